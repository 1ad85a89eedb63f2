"""Preemption attacked with an oracle of its own: conflicts judged from the conflict sets.

Nothing of :mod:`skylanes.planners.preempt` is used to decide what is right: the view, the
set of operations that must be preempted and the conflicts after the answer are computed
here from the rules of docs/f3548.md ("Priority and preemption") and the unit graph's
conflict sets, and the earliest arrival from :func:`brute_force_plan`.
"""

from __future__ import annotations

import itertools

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.planners import fast_plan
from skylanes.planners.bruteforce import brute_force_plan
from skylanes.planners.preempt import Holder, plan_preempting
from skylanes.plans import Plan
from skylanes.requests import Deadline, GroupRequest
from skylanes.schedule import schedule_table
from skylanes.verify import check_plan, check_separation
from tests.nojit import examples
from tests.zones.helpers import grid

GRIDS = {"3x3": grid("grid:3x3:10"), "2x4": grid("grid:2x4:10")}
ENDS = {"3x3": [0, 2, 4, 6, 8, 1, 7], "2x4": [0, 3, 4, 7, 1, 6]}
H = 30


def uses(unit, tr) -> set[tuple[int, int]]:
    """The ``(step, resource)`` pairs ``tr`` uses (hover points reserved)."""
    edge = {
        (int(a), int(b)): e
        for e, (a, b) in enumerate(zip(unit.edge_src, unit.edge_dst, strict=True))
    }
    out = set()
    vs, gs = tr.vertices.tolist(), tr.ground_flags.tolist()
    for i, ground in enumerate(gs):
        u, w = vs[i], vs[i + 1]
        if ground:
            continue
        r = edge[(u, w)] if u != w else unit.n_edges + u
        out.add((tr.t0 + i, r))
    return out


def conflict(unit, a, b) -> bool:
    """Whether trajectories ``a`` and ``b`` use conflicting resources at one step."""
    ub = uses(unit, b)
    return any((t, int(c)) in ub for t, r in uses(unit, a) for c in unit.conflicts(r))


@st.composite
def instances(draw):
    name = draw(st.sampled_from(sorted(GRIDS)))
    unit, ends = GRIDS[name], st.sampled_from(ENDS[name])
    air = CompiledAirspace(unit)
    holders: dict[str, Holder] = {}
    prios = draw(st.sampled_from([[0, 1, 2], [99, 100], [5], [0, 50, 99, 100]]))
    for i in range(draw(st.integers(1, 9))):
        a = draw(ends)
        b = draw(ends.filter(lambda v, a=a: v != a))
        t_s = draw(st.integers(1, 6))
        late = draw(st.one_of(st.none(), st.integers(1, 10)))
        extra = () if late is None else (Deadline(1, t_s + late),)
        groups = ((a,), (b,)) if draw(st.booleans()) else ((a,), (draw(ends),), (b,))
        req = GroupRequest(groups, t_s, extra, operation_id=f"op{i}")
        try:
            plan = fast_plan(air, req, allocate=True)
        except Exception:  # noqa: BLE001 - an odd request: not held
            continue
        if isinstance(plan, Plan):
            keep = draw(st.sampled_from(["request", "request", "none"]))
            holders[req.operation_id] = Holder(
                draw(st.sampled_from(prios)),
                draw(st.booleans()),
                req if keep == "request" else None,
            )
    a = draw(ends)
    b = draw(ends.filter(lambda v: v != a))
    new = GroupRequest(((a,), (b,)), draw(st.integers(1, 4)), operation_id="new")
    priority = draw(st.sampled_from(sorted({*prios, 0, 100})))
    return unit, air, holders, new, priority, draw(st.integers(1, 12))


def _oracle_view(unit, held, holders, priority) -> tuple[Airspace, set[str]]:
    free = {op for op, h in holders.items() if h.priority < priority and not h.activated}
    ref = Airspace(unit)
    for op, tr in sorted(held.items()):
        if op not in free:
            ref.allocate(op, tr)
    return ref, free


@settings(
    max_examples=examples(150, 15), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(instances())
def test_preemption_against_an_oracle_of_conflict_sets(inst):
    unit, air, holders, new, priority, earliest = inst
    before = air.trajectories()
    shadow = air.copy()
    answer = plan_preempting(
        air, lambda v: fast_plan(v, new, allocate=False), priority, holders, earliest=earliest
    )
    ref, free = _oracle_view(unit, before, holders, priority)
    brute = brute_force_plan(ref, new, max_steps=H)
    # (a) planned exactly when the view admits a plan, at the earliest arrival
    assert answer.plan.approved == (brute.arrival is not None)
    after = air.trajectories()
    if not answer.plan.approved:
        assert after.keys() == before.keys()
        assert all(after[op] is before[op] for op in before)
        return
    assert answer.plan.arrival == brute.arrival
    mine = answer.plan.trajectory
    assert not any(conflict(unit, mine, tr) for op, tr in before.items() if op not in free)
    # (b) exactly the preemptible ones the plan conflicts with
    must = {op for op in free if conflict(unit, mine, before[op])}
    assert set(answer.preempted) == must
    # (c) after: nothing conflicts; nothing else touched; replans keep their requests
    for (p, a), (q, b) in itertools.combinations(sorted(after.items()), 2):
        assert not conflict(unit, a, b), (p, q)
    assert check_separation(schedule_table(unit, after)).violations == 0
    for op, tr in before.items():
        if op not in must:
            assert after[op] is tr, op  # (no chain: a replan never takes from another)
    assert set(answer.replanned) | set(answer.ended) == must
    assert not set(answer.replanned) & set(answer.ended)
    for op in answer.ended:
        assert op not in after
    for op, plan in answer.replanned.items():
        req = holders[op].request
        assert req is not None  # (one without its request can only be ended)
        start = max(req.earliest_departure, earliest)
        assert plan.trajectory.t0 >= start
        assert after[op] is plan.trajectory
        shifted = GroupRequest(req.groups, start, req.constraints, operation_id=op)
        assert check_plan(shifted, plan) == []
    # the answer replayed on the airspace as it was gives the same airspace
    answer.apply(shadow)
    assert {op: tr.path() for op, tr in shadow.trajectories().items()} == {
        op: tr.path() for op, tr in after.items()
    }


@pytest.mark.parametrize("low_t0", [3, 4, 5, 6])
def test_a_chain_is_never_followed(low_t0):
    """The preempted flight's replan would need what a lower priority holds: not taken."""
    unit = GRIDS["2x4"]
    air = CompiledAirspace(unit)
    mid = GroupRequest(((0,), (3,)), 2, (Deadline(1, 9),), operation_id="mid")
    low = GroupRequest(((0,), (3,)), low_t0, operation_id="low")
    for req in (mid, low):
        assert isinstance(fast_plan(air, req, allocate=True), Plan)
    before = air.trajectories()
    holders = {"low": Holder(0, False, low), "mid": Holder(1, False, mid)}
    high = GroupRequest(((0,), (3,)), 2, operation_id="high")
    answer = plan_preempting(
        air, lambda v: fast_plan(v, high, allocate=False), 2, holders, earliest=2
    )
    assert answer.plan.approved
    assert "mid" in answer.preempted
    held = air.trajectories()
    if "low" not in answer.preempted:  # (only what the new plan meets)
        assert held["low"] is before["low"]
    for (p, a), (q, b) in itertools.combinations(sorted(held.items()), 2):
        assert not conflict(unit, a, b), (p, q)


@pytest.mark.parametrize("earliest", [1, 40])
def test_a_deadline_that_leaves_no_replan_ends_it_without_raising(earliest):
    unit = GRIDS["3x3"]
    air = CompiledAirspace(unit)
    old = GroupRequest(((0,), (2,)), 1, (Deadline(1, 3),), operation_id="old")
    assert isinstance(fast_plan(air, old, allocate=True), Plan)
    new = GroupRequest(((0,), (2,)), 1, operation_id="new")
    answer = plan_preempting(
        air,
        lambda v: fast_plan(v, new, allocate=False),
        100,
        {"old": Holder(99, False, old)},
        earliest=earliest,
    )
    assert answer.preempted == ("old",)
    assert answer.ended == ("old",)
    assert set(air.trajectories()) == {"new"}
