"""Priority and preemption, checked against a brute force and skylanes.verify's check."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.errors import InvalidRequestError
from skylanes.planners import fast_plan
from skylanes.planners.bruteforce import brute_force_plan
from skylanes.planners.preempt import Holder, plan_preempting, preemptible
from skylanes.plans import Plan
from skylanes.requests import Deadline, GroupRequest
from skylanes.schedule import schedule_table
from skylanes.verify import check_plan, check_separation
from tests.nojit import examples
from tests.zones.helpers import grid

GRID = grid("grid:2x4:10")  # a ladder: flights between its corners meet
H = 30


def violations(trajectories) -> int:
    return check_separation(schedule_table(GRID, trajectories)).violations


def planner(request: GroupRequest):
    return lambda air: fast_plan(air, request, allocate=False)


def mirror(air: CompiledAirspace) -> Airspace:
    """A plain airspace holding what ``air`` holds (for the brute force)."""
    ref = Airspace(GRID, hover=air.hover)
    for op, tr in sorted(air.trajectories().items()):
        ref.allocate(op, tr)
    return ref


@st.composite
def instances(draw):
    """Flights between a few vertices (so that they meet), some with a deadline."""
    ends = st.sampled_from([0, 3, 4, 7])
    air = CompiledAirspace(GRID)
    holders: dict[str, Holder] = {}
    for i in range(draw(st.integers(1, 8))):
        a = draw(ends)
        b = draw(ends.filter(lambda v, a=a: v != a))
        t_s = draw(st.integers(1, 6))
        late = draw(st.one_of(st.none(), st.integers(3, 12)))
        extra = () if late is None else (Deadline(1, t_s + late),)
        req = GroupRequest(((a,), (b,)), t_s, extra, operation_id=f"op{i}")
        plan = fast_plan(air, req, allocate=True)
        if isinstance(plan, Plan):
            holders[req.operation_id] = Holder(draw(st.integers(0, 3)), draw(st.booleans()), req)
    a = draw(ends)
    b = draw(ends.filter(lambda v: v != a))
    new = GroupRequest(((a,), (b,)), draw(st.integers(1, 3)), operation_id="new")
    return air, holders, new, draw(st.integers(0, 4) | st.just(4)), draw(st.integers(1, 8))


@settings(
    max_examples=examples(100, 10),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(instances())
def test_preemption_agrees_with_a_brute_force_and_keeps_separation(inst):
    air, holders, new, priority, earliest = inst
    before = air.trajectories()
    answer = plan_preempting(air, planner(new), priority, holders, earliest=earliest)
    # the view: what remains when every preemptible operation is taken out
    free = preemptible(holders, priority)
    ref = Airspace(GRID)
    for op, tr in sorted(before.items()):
        if op not in free:
            ref.allocate(op, tr)
    brute = brute_force_plan(ref, new, max_steps=H)
    assert answer.plan.approved == (brute.arrival is not None)
    after = air.trajectories()
    if not answer.plan.approved:
        assert set(after) == set(before)  # nothing changed
        assert all(after[op] is before[op] for op in before)
        return
    assert answer.plan.arrival == brute.arrival
    assert violations(after) == 0  # the separation promise, checked from positions alone
    taken = set(answer.preempted)
    assert taken <= set(free)  # never one of equal or higher priority, nor activated
    new_tr = answer.plan.trajectory
    for op, tr in before.items():
        conflicts = violations({"new": new_tr, op: tr}) > 0
        assert conflicts == (op in taken), op  # exactly those the new plan conflicts with
        if op not in taken:
            assert after[op] is tr
    assert set(answer.ended) | set(answer.replanned) == taken
    event(f"preempted: {len(answer.replanned)} replanned, {len(answer.ended)} ended")
    assert not set(answer.ended) & set(answer.replanned)
    order = list(answer.preempted)
    assert order == sorted(order, key=lambda op: (-holders[op].priority, before[op].t0, op))
    for op, plan in answer.replanned.items():
        assert after[op] is plan.trajectory
        assert plan.trajectory.t0 >= max(earliest, holders[op].request.earliest_departure)
        req = holders[op].request
        start = max(req.earliest_departure, earliest)
        shifted = GroupRequest(req.groups, start, req.constraints, operation_id=op)
        assert check_plan(shifted, plan) == []
    final = mirror(air)
    for op in answer.ended:
        assert op not in after
        req = holders[op].request
        start = max(req.earliest_departure, earliest)
        if any(c.step < start for c in req.constraints):
            continue  # (its deadline passes before it may take off again)
        shifted = GroupRequest(req.groups, start, req.constraints, operation_id=op)
        # it found no plan with fewer operations held than now: none exists now either
        assert brute_force_plan(final, shifted, max_steps=H).arrival is None


def grid_street():
    """An accepted flight holds the west-east street; an emergency wants the same."""
    west, east = 0, 3  # the first rail of the ladder
    return west, east


@pytest.mark.parametrize("room", [True, False])
def test_an_emergency_takes_a_street_and_the_holder_is_replanned_or_ended(room):
    west, east = grid_street()
    air = CompiledAirspace(GRID)
    old = GroupRequest(((west,), (east,)), 2, operation_id="delivery")
    plan = fast_plan(air, old, allocate=True)
    assert isinstance(plan, Plan)
    holders = {"delivery": Holder(0, False, old if room else None)}
    emergency = GroupRequest(((west,), (east,)), 2, operation_id="ems")
    answer = plan_preempting(air, planner(emergency), 90, holders, earliest=3)
    assert answer.plan.approved
    assert answer.plan.trajectory.t0 == 2  # where the delivery was
    assert answer.preempted == ("delivery",)
    held = air.trajectories()
    assert violations(held) == 0
    if room:
        assert answer.replanned["delivery"].trajectory.t0 >= 3
        assert held["delivery"] is answer.replanned["delivery"].trajectory
    else:
        assert answer.ended == ("delivery",)
        assert "delivery" not in held


@pytest.mark.parametrize(("holder", "priority"), [(Holder(5, False), 5), (Holder(0, True), 99)])
def test_equal_priority_and_activated_are_never_preempted(holder, priority):
    west, east = grid_street()
    air = CompiledAirspace(GRID)
    old = GroupRequest(((west,), (east,)), 2, operation_id="first")
    first = fast_plan(air, old, allocate=True)
    assert isinstance(first, Plan)
    emergency = GroupRequest(((west,), (east,)), 2, operation_id="second")
    answer = plan_preempting(air, planner(emergency), priority, {"first": holder}, earliest=3)
    assert answer.preempted == ()
    assert air.trajectories()["first"] is first.trajectory
    if answer.plan.approved:  # (later, or another way, around the first)
        assert answer.plan.trajectory.t0 > 2 or not np.array_equal(
            answer.plan.trajectory.vertices, first.trajectory.vertices
        )
    assert violations(air.trajectories()) == 0


def test_apply_replays_the_answer_on_the_airspace_it_was_made_on():
    west, east = grid_street()
    air = CompiledAirspace(GRID)
    old = GroupRequest(((west,), (east,)), 2, operation_id="delivery")
    fast_plan(air, old, allocate=True)
    scratch = air.copy()
    emergency = GroupRequest(((west,), (east,)), 2, operation_id="ems")
    answer = plan_preempting(
        scratch, planner(emergency), 1, {"delivery": Holder(0, False, old)}, earliest=3
    )
    answer.apply(air)
    assert {op: tr.path() for op, tr in air.trajectories().items()} == {
        op: tr.path() for op, tr in scratch.trajectories().items()
    }


@pytest.mark.parametrize("bad", [-1, 101, 2.5, True])
def test_a_priority_outside_0_to_100_is_refused(bad):
    air = CompiledAirspace(GRID)
    req = GroupRequest(((0,), (5,)), 1, operation_id="x")
    with pytest.raises(InvalidRequestError, match="priority"):
        plan_preempting(air, planner(req), bad, {}, earliest=1)
