"""What the service's parts read of the server itself (:class:`skylanes.service.core.Uss`).

Each part states what it needs as a :class:`~typing.Protocol` built on :class:`Server`,
so that none of them imports the server's module.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    import contextlib
    from collections.abc import Sequence

    from sqlalchemy.orm import Session

    from skylanes.airspace import CompiledAirspace
    from skylanes.trajectory import Trajectory

__all__ = ["Server"]


class Server(Protocol):
    """The airspace, a storage session, the airspace alone, and the shared log's order."""

    @property
    def airspace(self) -> CompiledAirspace: ...

    def session(self) -> Session: ...

    def _alone(self) -> contextlib.AbstractContextManager[int]: ...

    def log_guard(
        self,
        session: Session,
        kind: str,
        ids: list[str],
        claims: list[tuple[str, Trajectory]] | None = None,
        *,
        strict: bool = False,
        replanned: Sequence[str] = (),
    ) -> None: ...

    def log_settled(self, session: Session) -> None: ...
