"""What planners answer: an approved :class:`Plan` or a :class:`Rejection` with a reason."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from skylanes.trajectory import Trajectory

__all__ = ["Conflict", "Plan", "Rejection", "RejectionReason", "Visit"]


class RejectionReason(StrEnum):
    """Machine-readable reason of a rejection."""

    CONFLICT = "conflict"
    """A resource of the proposed trajectory is not available (VALIDATE_PATH)."""
    NO_PATH = "no_path"
    """No trajectory reaches the groups within the search limits."""
    CONSTRAINT = "constraint"
    """Paths exist, but none meets the time constraints."""
    HORIZON = "horizon"
    """The request reaches beyond the airspace's planning horizon."""
    INVALID = "invalid"
    """The request is malformed."""
    ZONE = "zone"
    """An airspace constraint (a zone) keeps the request out: the proposed trajectory
    enters an active zone (VALIDATE_PATH, the baseline), every vertex of a waypoint
    group lies in zones that are active over the request's whole window, or a search
    failed that succeeds with the zones in force disregarded (and its plan then crosses
    them): see ``docs/zones.md``."""


@dataclass(frozen=True)
class Conflict:
    """The first conflict of a trajectory: at ``step`` its ``resource`` is blocked.

    ``blocking_resource`` is the resource in use that conflicts with it and ``holder``
    the operation that holds that resource. When an active zone blocks the resource
    itself, ``zone`` is the zone's id, ``blocking_resource`` the resource and ``holder``
    empty (a zone is held by no operation).
    """

    step: int
    resource: int
    blocking_resource: int
    holder: str
    zone: str | None = None

    def describe(self) -> str:
        """A human sentence."""
        if self.zone is not None:
            return f"resource {self.resource} at step {self.step} lies in zone {self.zone!r}"
        return (
            f"resource {self.resource} at step {self.step} conflicts with resource "
            f"{self.blocking_resource} held by operation {self.holder!r}"
        )


@dataclass(frozen=True)
class Visit:
    """Where and when a plan visits one waypoint group.

    ``departure`` is ``arrival`` plus any dwell at the vertex.
    """

    group: int
    vertex: int
    arrival: int
    departure: int


@dataclass(frozen=True)
class Plan:
    """An approved trajectory (and, for group requests, its group visits).

    The planners allocate it in their airspace only when called with ``allocate=True``.
    """

    operation_id: str
    trajectory: Trajectory
    visits: tuple[Visit, ...] = ()

    @property
    def arrival(self) -> int:
        """Landing step (arrival at the last group)."""
        return self.trajectory.t_end

    @property
    def approved(self) -> bool:
        """Always true (a :class:`Rejection` is false)."""
        return True


@dataclass(frozen=True)
class Rejection:
    """A rejected request, with a machine-readable reason and a human message."""

    operation_id: str
    reason: RejectionReason
    message: str
    conflict: Conflict | None = None
    zone: str | None = None
    """The id of the zone behind a rejection with reason ``zone`` (the first of ``zones``)."""
    zones: tuple[str, ...] = ()
    """The ids of every zone behind a rejection with reason ``zone``: for a search, the
    zones the plan found with the zones disregarded crosses, in the order it meets
    them; otherwise ``(zone,)``."""

    def __post_init__(self) -> None:
        if self.zone is not None and not self.zones:
            object.__setattr__(self, "zones", (self.zone,))

    @property
    def approved(self) -> bool:
        """Always false."""
        return False
