"""The brute-force oracle: an exhaustive search over ``(vertex, time)`` states.

No cleverness: a state is ``(t, group, vertex, group times, dwell left, on the ground)``
and every state reachable by ``t`` is kept, step after step, so the search finds the
earliest feasible arrival at the last group with every constraint checked exactly, under
either semantics and either hover policy. Small graphs and short horizons only: the tests
use it as the oracle of every planner.

From a state at step ``t`` the drone may move along an available unit edge, hover (when
the hover point is available; always under ``free``), or *claim* the next group when it
stands on one of its vertices (then it dwells there as the request says). Under
``skylanes`` semantics it may also stay on the ground at its start before take-off (the
trajectory then starts at the take-off). A deadline on group 0 bounds the take-off (the
trajectory's first step, group 0's arrival).

When nothing is found and the airspace holds zones, the search is made again with the
zones disregarded (the operations' resources still respected): the zones its earliest
trajectory uses at a step they block are the ones that keep the request out
(``BruteForceResult.zones``, the oracle of the planners' rejections with reason
``zone``; found here from the zones' own resources and windows).

The constraints are read from ``request.constraints`` here, not through the request's
helpers (``max_flights``, ``deadlines``, ``dwell``), which the planners use: a misreading
in one of them then shows as a disagreement instead of hiding in both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from skylanes.plans import Visit
from skylanes.requests import Deadline, Dwell, MaxFlight
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from skylanes.airspace import Airspace
    from skylanes.requests import GroupRequest, Semantics

__all__ = ["BruteForceResult", "brute_force_plan"]

Times = tuple[tuple[int, int], ...]  # (arrival, departure) at every claimed group
State = tuple[int, int, int, Times, int, bool]  # t, group, vertex, times, dwell left, ground


@dataclass(frozen=True)
class BruteForceResult:
    """Earliest arrival at the last group (``None`` if infeasible) and a witness plan."""

    arrival: int | None
    trajectory: Trajectory | None
    visits: tuple[Visit, ...] = ()
    zones: tuple[str, ...] = ()
    """When nothing is found: the zones the earliest trajectory found with the zones
    disregarded uses at a step they block, in the order it meets them (empty when the
    request is infeasible without them too, or that trajectory crosses none)."""


def brute_force_plan(
    airspace: Airspace,
    request: GroupRequest,
    *,
    semantics: Semantics = "paper",
    max_steps: int = 60,
) -> BruteForceResult:
    """Exhaustively find the earliest feasible arrival for ``request``.

    Parameters
    ----------
    airspace
        The airspace; it is not changed.
    request
        The group request.
    semantics
        ``"paper"`` or ``"skylanes"`` (see :mod:`skylanes.requests`).
    max_steps
        Search horizon from ``t_s`` when the request's own bounds are longer.
    """
    request.check_vertices(airspace.unit)
    found = _search(_Rules.of(airspace, request, semantics), request, max_steps)
    if found.arrival is not None or not airspace.zones:
        return found
    free = _search(_Rules.of(airspace, request, semantics, zones=False), request, max_steps)
    if free.trajectory is None:
        return found
    return BruteForceResult(None, None, zones=_crossed(airspace, free.trajectory))


def _crossed(airspace: Airspace, trajectory: Trajectory) -> tuple[str, ...]:
    """The zones whose resources ``trajectory`` uses at a step of their window."""
    held = [(hold, set(hold.resources.tolist())) for hold in airspace.zones]
    out: list[str] = []
    for t, r in airspace.resources(trajectory):
        for hold, resources in held:
            if hold.zone_id not in out and hold.active(t) and r in resources:
                out.append(hold.zone_id)
    return tuple(out)


def _search(rules: _Rules, request: GroupRequest, max_steps: int) -> BruteForceResult:
    """The exhaustive search under ``rules``."""
    t_s = request.earliest_departure
    t_end = t_s + max_steps
    if request.horizon is not None:
        t_end = min(t_end, t_s + request.horizon)
    parent: dict[State, tuple[State, bool] | None] = {}  # state -> (previous, on ground)
    pending = _seeds(rules, request, parent, t_end)
    goal: State | None = None
    for t in range(t_s, t_end + 1):
        frontier = pending.pop(t, [])
        goal = _claims(rules, parent, frontier, t)
        if goal is not None or t == t_end:
            break
        nxt = pending.setdefault(t + 1, [])
        for st in frontier:
            _successors(rules, parent, nxt, st, t)
    if goal is None:
        return BruteForceResult(None, None)
    return _witness(parent, goal)


@dataclass(frozen=True)
class _Rules:
    """The request's constraints, read from ``request.constraints``, on one airspace."""

    airspace: Airspace
    semantics: Semantics
    k: int
    groups: list[set[int]]
    flights: list[MaxFlight]
    deadlines: list[Deadline]
    dwells: list[Dwell]
    zones: bool = True
    """``False``: the zones in force are disregarded."""

    @classmethod
    def of(
        cls,
        airspace: Airspace,
        request: GroupRequest,
        semantics: Semantics,
        *,
        zones: bool = True,
    ) -> _Rules:
        """The rules of ``request`` on ``airspace`` under ``semantics``."""
        cs = request.constraints
        return cls(
            zones=zones,
            airspace=airspace,
            semantics=semantics,
            k=request.n_groups,
            groups=[set(g) for g in request.groups],
            flights=[c for c in cs if isinstance(c, MaxFlight)],
            deadlines=[c for c in cs if isinstance(c, Deadline)],
            dwells=[c for c in cs if isinstance(c, Dwell)],
        )

    def dwell(self, g: int) -> tuple[int, bool]:
        """Steps and whether on the ground at group ``g`` (several dwells add up)."""
        if g == self.k - 1:
            return 0, True
        mine = [c for c in self.dwells if c.group == g]
        return sum(c.steps for c in mine), all(c.ground for c in mine)

    def hover_ok(self, v: int, t: int) -> bool:
        """Whether the drone may hover at ``v`` during step ``t``."""
        return self.airspace.available(self.airspace.unit.n_edges + v, t, zones=self.zones)

    def ref_time(self, times: Times, g: int) -> int:
        """The time a ``max_flight`` clock of group ``g`` starts at."""
        return times[g][1] if self.semantics == "skylanes" else times[g][0]

    def claim_ok(self, times: Times, g: int, t: int) -> bool:
        """Whether group ``g`` may be claimed at ``t``: its constraints that end there."""
        for c in self.flights:
            if c.end == g and t - self.ref_time(times, c.start) > c.steps:
                return False
        return all(not (d.group == g and t > d.step) for d in self.deadlines)

    def alive(self, times: Times, t: int) -> bool:
        """No constraint towards a later group is already missed at ``t``."""
        g = len(times) - 1
        for c in self.flights:
            if c.start <= g < c.end and t - self.ref_time(times, c.start) > c.steps:
                return False
        return all(not (d.group > g and t > d.step) for d in self.deadlines)

    def seed(self, t0: int, s: int) -> State:
        """Group 0 claimed at ``s`` at ``t0``, its dwell ahead."""
        steps, ground = self.dwell(0)
        return (t0, 0, s, ((t0, t0 + steps),), steps, ground)


def _seeds(
    rules: _Rules,
    request: GroupRequest,
    parent: dict[State, tuple[State, bool] | None],
    t_end: int,
) -> dict[int, list[State]]:
    """The start states by step: at ``t_s``, or any step up to ``t_end`` (``skylanes``)."""
    t_s = request.earliest_departure
    pending: dict[int, list[State]] = {}
    starts = [t_s] if rules.semantics == "paper" else list(range(t_s, t_end + 1))
    starts = [t0 for t0 in starts if rules.claim_ok((), 0, t0)]  # group 0's deadline: take-off
    for t0 in starts:
        for s in dict.fromkeys(request.groups[0]):
            st = rules.seed(t0, s)
            parent[st] = None
            pending.setdefault(t0, []).append(st)
    return pending


def _claims(
    rules: _Rules,
    parent: dict[State, tuple[State, bool] | None],
    frontier: list[State],
    t: int,
) -> State | None:
    """Add to ``frontier`` the claims made at ``t``; the goal state if the last is claimed."""
    i = 0
    while i < len(frontier):  # claims happen within the step
        st = frontier[i]
        i += 1
        _, g, v, times, left, _ = st
        if left == 0 and g + 1 < rules.k and v in rules.groups[g + 1]:
            if not rules.claim_ok(times, g + 1, t):
                continue
            steps, ground = rules.dwell(g + 1)
            new: State = (t, g + 1, v, (*times, (t, t + steps)), steps, ground)
            if new not in parent:
                parent[new] = (st, False)
                if g + 1 == rules.k - 1:
                    return new
                frontier.append(new)
    return None


def _successors(
    rules: _Rules,
    parent: dict[State, tuple[State, bool] | None],
    nxt: list[State],
    st: State,
    t: int,
) -> None:
    """Add to ``nxt`` the states at ``t + 1`` that follow ``st``: dwell, hover or move."""
    _, g, v, times, left, ground = st
    if g == rules.k - 1:
        return
    if left > 0:  # dwelling: stay, on the ground or hovering
        if ground or rules.hover_ok(v, t):
            _push(parent, nxt, (t + 1, g, v, times, left - 1, ground), st, ground=ground)
        return
    if not rules.alive(times, t + 1):
        return
    if rules.hover_ok(v, t):
        _push(parent, nxt, (t + 1, g, v, times, 0, False), st, ground=False)
    unit = rules.airspace.unit
    for e in unit.out_edges(v).tolist():
        if rules.airspace.available(e, t, zones=rules.zones):
            u = int(unit.edge_dst[e])
            _push(parent, nxt, (t + 1, g, u, times, 0, False), st, ground=False)


def _push(
    parent: dict[State, tuple[State, bool] | None],
    nxt: list[State],
    new: State,
    prev: State,
    *,
    ground: bool,
) -> None:
    if new not in parent:
        parent[new] = (prev, ground)
        nxt.append(new)


def _witness(parent: dict[State, tuple[State, bool] | None], goal: State) -> BruteForceResult:
    chain: list[tuple[State, tuple[State, bool] | None]] = []
    st: State | None = goal
    while st is not None:
        link = parent[st]
        chain.append((st, link))
        st = None if link is None else link[0]
    chain.reverse()
    t0 = chain[0][0][0]
    verts: dict[int, int] = {}
    ground: dict[int, bool] = {}
    for state, link in chain:
        t = state[0]
        verts[t] = state[2]  # a claim keeps the step and the vertex
        if link is not None and link[0][0] == t - 1:
            ground[t - 1] = link[1]
    n = goal[0] - t0
    trajectory = Trajectory(
        t0, [verts[t0 + i] for i in range(n + 1)], ground=[ground[t0 + i] for i in range(n)]
    )
    visits = tuple(
        Visit(group=g, vertex=verts[a], arrival=a, departure=dep)
        for g, (a, dep) in enumerate(goal[3])
    )
    return BruteForceResult(goal[0], trajectory, visits)
