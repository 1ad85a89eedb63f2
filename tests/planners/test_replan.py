"""In-flight replanning, checked with the independent checks of :mod:`skylanes.verify`."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.errors import AllocationError, InvalidRequestError
from skylanes.planners import fast_plan
from skylanes.planners.replan import replan
from skylanes.plans import Plan
from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_separation, zone_incursions
from skylanes.zones import Blocked
from tests.nojit import examples
from tests.zones.helpers import LOCAL, grid, square

GRID = grid("grid:5x5:10")


def vertex_at(x: float, y: float) -> int:
    d = np.linalg.norm(GRID.xyz[:, :2] - np.array([x, y]), axis=1)
    return int(np.argmin(d))


WEST, EAST = vertex_at(0, 20), vertex_at(40, 20)


def counts(air: Airspace, last: int = 60) -> np.ndarray:
    """Every block count of every resource at every step of ``[now, last]``."""
    return np.array(
        [[air.block_count(r, t) for r in range(GRID.n_resources)] for t in range(air.now, last)]
    )


def approve(air: CompiledAirspace, request: GroupRequest) -> Plan:
    plan = fast_plan(air, request, allocate=True)
    assert isinstance(plan, Plan)
    return plan


def after(trajectories: dict[str, Trajectory], first: int) -> dict[str, Trajectory]:
    """The trajectories from step ``first`` on (those still flying then)."""
    out = {}
    for op, tr in trajectories.items():
        if tr.t_end > first:
            i = max(0, first - tr.t0)
            out[op] = Trajectory(tr.t0 + i, tr.vertices[i:], ground=tr.ground_flags[i:])
    return out


def incursions(trajectories: dict[str, Trajectory], zones, first: int) -> int:
    later = after(trajectories, first)
    if not later:
        return 0
    return zone_incursions(schedule_table(GRID, later), zones, crs=LOCAL).zone_incursions


def violations(trajectories: dict[str, Trajectory]) -> int:
    return check_separation(schedule_table(GRID, trajectories)).violations


def test_a_zone_across_the_route_reroutes_around_it() -> None:
    air = CompiledAirspace(GRID)
    other = approve(
        air, GroupRequest(((vertex_at(0, 0),), (vertex_at(40, 0),)), 0, operation_id="b")
    )
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    assert plan.trajectory.t_end == 4  # straight along y = 20
    zone = square("mid", 15, 15, 25, 25, start=0, end=50)
    air.add_zone(zone)
    assert air.operations_in_zone("mid") == ["a"]
    answer = replan(air, request, plan.trajectory, 0, lead=1, visits=plan.visits, version=4)
    assert answer.outcome == "rerouted"
    assert answer.version == 5
    assert answer.since == 1
    new = answer.trajectory
    assert new.path()[:2] == plan.trajectory.path()[:2]  # the steps being flown
    assert int(new.vertices[-1]) == EAST
    assert air.trajectories()["a"] is new
    assert air.operations_in_zone("mid") == []
    assert incursions(air.trajectories(), [zone], 1) == 0
    assert violations(air.trajectories()) == 0
    assert other.trajectory is air.trajectories()["b"]
    # the airspace holds exactly what a fresh one holding the new plans would
    fresh = CompiledAirspace(GRID)
    fresh.add_zone(zone)
    fresh.allocate("b", other.trajectory)
    fresh.allocate("a", new)
    assert np.array_equal(counts(air), counts(fresh))


def test_a_zone_off_the_route_leaves_it_unchanged() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    air.add_zone(square("far", 15, 35, 25, 45))
    before = counts(air)
    answer = replan(air, request, plan.trajectory, 0, visits=plan.visits, version=2)
    assert (answer.outcome, answer.version, answer.changed) == ("unchanged", 2, False)
    assert answer.trajectory is plan.trajectory
    assert np.array_equal(counts(air), before)


def test_unreachable_groups_divert_to_the_origin() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    zone = square("east", 35, -5, 45, 45)  # the whole east column, permanent
    air.add_zone(zone)
    answer = replan(air, request, plan.trajectory, 0, lead=2, visits=plan.visits)
    assert answer.outcome == "diverted"
    assert answer.landing == WEST
    assert answer.reason is not None
    assert answer.trajectory.path()[:3] == plan.trajectory.path()[:3]
    assert int(answer.trajectory.vertices[-1]) == WEST
    assert incursions(air.trajectories(), [zone], 2) == 0
    assert violations(air.trajectories()) == 0


def test_a_run_out_clock_diverts_within_what_is_left() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, (MaxFlight(0, 1, 5),), operation_id="a")
    plan = approve(air, request)
    air.add_zone(square("mid", 15, 15, 25, 25))  # the detour lands at step 6: 1 too late
    answer = replan(air, request, plan.trajectory, 0, lead=1, visits=plan.visits)
    assert answer.outcome == "diverted"
    assert answer.trajectory.t_end <= 5  # back home within the battery


def test_everything_blocked_lands_in_place() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    # every piece and hover point of the grid closed from step 2 on
    everything = square("all", -5, -5, 45, 45, start=2)
    air.add_zone(everything)
    answer = replan(air, request, plan.trajectory, 0, lead=2, visits=plan.visits, hold=5)
    # inside the zone at step 2, with no way out of it: it lands where it is
    assert answer.outcome == "landed"
    assert answer.landing == int(plan.trajectory.vertices[2])
    assert answer.reason is not None
    assert "no way out" in answer.reason or "cover" in answer.reason
    assert answer.trajectory.path()[:3] == plan.trajectory.path()[:3]
    # nothing is kept after step 2
    assert answer.trajectory.t_end == 2
    assert air.holdings("a") == [(t, r) for t, r in air.resources(answer.trajectory)]


def test_holding_keeps_the_hover_point_when_it_is_free() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    here = int(plan.trajectory.vertices[2])
    pieces = np.arange(GRID.n_edges, dtype=np.int64)
    air.add_zone(Blocked("edges", pieces, np.array([], dtype=np.int64), GRID.n_edges), start=2)
    answer = replan(air, request, plan.trajectory, 0, lead=2, visits=plan.visits, hold=5)
    assert answer.outcome == "holding"
    assert answer.trajectory.vertices[2:].tolist() == [here] * 6
    assert air.available(GRID.n_edges + here, 3) is False  # held by "a"


def test_bad_arguments_change_nothing() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, operation_id="a")
    plan = approve(air, request)
    air.add_zone(square("mid", 15, 15, 25, 25))
    before = counts(air)
    for kwargs in ({"lead": 0}, {"lead": 11}, {"landing_sites": [10**6]}, {"hold": -1}):
        with pytest.raises(InvalidRequestError):
            replan(air, request, plan.trajectory, 0, **kwargs)
    with pytest.raises(InvalidRequestError):
        replan(air, request, Trajectory(0, [WEST, WEST]), 0)
    assert np.array_equal(counts(air), before)


@pytest.mark.parametrize("twin", [Airspace, CompiledAirspace])
def test_a_refused_replace_changes_nothing(twin) -> None:
    air = twin(GRID)
    a = Trajectory(0, [WEST, vertex_at(10, 20), vertex_at(20, 20)])
    b = Trajectory(0, [vertex_at(0, 40), vertex_at(10, 40), vertex_at(10, 30)])
    air.allocate("a", a)
    air.allocate("b", b)
    before = counts(air)
    bad = Trajectory(0, [WEST, vertex_at(10, 20), vertex_at(10, 30)])  # into b at step 1
    with pytest.raises(AllocationError) as err:
        air.replace("a", bad, since=1)
    assert err.value.conflict.holder == "b"
    with pytest.raises(InvalidRequestError):  # not a's before step 1
        air.replace("a", Trajectory(0, [WEST, WEST, WEST]), since=1)
    assert np.array_equal(counts(air), before)
    assert air.trajectories()["a"] is a
    good = Trajectory(0, [WEST, vertex_at(10, 20), vertex_at(10, 10)])
    air.replace("a", good, since=1)
    fresh = twin(GRID)
    fresh.allocate("a", good)
    fresh.allocate("b", b)
    assert np.array_equal(counts(air), counts(fresh))


def _first_incursion(air: CompiledAirspace, op: str, zone_id: str) -> int:
    hold = air.zone(zone_id)
    inside = [t for t, r in air.holdings(op) if r in set(hold.resources.tolist())]
    return min(inside)


@settings(
    max_examples=examples(25, 3),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    pairs=st.lists(
        st.tuples(st.integers(0, 24), st.integers(0, 24), st.integers(0, 4)),
        min_size=2,
        max_size=8,
    ),
    box=st.tuples(st.integers(0, 3), st.integers(0, 3), st.integers(1, 2), st.integers(1, 2)),
    announce=st.integers(0, 5),
    lead=st.integers(1, 4),
)
def test_replanning_every_operation_in_a_new_zone_keeps_the_promises(
    pairs, box, announce, lead
) -> None:
    air = CompiledAirspace(GRID)
    requests, plans = {}, {}
    for i, (a, b, t_s) in enumerate(pairs):
        if a == b:
            continue
        request = GroupRequest(((a,), (b,)), t_s, operation_id=f"op{i}")
        plan = fast_plan(air, request, semantics="skylanes", allocate=True)
        if isinstance(plan, Plan):
            requests[request.operation_id], plans[request.operation_id] = request, plan
    x, y, w, h = box
    zone = square("z", 10 * x + 2, 10 * y + 2, 10 * (x + w) - 2, 10 * (y + h) - 2)
    air.advance(announce)
    air.add_zone(zone)
    order = sorted(
        air.operations_in_zone("z"), key=lambda op: (_first_incursion(air, op, "z"), op)
    )
    for op in order:
        answer = replan(
            air,
            requests[op],
            air.trajectories()[op],
            announce,
            lead=lead,
            visits=plans[op].visits,
            semantics="skylanes",
        )
        old, new = plans[op].trajectory, answer.trajectory
        if old.t0 < answer.since:  # in the air before since: those steps are kept
            n = answer.since - old.t0 + 1
            assert new.path()[:n] == old.path()[:n]
        else:  # not taken off: it takes off at since or later (waiting on the ground)
            assert new.t0 >= answer.since
    flying = air.trajectories()
    assert violations(flying) == 0
    # announced at `announce`: no drone inside it from announce + lead on, but on its
    # way out when it was inside then (counted independently, from the positions)
    known = dataclasses.replace(zone, start=announce, announce=announce)
    table = schedule_table(GRID, flying)
    assert zone_incursions(table, [known], crs=LOCAL, lead=lead).zone_incursions == 0


def test_a_deadline_the_detour_misses_diverts() -> None:
    air = CompiledAirspace(GRID)
    request = GroupRequest(((WEST,), (EAST,)), 0, (Deadline(1, 5),), operation_id="a")
    plan = approve(air, request)
    air.add_zone(square("mid", 15, 15, 25, 25))  # the detour lands at step 6
    answer = replan(air, request, plan.trajectory, 0, lead=1, visits=plan.visits)
    assert answer.outcome == "diverted"
    assert answer.reason is not None
    assert "constraint" in answer.reason or "meets" in answer.reason
    loose = GroupRequest(((WEST,), (EAST,)), 0, (Deadline(1, 6),), operation_id="b")
    air2 = CompiledAirspace(GRID)
    plan2 = approve(air2, loose)
    air2.add_zone(square("mid", 15, 15, 25, 25))
    assert replan(air2, loose, plan2.trajectory, 0, lead=1).outcome == "rerouted"


def test_the_visits_are_found_from_the_trajectory_when_not_given() -> None:
    zone = square("mid", 15, 15, 25, 25)
    answers = []
    for given_visits in (True, False):
        air = CompiledAirspace(GRID)
        request = GroupRequest(
            ((WEST,), (vertex_at(10, 20),), (EAST,)), 0, (MaxFlight(1, 2, 5),), operation_id="a"
        )
        plan = approve(air, request)
        air.add_zone(zone)
        visits = plan.visits if given_visits else None
        answers.append(replan(air, request, plan.trajectory, 0, lead=1, visits=visits))
    assert answers[0].outcome == answers[1].outcome == "rerouted"
    assert answers[0].trajectory.path() == answers[1].trajectory.path()
    assert [v.group for v in answers[0].visits] == [0, 1, 2]
    # the clock of max_flight(1, 2) started at group 1 (step 1): at most 5 steps from there
    assert answers[0].visits[2].arrival - answers[0].visits[1].arrival <= 5


def test_a_dwell_in_progress_is_kept_to_its_end() -> None:
    air = CompiledAirspace(GRID)
    mid = vertex_at(10, 20)
    request = GroupRequest(
        ((WEST,), (mid,), (EAST,)), 0, (Dwell(1, 4, ground=True),), operation_id="a"
    )
    plan = approve(air, request)
    assert plan.visits[1].arrival == 1 and plan.visits[1].departure == 5
    air.add_zone(square("mid", 15, 15, 25, 25))
    answer = replan(air, request, plan.trajectory, 0, lead=2, visits=plan.visits)
    assert answer.since == 5
    assert answer.outcome == "rerouted"
    assert answer.trajectory.path()[:6] == plan.trajectory.path()[:6]
    assert answer.trajectory.ground_flags[1:5].all()
    assert incursions(air.trajectories(), [square("mid", 15, 15, 25, 25)], 0) == 0
