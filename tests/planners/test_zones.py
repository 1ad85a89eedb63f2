"""Planners and zones: no plan uses a blocked resource at a blocked step.

Every planner keeps out of zones by reading the airspace; a rejection a zone causes has
reason ``zone`` and names it. The independent check of :mod:`skylanes.verify` (from
positions, sharing no code with the blocking) finds no incursion in any plan.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.delivery import DeliveryRequest, plan_delivery
from skylanes.planners import (
    baseline_plan,
    brute_force_plan,
    fast_plan,
    utm_compute_path,
    validate_path,
)
from skylanes.plans import Plan, RejectionReason
from skylanes.requests import Deadline, GroupRequest
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import zone_incursions
from tests.nojit import examples
from tests.zones.helpers import LOCAL, grid, square, two_layers

GRID = grid("grid:5x5:10")


def vertex_at(unit, x: float, y: float, z: float = 0.0) -> int:
    d = np.linalg.norm(unit.xyz - np.array([x, y, z]), axis=1)
    v = int(np.argmin(d))
    assert d[v] < 1e-6
    return v


WEST, EAST, MIDDLE = vertex_at(GRID, 0, 20), vertex_at(GRID, 40, 20), vertex_at(GRID, 20, 20)
ZONE = square("mid", 15, 15, 25, 25, start=0, end=50)


def uses(air: Airspace, trajectory: Trajectory) -> list[tuple[int, int]]:
    return list(air.resources(trajectory))


def no_blocked_use(air: Airspace, trajectory: Trajectory) -> bool:
    return all(not air.zones_at(r, t) for t, r in uses(air, trajectory))


def incursions(unit, plans: dict[str, Trajectory], zones) -> int:
    if not plans:
        return 0
    return zone_incursions(schedule_table(unit, plans), zones, crs=LOCAL).zone_incursions


def test_three_planners_agree_on_the_detour_around_a_zone():
    """West to east through the middle of a 5 x 5 grid: the zone in the middle makes a
    detour of 2 steps, the same arrival for the fast search, the paper's planner and the
    brute-force oracle."""
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="r")
    free = brute_force_plan(Airspace(GRID), request).arrival
    assert free == 4
    plain, fast = Airspace(GRID), CompiledAirspace(GRID)
    plain.add_zone(ZONE)
    fast.add_zone(ZONE)
    oracle = brute_force_plan(plain, request)
    ref = utm_compute_path(plain, request)
    got = fast_plan(fast, request)
    assert isinstance(ref, Plan) and isinstance(got, Plan)
    assert oracle.arrival == ref.arrival == got.arrival == 6
    for plan in (ref, got):
        assert MIDDLE not in plan.trajectory.vertices.tolist()
        assert no_blocked_use(plain, plan.trajectory)
    assert incursions(GRID, {"ref": ref.trajectory, "fast": got.trajectory}, [ZONE]) == 0
    base = baseline_plan(plain, request)  # no detour: it waits for the zone to end
    assert isinstance(base, Plan) and base.arrival >= 50 and no_blocked_use(plain, base.trajectory)
    # after the zone's end the straight line is back
    late = GroupRequest(((WEST,), (EAST,)), 50, operation_id="late")
    assert fast_plan(fast, late).arrival == 54 == utm_compute_path(plain, late).arrival


def test_validate_path_rejects_a_path_into_the_zone_and_names_it():
    line = [vertex_at(GRID, x, 20) for x in (0, 10, 20, 30, 40)]
    for cls in (Airspace, CompiledAirspace):
        air = cls(GRID)
        air.add_zone(ZONE)
        # the second step (10 -> 20) meets the zone: at step 49 it is still active
        answer = validate_path(air, "p", Trajectory(48, line), allocate=True)
        assert answer.reason is RejectionReason.ZONE and answer.zone == "mid"
        assert answer.conflict is not None and answer.conflict.zone == "mid"
        assert answer.conflict.step == 49 and "zone 'mid'" in answer.message
        assert air.operations == []
        # the same path one step later meets the middle at the zone's end: approved
        assert validate_path(air, "q", Trajectory(49, line), allocate=True).approved
        assert air.operations == ["q"]


def test_baseline_names_the_zone_it_waits_for():
    permanent = square("wall", 15, 15, 25, 25)
    air = Airspace(GRID)
    air.add_zone(permanent)
    line = [vertex_at(GRID, x, 20) for x in (0, 10, 20, 30, 40)]
    answer = baseline_plan(air, GroupRequest(((line[0],), (line[-1],)), 0, operation_id="b"))
    assert not answer.approved
    assert answer.reason is RejectionReason.ZONE and answer.zone == "wall"


def test_baseline_names_every_zone_its_schedule_meets():
    """Two overlapping walls across the line: the rejection names both (lifting only the
    first would still leave the line blocked), and lifting both lets the baseline through."""
    line = [vertex_at(GRID, x, 20) for x in (0, 10, 20, 30, 40)]
    request = GroupRequest(((line[0],), (line[-1],)), 0, operation_id="b", horizon=100)
    for cls in (Airspace, CompiledAirspace):
        air = cls(GRID)
        air.add_zone(square("a", 15, 15, 25, 25))
        air.add_zone(square("b", 12, 12, 28, 28))
        answer = baseline_plan(air, request)
        assert answer.reason is RejectionReason.ZONE and set(answer.zones) == {"a", "b"}
        air.remove_zone("a")
        answer = baseline_plan(air, request)
        assert answer.reason is RejectionReason.ZONE and answer.zones == ("b",)
        air.remove_zone("b")
        assert baseline_plan(air, request).approved


def test_baseline_blocked_by_zones_and_by_traffic_is_not_rejected_for_the_zones():
    """A wall across the line and a flight holding the line's first edge for the whole
    horizon: with the wall lifted the baseline still cannot go, so the reason is not
    ``zone`` (the message still names the wall where the schedule met it)."""
    line = [vertex_at(GRID, x, 20) for x in (0, 10, 20, 30, 40)]
    request = GroupRequest(((line[1],), (line[-1],)), 0, operation_id="b", horizon=30)
    air = Airspace(GRID)
    # another drone hovers at the middle for the whole horizon
    air.allocate("other", Trajectory(0, [line[2]] * 41, ground=[False] * 40))
    air.add_zone(square("wall", 15, 15, 25, 25))
    answer = baseline_plan(air, request)
    assert not answer.approved and answer.reason is not RejectionReason.ZONE
    air.remove_zone("wall")
    assert baseline_plan(air, request).reason is answer.reason


@pytest.mark.parametrize("deadline", [None, 40])
def test_a_group_inside_zones_for_its_whole_window_is_rejected_without_a_search(deadline):
    """Every vertex of the last group in an active zone: reason zone, before any search
    (the search would fail with no_path or constraint)."""
    cons = () if deadline is None else (Deadline(1, deadline),)
    request = GroupRequest(((WEST,), (MIDDLE,)), 0, cons, operation_id="in", horizon=200)
    zone = square("mid", 15, 15, 25, 25, start=0, end=None if deadline is None else 41)
    plain, fast = Airspace(GRID), CompiledAirspace(GRID)
    plain.add_zone(zone)
    fast.add_zone(zone)
    answers = [
        fast_plan(fast, request),
        utm_compute_path(plain, request),
        baseline_plan(plain, request),
    ]
    for answer in answers:
        assert answer.reason is RejectionReason.ZONE and answer.zone == "mid"
        assert "waypoint group 1" in answer.message
    assert brute_force_plan(plain, request).arrival is None  # the oracle agrees
    # a window that reaches past the zone's end is searched and finds the way in
    later = GroupRequest(((WEST,), (MIDDLE,)), 0, operation_id="late", horizon=200)
    if deadline is not None:
        assert fast_plan(fast, later).arrival == 42 == brute_force_plan(plain, later).arrival


def test_a_zone_over_one_layer_only():
    """A two-layer graph (z = 0 and z = 50) and a zone whose band holds the upper layer
    only: a flight across the upper layer goes down and under it; one on the lower layer
    flies straight."""
    unit = two_layers()
    zone = square("upper", -5, -5, 25, 25, lower_m=40, upper_m=60)
    plain, fast = Airspace(unit), CompiledAirspace(unit)
    plain.add_zone(zone)
    fast.add_zone(zone)
    held = plain.zones[0]
    assert held.resources.size and all(
        unit.xyz[v - unit.n_edges][2] >= 40 for v in held.resources if v >= unit.n_edges
    )
    low = GroupRequest(((vertex_at(unit, 0, 0, 0),), (vertex_at(unit, 20, 20, 0),)), 0)
    assert fast_plan(fast, low).arrival == 4 == brute_force_plan(plain, low).arrival
    up = GroupRequest(
        ((vertex_at(unit, 20, 0, 50),), (vertex_at(unit, 0, 20, 0), vertex_at(unit, 0, 20, 50))),
        0,
    )
    # the upper start vertex is inside the zone: its group is closed for good
    assert fast_plan(fast, up).reason is RejectionReason.ZONE
    outside = square("corner", 15, 15, 25, 25, lower_m=40, upper_m=60)
    plain2, fast2 = Airspace(unit), CompiledAirspace(unit)
    plain2.add_zone(outside)
    fast2.add_zone(outside)
    across = GroupRequest(((vertex_at(unit, 20, 10, 50),), (vertex_at(unit, 10, 20, 50),)), 0)
    ref = utm_compute_path(plain2, across)
    got = fast_plan(fast2, across)
    oracle = brute_force_plan(plain2, across)
    assert oracle.arrival == ref.arrival == got.arrival
    assert no_blocked_use(plain2, got.trajectory) and no_blocked_use(plain2, ref.trajectory)
    assert incursions(unit, {"a": got.trajectory, "b": ref.trajectory}, [outside]) == 0


def test_the_delivery_planner_keeps_out_of_zones():
    air = CompiledAirspace(GRID)
    air.add_zone(ZONE)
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
    result = plan_delivery(air, request, fast_plan, allocate=True)
    assert result.answer.approved
    assert no_blocked_use(air, result.answer.trajectory)
    assert incursions(GRID, {"d": result.answer.trajectory}, [ZONE]) == 0


@settings(max_examples=examples(25, 3), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["fast", "reference", "baseline"]))
def test_random_zones_and_requests_never_enter_a_zone(seed, planner):
    """Random rectangles and discs of random windows among random requests, allocated
    one after the other: no plan uses a blocked resource at a blocked step, and the
    independent check from positions finds no incursion."""
    rng = np.random.default_rng(seed)
    unit = grid("grid:5x5:10")
    air = CompiledAirspace(unit) if planner == "fast" else Airspace(unit)
    zones = []
    for k in range(int(rng.integers(1, 4))):
        x, y = rng.uniform(-5, 45, 2)
        w, h = rng.uniform(2, 15, 2)
        start = int(rng.integers(0, 20))
        end = None if rng.random() < 0.3 else start + int(rng.integers(1, 30))
        zone = square(f"z{k}", x, y, x + w, y + h, start=start, end=end)
        zones.append(zone)
        air.add_zone(zone)
    plans: dict[str, Trajectory] = {}
    for i in range(12):
        a, b = rng.choice(unit.n_vertices, 2, replace=False)
        request = GroupRequest(
            ((int(a),), (int(b),)), int(rng.integers(0, 25)), operation_id=f"o{i}", horizon=80
        )
        if planner == "fast":
            answer = fast_plan(air, request, allocate=True)
        elif planner == "reference":
            answer = utm_compute_path(air, request, allocate=True)
        else:
            answer = baseline_plan(air, request, allocate=True)
        if answer.approved:
            assert no_blocked_use(air, answer.trajectory), (i, answer)
            plans[answer.operation_id] = answer.trajectory
    assert incursions(unit, plans, zones) == 0
