"""The fast planner's bounds around zones (``zone_bounds=True``), as replanning uses them.

The bounds are distances in the graph without the edges that zones block over the whole
window of a search. They are checked against networkx on that graph, and a search made
with them against the same search made without them: with exact clocks both find a plan
or neither does, with the same arrival, and replanning gives the same outcomes.
"""

from __future__ import annotations

import importlib

import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skylanes.airspace import CompiledAirspace
from skylanes.airspace._blockstore import BIG
from skylanes.errors import AllocationError, InvalidRequestError
from skylanes.planners import fast_plan
from skylanes.planners.fast import _around_zones, _bounds_pair, _encode
from skylanes.planners.reroute import Flight, reroute
from skylanes.plans import Plan
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.schedule import schedule_table
from skylanes.verify import check_separation
from skylanes.versions import History
from skylanes.zones import Blocked
from tests.nojit import examples
from tests.zones.helpers import grid

replan_module = importlib.import_module("skylanes.planners.replan")
GRID = grid("grid:6x6:10")
N_PIECES = GRID.n_edges // 2


def blocked(zone_id: str, pieces: list[int], hovers: list[int]) -> Blocked:
    """A zone over both directions of ``pieces`` and the hover points ``hovers``."""
    edges = np.array(sorted({e for p in pieces for e in (2 * p, 2 * p + 1)}), dtype=np.int64)
    verts = np.array(sorted(set(hovers)), dtype=np.int64)
    return Blocked(zone_id, edges, verts, GRID.n_edges)


def wall(zone_id: str, column: int) -> Blocked:
    """A zone over every piece crossing the vertical line ``x = 10 * column + 5``."""
    xy = GRID.xyz[:, :2]
    a, b = xy[GRID.edge_src[0::2]], xy[GRID.edge_dst[0::2]]
    lo, hi = np.minimum(a[:, 0], b[:, 0]), np.maximum(a[:, 0], b[:, 0])
    line = 10.0 * column + 5.0
    pieces = np.flatnonzero((lo < line) & (hi > line)).tolist()
    return blocked(zone_id, pieces, [])


def vertex_at(x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(GRID.xyz[:, :2] - np.array([x, y]), axis=1)))


def test_bounds_around_zones_are_the_distances_without_their_edges() -> None:
    air = CompiledAirspace(GRID, hover="reserved")
    zone = wall("w", 2)
    air.add_zone(zone, start=0, end=100)
    air.add_zone(wall("later", 4), start=50, end=100)  # not over the window: kept
    a, b = vertex_at(0, 0), vertex_at(50, 50)
    request = GroupRequest(((a,), (b,)), 0)
    graph = _around_zones(air, request, "skylanes", 80)
    assert graph is not None
    enc = _encode(request)
    hlb, hnext = _bounds_pair(GRID, enc, 1000, 1000, graph)
    g = nx.DiGraph()
    g.add_nodes_from(range(GRID.n_vertices))
    cut = set(zone.edges.tolist())
    for e in range(GRID.n_edges):
        if e not in cut:
            g.add_edge(int(GRID.edge_src[e]), int(GRID.edge_dst[e]))
    dist = nx.single_target_shortest_path_length(g, b)
    want = np.full(GRID.n_vertices, BIG, dtype=np.int64)
    for v, n in dict(dist).items():
        want[v] = n
    assert np.array_equal(hlb[0], want)
    assert np.array_equal(hnext[0], want)
    plain, _ = _bounds_pair(GRID, enc, 1000, 1000)
    assert (hlb[0] >= plain[0]).all()
    assert hlb[0, a] > plain[0, a]  # around the wall
    # a zone that lifts before the window ends bounds nothing; one that has not started
    # by the request's departure neither
    assert _around_zones(air, request, "skylanes", 100) is None
    later = GroupRequest(((a,), (b,)), 60)
    assert _around_zones(air, later, "skylanes", 99) is not None
    # under paper semantics a route's clock starts at t_s: the window ends with it
    route = GroupRequest(((a,), (b,)), 0, (MaxFlight(0, 1, 99),))
    assert _around_zones(air, route, "paper", 500) is not None
    assert _around_zones(air, route, "skylanes", 500) is None
    assert _around_zones(air, route, "paper", 500, disregard=("w",)) is None


def test_a_group_cut_off_by_a_zone_is_refused_and_one_that_lifts_in_time_is_not() -> None:
    a, b = vertex_at(0, 20), vertex_at(50, 20)
    request = GroupRequest(((a,), (b,)), 0, (MaxFlight(0, 1, 60),), operation_id="x")
    air = CompiledAirspace(GRID, hover="reserved")
    air.add_zone(wall("w", 2), start=0, end=200)
    for bounded in (False, True):
        got = fast_plan(air, request, explain=False, zone_bounds=bounded)
        assert not isinstance(got, Plan)
    lifting = CompiledAirspace(GRID, hover="reserved")
    lifting.add_zone(wall("w", 2), start=0, end=30)  # lifts within the 60 steps
    plans = [fast_plan(lifting, request, explain=False, zone_bounds=b) for b in (False, True)]
    assert all(isinstance(p, Plan) for p in plans)
    assert plans[0].trajectory.t_end == plans[1].trajectory.t_end  # type: ignore[union-attr]


def test_zone_bounds_need_explain_off() -> None:
    air = CompiledAirspace(GRID)
    with pytest.raises(InvalidRequestError, match="explain=False"):
        fast_plan(air, GroupRequest(((0,), (5,)), 0), zone_bounds=True)


@st.composite
def scenes(draw: st.DrawFn) -> tuple:
    """Traffic, zones (some over part of the window only) and a request with clocks."""
    n = GRID.n_vertices
    traffic = draw(
        st.lists(
            st.tuples(st.integers(0, n - 1), st.integers(0, n - 1), st.integers(0, 8)),
            max_size=8,
        )
    )
    zones = draw(
        st.lists(
            st.tuples(
                st.lists(st.integers(0, N_PIECES - 1), min_size=1, max_size=25),
                st.lists(st.integers(0, n - 1), max_size=4),
                st.integers(0, 10),
                st.one_of(st.none(), st.integers(1, 80)),
            ),
            min_size=1,
            max_size=3,
        )
    )
    groups = draw(
        st.lists(
            st.lists(st.integers(0, n - 1), min_size=1, max_size=3, unique=True),
            min_size=2,
            max_size=4,
        )
    )
    leg = draw(st.integers(4, 25))
    route = draw(st.one_of(st.none(), st.integers(6, 60)))
    t_s = draw(st.integers(0, 6))
    semantics = draw(st.sampled_from(["paper", "skylanes"]))
    clocks = draw(st.sampled_from(["certified", "pareto"]))
    hover = draw(st.sampled_from(["free", "reserved"]))
    return traffic, zones, groups, leg, route, t_s, semantics, clocks, hover


def _airspace(traffic: list, zones: list, hover: str, semantics: str) -> CompiledAirspace:
    air = CompiledAirspace(GRID, hover=hover)
    for i, (a, b, t) in enumerate(traffic):
        if a != b:
            req = GroupRequest(((a,), (b,)), t, operation_id=f"t{i}")
            fast_plan(air, req, allocate=True, semantics=semantics)
    for i, (pieces, hovers, start, length) in enumerate(zones):
        end = None if length is None else start + length
        air.add_zone(blocked(f"z{i}", pieces, hovers), start=start, end=end)
    return air


@settings(
    max_examples=examples(60, 6),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(scene=scenes())
def test_a_search_bounded_around_zones_finds_the_same_arrival(scene: tuple) -> None:
    traffic, zones, groups, leg, route, t_s, semantics, clocks, hover = scene
    air = _airspace(traffic, zones, hover, semantics)
    k = len(groups)
    constraints = [MaxFlight(i, i + 1, leg) for i in range(k - 1)]
    if route is not None and k > 2:
        constraints.append(MaxFlight(0, k - 1, route))
    request = GroupRequest(tuple(map(tuple, groups)), t_s, tuple(constraints), horizon=120)
    plain = fast_plan(air, request, semantics=semantics, clocks=clocks, explain=False)
    bounded = fast_plan(
        air, request, semantics=semantics, clocks=clocks, explain=False, zone_bounds=True
    )
    assert isinstance(plain, Plan) == isinstance(bounded, Plan)
    if isinstance(plain, Plan) and isinstance(bounded, Plan):
        assert bounded.trajectory.t_end == plain.trajectory.t_end
        for t, r in air.resources(bounded.trajectory):
            assert air.available(int(r), int(t))


def _without_zone_bounds(*args: object, **kwargs: object) -> object:
    kwargs.pop("zone_bounds", None)
    return fast_plan(*args, **kwargs)  # type: ignore[arg-type]


@settings(
    max_examples=examples(25, 3),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    flights=st.lists(
        st.tuples(
            st.lists(st.integers(0, GRID.n_vertices - 1), min_size=3, max_size=4, unique=True),
            st.integers(0, 6),
            st.integers(8, 30),
        ),
        min_size=1,
        max_size=8,
    ),
    wall_at=st.integers(1, 4),
    at=st.integers(0, 12),
    length=st.integers(5, 200),
    lead=st.integers(1, 4),
)
def test_reroutes_bounded_around_zones_have_the_outcomes_of_plain_ones(
    flights: list,
    wall_at: int,
    at: int,
    length: int,
    lead: int,
) -> None:
    answers = []
    for bounded in (True, False):
        with pytest.MonkeyPatch.context() as m:
            if not bounded:
                m.setattr(replan_module, "fast_plan", _without_zone_bounds)
            answers.append(_reroute_once(flights, wall_at, at, length, lead))
    (out_b, flown_b), (out_p, _) = answers
    assert out_b.order == out_p.order
    for op in out_b.order:
        a, b = out_b.answers[op], out_p.answers[op]
        assert (a.outcome, a.since, a.landing) == (b.outcome, b.since, b.landing), op
        assert a.trajectory.t_end == b.trajectory.t_end, op
    assert check_separation(schedule_table(GRID, flown_b)).violations == 0


def _reroute_once(flights: list, wall_at: int, at: int, length: int, lead: int) -> tuple:
    air = CompiledAirspace(GRID, hover="reserved")
    given: dict[str, Flight] = {}
    for i, (groups, t, leg) in enumerate(flights):
        op = f"op{i}"
        k = len(groups)
        cons = (*(MaxFlight(g, g + 1, leg) for g in range(k - 1)), MaxFlight(0, k - 1, 2 * leg))
        req = GroupRequest(tuple((v,) for v in groups), t, cons, operation_id=op)
        plan = fast_plan(air, req, allocate=True, semantics="skylanes", clocks="certified")
        if isinstance(plan, Plan):
            given[op] = Flight(req, History.approved(op, plan.trajectory, plan.visits))
    air.advance(at)
    air.add_zone(wall("w", wall_at), start=at, end=at + length)
    out = reroute(air, given, ["w"], at, lead=lead, semantics="skylanes", clocks="certified")
    flown: dict = {}
    for op, f in given.items():
        h = out.histories.get(op, f.history)
        flown.update(h.flown_trajectories())
    return out, flown


def test_a_search_disregarding_one_zone_keeps_out_of_the_others() -> None:
    a, b = vertex_at(0, 20), vertex_at(50, 20)
    request = GroupRequest(((a,), (b,)), 0, operation_id="x", horizon=100)
    air = CompiledAirspace(GRID, hover="reserved")
    air.add_zone(wall("w", 2), start=0, end=500)
    air.add_zone(wall("w-too", 2), start=0, end=500)  # the same pieces, another zone
    air.add_zone(wall("v", 3), start=0, end=500)
    for disregard in (("w",), ("w", "v"), ("w", "w-too")):
        got = fast_plan(air, request, explain=False, disregard=disregard)
        assert not isinstance(got, Plan), disregard
    free = fast_plan(air, request, explain=False, disregard=("w", "w-too", "v"))
    assert isinstance(free, Plan)
    # held through the zones it disregards only, never through an operation's step
    air.allocate("x", free.trajectory, through=("w", "w-too", "v"))
    assert air.trajectories()["x"] is free.trajectory
    with pytest.raises(AllocationError):
        air.allocate("y", free.trajectory, through=("w", "w-too", "v"))
    other = CompiledAirspace(GRID, hover="reserved")
    other.add_zone(wall("w", 2), start=0, end=500)
    other.add_zone(wall("v", 3), start=0, end=500)
    with pytest.raises(AllocationError):  # zone v is not let through
        other.allocate("y", free.trajectory, through=("w",))
    assert other.operations == []
