"""The baseline ("d"): shortest paths ignoring traffic, scheduled by hovering in place."""

from __future__ import annotations

import numpy as np

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.delivery import DeliveryRequest, plan_delivery
from skylanes.graph import build_unit_graph, load_map, spatial_graph_from_segments
from skylanes.planners.baseline import baseline_plan
from skylanes.planners.fast import fast_plan
from skylanes.plans import RejectionReason
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.schedule import schedule_table
from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate
from skylanes.trajectory import Trajectory
from skylanes.verify import check_plan, check_separation

D = 10.0


def detour_map():
    #   3 -- 6 -- 4        s = 0, J = 1, g = 2; cut points 5, 6, 7 on the 20 m streets
    #   5         7
    #   0 -- 1 -- 2
    pts = [(0, 0), (10, 0), (20, 0), (0, 20), (20, 20)]
    edges = [(0, 1), (1, 2), (0, 3), (3, 4), (4, 2)]
    return build_unit_graph(spatial_graph_from_segments(pts, edges), D)


def test_baseline_hovers_where_the_group_planner_detours():
    unit = detour_map()
    req = GroupRequest(((0,), (2,)), 0, operation_id="b")
    base_air, fast_air = Airspace(unit), CompiledAirspace(unit)
    for air in (base_air, fast_air):
        air.allocate("a", Trajectory(0, [1] * 11))  # hovers at the junction for 10 steps
    base = baseline_plan(base_air, req, allocate=True)
    fast = fast_plan(fast_air, req, allocate=True)
    assert base.trajectory.vertices.tolist() == [0] * 11 + [1, 2]  # waits, then straight
    assert fast.trajectory.vertices.tolist() == [0, 5, 3, 6, 4, 7, 2]  # goes around
    assert fast.arrival < base.arrival


def test_baseline_respects_constraints_and_hover_availability():
    unit = detour_map()
    air = Airspace(unit)
    air.allocate("a", Trajectory(0, [1] * 11))
    late = baseline_plan(
        air, GroupRequest(((0,), (2,)), 0, (MaxFlight(0, 1, 5),), "c"), allocate=True
    )
    assert late.reason is RejectionReason.CONSTRAINT
    # skylanes semantics: the wait happens on the ground, the flight starts at take-off
    sky = baseline_plan(
        air,
        GroupRequest(((0,), (2,)), 0, (MaxFlight(0, 1, 5),), "d"),
        semantics="skylanes",
        allocate=True,
    )
    assert sky.approved
    assert sky.trajectory.t0 == 10
    assert (
        check_plan(
            GroupRequest(((0,), (2,)), 0, (MaxFlight(0, 1, 5),), "d"), sky, semantics="skylanes"
        )
        == []
    )


def test_baseline_traffic_keeps_separation_and_delivers():
    unit = build_unit_graph(load_map("grid:5x5:20"), D)
    stream = generate_requests(
        unit, WorkloadConfig(rate=1, duration=200, groups=3, group_size=2, leg_limit=40, seed=5)
    )
    res = simulate(unit, stream, PlannerOptions(planner="baseline", hover="reserved"))
    assert res.summary()["admitted"] > 20
    assert check_separation(schedule_table(unit, res.trajectories), d=D).violations == 0
    fast = simulate(unit, stream, PlannerOptions(planner="fast", hover="reserved"))
    assert fast.summary()["admitted"] >= res.summary()["admitted"]
    air = Airspace(unit)
    r = plan_delivery(
        air,
        DeliveryRequest(12, (0,), (0, 24), (6,), 0, 100, 200, 30, 2),
        lambda a, q: baseline_plan(a, q, semantics="skylanes"),
        allocate=True,
    )
    assert r.approved
    assert np.isin(r.answer.trajectory.vertices, [12]).any()


def test_baseline_respects_the_horizon():
    unit = build_unit_graph(load_map("grid:3x3:20"), D)
    req = GroupRequest(((0,), (8,)), 0, (), "b", 3)  # 8 steps needed
    r = baseline_plan(Airspace(unit), req, allocate=True)
    assert not r.approved
    assert r.reason is RejectionReason.HORIZON
    ok = GroupRequest(((0,), (8,)), 0, (), "c", 8)
    plan = baseline_plan(Airspace(unit), ok, allocate=True)
    assert plan.approved
    assert check_plan(ok, plan) == []
