"""The fast planner against the brute-force oracle and the paper's reference planner."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.airspace._blockstore import BIG
from skylanes.errors import InvalidRequestError
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import utm_compute_path
from skylanes.planners.bruteforce import brute_force_plan
from skylanes.planners.fast import fast_plan
from skylanes.plans import Plan, RejectionReason, Visit
from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_plan, check_separation
from tests.nojit import examples
from tests.planners import wide
from tests.planners.model_brute import model_arrival
from tests.planners.wide import D, H


def check_answer(answer, before, request, semantics):
    if answer.approved:
        assert before.first_conflict(answer.trajectory) is None
        assert check_plan(request, answer, semantics=semantics) == []


def _arrival(answer):
    return answer.arrival if answer.approved else None


@pytest.mark.nojit
@settings(max_examples=examples(300, 20), deadline=None)
@given(wide.instances())
def test_fast_is_exact_on_wide_instances(inst):
    """The default and the Pareto search give the oracle's arrival; the greedy one is sound.

    The wide distribution (``tests/planners/wide.py``): groups sharing vertices with the
    previous one (the start too), overlapping ``MaxFlight`` constraints, dwells and
    deadlines on any group, dense background traffic, both hover policies and semantics.
    Without ``MaxFlight`` the greedy search is exact too; under paper semantics with hover
    ``free`` it admits whatever the paper's planner admits, no later.
    """
    request, semantics = inst.request, inst.semantics
    ref, fast = inst.airspaces()
    brute = brute_force_plan(ref, request, semantics=semantics, max_steps=H)
    for kw in ({}, {"clocks": "pareto"}, {"clocks": "greedy"}):
        answer = fast_plan(fast, request, semantics=semantics, allocate=False, **kw)
        check_answer(answer, ref, request, semantics)
        if kw != {"clocks": "greedy"} or not request.max_flights():
            assert _arrival(answer) == brute.arrival, kw
        elif answer.approved:
            assert brute.arrival is not None
            assert brute.arrival <= answer.arrival
        if kw == {"clocks": "greedy"} and semantics == "paper" and inst.hover == "free":
            paper = utm_compute_path(ref.copy(), request)
            if paper.approved:
                assert answer.approved
                assert answer.arrival <= paper.arrival


@pytest.mark.nojit
@settings(max_examples=examples(200, 20), deadline=None)
@given(wide.instances())
def test_the_oracle_agrees_with_a_brute_force_from_the_model(inst):
    """Two brute forces written apart (one from MODEL.md alone) give the same arrival."""
    ref, _ = inst.airspaces()
    brute = brute_force_plan(ref, inst.request, semantics=inst.semantics, max_steps=H)
    assert brute.arrival == model_arrival(ref, inst.request, inst.semantics, H)
    if brute.trajectory is not None:
        assert ref.first_conflict(brute.trajectory) is None
        plan = Plan("x", brute.trajectory, brute.visits)
        assert check_plan(inst.request, plan, semantics=inst.semantics) == []


def test_a_later_claim_starts_the_clock_later():
    """Claiming group 1 on the first pass misses the leg's budget; claiming later meets it.

    Corridor 0 - 1 - 2 - 3, hover ``reserved``, paper semantics (take-off at ``t_s = 0``).
    Groups: 0, then 1, then 3 within 2 steps of the claim at 1. Another drone hovers at 3
    during steps 0-3, so 3 can be reached at step 5 at the earliest: the claim at 1 must
    be at step 3 or later, after hovering there, not at step 1 when the drone first gets
    there.
    """
    unit = build_unit_graph(load_map("grid:1x4:10"), D)
    fast, ref = CompiledAirspace(unit), Airspace(unit)
    for air in (fast, ref):
        air.allocate("hoverer", Trajectory(0, [3, 3, 3, 3, 3]))
    request = GroupRequest(((0,), (1,), (3,)), 0, (MaxFlight(1, 2, 2),), "x", H)
    brute = brute_force_plan(ref, request, semantics="paper", max_steps=H)
    assert brute.arrival == 5
    exact = fast_plan(fast, request, semantics="paper", clocks="pareto")
    assert exact.approved and exact.arrival == 5
    claim = exact.visits[1]
    assert claim.vertex == 1 and claim.arrival >= 3  # claimed after hovering there
    assert ref.first_conflict(exact.trajectory) is None
    assert check_plan(request, exact, semantics="paper") == []
    greedy = fast_plan(fast, request, semantics="paper", clocks="greedy")
    assert not greedy.approved  # the first claim is too early and the later ones dominated
    # by default the greedy search sees that a clock cut a label below any answer, and
    # searches again with Pareto labels
    default = fast_plan(fast, request, semantics="paper")
    assert default.approved and default.arrival == 5
    certified = fast_plan(fast, request, semantics="paper", clocks="certified")
    assert certified.trajectory.path() == default.trajectory.path()


@pytest.mark.nojit
@settings(max_examples=examples(60, 6), deadline=None)
@given(wide.instances())
def test_fast_admits_whatever_the_paper_admits_under_paper_semantics(inst):
    request = inst.request
    ref, fast = dataclasses.replace(inst, hover="free").airspaces()
    paper = utm_compute_path(ref, request)
    answer = fast_plan(fast, request, semantics="paper")
    if paper.approved:
        assert answer.approved
        assert answer.arrival <= paper.arrival


@pytest.mark.parametrize("hover", ["free", "reserved"])
@pytest.mark.parametrize("semantics", ["paper", "skylanes"])
def test_planned_traffic_keeps_separation_and_is_deterministic(hover, semantics):
    unit = build_unit_graph(load_map("grid:5x5:15"), D)
    runs = []
    for _ in range(2):
        air = CompiledAirspace(unit, hover=hover)
        rng = np.random.default_rng(2)
        out = []
        for k in range(200):
            groups = tuple(
                tuple(rng.choice(unit.n_vertices, 3, replace=False).tolist()) for _ in range(3)
            )
            r = fast_plan(
                air,
                GroupRequest(groups, int(rng.integers(0, 60)), operation_id=f"o{k}"),
                semantics=semantics,
                allocate=True,
            )
            out.append(r.trajectory.path() if r.approved else r.reason)
        runs.append(out)
        report = check_separation(schedule_table(unit, air.trajectories()), d=D)
        if hover == "reserved":
            assert report.violations == 0, report.examples
        else:
            assert report.violations == report.violations_with_hover
    assert runs[0] == runs[1]
    assert sum(not isinstance(x, RejectionReason) for x in runs[0]) > 100


def test_horizon_edge():
    unit = build_unit_graph(load_map("grid:1x4:10"), D)  # 0 - 1 - 2 - 3: three steps
    air = CompiledAirspace(unit)
    exact = GroupRequest(((0,), (3,)), 5, operation_id="a", horizon=3)
    assert fast_plan(air, exact, allocate=False).arrival == 8
    short = GroupRequest(((0,), (3,)), 5, operation_id="a", horizon=2)
    r = fast_plan(air, short, allocate=True)
    assert not r.approved
    assert r.reason is RejectionReason.HORIZON
    assert (
        fast_plan(air, GroupRequest(((0,), (3,)), 5, (Deadline(1, 7),), "c"), allocate=True).reason
        is (RejectionReason.CONSTRAINT)
        or not fast_plan(
            air, GroupRequest(((0,), (3,)), 5, (Deadline(1, 7),), "c"), allocate=True
        ).approved
    )


def test_rolling_window_wrap_and_bounded_pool():
    unit = build_unit_graph(load_map("grid:4x4:15"), D)
    fast, ref = CompiledAirspace(unit), Airspace(unit)
    rng = np.random.default_rng(9)
    for k in range(600):
        now = k // 3
        fast.advance(now)
        ref.advance(now)
        groups = tuple(
            tuple(rng.choice(unit.n_vertices, 2, replace=False).tolist()) for _ in range(2)
        )
        req = GroupRequest(groups, now + int(rng.integers(0, 5)), operation_id=f"o{k}")
        a = fast_plan(fast, req, semantics="skylanes", allocate=True)
        if a.approved:
            ref.allocate(a.operation_id, a.trajectory)  # the reference accepts it too
    for t in range(fast.now, fast.now + 30):
        for r in range(0, unit.n_resources, 7):
            assert fast.block_count(r, t) == ref.block_count(r, t)
    # past steps are dropped as lists grow and freed blocks are reused: the pool holds
    # a few times the live entries, not the 600 requests' history
    assert fast.store.pool_used() < 8 * fast.store.entries() + 4 * unit.n_resources
    assert fast.store.grown == 0


def test_fast_needs_a_compiled_airspace():
    unit = build_unit_graph(load_map("grid:1x3:10"), D)
    with pytest.raises(InvalidRequestError, match="CompiledAirspace"):
        fast_plan(Airspace(unit), GroupRequest(((0,), (2,)), 0))  # type: ignore[arg-type]
    with pytest.raises(InvalidRequestError, match="semantics"):
        fast_plan(CompiledAirspace(unit), GroupRequest(((0,), (2,)), 0), semantics="x")  # type: ignore[arg-type]
    with pytest.raises(InvalidRequestError, match="clocks"):
        fast_plan(CompiledAirspace(unit), GroupRequest(((0,), (2,)), 0), clocks="exact")  # type: ignore[arg-type]
    air = CompiledAirspace(unit, now=4)
    with pytest.raises(InvalidRequestError, match="in the past"):
        fast_plan(air, GroupRequest(((0,), (2,)), 1))
    assert (
        fast_plan(air, GroupRequest(((0,), (2,)), 4, operation_id="z"), allocate=True).trajectory
        == air.trajectories()["z"]
    )
    assert Trajectory(0, [0]).n_steps == 0


def test_a_grounded_start_claims_a_next_group_at_the_same_vertex():
    unit = build_unit_graph(load_map("grid:3x3:20"), D)
    air = CompiledAirspace(unit)
    same = GroupRequest(((1,), (1,), (1,)), 0, (MaxFlight(0, 2, 12),), "a")
    plan = fast_plan(air, same, semantics="skylanes", allocate=False)
    brute = brute_force_plan(Airspace(unit), same, semantics="skylanes", max_steps=H)
    assert plan.arrival == brute.arrival == 0
    tight = GroupRequest(((1,), (1,), (4,)), 0, (MaxFlight(0, 1, 1),), "b")
    plan = fast_plan(air, tight, semantics="skylanes", allocate=False)
    brute = brute_force_plan(Airspace(unit), tight, semantics="skylanes", max_steps=H)
    assert plan.approved and plan.arrival == brute.arrival
    assert check_plan(tight, plan, semantics="skylanes") == []


MODES = {"default": {}, "greedy": {"clocks": "greedy"}, "pareto": {"clocks": "pareto"}}


def _line_case(spec, hover, traffic, request, semantics):
    """Every mode of ``fast_plan`` and the oracle on a small line: their arrivals."""
    unit = build_unit_graph(load_map(spec), D)
    fast, ref = CompiledAirspace(unit, hover=hover), Airspace(unit, hover=hover)
    for i, tr in enumerate(traffic):
        fast.allocate(f"bg{i}", tr)
        ref.allocate(f"bg{i}", tr)
    out = {}
    for name, kw in MODES.items():
        answer = fast_plan(fast, request, semantics=semantics, allocate=False, **kw)
        check_answer(answer, ref, request, semantics)
        out[name] = answer.arrival if answer.approved else answer.reason
    brute = brute_force_plan(ref, request, semantics=semantics, max_steps=H)
    out["oracle"] = brute.arrival
    out["model"] = model_arrival(ref, request, semantics, H)
    return out


SAME_START = ((0,), (0,), (2,))  # group 1 at the start vertex, on the line 0 - 1 - 2


@pytest.mark.parametrize("constraints", [(), (MaxFlight(1, 2, 10),)])
def test_a_claim_from_the_ground_can_wait_on_the_ground(constraints):
    """Group 1 is the start vertex, whose hover point is taken until step 3.

    The drone waits on the ground, takes off by claiming group 1 at 3 and lands at 2 at 5.
    Claiming at the first step and hovering is impossible (the hover point is taken), and
    flying away and back lands at 7. The ``MaxFlight``, which never binds, must not make
    the default keep 7.
    """
    request = GroupRequest(SAME_START, 0, constraints, "x", H)
    out = _line_case("grid:1x3:10", "reserved", [Trajectory(0, [0, 0, 0, 0])], request, "skylanes")
    assert out == dict.fromkeys([*MODES, "oracle", "model"], 5)


@pytest.mark.parametrize("hover", ["free", "reserved"])
def test_a_claim_from_the_ground_starts_the_clock_when_it_is_made(hover):
    """Edge 0 -> 1 is taken during steps 0-2; the flight may last 2 steps from take-off.

    Only a claim of group 1 at step 3, after waiting on the ground, meets the budget.
    """
    traffic = [Trajectory(t, [0, 1]) for t in range(3)]
    request = GroupRequest(SAME_START, 0, (MaxFlight(0, 2, 2),), "x", H)
    out = _line_case("grid:1x3:10", hover, traffic, request, "skylanes")
    assert out["oracle"] == out["model"] == out["default"] == out["pareto"] == 5
    if hover == "reserved":  # each blocked step of the hover point is its own interval
        assert out["greedy"] == 5
    else:  # one claim covers the later ones, which only the Pareto search tries
        assert out["greedy"] is RejectionReason.CONSTRAINT


def test_a_hovering_dwell_claimed_from_the_ground_waits_for_its_hover_point():
    """A hovering dwell at group 1 (the start vertex) fits only from step 3 on."""
    request = GroupRequest(SAME_START, 0, (Dwell(1, 2, ground=False),), "x", H)
    out = _line_case("grid:1x3:10", "reserved", [Trajectory(0, [0, 0, 0, 0])], request, "skylanes")
    assert out == dict.fromkeys([*MODES, "oracle", "model"], 7)  # dwell 3-5, then 2 steps


@pytest.mark.parametrize("hover", ["free", "reserved"])
@pytest.mark.parametrize("semantics", ["paper", "skylanes"])
def test_a_bound_to_the_next_group_rules_only_on_legs(hover, semantics):
    """A one-step leg to group 1 and a 10-step budget over the route to group 2.

    The delivery planner's first case has this shape (``[ws, client, wf]`` with the
    client's deadline as a ``MaxFlight`` from 0 to 1 and the battery from 0 to 2): the
    route's last leg (3 steps) is longer than every leg budget plus one, which must not
    make the route hopeless.
    """
    request = GroupRequest(
        ((0,), (1,), (4,)), 0, (MaxFlight(0, 1, 1), MaxFlight(0, 2, 10)), "x", H
    )
    out = _line_case("grid:1x5:10", hover, [], request, semantics)
    assert out == dict.fromkeys([*MODES, "oracle", "model"], 4)


def test_a_delivery_whose_last_leg_is_longer_than_the_client_budget():
    """The delivery planner's first case: the client 1 step out, the final warehouse 3 on."""
    from skylanes.delivery import DeliveryRequest, delivery_cases

    delivery = DeliveryRequest(1, (0,), (4,), (), 0, 1, 10, 10, require_subset=False)
    (case, request), *_ = delivery_cases(delivery)
    assert case == 1
    unit = build_unit_graph(load_map("grid:1x5:10"), D)
    for semantics in ("paper", "skylanes"):
        plan = fast_plan(CompiledAirspace(unit), request, semantics=semantics)
        brute = brute_force_plan(Airspace(unit), request, semantics=semantics, max_steps=H)
        assert plan.approved
        assert plan.arrival == brute.arrival == 4


@pytest.mark.parametrize("hover", ["free", "reserved"])
def test_a_deadline_on_the_start_group_bounds_the_take_off(hover):
    """Another drone hovers at the start during steps 0-3; take off by step 0.

    With hover ``reserved`` the drone cannot leave by then (the hover point and the edges
    out of 0 conflict with the hoverer): no plan. With ``free`` it leaves at 0.
    """
    request = GroupRequest(((0,), (2,)), 0, (Deadline(0, 0),), "x", H)
    out = _line_case("grid:1x3:10", hover, [Trajectory(0, [0] * 5)], request, "skylanes")
    if hover == "reserved":
        assert out["oracle"] is out["model"] is None
        assert {out[m] for m in MODES} == {RejectionReason.CONSTRAINT}
    else:
        assert out == dict.fromkeys([*MODES, "oracle", "model"], 2)
    late = Plan("x", Trajectory(3, [0, 1, 2]), (Visit(0, 0, 3, 3), Visit(1, 2, 5, 5)))
    assert check_plan(request, late, semantics="skylanes") == [
        "Deadline(group=0, step=0) violated: arrival 3"
    ]


def test_a_take_off_due_early_can_hover_until_the_way_is_free():
    """Take off by step 1, but edge 0 -> 1 is taken during steps 0-3: hover at 0 first."""
    request = GroupRequest(((0,), (2,)), 0, (Deadline(0, 1), Dwell(0, 1)), "x", H)
    traffic = [Trajectory(t, [0, 1]) for t in range(4)]
    for hover in ("free", "reserved"):
        out = _line_case("grid:1x3:10", hover, traffic, request, "skylanes")
        # free: ground step 0, airborne from 1, hovering 1-3, then 1 at 5 and 2 at 6;
        # reserved: the hover point conflicts with the traffic on 0 -> 1 until step 4
        expected = 6 if hover == "free" else RejectionReason.CONSTRAINT
        assert out["default"] == out["pareto"] == out["greedy"] == expected
        assert out["oracle"] == out["model"] == (6 if hover == "free" else None)


@st.composite
def bound_cases(draw):
    rows, cols = draw(st.integers(1, 4)), draw(st.integers(2, 4))
    spec = f"grid:{rows}x{cols}:{draw(st.sampled_from([10, 20, 30]))}"
    unit = build_unit_graph(load_map(spec), D)
    n = unit.n_vertices
    k = draw(st.integers(2, 4))
    groups = [draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=3, unique=True))]
    groups += [
        draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=3, unique=True))
        for _ in range(k - 1)
    ]
    ptr = np.cumsum([0, *map(len, groups)]).astype(np.int64)
    flat = np.array([v for g in groups for v in g], dtype=np.int64)
    dwell = np.array([draw(st.integers(0, 3)) for _ in range(k)], dtype=np.int64)
    return unit, ptr, flat, dwell, draw(st.integers(0, 40)), draw(st.booleans())


@pytest.mark.nojit
@settings(max_examples=examples(200, 20), deadline=None)
@given(bound_cases())
def test_lower_bounds_from_the_hop_table_equal_the_search(case):
    from skylanes.graph.hops import hop_table
    from skylanes.planners import _fast_kernel as fk

    unit, ptr, flat, dwell, limit, chain = case
    searched = fk.lower_bounds(
        unit.out_ptr, unit.out_edge, unit.edge_dst, ptr, flat, dwell, limit, chain
    )
    hops = hop_table(unit.out_ptr, unit.out_edge, unit.edge_dst)
    tabled = fk.lower_bounds_from_table(hops, ptr, flat, dwell, limit, chain)
    np.testing.assert_array_equal(tabled, searched)
    other = limit // 2 + 3
    both = fk.lower_bounds_pair_from_table(hops, ptr, flat, dwell, limit, other)
    np.testing.assert_array_equal(
        both[0], fk.lower_bounds_from_table(hops, ptr, flat, dwell, limit, True)
    )
    np.testing.assert_array_equal(
        both[1], fk.lower_bounds_from_table(hops, ptr, flat, dwell, other, False)
    )


def test_hop_table_matches_breadth_first_search():
    from skylanes.graph.hops import HOP_UNREACHABLE, hop_distances, hop_table

    for spec, workers in (("grid:3x4:20", 2), ("grid:12x12:30", 2)):  # the second in threads
        unit = build_unit_graph(load_map(spec), D)
        assert (unit.n_vertices >= 256 * workers) is (spec == "grid:12x12:30")
        table = hop_table(unit.out_ptr, unit.out_edge, unit.edge_dst, workers=workers)
        for s in range(unit.n_vertices):
            d = hop_distances(unit.out_ptr, unit.out_edge, unit.edge_dst, s, 10**6)
            expect = np.where(d < 0, HOP_UNREACHABLE, d)
            np.testing.assert_array_equal(table[s], expect)


def test_hop_rows_made_on_demand_equal_the_table_and_the_planner_makes_only_its_own():
    from skylanes.graph.hops import HopRows, hop_table
    from skylanes.planners import fast as fast_module

    unit = build_unit_graph(load_map("grid:12x12:30"), D)
    table = hop_table(unit.out_ptr, unit.out_edge, unit.edge_dst)
    rows = HopRows(unit.out_ptr, unit.out_edge, unit.edge_dst)
    rng = np.random.default_rng(3)
    for _ in range(5):
        asked = rng.integers(0, unit.n_vertices, size=7)
        got = rows.with_rows(asked)
        np.testing.assert_array_equal(got[asked], table[asked])
    np.testing.assert_array_equal(rows.full(workers=2), table)
    # a fresh graph: planning makes the rows of the groups after the first, no others
    fresh = build_unit_graph(load_map("grid:12x12:30"), D)
    air = CompiledAirspace(fresh, hover="reserved")
    plan = fast_plan(air, GroupRequest(((0, 1), (50, 60), (143,)), 0, operation_id="a"))
    assert plan.approved
    assert fast_module._hop_rows(fresh).made == 3


def test_a_group_of_many_vertices_is_bounded_breadth_first_with_the_same_plan(monkeypatch):
    from skylanes.planners import fast as fast_module

    unit = build_unit_graph(load_map("grid:12x12:30"), D)
    air = CompiledAirspace(unit, hover="reserved")
    rng = np.random.default_rng(5)
    for k in range(30):  # traffic to plan around
        a, b = (int(x) for x in rng.choice(unit.n_vertices, 2, replace=False))
        fast_plan(
            air,
            GroupRequest(((a,), (b,)), int(rng.integers(0, 20)), operation_id=f"o{k}"),
            allocate=True,
        )
    far = tuple(range(100, unit.n_vertices))  # a way out to every vertex of a large part
    request = GroupRequest(((0,), far), 3, operation_id="x")
    assert len(far) > fast_module.TABLE_ROWS_MAX
    made = fast_module._hop_rows(unit).made  # (the traffic's destinations)
    searched = fast_plan(air, request)
    assert fast_module._hop_rows(unit).made == made  # no rows made for it
    monkeypatch.setattr(fast_module, "TABLE_ROWS_MAX", 10**6)
    tabled = fast_plan(air, request)
    assert fast_module._hop_rows(unit).made > made
    assert searched.trajectory.path() == tabled.trajectory.path()
    assert searched.visits == tabled.visits


@pytest.mark.nojit
@settings(max_examples=examples(40, 5), deadline=None)
@given(wide.instances())
def test_fast_gives_the_same_plan_without_the_hop_table(inst):
    from skylanes.planners import fast as fast_module

    request, semantics = inst.request, inst.semantics
    answers = []
    saved = fast_module.HOP_TABLE_MAX_VERTICES
    try:
        for limit in (saved, 0):  # 0: every graph is "big", the bounds come from searches
            fast_module.HOP_TABLE_MAX_VERTICES = limit
            _, air = inst.airspaces()
            answers.append(fast_plan(air, request, semantics=semantics))
    finally:
        fast_module.HOP_TABLE_MAX_VERTICES = saved
    with_table, without = answers
    assert with_table.approved == without.approved
    if with_table.approved:
        assert with_table.trajectory.path() == without.trajectory.path()
    else:
        assert with_table.reason == without.reason


@pytest.mark.nojit
@settings(max_examples=examples(80, 8), deadline=None)
@given(wide.instances())
def test_compiled_reconstruction_matches_the_reference(inst):
    """The compiled trajectory rebuild gives what the plain Python one gives."""
    from skylanes.planners import _fast_kernel as fk
    from skylanes.planners import fast as fast_module

    request, semantics = inst.request, inst.semantics
    _, air = inst.airspaces()
    seen = []
    search = fk.search

    def spy(*args):
        out = search(*args)
        seen.append((out[0], out[1], out[2].copy()))  # (the table is reused by the next)
        return out

    fast_module.fk.search = spy
    try:
        answer = fast_plan(air, request, semantics=semantics, allocate=False)
    finally:
        fast_module.fk.search = search
    if not answer.approved:
        return
    _, goal, table = seen[-1]
    s0 = request.dwell(0)[0]
    trajectory, visits = fast_module._reconstruct_reference(table, int(goal), s0)
    assert answer.trajectory.t0 == trajectory.t0
    assert answer.trajectory.vertices.tolist() == trajectory.vertices.tolist()
    assert answer.trajectory.ground_flags.tolist() == trajectory.ground_flags.tolist()
    assert answer.visits == visits


@pytest.mark.nojit
@settings(max_examples=examples(120, 12), deadline=None)
@given(wide.instances(), st.sampled_from([40, 60, 200]))
def test_plans_do_not_depend_on_the_bitmap_window(inst, offset):
    """A 64-step bitmap (growing to 256; the lists answer past it) gives the plans of one
    covering all.

    The instance is moved ``offset`` steps later, so its steps straddle the small window's
    end (40, 60) or lie past it (200). Both bitmaps are made first and kept through the
    allocations, a few releases and an advance to a step that is not a multiple of 64.
    """
    from skylanes.airspace import _bitmap

    unit, hover, semantics, request = inst.unit, inst.hover, inst.semantics, inst.request
    walks = [Trajectory(tr.t0 + offset, tr.vertices) for tr in inst.traffic]
    moved = GroupRequest(
        request.groups,
        request.earliest_departure + offset,
        tuple(
            Deadline(c.group, c.step + offset) if isinstance(c, Deadline) else c
            for c in request.constraints
        ),
        "x",
        H,
    )
    plans = []
    for steps, cap in ((_bitmap.MIN_STEPS, _bitmap.MAX_STEPS), (64, 256)):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(_bitmap, "MIN_STEPS", steps)
            mp.setattr(_bitmap, "MAX_STEPS", cap)
            air = CompiledAirspace(unit, hover=hover)
            air.bitmap()
            for i, tr in enumerate(walks):
                air.try_allocate(f"bg{i}", tr)
            for op in air.operations[::3]:
                air.release(op)
            air.advance(offset - 5)
            assert air.bitmap().end <= (offset + 256 if steps == 64 else BIG)
            answer = fast_plan(air, moved, semantics=semantics, allocate=False)
            plans.append(answer.trajectory.path() if answer.approved else answer.reason)
    assert plans[0] == plans[1]


@pytest.mark.parametrize("horizon", [2**62, 2**31])
def test_a_horizon_past_the_airspace_range_is_refused_with_a_typed_error(horizon):
    # found by an independent attack: numpy's "array is too big" escaped before
    unit = build_unit_graph(load_map("grid:1x3:10"), D)
    air = CompiledAirspace(unit, hover="reserved")
    with pytest.raises(InvalidRequestError, match="horizon must be"):
        fast_plan(air, GroupRequest(((0,), (2,)), 0, horizon=horizon), semantics="skylanes")
    with pytest.raises(InvalidRequestError, match="horizon must be"):
        fast_plan(air, GroupRequest(((0,), (2,)), 0), default_horizon=horizon)
