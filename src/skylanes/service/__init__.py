"""The USS service: an HTTP API over one airspace, with durable storage.

Operators send ``Request(path)`` or ``Request(WG)`` and get ``Approved(path)`` or
``Rejected`` (the paper's Figure 1). See ``docs/service.md``.

How it stays correct
--------------------
The promise is that two approved operations never conflict, and that an operation is
approved only once it is durable. The parts, each in its own module with its own locks:

- :mod:`~skylanes.service.core`, the facade the routers call (:class:`Uss`).
- :mod:`~skylanes.service._overlay`: the airspace, its lock, and the allocations decided
  but not yet applied to it.
- :mod:`~skylanes.service._commit`: the group commit of new operations.
- :mod:`~skylanes.service._startup`: the database's fingerprint, the rebuild, the warm-up.
- :mod:`~skylanes.service._time`: steps and instants.
- :mod:`~skylanes.service._writer`: one server per SQLite database.
- :mod:`~skylanes.service._replica`: several servers on one PostgreSQL database, each
  airspace a replica of one ordered log of changes.

Allocation is serialized, so two requests can never both win the same space-time
resource. Waypoint-group requests are planned beside each other (``planning_threads`` at
once, holding the airspace's lock shared: the planner only reads). Each plan is then
*decided* alone, under the decision lock: it wins if it fits both the airspace and the
allocations decided but not yet applied to it, which are kept in a small second airspace
(the *overlay*) and go into the airspace as soon as nobody is reading it. So deciding
never waits for a long search to end, and a search never sees the arrays change under
it. A plan that meets an allocation decided meanwhile is drafted again once that
allocation is in the airspace (waiting for it does not hold up new searches), and after
two such tries planned alone, with everything applied. A plan that still fits is as
early as one made now, since the airspace only gained traffic meanwhile (or, after a
cancellation, the request is served as if it came first). Paths, deliveries,
cancellations and state changes take the lock alone, with everything applied first.

The approved operation is then committed to storage (outside the lock, so the next
request plans while this one is written) and only then answered: an operation is durable
before anyone is told it was approved. If the commit fails, the request fails with a
5xx, and the allocation is released once the operation is proved not stored (a commit
can succeed and still raise); while storage cannot tell, the allocation stays held and
the outcome is settled before a later commit. Until then, other requests see its
resources as taken (a rejection in that window is against an allocation that did not
last). Before each commit, the batch's transaction checks that this server still holds
the database's writer lock; once it is lost, the server approves nothing more.

A state change is written to storage first, without holding the airspace; an ended
operation gives its resources back only once that is stored.

On start-up the airspace is rebuilt from storage: every accepted or activated operation
that has not landed is allocated again, in approval order, then the airspace advances to
the present step.

Time: step ``t`` covers ``[epoch + t * step_seconds, epoch + (t + 1) * step_seconds)``.
The epoch is fixed when the database is created.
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
