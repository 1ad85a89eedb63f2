"""Requests an operator sends to the USS (docs/model.md section 5, paper Figure 1).

* :class:`PathRequest` -- ``Request(path)``: a trajectory proposed by the operator, checked by
  VALIDATE_PATH.
* :class:`GroupRequest` -- ``Request(WG)``: waypoint groups ``WG_0 .. WG_{n-1}`` (one vertex
  of each to visit, in order), an earliest departure ``t_s`` and time constraints:
  :class:`MaxFlight`, :class:`Deadline` and :class:`Dwell`.

Two semantics exist (docs/model.md section 5): ``"paper"`` (departure at ``t_s`` exactly,
waiting anywhere is hovering, every time difference is measured between group *arrival*
times) and ``"skylanes"`` (take-off may wait on the ground at a station; ``MaxFlight``
counts from the *departure* of its origin group). The reference planner implements the
paper's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from skylanes.errors import InvalidRequestError

if TYPE_CHECKING:
    from collections.abc import Iterable

    from skylanes.graph.unit import UnitGraph
    from skylanes.trajectory import Trajectory

__all__ = [
    "Constraint",
    "Deadline",
    "Dwell",
    "GroupRequest",
    "MaxFlight",
    "PathRequest",
    "Semantics",
]

Semantics = Literal["paper", "skylanes"]


@dataclass(frozen=True)
class MaxFlight:
    """``time(WG_end) - time(WG_start) <= steps`` (battery: ``steps = H``).

    Under paper semantics both times are arrival times; under skylanes semantics the first
    is the departure from the origin group's vertex (after any dwell there).
    """

    start: int
    end: int
    steps: int


@dataclass(frozen=True)
class Deadline:
    """The chosen vertex of group ``group`` is reached by absolute step ``step``.

    On group 0 it bounds the take-off: the trajectory's first step (MODEL.md section 4),
    which is ``t_s`` under paper semantics and may be later under skylanes semantics,
    where the drone waits on the ground before it. A dwell at group 0 comes after that
    step (the visit's arrival), before the drone leaves the ground.
    """

    group: int
    step: int


@dataclass(frozen=True)
class Dwell:
    """The drone stays ``steps`` steps at the vertex of group ``group``.

    On the ground (``ground=True``, charging or delivery at a station: no resource) or
    hovering (``ground=False``: uses the hover point under the ``reserved`` policy).
    """

    group: int
    steps: int
    ground: bool = True


Constraint = MaxFlight | Deadline | Dwell


@dataclass(frozen=True)
class PathRequest:
    """``Request(path)``: an operator-proposed trajectory."""

    operation_id: str
    trajectory: Trajectory


@dataclass(frozen=True)
class GroupRequest:
    """``Request(WG)``: waypoint groups, earliest departure and constraints.

    Parameters
    ----------
    groups
        ``WG_0 .. WG_{n-1}``: each a non-empty tuple of unit vertex ids; ``WG_0`` holds the
        possible starts, ``WG_{n-1}`` the possible ends. ``n >= 2``.
    earliest_departure
        ``t_s``: the step the drone may take off (paper semantics: takes off).
    constraints
        :class:`MaxFlight`, :class:`Deadline` and :class:`Dwell` constraints.
    operation_id
        Id under which an approved plan is allocated.
    horizon
        Optional cap on the whole flight, in steps from ``t_s`` (planners bound their
        search with it when the constraints do not).
    """

    groups: tuple[tuple[int, ...], ...]
    earliest_departure: int
    constraints: tuple[Constraint, ...] = field(default=())
    operation_id: str = "request"
    horizon: int | None = None

    def __post_init__(self) -> None:
        try:
            groups = tuple(tuple(int(v) for v in g) for g in self.groups)
        except (TypeError, ValueError) as exc:
            msg = f"groups must be lists of vertex ids: {exc}"
            raise InvalidRequestError(msg) from exc
        object.__setattr__(self, "groups", groups)
        object.__setattr__(self, "constraints", tuple(self.constraints))
        if len(groups) < 2:
            msg = f"a group request needs at least two groups (start and end), got {len(groups)}"
            raise InvalidRequestError(msg)
        for i, g in enumerate(groups):
            if not g:
                msg = f"waypoint group {i} is empty"
                raise InvalidRequestError(msg)
        if isinstance(self.earliest_departure, bool) or not isinstance(
            self.earliest_departure, int
        ):
            msg = f"earliest_departure must be an integer step, got {self.earliest_departure!r}"
            raise InvalidRequestError(msg)
        if self.horizon is not None and self.horizon < 1:
            msg = f"horizon must be a positive number of steps, got {self.horizon}"
            raise InvalidRequestError(msg)
        for c in self.constraints:
            _check_constraint(c, len(groups), self.earliest_departure)

    @property
    def n_groups(self) -> int:
        """Number of waypoint groups ``k``."""
        return len(self.groups)

    def max_flights(self) -> list[MaxFlight]:
        """The :class:`MaxFlight` constraints."""
        return [c for c in self.constraints if isinstance(c, MaxFlight)]

    def deadlines(self) -> list[Deadline]:
        """The :class:`Deadline` constraints."""
        return [c for c in self.constraints if isinstance(c, Deadline)]

    def dwell(self, group: int) -> tuple[int, bool]:
        """``(steps, ground)`` to stay at group ``group`` (``(0, True)`` when none)."""
        steps, ground = 0, True
        for c in self.constraints:
            if isinstance(c, Dwell) and c.group == group:
                steps, ground = steps + c.steps, ground and c.ground
        return steps, ground

    def check_vertices(self, unit: UnitGraph) -> None:
        """Raise :class:`InvalidRequestError` if a group names a vertex not in ``unit``."""
        for i, g in enumerate(self.groups):
            for v in g:
                if not 0 <= v < unit.n_vertices:
                    msg = f"group {i}: unknown unit vertex {v} (the graph has {unit.n_vertices})"
                    raise InvalidRequestError(msg)

    def check_departure(self, now: int) -> None:
        """Raise :class:`InvalidRequestError` if ``t_s`` is before ``now``."""
        if self.earliest_departure < now:
            msg = (
                f"earliest departure {self.earliest_departure} is in the past of the "
                f"airspace (now = {now})"
            )
            raise InvalidRequestError(msg)


def _check_constraint(c: Constraint, k: int, earliest_departure: int) -> None:
    """Raise :class:`InvalidRequestError` if ``c`` does not fit a request of ``k`` groups."""
    if isinstance(c, MaxFlight):
        if not 0 <= c.start < c.end < k:
            msg = f"{c}: needs 0 <= start < end < {k}"
            raise InvalidRequestError(msg)
        if c.steps < 0:
            msg = f"{c}: steps must be >= 0"
            raise InvalidRequestError(msg)
    elif isinstance(c, Deadline):
        if not 0 <= c.group < k:
            msg = f"{c}: group out of range [0, {k})"
            raise InvalidRequestError(msg)
        if c.step < earliest_departure:
            msg = f"{c}: deadline before the earliest departure {earliest_departure}"
            raise InvalidRequestError(msg)
    elif isinstance(c, Dwell):
        _check_dwell(c, k)
    else:  # reachable from untyped callers
        msg = f"unknown constraint {c!r}"  # type: ignore[unreachable]
        raise InvalidRequestError(msg)


def _check_dwell(c: Dwell, k: int) -> None:
    if not 0 <= c.group < k - 1:
        msg = (
            f"{c}: a dwell needs a group in [0, {k - 1}) "
            "(the flight ends on arrival at the last group)"
        )
        raise InvalidRequestError(msg)
    if c.group == 0 and not c.ground:
        msg = f"{c}: a dwell at the start group is on the ground (before take-off)"
        raise InvalidRequestError(msg)
    if c.steps < 0:
        msg = f"{c}: steps must be >= 0"
        raise InvalidRequestError(msg)


def deadline_of(request: GroupRequest, group: int) -> int | None:
    """The tightest deadline on ``group``, if any."""
    steps = [c.step for c in request.deadlines() if c.group == group]
    return min(steps) if steps else None


def groups_of(vertices: Iterable[int]) -> tuple[int, ...]:
    """A group as a tuple of ints (helper for callers building requests)."""
    return tuple(int(v) for v in vertices)
