"""The USS service: an HTTP API over one airspace, with durable storage.

Operators send ``Request(path)`` or ``Request(WG)`` and get ``Approved(path)`` or
``Rejected`` (the paper's Figure 1). See ``docs/service.md``.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from skylanes.service.app import create_app
    from skylanes.service.core import Actor, ServiceStateError, Uss
    from skylanes.service.settings import DEFAULT_DB_URL, ServiceSettings

__all__ = ["DEFAULT_DB_URL", "Actor", "ServiceSettings", "ServiceStateError", "Uss", "create_app"]

_WHERE = {
    "create_app": "app",
    "Actor": "core",
    "ServiceStateError": "core",
    "Uss": "core",
    "DEFAULT_DB_URL": "settings",
    "ServiceSettings": "settings",
}


def __getattr__(name: str) -> Any:  # noqa: ANN401 - the names above, imported on first use
    # lazily, so that the CLI's other commands do not pay for FastAPI at start-up
    if name in _WHERE:
        return getattr(importlib.import_module(f"skylanes.service.{_WHERE[name]}"), name)
    msg = f"module {__name__!r} has no attribute {name!r}"
    raise AttributeError(msg)
