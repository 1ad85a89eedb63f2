"""The fast planner against the brute-force oracle and the paper's reference planner."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.airspace._blockstore import BIG
from skylanes.errors import InvalidRequestError
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import utm_compute_path, validate_path
from skylanes.planners.bruteforce import brute_force_plan
from skylanes.planners.fast import fast_plan
from skylanes.plans import RejectionReason
from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_plan, check_separation
from tests.airspace.test_airspace import random_walk
from tests.nojit import examples

D = 10.0
H = 24  # search horizon of every instance


@st.composite
def instances(draw, *, max_flight: bool | None = None):
    rows, cols = draw(st.integers(2, 3)), draw(st.integers(2, 3))
    spacing = draw(st.sampled_from([10, 15, 20]))
    unit = build_unit_graph(load_map(f"grid:{rows}x{cols}:{spacing}"), D)
    hover = draw(st.sampled_from(["free", "reserved"]))
    semantics = draw(st.sampled_from(["paper", "skylanes"]))
    seed = draw(st.integers(0, 2**32 - 1))
    n = unit.n_vertices
    k = draw(st.integers(2, 3))
    groups, prev = [], set()
    for _ in range(k):
        g = draw(
            st.lists(
                st.sampled_from([v for v in range(n) if v not in prev]),
                min_size=1,
                max_size=3,
                unique=True,
            )
        )
        groups.append(g)
        prev = set(g)
    constraints = []
    t_s = draw(st.integers(0, 4))
    use_mf = draw(st.booleans()) if max_flight is None else max_flight
    if use_mf:
        a = draw(st.integers(0, k - 2))
        constraints.append(MaxFlight(a, draw(st.integers(a + 1, k - 1)), draw(st.integers(1, 12))))
    if draw(st.booleans()):
        constraints.append(Deadline(draw(st.integers(1, k - 1)), t_s + draw(st.integers(2, 14))))
    if k == 3 and draw(st.booleans()):
        constraints.append(Dwell(1, draw(st.integers(1, 3)), ground=draw(st.booleans())))
    request = GroupRequest(tuple(map(tuple, groups)), t_s, tuple(constraints), "x", H)
    return unit, hover, semantics, seed, request


def twin_airspaces(unit, hover, seed):
    ref, fast = Airspace(unit, hover=hover), CompiledAirspace(unit, hover=hover)
    rng = np.random.default_rng(seed)
    for i in range(int(rng.integers(0, 14))):
        tr = random_walk(unit, rng, int(rng.integers(0, 8)), 6)
        assert (
            validate_path(ref, f"bg{i}", tr, allocate=True).approved
            == validate_path(fast, f"bg{i}", tr, allocate=True).approved
        )
    return ref, fast


def check_answer(answer, before, request, semantics):
    if answer.approved:
        assert before.first_conflict(answer.trajectory) is None
        assert check_plan(request, answer, semantics=semantics) == []


@pytest.mark.nojit
@settings(max_examples=examples(250, 20), deadline=None)
@given(instances(max_flight=False))
def test_fast_is_exact_without_max_flight(case):
    unit, hover, semantics, seed, request = case
    ref, fast = twin_airspaces(unit, hover, seed)
    before = ref.copy()
    answer = fast_plan(fast, request, semantics=semantics, allocate=True)
    brute = brute_force_plan(before, request, semantics=semantics, max_steps=H)
    check_answer(answer, before, request, semantics)
    assert (answer.arrival if answer.approved else None) == brute.arrival


@pytest.mark.nojit
@settings(max_examples=examples(250, 20), deadline=None)
@given(instances(max_flight=True))
def test_fast_is_exact_with_max_flight_by_default(case):
    """The greedy search, searched again with Pareto labels when a clock cut too early."""
    unit, hover, semantics, seed, request = case
    ref, fast = twin_airspaces(unit, hover, seed)
    before = ref.copy()
    answer = fast_plan(fast, request, semantics=semantics, allocate=True)
    brute = brute_force_plan(before, request, semantics=semantics, max_steps=H)
    check_answer(answer, before, request, semantics)
    assert (answer.arrival if answer.approved else None) == brute.arrival


@pytest.mark.nojit
@settings(max_examples=examples(150, 15), deadline=None)
@given(instances(max_flight=True))
def test_greedy_clocks_are_sound_and_beat_the_reference(case):
    """``clocks="greedy"``: one search, never worse than the paper's planner."""
    unit, hover, semantics, seed, request = case
    ref, fast = twin_airspaces(unit, hover, seed)
    before = ref.copy()
    answer = fast_plan(fast, request, semantics=semantics, clocks="greedy", allocate=True)
    brute = brute_force_plan(before, request, semantics=semantics, max_steps=H)
    check_answer(answer, before, request, semantics)
    if answer.approved:
        assert brute.arrival is not None
        assert brute.arrival <= answer.arrival
    if semantics == "paper" and hover == "free":
        paper = utm_compute_path(ref, request, allocate=True)
        if paper.approved:
            assert answer.approved
            assert answer.arrival <= paper.arrival


@pytest.mark.nojit
@settings(max_examples=examples(250, 20), deadline=None)
@given(instances(max_flight=True))
def test_fast_with_pareto_labels_is_exact_with_max_flight(case):
    """Pareto labels, every later claim and take-off where a clock starts: the oracle's answer."""
    unit, hover, semantics, seed, request = case
    ref, fast = twin_airspaces(unit, hover, seed)
    before = ref.copy()
    answer = fast_plan(fast, request, semantics=semantics, clocks="pareto", allocate=True)
    brute = brute_force_plan(before, request, semantics=semantics, max_steps=H)
    check_answer(answer, before, request, semantics)
    assert (answer.arrival if answer.approved else None) == brute.arrival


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
@settings(max_examples=examples(60, 10), deadline=None)
@given(instances())
def test_fast_admits_whatever_the_paper_admits_under_paper_semantics(case):
    unit, _, _, seed, request = case
    ref, fast = twin_airspaces(unit, "free", seed)
    paper = utm_compute_path(ref, request, allocate=True)
    answer = fast_plan(fast, request, semantics="paper", allocate=True)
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


@pytest.mark.nojit
@settings(max_examples=examples(40, 8), deadline=None)
@given(instances())
def test_fast_gives_the_same_plan_without_the_hop_table(case):
    from skylanes.planners import fast as fast_module

    unit, hover, semantics, seed, request = case
    answers = []
    saved = fast_module.HOP_TABLE_MAX_VERTICES
    try:
        for limit in (saved, 0):  # 0: every graph is "big", the bounds come from searches
            fast_module.HOP_TABLE_MAX_VERTICES = limit
            _, air = twin_airspaces(unit, hover, seed)
            answers.append(fast_plan(air, request, semantics=semantics, allocate=True))
    finally:
        fast_module.HOP_TABLE_MAX_VERTICES = saved
    with_table, without = answers
    assert with_table.approved == without.approved
    if with_table.approved:
        assert with_table.trajectory.path() == without.trajectory.path()
    else:
        assert with_table.reason == without.reason


@pytest.mark.nojit
@settings(max_examples=examples(80, 10), deadline=None)
@given(instances())
def test_compiled_reconstruction_matches_the_reference(case):
    """The compiled trajectory rebuild gives what the plain Python one gives."""
    from skylanes.planners import _fast_kernel as fk
    from skylanes.planners import fast as fast_module

    unit, hover, semantics, seed, request = case
    _, air = twin_airspaces(unit, hover, seed)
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
@settings(max_examples=examples(120, 10), deadline=None)
@given(instances(), st.sampled_from([40, 60, 200]))
def test_plans_do_not_depend_on_the_bitmap_window(case, offset):
    """A 64-step bitmap (growing to 256; the lists answer past it) gives the plans of one
    covering all.

    The instance is moved ``offset`` steps later, so its steps straddle the small window's
    end (40, 60) or lie past it (200). Both bitmaps are made first and kept through the
    allocations, a few releases and an advance to a step that is not a multiple of 64.
    """
    from skylanes.airspace import _bitmap

    unit, hover, semantics, seed, request = case
    rng = np.random.default_rng(seed)
    walks = [
        random_walk(unit, rng, offset + int(rng.integers(0, 8)), 6)
        for _ in range(int(rng.integers(0, 14)))
    ]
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
