"""Replanning an operation again, from a position off its plan, and its version history."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from skylanes.airspace import CompiledAirspace
from skylanes.errors import InvalidRequestError
from skylanes.planners import fast_plan
from skylanes.planners.replan import replan
from skylanes.plans import Plan
from skylanes.requests import GroupRequest
from skylanes.schedule import schedule_table
from skylanes.verify import check_kinematics, check_separation, zone_incursions
from skylanes.versions import History
from tests.zones.helpers import LOCAL, grid, square

GRID = grid("grid:5x5:10")


def vertex_at(x: float, y: float) -> int:
    d = np.linalg.norm(GRID.xyz[:, :2] - np.array([x, y]), axis=1)
    return int(np.argmin(d))


WEST, EAST = vertex_at(0, 20), vertex_at(40, 20)


def approve(air: CompiledAirspace, request: GroupRequest) -> Plan:
    plan = fast_plan(air, request, allocate=True)
    assert isinstance(plan, Plan)
    return plan


def test_a_diverted_operation_is_replanned_towards_its_landing_site() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    air.add_zone(square("east", 35, -5, 45, 45))  # the destination closed
    history = History.approved("a", plan.trajectory, plan.visits)
    first = replan(air, request, plan.trajectory, 0, lead=2, **history.replan_args())
    assert first.outcome == "diverted"
    assert first.landing == WEST
    history = history.record(first)
    assert history.status == "diverted"
    assert history.replan_args()["diverted_to"] == WEST
    # a second closure across the way back: replanned again, still to its landing site
    u, v = (int(x) for x in first.trajectory.vertices[2:4])
    back = set(air.add_zone(square("back", *_box(u, v))).resources.tolist())
    assert air.operations_in_zone("back") == ["a"]
    again = replan(air, request, first.trajectory, 1, lead=1, **history.replan_args())
    assert again.outcome == "diverted", again
    assert again.landing == WEST
    assert again.version == 2
    assert [r for t, r in air.holdings("a") if t >= again.since and r in back] == []
    history = history.record(again)
    assert [v.number for v in history.versions] == [0, 1, 2]
    # with nothing blocking it any more it is left as it is
    still = replan(air, request, again.trajectory, 1, lead=1, **history.replan_args())
    assert still.outcome == "unchanged"
    assert history.record(still) is history


def _box(u: int, v: int) -> tuple[float, float, float, float]:
    """A small box around the middle of the piece ``u - v`` (not reaching its ends)."""
    (x0, y0), (x1, y1) = GRID.xyz[u, :2], GRID.xyz[v, :2]
    mx, my = (x0 + x1) / 2, (y0 + y1) / 2
    return mx - 2, my - 2, mx + 2, my + 2


def test_a_holding_operation_retries_its_groups_then_reroutes() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    here = int(plan.trajectory.vertices[2])
    edges = np.arange(GRID.n_edges, dtype=np.int64)
    from skylanes.zones import Blocked

    air.add_zone(Blocked("all", edges, np.array([], dtype=np.int64), GRID.n_edges), start=2)
    history = History.approved("a", plan.trajectory, plan.visits)
    held = replan(air, request, plan.trajectory, 0, lead=2, hold=4, **history.replan_args())
    assert held.outcome == "holding"
    history = history.record(held)
    assert held.trajectory.vertices[2:].tolist() == [here] * 5
    # still closed: it holds again, from the next step, for a fresh hold
    again = replan(air, request, held.trajectory, 1, lead=2, hold=4, **history.replan_args())
    assert again.outcome == "holding"
    assert again.since == 3
    assert again.trajectory.t_end == 7
    history = history.record(again)
    air.remove_zone("all")
    done = replan(air, request, again.trajectory, 2, lead=1, **history.replan_args())
    assert done.outcome == "rerouted"
    assert int(done.trajectory.vertices[-1]) == EAST
    assert [v.group for v in done.visits] == [0, 1]
    history = history.record(done)
    assert history.status == "planned"
    assert [v.outcome for v in history.versions] == ["approved", "holding", "holding", "rerouted"]


def test_off_its_plan_the_drone_rejoins_at_the_nearest_reachable_vertex() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    south = GroupRequest(((vertex_at(0, 0),), (vertex_at(40, 0),)), 0, operation_id="b")
    other = approve(air, south)
    # at step 1 it reports 7 m north of (10, 20): nearest vertex (10, 30)
    q = [10.0, 27.0, float(GRID.xyz[0, 2])]
    answer = replan(air, request, plan.trajectory, 1, lead=1, visits=plan.visits, position=q)
    assert answer.rejoined
    assert answer.outcome == "rerouted"
    assert answer.since == 2
    new = answer.trajectory
    assert new.t0 == 2
    assert int(new.vertices[0]) == vertex_at(10, 30)
    assert int(new.vertices[-1]) == EAST
    assert air.trajectories()["a"] is new
    # the old steps before since stay held, the new ones from since
    assert sorted(t for t, _ in air.holdings("a")) == list(range(new.t_end))  # air.now = 0
    history = History.approved("a", plan.trajectory, plan.visits).record(answer)
    flown = history.flown_trajectories()
    assert set(flown) == {"a", "a@0"}
    assert flown["a@0"].t_end == 2
    assert flown["a"].t0 == 2
    table = schedule_table(GRID, {**flown, "b": other.trajectory})
    assert check_separation(table).violations == 0
    assert check_kinematics(table, unit=GRID, d=GRID.d).ok
    # a drone back on its own vertex at since is on its plan: nothing changes
    on_plan = list(GRID.xyz[int(new.vertices[1])])
    again = replan(air, request, new, 2, lead=1, visits=answer.visits, position=on_plan)
    assert again.outcome == "unchanged"


def test_a_position_out_of_reach_or_malformed_is_refused() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    for bad in ([1.0, 2.0], [np.nan, 0.0, 0.0], [500.0, 500.0, 0.0]):
        with pytest.raises(InvalidRequestError):
            replan(air, request, plan.trajectory, 0, lead=1, visits=plan.visits, position=bad)
    assert air.trajectories()["a"] is plan.trajectory


def test_a_drone_on_the_ground_off_its_start_takes_off_from_where_it_is() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 5, operation_id="a")
    plan = approve(air, request)
    # on the ground 4 m south of (0, 10): it takes off there, at step 5
    q = [0.0, 6.0, float(GRID.xyz[0, 2])]
    answer = replan(air, request, plan.trajectory, 0, lead=3, visits=plan.visits, position=q)
    assert answer.rejoined
    assert answer.outcome == "rerouted"
    assert int(answer.trajectory.vertices[0]) == vertex_at(0, 10)
    assert answer.trajectory.t0 >= 5
    assert int(answer.trajectory.vertices[-1]) == EAST


def test_a_drone_inside_a_new_zone_leaves_by_the_fastest_way_out() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)  # along y = 20, at (20, 20) at step 2
    zone = square("mid", 15, 15, 25, 25, start=1, announce=1)
    air.add_zone(zone)
    answer = replan(air, request, plan.trajectory, 1, lead=1, visits=plan.visits)
    assert answer.outcome == "rerouted"
    assert answer.left_zones == ("mid",)
    new = answer.trajectory
    assert int(new.vertices[2]) == vertex_at(20, 20)  # inside at since
    assert int(new.vertices[3]) != vertex_at(20, 20)  # out at once
    assert int(new.vertices[-1]) == EAST
    table = schedule_table(GRID, {"a": new})
    # inside at announce + lead and on its way out: not an entry; counted without lead
    assert zone_incursions(table, [zone], crs=LOCAL, lead=1).zone_incursions == 0
    assert zone_incursions(table, [zone], crs=LOCAL).zone_incursions > 0
    # known from step 0 with no lead: outside during step 0, then it enters
    known = dataclasses.replace(zone, announce=0, start=0)
    assert zone_incursions(table, [known], crs=LOCAL, lead=0).zone_incursions > 0


def test_cancelled_before_departure_releases_everything() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 6, operation_id="a")
    plan = approve(air, request)
    air.add_zone(square("east", 35, -5, 45, 45))
    answer = replan(air, request, plan.trajectory, 0, lead=2, visits=plan.visits)
    assert answer.outcome == "cancelled"
    assert "a" not in air.trajectories()
    history = History.approved("a", plan.trajectory, plan.visits).record(answer)
    assert history.status == "cancelled"
    assert history.flown_trajectories() == {}


def test_a_flight_whose_first_groups_share_its_take_off_is_cancelled_not_diverted() -> None:
    # groups 0 and 1 both at the take-off vertex: both are visited at the departure step
    # while the drone is still on the ground, so a failed reroute cancels it (it never
    # takes off) rather than "diverting" it to where it stands
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (WEST,), (EAST,)), 6, operation_id="a")
    plan = approve(air, request)
    assert [v.group for v in plan.visits if v.arrival == plan.trajectory.t0] == [0, 1]
    air.add_zone(square("east", 35, -5, 45, 45))
    answer = replan(air, request, plan.trajectory, 0, lead=2, visits=plan.visits)
    assert answer.outcome == "cancelled", answer
    assert "a" not in air.trajectories()
    history = History.approved("a", plan.trajectory, plan.visits).record(answer)
    assert history.flown_trajectories() == {}


def test_a_replan_of_another_version_is_refused_by_the_history() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    history = History.approved("a", plan.trajectory, plan.visits)
    air.add_zone(square("mid", 15, 15, 25, 25))
    answer = replan(air, request, plan.trajectory, 0, lead=1, visits=plan.visits, version=5)
    assert answer.changed
    with pytest.raises(InvalidRequestError):
        history.record(answer)


@pytest.mark.parametrize("moment", ["first", "hover", "last"])
def test_a_deviation_at_the_first_step_in_a_hover_and_at_the_last_step(moment: str) -> None:
    from skylanes.requests import Dwell

    air = CompiledAirspace(GRID)
    mid = vertex_at(20, 20)
    request = GroupRequest(((WEST,), (mid,), (EAST,)), 0, (Dwell(1, 3),), operation_id="a")
    plan = approve(air, request)  # hovers at (20, 20) during steps 2 .. 4
    south = GroupRequest(((vertex_at(0, 10),), (vertex_at(40, 10),)), 0, operation_id="b")
    other = approve(air, south)
    tr = plan.trajectory
    now = {"first": tr.t0, "hover": 3, "last": tr.t_end - 1}[moment]
    here = planned_position = GRID.xyz[int(tr.vertices[now - tr.t0])]
    q = [planned_position[0], planned_position[1] + 4.0, planned_position[2]]  # 4 m north
    assert float(np.linalg.norm(np.subtract(q, here))) > 2.5  # beyond conformance_m
    history = History.approved("a", tr, plan.visits)
    answer = replan(air, request, tr, now, lead=1, position=q, **history.replan_args())
    history = history.record(answer)
    # its nearest vertex is its own at now: back on its plan at since when that is still
    # its vertex then (a hover, or the last step), else it rejoins where it is
    assert answer.outcome in ("unchanged", "rerouted")
    if answer.rejoined:
        assert int(answer.trajectory.vertices[0]) == int(tr.vertices[now - tr.t0])
    final = history.current.trajectory
    assert int(final.vertices[-1]) == EAST
    flown = {**history.flown_trajectories(), "b": other.trajectory}
    table = schedule_table(GRID, flown)
    assert check_separation(table).violations == 0
    assert check_kinematics(table, unit=GRID, d=GRID.d).ok
    if answer.outcome == "rerouted":  # the middle group is still visited, for its dwell
        assert [v.group for v in answer.visits] == [0, 1, 2]
        dwell = answer.visits[1]
        assert dwell.departure - dwell.arrival == 3
