"""UTM_COMPUTE_PATH, the paper's planner (Algorithms 2-4), as the reference.

This module reads like the pseudocode of Section IV-B on purpose: plain Python, dicts and a
binary heap, no cleverness. It answers a :class:`~skylanes.requests.GroupRequest` under the
paper's semantics (docs/model.md section 5): take-off at ``t_s`` exactly, every wait is a hover,
every time difference is measured between group *arrival* times. It returns a
:class:`Plan` or a :class:`Rejection`; the airspace is only read, unless the caller asks
for the paper's line 29 (PRUNE_GRAPH: allocate the trajectory) with ``allocate=True``.

Readings of the pseudocode
--------------------------
Where the pseudocode is wrong or silent we chose, and write down, the reading that matches
the text around it:

1. **Line 19's loop condition.** It reads ``REACHED_ALL_GROUP_VERTICES(WG, i+1)`` where the
   text says the loop runs while "there are destination vertices which are not yet
   reached": we use ``not REACHED_ALL_GROUP_VERTICES``.
2. **What "reached" means during a leg.** ``wgTime`` of ``WG[i+1]`` is only set after the
   loop (lines 40-44), so Algorithm 4 on ``wgTime`` could never stop the loop early. A
   destination vertex counts as reached once the search has discovered it (coloured gray).
3. **``wgTime`` of the start group** (Algorithm 3, line 5, "based on the Request"): the
   earliest departure ``t_s`` for every start vertex.
4. **When the search of a leg stops.** When the queue is empty, when every vertex of
   ``WG[i+1]`` is reached, or when the element dequeued at ``t`` could only reach a vertex
   at ``t + 1 > t_s + t_maxIntervalTime`` (line 19's ``t <= t_s + t_maxIntervalTime``,
   read as a bound on arrival times: ``t_maxIntervalTime`` is "the maximum path length").
5. **``COMPUTE_INTERVAL_MAX_TIME(WG, i, i+1)``.** The smallest slack any constraint leaves
   for the leg, measured from the leg's earliest departure ``t_s``: ``T - (t_s - a_min)``
   for every ``MaxFlight(a, c, T)`` with ``a <= i < c`` (``a_min`` the earliest arrival at
   group ``a``), ``t - t_s`` for every ``Deadline(c, t)`` with ``c > i``, the request's
   ``horizon``, and otherwise ``default_interval`` steps. It bounds the search only; the
   exact test is item 6.
6. **``CHECK_TIME_CONSTRAINTS(WG[b][j])``** checks every constraint that *ends* at group
   ``b`` for the path that reaches this vertex: ``MaxFlight(a, b, T)`` against the arrival
   time at group ``a`` along that path, ``Deadline(b, t)``, the horizon, and, for a
   hovering dwell under the ``reserved`` policy, that the hover point is free for it.
7. **Line 6's ``t_s``** is the earliest departure from ``WG[i]``: ``wgTime`` plus the
   dwell at the group (zero without :class:`~skylanes.requests.Dwell`).
8. **Waiting** (line 36) is a hover at ``v``; under the ``reserved`` policy it needs ``h(v)``
   available during that step (the paper's model is ``free``, where it always is).
9. **Ties** in the priority queue (same ``t``) are broken first-in, first-out; vertices of
   a group are seeded in the order the request lists them.
10. **A vertex both in ``WG[i]`` and ``WG[i+1]``** starts the leg gray, so the search never
    discovers it (line 22). For an intermediate group, lines 40-44 then assign it an empty
    leg at its own departure time; for the last group, line 27 never fires for it, so it
    is never the end of the trajectory. (The workloads draw consecutive groups apart.)
11. **Dwell** (not in the paper): a group vertex seeds the next leg at its arrival plus the
    dwell. As every seed is coloured gray from the start (line 14), a path from another
    seed cannot pass through it earlier (line 22): with dwells the planner is no longer
    exact even with hover ``free`` (the brute-force oracle finds such cases).

Rejections: ``no_path`` when a leg's search reaches no vertex of the next group before its
queue empties, ``constraint`` when the vertices it reaches all fail the constraints (or the
constraints leave no time), ``horizon`` when the search ran out of the default interval or
the request's horizon; ``zone`` instead of any of them when the same search with the zones
in force disregarded plans the request through a zone
(:func:`skylanes.planners._zones.zone_cause`), or at once when zones close a waypoint
group.
"""

from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from skylanes.errors import InvalidRequestError
from skylanes.planners._zones import closed_group, zone_cause
from skylanes.plans import Plan, Rejection, RejectionReason, Visit
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from skylanes.airspace import Airspace
    from skylanes.graph.unit import UnitGraph
    from skylanes.requests import GroupRequest, Semantics

__all__ = ["DEFAULT_INTERVAL", "utm_compute_path"]

INF = math.inf
DEFAULT_INTERVAL = 1000
"""Search bound of a leg, in steps, when no constraint gives one."""


class Reads(Protocol):
    """What the search reads of the airspace: the unit graph and availability."""

    @property
    def unit(self) -> UnitGraph:
        """The unit graph ``G_u``."""
        ...

    def available(self, resource: int, t: int) -> bool:
        """Whether ``resource`` can be used during step ``t``."""
        ...


class _ZoneFree:
    """An airspace read with its zones disregarded (the operations' resources count)."""

    def __init__(self, airspace: Airspace) -> None:
        self.airspace = airspace

    @property
    def unit(self) -> UnitGraph:
        """The airspace's unit graph."""
        return self.airspace.unit

    def available(self, resource: int, t: int) -> bool:
        """:meth:`Airspace.available` with ``zones=False``."""
        return self.airspace.available(resource, t, zones=False)


@dataclass
class WGElement:
    """``WG[i][j]``: a vertex of a waypoint group with the fields the paper gives it."""

    vertex: int
    wgTime: float = INF  # noqa: N815 - the paper's name
    path: list[tuple[int, int]] | None = None  # the leg from WG[i-1], as [(v, t), ...]
    prev: WGElement | None = field(default=None, repr=False)  # where that leg started
    dwell: int = 0
    ground: bool = True

    @property
    def departure(self) -> float:
        """When the drone leaves this vertex: arrival plus dwell."""
        return self.wgTime + self.dwell


def INIT_GROUPS(request: GroupRequest) -> list[list[WGElement]]:  # noqa: N802
    """Algorithm 3: ``wgTime = t_s`` in ``WG[0]``, infinity elsewhere; no paths."""
    WG: list[list[WGElement]] = []  # noqa: N806
    for i, group in enumerate(request.groups):
        dwell, ground = request.dwell(i)
        row = []
        for v in dict.fromkeys(group):  # a vertex listed twice is one element
            e = WGElement(vertex=v, dwell=dwell, ground=ground)
            if i == 0:
                e.wgTime = request.earliest_departure
            row.append(e)
        WG.append(row)
    return WG


def REACHED_ALL_GROUP_VERTICES(WG: list[list[WGElement]], i: int, color: dict[int, str]) -> bool:  # noqa: N802, N803
    """Algorithm 4, on the search's colours (reading 2)."""
    return all(color.get(e.vertex) == "gray" for e in WG[i])


def _arrival_at(e: WGElement, group: int, at: int) -> float:
    """Arrival time at group ``group`` along the chain that ends at ``e`` (group ``at``)."""
    node: WGElement | None = e
    while node is not None and at > group:
        node, at = node.prev, at - 1
    return INF if node is None else node.wgTime


def COMPUTE_INTERVAL_MAX_TIME(  # noqa: N802
    WG: list[list[WGElement]],  # noqa: N803
    request: GroupRequest,
    i: int,
    t_s: float,
    default_interval: int,
) -> tuple[int, bool]:
    """Reading 5. Returns ``(steps, from_constraints)``."""
    bounds: list[float] = []
    for c in request.max_flights():
        if c.start <= i < c.end:
            a_min = min(e.wgTime for e in WG[c.start])
            bounds.append(c.steps - (t_s - a_min))
    bounds.extend(dl.step - t_s for dl in request.deadlines() if dl.group > i)
    limits: list[float] = [float(default_interval)]
    if request.horizon is not None:
        limits.append(request.earliest_departure + request.horizon - t_s)
    hard = min(bounds) if bounds else INF
    soft = min(limits)
    return (int(hard), True) if hard <= soft else (int(soft), False)


def CHECK_TIME_CONSTRAINTS(  # noqa: N802
    element: WGElement,
    b: int,
    arrival: float,
    source: WGElement,
    *,
    request: GroupRequest,
    airspace: Reads,
) -> bool:
    """Reading 6: the constraints that end at group ``b``, for this vertex and arrival.

    ``source`` is the element of ``WG[b-1]`` the leg to this vertex started from.
    """
    if arrival == INF:
        return False
    for c in request.max_flights():
        if c.end == b:
            start = _arrival_at(source, c.start, b - 1)
            if arrival - start > c.steps:
                return False
    for dl in request.deadlines():
        if dl.group == b and arrival > dl.step:
            return False
    if request.horizon is not None and arrival > request.earliest_departure + request.horizon:
        return False
    if element.dwell and not element.ground and b < request.n_groups - 1:
        h = airspace.unit.hover_resource(element.vertex)
        t0 = int(arrival)
        if not all(airspace.available(h, t) for t in range(t0, t0 + element.dwell)):
            return False
    return True


def ASSIGN_PATH(  # noqa: N802
    element: WGElement, source: WGElement, leg: list[tuple[int, int]]
) -> None:
    """Set ``wgTime``, ``path`` and the element the leg started from."""
    element.wgTime = leg[-1][1]
    element.path = leg
    element.prev = source


def _leg_path(u: int, pi: dict[int, int | None], time: dict[int, float]) -> list[tuple[int, int]]:
    """Follow ``pi`` back from ``u``; fill the waits as hovers. Returns ``[(v, t), ...]``."""
    chain = [u]
    while (p := pi[chain[-1]]) is not None:
        chain.append(p)
    chain.reverse()
    out: list[tuple[int, int]] = [(chain[0], int(time[chain[0]]))]
    for b in chain[1:]:
        tb = int(time[b])
        a, ta = out[-1]
        out.extend((a, t) for t in range(ta + 1, tb))  # hovering at a until it leaves
        out.append((b, tb))
    return out


def _trajectory(last: WGElement, n_groups: int) -> tuple[Trajectory, tuple[Visit, ...]]:
    """Concatenate the legs along ``prev``, with the dwells between them."""
    elements = []
    node: WGElement | None = last
    while node is not None:
        elements.append(node)
        node = node.prev
    elements.reverse()
    assert len(elements) == n_groups
    verts: list[int] = [elements[0].vertex]
    ground: list[bool] = []
    t0 = int(elements[0].wgTime)
    visits = []
    for g, e in enumerate(elements):
        if g > 0:
            assert e.path is not None
            for v, _ in e.path[1:]:
                verts.append(v)
                ground.append(False)
        arrival = int(e.wgTime)
        dwell = e.dwell if g < n_groups - 1 else 0
        verts.extend([e.vertex] * dwell)
        ground.extend([e.ground] * dwell)
        visits.append(Visit(group=g, vertex=e.vertex, arrival=arrival, departure=arrival + dwell))
    return Trajectory(t0, verts, ground=ground), tuple(visits)


def utm_compute_path(
    airspace: Airspace,
    request: GroupRequest,
    *,
    semantics: Semantics = "paper",
    default_interval: int = DEFAULT_INTERVAL,
    allocate: bool = False,
) -> Plan | Rejection:
    """Algorithm 2, UTM_COMPUTE_PATH: plan a waypoint-group request the paper's way.

    Parameters
    ----------
    airspace
        The space-time airspace (its unit graph is ``G_u``); read only, unless
        ``allocate``.
    request
        The waypoint groups, ``t_s`` and constraints.
    semantics
        ``"paper"``, the only semantics the paper's planner has (the parameter is there so
        that every planner takes the same keywords).
    default_interval
        Search bound of a leg when no constraint gives one (reading 5).
    allocate
        Also allocate the trajectory in the airspace (line 29, PRUNE_GRAPH). By default the
        airspace is not changed.

    Returns
    -------
    Plan or Rejection

    Raises
    ------
    InvalidRequestError
        Unknown vertices, ``t_s`` before the airspace's ``now``, or ``semantics`` other
        than ``"paper"``.

    Examples
    --------
    >>> from skylanes.airspace import Airspace
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> from skylanes.requests import GroupRequest
    >>> unit = build_unit_graph(load_map("grid:1x3:10"), d=10)  # 0 - 1 - 2
    >>> air = Airspace(unit, hover="free")
    >>> a = GroupRequest(((0,), (2,)), 0, operation_id="a")
    >>> utm_compute_path(air, a, allocate=True).trajectory.path()
    [(0, 0), (1, 1), (2, 2)]
    >>> utm_compute_path(air, GroupRequest(((0,), (2,)), 0, operation_id="b")).trajectory.path()
    [(0, 0), (0, 1), (1, 2), (2, 3)]
    >>> air.operations  # b was only planned
    ['a']
    """
    if semantics != "paper":
        msg = f"the paper's planner has the paper's semantics only, got {semantics!r}"
        raise InvalidRequestError(msg)
    answer = _compute_path(airspace, request, default_interval)
    if isinstance(answer, Rejection):  # (a failed search: did the zones cause it?)
        answer = zone_cause(
            airspace,
            answer,
            lambda: _compute_path(airspace, request, default_interval, zones=False),
        )
    if allocate and isinstance(answer, Plan):
        airspace.allocate(answer.operation_id, answer.trajectory)  # line 29: PRUNE_GRAPH
    return answer


def _compute_path(
    airspace: Airspace, request: GroupRequest, default_interval: int, *, zones: bool = True
) -> Plan | Rejection:
    """Algorithm 2 without its line 29: the plan, the airspace unchanged.

    ``zones=False`` disregards the zones in force (:func:`~skylanes.planners._zones.zone_cause`).
    """
    request.check_vertices(airspace.unit)
    request.check_departure(airspace.now)
    if zones:
        closed = closed_group(airspace, request)  # (before line 1, no search)
        if closed is not None:
            return closed
    reads: Reads = airspace if zones else _ZoneFree(airspace)
    op = request.operation_id
    k = request.n_groups  # line 1
    WG = INIT_GROUPS(request)  # line 2  # noqa: N806
    for i in range(k - 1):  # line 3
        sources = [e for e in WG[i] if e.wgTime < INF]
        if i == 0 and not sources:  # pragma: no cover - t_s is finite
            return Rejection(op, RejectionReason.INVALID, "no start vertex")
        t_s = min(e.departure for e in sources)  # line 6 (reading 7)
        t_max, from_constraints = COMPUTE_INTERVAL_MAX_TIME(WG, request, i, t_s, default_interval)
        if t_max <= 0:
            return Rejection(
                op, RejectionReason.CONSTRAINT, f"the constraints leave no time for leg {i}"
            )
        leg = _Leg(
            i=i,
            t_s=t_s,
            t_max=t_max,
            from_constraints=from_constraints,
            last=i == k - 2,
            group=WG[i + 1],
        )
        search = _LegSearch(reads, request, leg)  # lines 7-12
        search.seed(sources)  # lines 13-18
        plan = search.run(WG)  # lines 19-36, with lines 27-30 on the last leg
        if plan is not None:
            return plan
        if not leg.last:
            search.assign_reached()  # lines 40-44
            if any(e.wgTime < INF for e in WG[i + 1]):
                continue
        return search.rejection()
    return Rejection(  # line 46 (unreachable: the last leg returns above)  # pragma: no cover
        op, RejectionReason.CONSTRAINT, f"no vertex of group {k - 1} meets the constraints"
    )


@dataclass(frozen=True)
class _Leg:
    """Leg ``i`` (from ``WG[i]`` to ``WG[i+1]``) and the bound its search runs under."""

    i: int
    t_s: float  # line 6: the earliest departure from WG[i]
    t_max: int  # COMPUTE_INTERVAL_MAX_TIME
    from_constraints: bool  # whether t_max comes from a constraint (or the default/horizon)
    last: bool  # WG[i+1] is the last group
    group: list[WGElement]  # WG[i+1]


class _LegSearch:
    """The search of one leg, lines 7-44 of Algorithm 2.

    A vertex absent from ``color`` is white, with ``pi`` NIL and ``time`` infinity (lines
    7-11); ``origin`` is the element of ``WG[i]`` the path to a vertex started from.
    """

    def __init__(self, airspace: Reads, request: GroupRequest, leg: _Leg) -> None:
        self.airspace = airspace
        self.request = request
        self.leg = leg
        self.targets = {e.vertex for e in leg.group}
        self.color: dict[int, str] = {}
        self.pi: dict[int, int | None] = {}
        self.time: dict[int, float] = {}
        self.origin: dict[int, WGElement] = {}
        self.Q: list[tuple[float, int, int]] = []  # line 12
        self.in_q: set[tuple[float, int]] = set()
        self.counter = itertools.count()  # FIFO among equal times (reading 9)
        self.stopped_by_time = False

    def enqueue(self, t: float, v: int) -> None:
        """Put ``(v, t)`` in the queue."""
        heapq.heappush(self.Q, (t, next(self.counter), v))
        self.in_q.add((t, v))

    def seed(self, sources: list[WGElement]) -> None:
        """Lines 13-18: the vertices of ``WG[i]`` at their departure times, gray."""
        for e in sources:
            v = e.vertex
            if v in self.color and self.time[v] <= e.departure:
                continue
            self.color[v], self.pi[v], self.time[v], self.origin[v] = "gray", None, e.departure, e
            self.enqueue(e.departure, v)

    def run(self, WG: list[list[WGElement]]) -> Plan | None:  # noqa: N803
        """Lines 19-36 (line 19 as readings 1 and 4); on the last leg, the plan if found."""
        leg = self.leg
        while self.Q and not REACHED_ALL_GROUP_VERTICES(WG, leg.i + 1, self.color):  # line 19
            t, _, v = heapq.heappop(self.Q)  # line 20
            self.in_q.discard((t, v))
            if t + 1 > leg.t_s + leg.t_max:  # line 19's time bound (reading 4)
                self.stopped_by_time = True
                break
            plan = self.expand(t, v)
            if plan is not None:
                return plan
        return None

    def expand(self, t: float, v: int) -> Plan | None:
        """Lines 21-36 for the element ``(v, t)`` dequeued; the plan if line 30 returns."""
        unit, airspace = self.airspace.unit, self.airspace
        for e_id in unit.out_edges(v).tolist():  # line 21
            u = int(unit.edge_dst[e_id])
            if u in self.color:  # line 22
                continue
            if airspace.available(e_id, int(t)):  # line 23
                self.color[u], self.pi[u], self.time[u] = "gray", v, t + 1  # lines 24-26
                self.origin[u] = self.origin[v]
                if self.leg.last and u in self.targets:  # line 27
                    plan = self.finish(u, t + 1)
                    if plan is not None:
                        return plan
                self.enqueue(t + 1, u)  # line 32
            elif (t + 1, v) not in self.in_q and _can_wait(airspace, v, int(t)):  # line 36
                self.enqueue(t + 1, v)
        return None

    def finish(self, u: int, arrival: float) -> Plan | None:
        """Lines 27-30: the trajectory to ``u`` of the last group, if it meets the constraints."""
        request, k = self.request, self.request.n_groups
        element = next(x for x in self.leg.group if x.vertex == u)
        if not CHECK_TIME_CONSTRAINTS(
            element, k - 1, arrival, self.origin[u], request=request, airspace=self.airspace
        ):
            return None
        ASSIGN_PATH(element, self.origin[u], _leg_path(u, self.pi, self.time))  # line 28
        trajectory, visits = _trajectory(element, k)
        # line 29, PRUNE_GRAPH: utm_compute_path(allocate=True)
        return Plan(request.operation_id, trajectory, visits)  # line 30

    def assign_reached(self) -> None:
        """Lines 40-44: a path to each vertex of ``WG[i+1]`` reached within the constraints."""
        b = self.leg.i + 1
        for element in self.leg.group:
            u = element.vertex
            if u in self.color and CHECK_TIME_CONSTRAINTS(
                element,
                b,
                self.time[u],
                self.origin[u],
                request=self.request,
                airspace=self.airspace,
            ):
                ASSIGN_PATH(element, self.origin[u], _leg_path(u, self.pi, self.time))

    def rejection(self) -> Rejection:
        """Why the leg gave the next group no vertex (the rejection reasons above)."""
        op, i = self.request.operation_id, self.leg.i
        reached = [
            e for e in self.leg.group if e.vertex in self.color and self.pi[e.vertex] is not None
        ]
        if not reached:
            reason = (
                RejectionReason.NO_PATH
                if not self.stopped_by_time
                else RejectionReason.CONSTRAINT
                if self.leg.from_constraints
                else RejectionReason.HORIZON
            )
            return Rejection(op, reason, f"no vertex of group {i + 1} reached (leg {i})")
        return Rejection(
            op,
            RejectionReason.CONSTRAINT,
            f"the vertices of group {i + 1} reached all miss the time constraints",
        )


def _can_wait(airspace: Reads, v: int, t: int) -> bool:
    """Reading 8: hovering at ``v`` during step ``t``."""
    return airspace.available(airspace.unit.hover_resource(v), t)
