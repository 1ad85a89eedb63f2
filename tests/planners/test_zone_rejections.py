"""A search that fails because of zones: reason ``zone``, and the zones in the way named.

The definition (docs/zones.md): a search's rejection is caused by zones when the same
planner, with the zones in force disregarded (the flights' resources still respected),
plans the request; the zones named are those whose blocked resources that plan uses at
a step they block. Other rejections keep their search reason and name no zone.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.airspace._blockstore import count_at
from skylanes.delivery import DeliveryRequest, plan_delivery
from skylanes.errors import AllocationError
from skylanes.planners import brute_force_plan, fast_plan, utm_compute_path, validate_path
from skylanes.plans import Plan, RejectionReason
from skylanes.requests import Deadline, GroupRequest
from skylanes.trajectory import Trajectory
from skylanes.zones import Blocked
from tests.nojit import examples
from tests.planners import wide
from tests.planners.wide import H
from tests.zones.helpers import grid, square

GRID = grid("grid:5x5:10")


def vertex_at(x: float, y: float) -> int:
    d = np.linalg.norm(GRID.xyz[:, :2] - np.array([x, y]), axis=1)
    v = int(np.argmin(d))
    assert d[v] < 1e-6
    return v


WEST, EAST = vertex_at(0, 20), vertex_at(40, 20)
# a strip across the whole grid at x = 20: every way from the west to the east crosses it
WALL = square("wall", 15, -5, 25, 45)
WALL_30 = square("wall", 15, -5, 25, 45, start=0, end=30)  # the same, over [0, 30)
CORNER = square("corner", 35, -5, 45, 5)  # around (40, 0): off the straight way
WEST_WALL = square("west", 5, -5, 15, 45)  # strips at x = 10 and x = 30
EAST_WALL = square("east", 25, -5, 35, 45)

PLANNERS = ["fast", "fast-greedy", "fast-pareto", "fast-skylanes", "reference", "ref-compiled"]


def airspace_for(name: str, zones, *, hover: str = "reserved") -> Airspace:
    cls = Airspace if name == "reference" else CompiledAirspace
    air = cls(GRID, hover=hover)
    for z in zones:
        air.add_zone(z)
    return air


def plan(name: str, air: Airspace, request: GroupRequest):
    if name.startswith("fast"):
        assert isinstance(air, CompiledAirspace)
        kw = {
            "fast": {},
            "fast-greedy": {"clocks": "greedy"},
            "fast-pareto": {"clocks": "pareto"},
            "fast-skylanes": {"semantics": "skylanes"},
        }[name]
        return fast_plan(air, request, **kw)
    return utm_compute_path(air, request)


def across(deadline: int | None = None, t_s: int = 0) -> GroupRequest:
    cons = () if deadline is None else (Deadline(1, deadline),)
    return GroupRequest(((WEST,), (EAST,)), t_s, cons, operation_id="r", horizon=50)


def hovering_at(v: int, t0: int, steps: int) -> Trajectory:
    return Trajectory(t0, [v] * (steps + 1))


@pytest.mark.parametrize("name", PLANNERS)
@pytest.mark.parametrize(
    ("zone", "deadline"),
    [(WALL, None), (WALL_30, 20)],
    ids=["permanent", "over-the-deadline"],
)
def test_a_request_whose_only_ways_cross_a_zone_is_rejected_for_the_zone(name, zone, deadline):
    """A permanent wall (the search finds no path) or one that lasts past the deadline
    (the search reports the time constraints): reason ``zone``, naming the wall; not
    its group, so the shortcut without a search does not fire."""
    air = airspace_for(name, [zone])
    answer = plan(name, air, across(deadline))
    assert not answer.approved
    assert answer.reason is RejectionReason.ZONE, answer
    assert answer.zone == "wall" and answer.zones == ("wall",)
    assert "'wall'" in answer.message and "waypoint group" not in answer.message
    assert air.operations == []
    # the oracle: nothing with the zone, and its trajectory without it crosses the wall
    oracle = brute_force_plan(airspace_for("reference", [zone]), across(deadline))
    assert oracle.arrival is None and oracle.zones == ("wall",)


@pytest.mark.parametrize("name", PLANNERS)
def test_a_zone_that_ends_in_time_is_waited_out(name):
    """The same wall over [0, 30) with a deadline at 40: planned (after 30), no zone."""
    answer = plan(name, airspace_for(name, [WALL_30]), across(40))
    assert isinstance(answer, Plan) and answer.arrival <= 40


@pytest.mark.parametrize("name", PLANNERS)
@pytest.mark.parametrize("zones", [[CORNER], [WALL, CORNER]], ids=["zone-aside", "wall-too"])
def test_a_rejection_by_other_flights_keeps_its_reason(name, zones):
    """A drone hovering over the east vertex for the whole horizon: refused with the
    reason the search gives without any zone, naming no zone; so with the wall too (the
    flight would keep the request out without the wall as well)."""
    expected = None
    for with_zones in (False, True):
        air = airspace_for(name, zones if with_zones else [])
        assert validate_path(air, "hover", hovering_at(EAST, 0, 80), allocate=True).approved
        answer = plan(name, air, across())
        assert not answer.approved
        assert answer.reason is not RejectionReason.ZONE, answer
        assert answer.zone is None and answer.zones == ()
        if expected is None:
            expected = answer.reason
        assert answer.reason is expected
    oracle_air = airspace_for("reference", zones)
    validate_path(oracle_air, "hover", hovering_at(EAST, 0, 80), allocate=True)
    assert brute_force_plan(oracle_air, across()).zones == ()


@pytest.mark.parametrize("name", PLANNERS)
def test_a_deadline_no_way_can_meet_keeps_its_reason(name):
    """Four steps at the least from west to east, a deadline at 3: the time constraints,
    whatever the wall (it is in the way, but not the cause)."""
    answer = plan(name, airspace_for(name, [WALL]), across(3))
    assert answer.reason is RejectionReason.CONSTRAINT and answer.zones == ()
    assert brute_force_plan(airspace_for("reference", [WALL]), across(3)).zones == ()


@pytest.mark.parametrize("name", PLANNERS)
def test_only_the_zone_in_the_way_is_named(name):
    answer = plan(name, airspace_for(name, [CORNER, WALL]), across())
    assert answer.reason is RejectionReason.ZONE and answer.zones == ("wall",)


@pytest.mark.parametrize("name", PLANNERS)
def test_two_zones_in_the_way_are_both_named_in_the_order_met(name):
    """Two walls, every way crosses both: both are named, the western one first (met
    first from the west); lifting one alone does not let the request through."""
    answer = plan(name, airspace_for(name, [EAST_WALL, WEST_WALL]), across())
    assert answer.reason is RejectionReason.ZONE and answer.zones == ("west", "east")
    assert answer.zone == "west"
    for kept in (EAST_WALL, WEST_WALL):
        one = plan(name, airspace_for(name, [kept]), across())
        assert one.reason is RejectionReason.ZONE and one.zones == (kept.id,)
    oracle = brute_force_plan(airspace_for("reference", [EAST_WALL, WEST_WALL]), across())
    assert oracle.zones == ("west", "east")


@pytest.mark.parametrize("name", PLANNERS)
def test_a_zone_made_of_blocked_resources_is_named_too(name):
    """A hand-made Blocked over every edge into the east vertex and its hover point."""
    into = [e for e in range(GRID.n_edges) if int(GRID.edge_dst[e]) == EAST]
    gate = Blocked("gate", np.array(into, dtype=np.int64), np.array([EAST]), GRID.n_edges)
    air = Airspace(GRID) if name == "reference" else CompiledAirspace(GRID)
    air.add_zone(gate, start=0, end=None)
    answer = plan(name, air, across())
    assert answer.reason is RejectionReason.ZONE and answer.zones == ("gate",)


def test_the_delivery_planner_names_the_zone():
    """A client behind the wall: every case crosses it; the delivery is refused for it."""
    air = airspace_for("fast", [WALL])
    request = DeliveryRequest(
        client=EAST,
        start_warehouses=(WEST,),
        final_warehouses=(WEST,),
        chargers=(),
        earliest_departure=0,
        max_time_client=40,
        max_time_wf=80,
        battery=100,
        operation_id="d",
    )
    result = plan_delivery(air, request, fast_plan)
    assert not result.approved
    assert result.answer.reason is RejectionReason.ZONE and result.answer.zones == ("wall",)
    plain = airspace_for("reference", [WALL])
    refused = plan_delivery(plain, request, utm_compute_path).answer
    assert refused.reason is RejectionReason.ZONE and refused.zones == ("wall",)
    # a battery too small for the round trip, wall or not: the constraints, no zone
    short = replace(request, battery=5, operation_id="e")
    answer = plan_delivery(air, short, fast_plan).answer
    assert answer.reason is not RejectionReason.ZONE and answer.zones == ()


def test_without_explain_the_fast_planner_searches_once():
    answer = fast_plan(airspace_for("fast", [WALL]), across(), explain=False)
    assert answer.reason is RejectionReason.HORIZON and answer.zones == ()


@pytest.mark.parametrize("hover", ["reserved", "free"])
def test_the_zone_free_lists_are_the_flights_counts(hover):
    """The lists the zone-free search reads: the plain twin's counts without the zones'."""
    rng = np.random.default_rng(5)
    plain, fast = Airspace(GRID, hover=hover), CompiledAirspace(GRID, hover=hover)
    zones = [WALL_30, CORNER, square("late", 0, 0, 12, 12, start=20, end=70)]
    for z in zones[:2]:
        plain.add_zone(z)
        fast.add_zone(z)
    for i in range(30):
        tr = wide._walk(GRID, lambda lo, hi: int(rng.integers(lo, hi + 1)), i, 12)
        a = validate_path(plain, f"o{i}", tr, allocate=True).approved
        assert a == validate_path(fast, f"o{i}", tr, allocate=True).approved
    plain.advance(10)
    fast.advance(10)
    plain.add_zone(zones[2])
    fast.add_zone(zones[2])
    fast.bitmap()
    lists = fast.zone_free_lists()
    rows = np.flatnonzero(lists.zmap >= 0)
    assert set(rows.tolist()) == set().union(*(set(h.resources.tolist()) for h in plain.zones))
    for r in rows.tolist():
        z = int(lists.zmap[r])
        for t in range(10, 90):
            want = plain.block_count(r, t) - len(plain.zones_at(r, t))
            assert count_at(lists.head, lists.size, lists.pool_t, lists.pool_c, z, t) == want
    assert all(lists.zmap[r] == -1 for r in range(GRID.n_resources) if r not in set(rows))


@settings(max_examples=examples(40, 4), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["reserved", "free"]))
@pytest.mark.nojit
def test_the_zone_free_lists_kept_follow_every_change(seed, hover):
    """Asked again after allocations, releases and swaps: the counts of a fresh copy."""
    rng = np.random.default_rng(seed)
    plain, fast = Airspace(GRID, hover=hover), CompiledAirspace(GRID, hover=hover)
    for z in (WALL_30, CORNER):
        plain.add_zone(z)
        fast.add_zone(z)

    def walk(i: int, n: int) -> Trajectory:
        return wide._walk(GRID, lambda lo, hi: int(rng.integers(lo, hi + 1)), i, n)

    for i in range(20):
        tr = walk(i, 12)
        a = validate_path(plain, f"o{i}", tr, allocate=True).approved
        assert a == validate_path(fast, f"o{i}", tr, allocate=True).approved
    ids = [[WALL_30.id], [CORNER.id], None][int(rng.integers(3))]
    first = fast.zone_free_lists(ids)
    for i in range(20, 50):
        action = rng.random()
        if action < 0.5:
            tr = walk(i, 12)
            a = validate_path(plain, f"o{i}", tr, allocate=True).approved
            assert a == validate_path(fast, f"o{i}", tr, allocate=True).approved
        elif action < 0.75 and plain.operations:
            op = plain.operations[int(rng.integers(len(plain.operations)))]
            plain.release(op)
            fast.release(op)
        elif plain.operations:  # a swap: the steps from some step on, for a hover there
            op = plain.operations[int(rng.integers(len(plain.operations)))]
            old = plain.trajectories()[op]
            since = int(rng.integers(old.t0, old.t_end + 1))
            n = since - old.t0
            verts = [*old.vertices[: n + 1].tolist(), *[int(old.vertices[n])] * 5]
            new = Trajectory(old.t0, verts)
            done = []
            for air in (plain, fast):
                try:
                    air.replace(op, new, since=since)
                except AllocationError:
                    done.append(False)
                else:
                    done.append(True)
            assert done[0] == done[1]
    assert fast.zone_free_lists(ids).zmap is first.zmap  # (kept, not made again)
    kept = fast.zone_free_lists(ids)
    fresh = fast.copy().zone_free_lists(ids)
    assert fresh.zmap is not kept.zmap
    np.testing.assert_array_equal(fresh.zmap, kept.zmap)
    for r in np.flatnonzero(kept.zmap >= 0).tolist():
        z = int(kept.zmap[r])
        for t in range(60):
            got = count_at(kept.head, kept.size, kept.pool_t, kept.pool_c, z, t)
            assert got == count_at(fresh.head, fresh.size, fresh.pool_t, fresh.pool_c, z, t)
            want = plain.block_count(r, t) - len(
                [zid for zid in plain.zones_at(r, t) if ids is None or zid in ids]
            )
            assert got == want, (r, t)


def _zones_for(inst: wide.Instance, draw: st.DrawFn) -> list[tuple[Blocked, int, int | None]]:
    unit = inst.unit
    out = []
    for k in range(draw(st.integers(1, 3))):
        n_e = draw(st.integers(0, unit.n_edges // 2))
        edges = draw(st.lists(st.integers(0, unit.n_edges - 1), min_size=n_e, max_size=n_e))
        verts = draw(st.lists(st.integers(0, unit.n_vertices - 1), max_size=3))
        start = draw(st.integers(0, 6))
        end = draw(st.one_of(st.none(), st.integers(start + 1, start + 30)))
        blocked = Blocked(
            f"z{k}",
            np.array(sorted(set(edges)), dtype=np.int64),
            np.array(sorted(set(verts)), dtype=np.int64),
            unit.n_edges,
        )
        out.append((blocked, start, end))
    return out


@pytest.mark.nojit
@settings(max_examples=examples(200, 15), deadline=None)
@given(wide.instances(), st.data())
def test_fast_names_zones_exactly_when_the_oracle_does(inst, data):
    """Random requests among random traffic and random zones (wide.py, plus blocked
    edges and hover points over random windows). The exact fast search (``certified``)
    and the brute-force oracle agree: the rejection is for zones exactly when the oracle
    finds nothing with the zones and a trajectory through them without; the zones named
    are in force and lifting them alone lets the request through, at the oracle's
    arrival without the zones at the latest."""
    request, semantics = inst.request, inst.semantics
    plain, fast = inst.airspaces()
    zones = _zones_for(inst, data.draw)
    for blocked, start, end in zones:
        plain.add_zone(blocked, start=start, end=end)
        fast.add_zone(blocked, start=start, end=end)
    oracle = brute_force_plan(plain, request, semantics=semantics, max_steps=H)
    answer = fast_plan(fast, request, semantics=semantics)
    # (the shortcut without a search: it also refuses a trajectory of no step at all, at
    # one vertex inside a zone, which uses no resource and which the oracle admits)
    closed = not answer.approved and "waypoint group" in answer.message
    assert answer.approved == (oracle.arrival is not None) or closed
    if answer.approved:
        assert answer.arrival == oracle.arrival
        return
    by_zone = answer.reason is RejectionReason.ZONE
    if not closed:
        assert by_zone == bool(oracle.zones), (answer, oracle)
    elif oracle.zones:
        assert by_zone
    if by_zone and not closed:
        ids = {b.zone_id for b, _, _ in zones}
        assert answer.zones and set(answer.zones) <= ids
        lifted = fast.copy()
        for z in answer.zones:
            lifted.remove_zone(z)
        again = fast_plan(lifted, request, semantics=semantics)
        assert isinstance(again, Plan)
        free_plain, _ = inst.airspaces()
        free = brute_force_plan(free_plain, request, semantics=semantics, max_steps=H)
        assert free.arrival is not None and again.arrival >= free.arrival
    # the paper's planner, on both twins, names zones alike
    ref_plain, ref_fast = utm_compute_path(plain, request), utm_compute_path(fast, request)
    assert (ref_plain.reason, ref_plain.zones) == (ref_fast.reason, ref_fast.zones)
