"""The baseline of the paper's comparison ("d", its reference [6]).

Each leg is a shortest path in the idle unit graph (fewest unit edges, multi-source from
the leg's possible starts to the nearest vertex of the next group), chosen ignoring
traffic; then the path is scheduled in time by hovering in place whenever the next edge is
not available, within the same deadlines, battery (``max_flight``) and dwells. No detours:
where the space-time planners go around, the baseline waits.

Semantics: ``paper`` (take-off at ``t_s``, every wait hovers) or ``skylanes`` (the first
wait at the start is on the ground). Waiting in the air needs the hover point under the
``reserved`` policy; where it is taken the baseline fails (reason ``conflict``). A failure
has reason ``zone`` when the zones in force caused it: the same schedule with them
disregarded succeeds, and the zones that schedule crosses are named.

Like the other planners it only reads the airspace, unless asked to allocate the plan.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from skylanes.errors import InvalidRequestError
from skylanes.graph.hops import hop_distances
from skylanes.planners._zones import closed_group, conflict_rejection, zone_cause
from skylanes.plans import Plan, Rejection, RejectionReason, Visit
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from skylanes.airspace import Airspace
    from skylanes.graph.unit import UnitGraph
    from skylanes.requests import GroupRequest, Semantics

__all__ = ["baseline_plan"]

MAX_WAIT = 2000
"""Longest a drone waits for one edge before the baseline gives up, in steps."""


def _shortest_leg(unit: UnitGraph, sources: list[int], targets: set[int]) -> list[int] | None:
    """Fewest-edge path from any of ``sources`` to the nearest of ``targets`` (idle graph)."""
    best: tuple[int, int, int] | None = None  # (hops, source, target)
    for s in sources:
        dist = hop_distances(unit.out_ptr, unit.out_edge, unit.edge_dst, s, unit.n_vertices)
        for t in sorted(targets):
            if dist[t] >= 0 and (best is None or dist[t] < best[0]):
                best = (int(dist[t]), s, t)
    if best is None:
        return None
    _, s, t = best
    dist = hop_distances(unit.out_ptr, unit.out_edge, unit.edge_dst, s, unit.n_vertices)
    path = [t]
    while path[-1] != s:  # walk back along decreasing distance, smallest vertex id first
        v = path[-1]
        prev = [int(u) for u in unit.neighbors(v).tolist() if dist[u] == dist[v] - 1]
        path.append(min(prev))
    path.reverse()
    return path


def baseline_plan(
    airspace: Airspace,
    request: GroupRequest,
    *,
    semantics: Semantics = "paper",
    allocate: bool = False,
) -> Plan | Rejection:
    """Plan ``request`` the baseline way: shortest legs, waiting in place for traffic.

    Parameters
    ----------
    airspace
        The airspace; read only, unless ``allocate``.
    request
        The group request.
    semantics
        ``"paper"`` or ``"skylanes"`` (see :mod:`skylanes.requests`).
    allocate
        Also allocate the plan in the airspace. By default the airspace is not changed.

    Returns
    -------
    Plan or Rejection

    Raises
    ------
    InvalidRequestError
        Unknown vertices, ``t_s`` before the airspace's ``now``, or an unknown
        ``semantics``.
    """
    if semantics not in ("paper", "skylanes"):
        msg = f"semantics must be 'paper' or 'skylanes', got {semantics!r}"
        raise InvalidRequestError(msg)
    answer = _schedule(airspace, request, semantics)
    if isinstance(answer, Rejection):
        answer = zone_cause(
            airspace, answer, lambda: _schedule(airspace, request, semantics, zones=False)
        )
    if allocate and isinstance(answer, Plan):
        airspace.allocate(answer.operation_id, answer.trajectory)
    return answer


Failure = tuple[RejectionReason, str]
"""Why a schedule fails: the rejection's reason and message."""


def _blocked(
    airspace: Airspace, resource: int, t: int, reason: RejectionReason, text: str
) -> Failure:
    """A failure at an unavailable resource, naming the zones that block it there.

    The reason stays ``reason``: whether the zones *caused* the failure is decided by
    scheduling once more with them disregarded (:func:`baseline_plan`).
    """
    ids = airspace.zones_at(resource, t)
    if ids:
        names = ", ".join(repr(z) for z in ids)
        return reason, f"{text}: it lies in zone {names} at step {t}"
    return reason, text


@dataclass
class _Flight:
    """The trajectory being scheduled: vertices, ground flags, visits, and the current step.

    Scheduled before ``horizon``, with the zones in force respected unless ``zones`` is
    false.
    """

    t: int
    horizon: int
    zones: bool
    verts: list[int] = field(default_factory=list)
    ground: list[bool] = field(default_factory=list)
    visits: list[Visit] = field(default_factory=list)

    def step(self, v: int, *, ground: bool) -> None:
        """Spend the current step going to (or staying at) ``v``."""
        self.verts.append(v)
        self.ground.append(ground)
        self.t += 1


def _schedule(
    airspace: Airspace, request: GroupRequest, semantics: Semantics, *, zones: bool = True
) -> Plan | Rejection:
    """The baseline's plan of ``request``; the airspace is not changed.

    ``zones=False`` disregards the zones in force (the operations' resources still count).
    """
    unit = airspace.unit
    request.check_vertices(unit)
    request.check_departure(airspace.now)
    closed = closed_group(airspace, request)
    if closed is not None:
        return closed
    op, k = request.operation_id, request.n_groups
    t_s = request.earliest_departure
    horizon = t_s + (request.horizon if request.horizon is not None else 10 * MAX_WAIT)
    flight = _Flight(t=t_s, horizon=horizon, zones=zones)
    cur_sources = list(dict.fromkeys(request.groups[0]))
    for g in range(k - 1):
        leg = _shortest_leg(unit, cur_sources, set(request.groups[g + 1]))
        if leg is None:
            return Rejection(op, RejectionReason.NO_PATH, f"group {g + 1} is out of reach")
        failure = (
            _take_off(airspace, request, leg, flight, semantics=semantics) if g == 0 else None
        )
        failure = failure or _fly(airspace, leg, flight)
        failure = failure or _arrive(airspace, request, flight, leg[-1], semantics=semantics)
        if failure is not None:
            return Rejection(op, *failure)
        cur_sources = [leg[-1]]
    t0 = flight.visits[0].arrival
    trajectory = Trajectory(t0, np.array(flight.verts, dtype=np.int64), ground=flight.ground)
    conflict = airspace.first_conflict(trajectory) if zones else None
    if conflict is not None:  # pragma: no cover - each step was checked as it was taken
        return conflict_rejection(op, conflict)
    return Plan(op, trajectory, tuple(flight.visits))


def _take_off(
    airspace: Airspace,
    request: GroupRequest,
    leg: list[int],
    flight: _Flight,
    *,
    semantics: Semantics,
) -> Failure | None:
    """Group 0: its dwell on the ground, then the take-off along ``leg``.

    Under ``skylanes`` semantics the drone waits on the ground until the first edge is
    available; under ``paper`` semantics it takes off at ``t_s`` (plus the dwell).
    """
    s0, _ = request.dwell(0)
    t_s = request.earliest_departure
    t0 = t_s
    if semantics == "skylanes" and len(leg) > 1:  # wait on the ground, then go
        e = airspace.unit.find_edge(leg[0], leg[1])
        take_off, last = t_s + s0, flight.horizon
        while not airspace.available(e, take_off, zones=flight.zones) and take_off < last:
            take_off += 1
        if take_off >= last:
            text = "no take-off within the horizon"
            return _blocked(airspace, e, last - 1, RejectionReason.HORIZON, text)
        t0 = take_off - s0
    flight.verts = [leg[0]] * (s0 + 1)
    flight.ground = [True] * s0
    flight.visits = [Visit(0, leg[0], t0, t0 + s0)]
    problem = _check(request, flight.visits, semantics)  # a deadline on the take-off
    if problem:
        return RejectionReason.CONSTRAINT, problem
    flight.t = t0 + s0
    return None


def _fly(airspace: Airspace, leg: list[int], flight: _Flight) -> Failure | None:
    """Follow ``leg``, hovering in place while the next edge is not available."""
    unit = airspace.unit
    hover_res = unit.n_edges
    for v_next in leg[1:]:
        v = flight.verts[-1]
        e = unit.find_edge(v, v_next)
        waited = 0
        while not airspace.available(e, flight.t, zones=flight.zones):
            if waited >= MAX_WAIT or flight.t >= flight.horizon:
                text = f"waited too long for edge {e}"
                return _blocked(airspace, e, flight.t, RejectionReason.HORIZON, text)
            if not airspace.available(hover_res + v, flight.t, zones=flight.zones):
                text = f"cannot hover at {v} during step {flight.t}"
                return _blocked(airspace, hover_res + v, flight.t, RejectionReason.CONFLICT, text)
            flight.step(v, ground=False)
            waited += 1
        flight.step(v_next, ground=False)
    return None


def _arrive(
    airspace: Airspace,
    request: GroupRequest,
    flight: _Flight,
    vertex: int,
    *,
    semantics: Semantics,
) -> Failure | None:
    """The visit of the next group at ``vertex``: its constraints, then its dwell."""
    b = len(flight.visits)
    arrival = flight.t
    steps, gr = request.dwell(b) if b < request.n_groups - 1 else (0, True)
    flight.visits.append(Visit(b, vertex, arrival, arrival + steps))
    if request.horizon is not None and arrival > request.earliest_departure + request.horizon:
        return RejectionReason.HORIZON, f"group {b} beyond the horizon"
    problem = _check(request, flight.visits, semantics)
    if problem:
        return RejectionReason.CONSTRAINT, problem
    hover = airspace.unit.n_edges + vertex
    for _ in range(steps):
        if not gr and not airspace.available(hover, flight.t, zones=flight.zones):
            text = f"cannot hover at {vertex}"
            return _blocked(airspace, hover, flight.t, RejectionReason.CONFLICT, text)
        flight.step(vertex, ground=gr)
    return None


def _check(request: GroupRequest, visits: list[Visit], semantics: Semantics) -> str | None:
    b = len(visits) - 1
    arrival = visits[b].arrival
    for c in request.max_flights():
        if c.end == b:
            start = (
                visits[c.start].departure if semantics == "skylanes" else visits[c.start].arrival
            )
            if arrival - start > c.steps:
                return f"{c} missed: {arrival - start} steps"
    for d in request.deadlines():
        if d.group == b and arrival > d.step:
            return f"{d} missed: arrival {arrival}"
    return None
