"""Conformance monitoring: telemetry against the plan, the state machine, a lost link."""

from __future__ import annotations

import numpy as np
import pytest

from skylanes.airspace import CompiledAirspace
from skylanes.conformance import (
    ConformanceSettings,
    FlightState,
    deviations,
    graph_position,
    planned_positions,
)
from skylanes.errors import ParameterError
from skylanes.planners import fast_plan
from skylanes.planners.replan import hold_at, replan
from skylanes.plans import Plan
from skylanes.requests import GroupRequest
from skylanes.schedule import lonlat, schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_separation
from skylanes.versions import History
from tests.zones.helpers import LOCAL, grid

GRID = grid("grid:5x5:10")


def vertex_at(x: float, y: float) -> int:
    d = np.linalg.norm(GRID.xyz[:, :2] - np.array([x, y]), axis=1)
    return int(np.argmin(d))


WEST, EAST = vertex_at(0, 20), vertex_at(40, 20)
Z = float(GRID.xyz[0, 2])


def test_the_planned_position_is_interpolated_along_each_step() -> None:
    tr = Trajectory(2, [WEST, vertex_at(10, 20), vertex_at(10, 20), vertex_at(20, 20)])
    got = planned_positions(GRID, tr, [0.0, 2.0, 2.5, 3.7, 4.5, 5.0, 9.0])
    xs = got[:, 0].tolist()
    assert xs == pytest.approx([0.0, 0.0, 5.0, 10.0, 15.0, 20.0, 20.0])
    assert got[:, 1].tolist() == pytest.approx([20.0] * 7)
    # twice as long a step: half as far
    assert planned_positions(GRID, tr, [5.0], step_s=2.0)[0, 0] == pytest.approx(5.0)
    dev = deviations(GRID, tr, [2.5], [[5.0, 23.0, Z]])
    assert dev[0] == pytest.approx(3.0)


def test_the_defaults_keep_conforming_drones_apart() -> None:
    s = ConformanceSettings()
    assert s.threshold_m(10.0) == 2.5  # two conforming drones stay >= d / 2 apart
    assert ConformanceSettings(conformance_m=1.0).threshold_m(10.0) == 1.0
    assert s.comm_loss_s == 5.0
    for bad in ({"conformance_m": 0}, {"comm_loss_s": -1.0}, {"step_s": float("nan")}):
        with pytest.raises(ParameterError):
            ConformanceSettings(**bad)


def test_wgs84_positions_come_back_to_graph_coordinates() -> None:
    ll = lonlat([10.0, 30.0], [20.0, 0.0], LOCAL)
    xyz = graph_position(GRID, ll[:, 0], ll[:, 1], [Z, Z + 1])
    assert np.allclose(xyz, [[10.0, 20.0, Z], [30.0, 0.0, Z + 1]], atol=1e-6)


def test_conforming_then_a_deviation_then_replanned_then_conforming() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = fast_plan(air, request, allocate=True)
    assert isinstance(plan, Plan)
    s, st = ConformanceSettings(), FlightState()
    tr = plan.trajectory
    st = st.report(s, GRID, tr, 0.5, [5.0, 21.0, Z])  # 1 m off
    assert st.state == "conforming"
    st = st.report(s, GRID, tr, 1.0, [10.0, 27.0, Z])  # 7 m off: beyond d / 4
    assert (st.state, st.reason) == ("nonconforming", "deviation")
    assert st.deviation_m == pytest.approx(7.0)
    # replanned from where it is
    answer = replan(air, request, tr, 1, lead=1, visits=plan.visits, position=st.position)
    assert answer.rejoined
    st = st.replanned(answer, 1.0)
    assert st.state == "replanned"
    st = st.report(s, GRID, answer.trajectory, 2.0, GRID.xyz[int(answer.trajectory.vertices[0])])
    assert st.state == "conforming"


def test_comm_loss_past_the_threshold_holds_then_replans() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = fast_plan(air, request, allocate=True)
    other = fast_plan(
        air, GroupRequest(((vertex_at(0, 30),), (vertex_at(40, 30),)), 0, operation_id="b")
    )
    assert isinstance(plan, Plan) and isinstance(other, Plan)
    air.allocate("b", other.trajectory)
    s = ConformanceSettings(comm_loss_s=1.5)
    tr = plan.trajectory
    st = FlightState().report(s, GRID, tr, 0.0, GRID.xyz[WEST])
    assert st.silence(s, tr, 1.0).state == "conforming"  # within the threshold
    st = st.silence(s, tr, 1.6)
    assert (st.state, st.reason) == ("nonconforming", "comm_loss")
    # the plan stays reserved up to the threshold; then it hovers where it is
    history = History.approved("a", tr, plan.visits)
    held = hold_at(air, request, tr, 2, hold=5, **history.replan_args())
    assert held.outcome == "holding"
    assert held.trajectory.vertices[2:].tolist() == [int(tr.vertices[2])] * 6
    history = history.record(held)
    st = st.replanned(held, 2.0)
    assert st.state == "contingent"
    # the link is back at step 4: replanned from the hover, towards its groups
    again = replan(air, request, held.trajectory, 4, lead=1, **history.replan_args())
    assert again.outcome == "rerouted"
    assert int(again.trajectory.vertices[-1]) == EAST
    history = history.record(again)
    assert [v.outcome for v in history.versions] == ["approved", "holding", "rerouted"]
    flown = {**history.flown_trajectories(), "b": other.trajectory}
    assert check_separation(schedule_table(GRID, flown)).violations == 0


def test_a_lost_link_before_take_off_cancels_and_after_landing_changes_nothing() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 5, operation_id="a")
    plan = fast_plan(air, request, allocate=True)
    assert isinstance(plan, Plan)
    late = hold_at(air, request, plan.trajectory, 20, visits=plan.visits)
    assert late.outcome == "unchanged"
    early = hold_at(air, request, plan.trajectory, 3, visits=plan.visits)
    assert early.outcome == "cancelled"
    assert "a" not in air.trajectories()
