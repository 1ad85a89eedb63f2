"""The USS service: an HTTP API over one airspace, with durable storage.

Operators send ``Request(path)`` or ``Request(WG)`` and get ``Approved(path)`` or
``Rejected`` (the paper's Figure 1). See ``docs/service.md``.
"""

from __future__ import annotations

from skylanes.service.app import create_app
from skylanes.service.core import Actor, ServiceStateError, Uss
from skylanes.service.settings import DEFAULT_DB_URL, ServiceSettings

__all__ = ["DEFAULT_DB_URL", "Actor", "ServiceSettings", "ServiceStateError", "Uss", "create_app"]
