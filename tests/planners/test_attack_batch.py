"""Attacks on the rerouting batch that plans on one copy kept in step.

The reference is the slow path written from the public API: each affected operation
replanned alone, in the batch's order, by :func:`replan` (which plans on a fresh copy of
the airspace). Separation and zones are checked by ``skylanes.verify``; what the airspace
holds by an occupancy book rebuilt from the trajectories through the conflict sets.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections import Counter

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from skylanes.airspace import CompiledAirspace
from skylanes.planners import fast as fast_module
from skylanes.planners import fast_plan
from skylanes.planners.bruteforce import brute_force_plan
from skylanes.planners.replan import InStep, _replan, replan
from skylanes.planners.reroute import affected_operations
from skylanes.plans import Plan
from skylanes.requests import GroupRequest
from skylanes.schedule import schedule_table
from skylanes.verify import check_kinematics, check_separation, zone_incursions
from tests.nojit import examples
from tests.planners.test_reroute import GRID, Fleet, _answer_key
from tests.zones.helpers import LOCAL, grid, square

replan_module = importlib.import_module("skylanes.planners.replan")

CONF = [
    GRID.conflict_idx[GRID.conflict_ptr[r] : GRID.conflict_ptr[r + 1]].tolist()
    for r in range(GRID.n_resources)
]


class InjectedFaultError(Exception):
    """An injected failure."""


def book(air: CompiledAirspace) -> Counter:
    """``(resource, step) -> count`` of the operations held, from their steps alone."""
    out: Counter = Counter()
    now = air.now
    for times, res in air._ops.values():
        for t, r in zip(times.tolist(), res.tolist(), strict=True):
            if t >= now:
                for c in CONF[r]:
                    out[c, t] += 1
    return out


def state(air: CompiledAirspace) -> tuple:
    """What the airspace holds, as plain values (trajectories, counts, zones)."""
    end = max([air.now + 2, *(tr.t_end + 2 for tr in air.trajectories().values())])
    counts = [
        [air.block_count(r, t) for r in range(GRID.n_resources)] for t in range(air.now, end)
    ]
    paths = {op: tr.path() for op, tr in air.trajectories().items()}
    return paths, counts, sorted(air._zones)


def traffic(pairs, semantics: str) -> Fleet:
    fleet = Fleet()
    for i, (a, b, t) in enumerate(pairs):
        if a != b:
            fleet.fly(f"op{i}", a, b, t, semantics=semantics)
    return fleet


PAIRS = st.lists(
    st.tuples(st.integers(0, 24), st.integers(0, 24), st.integers(0, 4)), min_size=10, max_size=24
)


def test_a_copy_that_fails_after_the_real_swap_does_not_lose_the_answer(monkeypatch):
    """One affected operation; the batch's copy fails to follow the swap just made.

    The airspace was changed (the new trajectory is held), so either the answer comes
    back or the airspace is as it was: never a new trajectory held that no answer (and no
    history) records.
    """
    fleet = traffic([(5, 9, 0)], "paper")  # along y = 10, west to east
    zone = square("z", 12, 2, 28, 18)
    real = CompiledAirspace.replace
    calls = {"n": 0}

    def replace(self, *args, **kw):
        if self.undo_swaps is False:  # the batch's copy only
            calls["n"] += 1
            if calls["n"] == 2:  # its second change: the swap that follows the answer
                msg = "injected"
                raise MemoryError(msg)
        return real(self, *args, **kw)

    monkeypatch.setattr(CompiledAirspace, "replace", replace)
    old = fleet.air.trajectories()["op0"].path()
    try:
        fleet.announce([zone], 0, 1)
    except MemoryError:
        after = fleet.air.trajectories()["op0"].path()
        # the history still says version 1 (the old trajectory): so must the airspace
        assert after == old, "the airspace holds a new trajectory that no answer records"
    else:  # answered: the history's last version is what the airspace holds
        last = fleet.flights["op0"].history.versions[-1]
        assert len(fleet.flights["op0"].history.versions) == 2
        assert last.trajectory.path() == fleet.air.trajectories()["op0"].path() != old


@settings(
    max_examples=examples(40, 3), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    pairs=PAIRS,
    boxes=st.lists(
        st.tuples(st.integers(0, 3), st.integers(0, 3), st.integers(1, 2), st.integers(1, 2)),
        min_size=1,
        max_size=3,
    ),
    at=st.integers(0, 4),
    lead=st.integers(1, 3),
    semantics=st.sampled_from(["paper", "skylanes"]),
    bfs=st.booleans(),
    sites=st.booleans(),
)
def test_a_batch_with_several_zones_answers_as_replans_alone(
    pairs, boxes, at, lead, semantics, bfs, sites
):
    """Several zones at one step (some over the landing sites), bounds by BFS or table.

    The same answers as :func:`replan` alone on a fresh copy, in the batch's order; the
    airspace after holds what the book of its trajectories says, and the flown schedule
    passes the independent separation and zone checks.
    """
    mp = pytest.MonkeyPatch()
    try:
        if bfs:  # every group searched breadth-first
            mp.setattr(fast_module, "TABLE_ROWS_MAX", 0)
        fleet = traffic(pairs, semantics)
        if sites:  # landing sites under the zones too
            land = tuple(sorted({0, 4, 12, 20, 24}))
            for op, f in list(fleet.flights.items()):
                fleet.flights[op] = dataclasses.replace(f, landing_sites=land)
        zones = [
            square(f"z{i}", 10 * x - 2, 10 * y - 2, 10 * (x + w) + 2, 10 * (y + h) + 2)
            for i, (x, y, w, h) in enumerate(boxes)
        ]
        alone, approved = fleet.air.copy(), dict(fleet.flights)
        assert isinstance(alone, CompiledAirspace)
        alone.advance(at)
        for z in zones:
            alone.add_zone(dataclasses.replace(z, start=at, announce=at))
        out = fleet.announce(zones, at, lead, semantics=semantics)
        first = affected_operations(alone, [z.id for z in zones], at + lead)
        assert set(out.order) == set(first)
        held = alone.trajectories()
        for op in out.order:
            f = approved[op]
            answer = replan(
                alone,
                f.request,
                held[op],
                at,
                lead=lead,
                landing_sites=f.landing_sites,
                semantics=semantics,
                **f.history.replan_args(),
            )
            assert _answer_key(answer) == _answer_key(out.answers[op]), op
        assert state(fleet.air) == state(alone)
        zone_steps = Counter()
        for z in fleet.air._zones:
            hold = fleet.air.zone(z)
            for t in range(at, at + 40):
                if hold.active(t):
                    for r in hold.resources.tolist():
                        zone_steps[r, t] += 1
        ops = book(fleet.air)
        for t in range(at, at + 40):
            for r in range(GRID.n_resources):
                # what the operations hold is what their steps say (zones aside)
                if zone_steps[r, t] == 0:
                    assert fleet.air.block_count(r, t) == ops[r, t], (r, t)
        table = schedule_table(GRID, fleet.flown())
        assert check_separation(table).violations == 0
        assert check_kinematics(table, unit=GRID, d=GRID.d).ok
        # entries after T + lead, but by drones inside a zone then: those are attacked
        # on their own below (a way out through two zones may enter one again)
        report = zone_incursions(table, fleet.zones, crs=LOCAL, lead=lead)
        others = [e for e in report.examples if e["operation"] not in out.inside]
        assert not others, others
        if not out.inside:
            assert report.zone_incursions == 0
    finally:
        mp.undo()


INSIDE_TWO = [
    (3, 2, 1), (16, 3, 3), (15, 9, 2), (21, 5, 4), (2, 21, 3), (18, 17, 4), (14, 7, 1),
    (3, 14, 1), (14, 12, 0), (11, 5, 3), (5, 23, 3), (4, 8, 1), (23, 6, 2), (22, 19, 4),
    (3, 20, 4), (13, 9, 4), (6, 9, 0), (15, 5, 0), (8, 12, 1), (5, 0, 0), (17, 10, 3),
    (16, 6, 0), (0, 4, 0), (7, 7, 3),
]  # fmt: skip


def _moves(air: CompiledAirspace, v: int) -> list[tuple[int, int]]:
    """``(next vertex, resource flown)`` of every step from ``v``: the hover, then edges."""
    unit = air.unit
    return [(v, unit.n_edges + v)] + [(int(unit.edge_dst[e]), int(e)) for e in unit.out_edges(v)]


def _earliest_way_out(air: CompiledAirspace, p: int, since: int, inside, steps: int):
    """Breadth-first over (vertex, zones still inside) from ``p`` at ``since``.

    A step may use a resource that no operation blocks and that only zones the drone is
    still inside block; the zones still inside are then those that block it. The way is
    out at a vertex whose hover point none of them blocks. Returns the earliest step a
    way out ends, or ``None`` within ``steps``.
    """
    frontier = {(p, frozenset(inside))}
    for t in range(since, since + steps):
        nxt = set()
        for v, still in frontier:
            for w, r in _moves(air, v):
                on = frozenset(air.zones_at(r, t))
                if air.block_count(r, t) != len(on) or not on <= still:
                    continue
                if not on & set(air.zones_at(air.unit.n_edges + w, t + 1)):
                    return t + 1
                nxt.add((w, on))
        frontier = nxt
    return None


def _check_way_out(air: CompiledAirspace, way, inside) -> None:
    """``way`` enters no zone it is not still inside, step by step, and ends out of them."""
    unit, still = air.unit, set(inside)
    verts = way.vertices.tolist()
    for i in range(way.n_steps):
        u, v = verts[i], verts[i + 1]
        r = unit.n_edges + u if u == v else unit.find_edge(u, v)
        on = set(air.zones_at(r, way.t0 + i))
        assert not way.ground_flags[i]
        assert on <= still, (way.t0 + i, on, still)
        still = on
    assert not still & set(air.zones_at(unit.n_edges + verts[-1], way.t_end))


def test_a_way_out_of_two_zones_does_not_enter_one_again(monkeypatch):
    """Three zones at step 1 over most of the grid; op18 is inside two of them at 3.

    Its fastest way out of both leaves z1 for z2 and comes back into z1; no way out of
    both enters neither again (a search over every way tells), so it lands.
    """
    seen = {}
    real = replan_module._escape

    def escape(scratch, split, inside, clocks):
        if split.request.operation_id == "op18":
            seen["op18"] = (scratch.copy(), split.p, split.since, list(inside))
        return real(scratch, split, inside, clocks)

    monkeypatch.setattr(replan_module, "_escape", escape)
    fleet = traffic(INSIDE_TWO, "skylanes")
    land = (0, 4, 12, 20, 24)
    for op, f in list(fleet.flights.items()):
        fleet.flights[op] = dataclasses.replace(f, landing_sites=land)
    boxes = [(3, 0, 1, 2), (0, 1, 2, 2), (0, 0, 2, 1)]
    zones = [
        square(f"z{i}", 10 * x - 2, 10 * y - 2, 10 * (x + w) + 2, 10 * (y + h) + 2)
        for i, (x, y, w, h) in enumerate(boxes)
    ]
    out = fleet.announce(zones, 1, 2, semantics="skylanes")
    assert "op18" in out.inside
    air, p, since, inside = seen["op18"]
    assert (p, since, inside) == (7, 3, ["z1", "z2"])
    assert _earliest_way_out(air, p, since, inside, 40) is None
    assert out.answers["op18"].outcome == "landed"
    table = schedule_table(GRID, fleet.flown())
    assert check_separation(table).violations == 0
    report = zone_incursions(table, fleet.zones, crs=LOCAL, lead=2)
    assert report.zone_incursions == 0, report.examples


BIG = grid("grid:7x7:10")


@settings(max_examples=examples(15, 4), deadline=None)
@given(
    groups=st.lists(
        st.lists(st.integers(0, 48), min_size=1, max_size=30, unique=True),
        min_size=2,
        max_size=4,
    ),
    t0=st.integers(0, 3),
    traffic_seed=st.integers(0, 2**16),
    box=st.tuples(st.integers(0, 5), st.integers(0, 5), st.integers(1, 3), st.integers(1, 3)),
    semantics=st.sampled_from(["paper", "skylanes"]),
)
def test_bounds_by_bfs_plan_as_bounds_by_table(groups, t0, traffic_seed, box, semantics):
    """A request planned with every group's bounds by BFS equals the one by table rows.

    (Big groups cross the limit for real; the limit forced to 0 and to a million covers
    both ways for small ones.) Planned with and without zone bounds, over traffic and a
    zone.
    """
    air = CompiledAirspace(BIG)
    rng = np.random.default_rng(traffic_seed)
    for k in range(12):
        a, b = (int(v) for v in rng.integers(0, 49, size=2))
        if a != b:
            fast_plan(
                air,
                GroupRequest(((a,), (b,)), int(rng.integers(0, 4)), operation_id=f"t{k}"),
                allocate=True,
            )
    x, y, w, h = box
    air.add_zone(square("z", 10 * x + 2, 10 * y + 2, 10 * (x + w) - 2, 10 * (y + h) - 2))
    req = GroupRequest(tuple(tuple(g) for g in groups), t0, operation_id="q")
    answers = []
    for limit in (0, 10**6):
        mp = pytest.MonkeyPatch()
        try:
            mp.setattr(fast_module, "TABLE_ROWS_MAX", limit)
            for zb in (False, True):
                got = fast_plan(air, req, semantics=semantics, explain=False, zone_bounds=zb)
                answers.append(
                    (got.trajectory.path(), got.visits) if isinstance(got, Plan) else None
                )
        finally:
            mp.undo()
    assert answers[0] == answers[2]
    assert answers[1] == answers[3]
    assert (answers[0] is None) == (answers[1] is None)


def _ops_state(air: CompiledAirspace) -> tuple:
    """Every operation's steps held, and its trajectory, as plain values."""
    ops = {op: (t.tolist(), r.tolist()) for op, (t, r) in air._ops.items()}
    return ops, {op: tr.path() for op, tr in air.trajectories().items()}


@settings(
    max_examples=examples(30, 3), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    pairs=PAIRS,
    box=st.tuples(st.integers(0, 3), st.integers(0, 3), st.integers(1, 2), st.integers(1, 2)),
    at=st.integers(0, 3),
    lead=st.integers(1, 3),
    faults=st.lists(
        st.one_of(
            # the copy's first write: the old steps released there, before the real swap
            # (a later one may follow the real swap: see the test of that above)
            st.tuples(
                st.just("copy"), st.just(1), st.sampled_from([MemoryError, InjectedFaultError])
            ),
            st.tuples(
                st.just("airspace"),
                st.integers(1, 3),
                st.sampled_from([MemoryError, InjectedFaultError]),
            ),
        ),
        max_size=4,
    ),
    semantics=st.sampled_from(["paper", "skylanes"]),
)
def test_the_copy_stays_in_step_after_every_answer_and_failure(
    pairs, box, at, lead, faults, semantics
):
    """Drive the batch's replans one by one with faults injected before the real swap.

    A fault in the copy's first change (the release of the old steps there), or in the
    airspace's block writes (the real swap, rolled back from its journal): the replan
    raises, the airspace holds exactly what it held, and the copy is dropped. After every
    answer, the copy holds exactly what the airspace holds.
    """
    fleet = traffic(pairs, semantics)
    x, y, w, h = box
    zone = square("z", 10 * x - 2, 10 * y - 2, 10 * (x + w) + 2, 10 * (y + h) + 2)
    air = fleet.air
    air.advance(at)
    air.add_zone(dataclasses.replace(zone, start=at, announce=at))
    first = affected_operations(air, ["z"], at + lead)
    order = sorted(first, key=lambda op: (first[op], op))
    in_step = InStep()
    pending = list(faults)
    for op in order:
        f = fleet.flights[op]
        tr = air.trajectories()[op]
        while True:
            before = (_ops_state(air), state(air))
            mp = pytest.MonkeyPatch()
            fault = pending.pop(0) if pending else None
            try:
                if fault is not None:
                    where, k, exc = fault
                    _fail_nth(mp, where, k, exc)
                try:
                    answer = _replan(
                        air,
                        f.request,
                        tr,
                        at,
                        lead=lead,
                        landing_sites=f.landing_sites,
                        semantics=semantics,
                        in_step=in_step,
                        **f.history.replan_args(),
                    )
                except (MemoryError, InjectedFaultError):
                    assert (_ops_state(air), state(air)) == before, (fault, op)
                    assert in_step.air is None or fault[0] == "airspace"
                    if in_step.air is not None:
                        assert _ops_state(in_step.air) == _ops_state(air)
                        assert state(in_step.air) == state(air)
                    continue  # the same replan again, without that fault
            finally:
                mp.undo()
            break
        fleet.flights[op] = dataclasses.replace(f, history=f.history.record(answer))
        if answer.outcome == "cancelled":
            assert op not in air.trajectories()
        elif answer.outcome != "unchanged":
            assert air.trajectories()[op].path() == answer.trajectory.path()
        if in_step.air is not None:
            assert _ops_state(in_step.air) == _ops_state(air)
            assert state(in_step.air) == state(air)
        assert {(r, t): k for (r, t), k in book(air).items()} == {
            (r, t): k for (r, t), k in book(in_step.air or air).items()
        }
    table = schedule_table(GRID, fleet.flown())
    assert check_separation(table).violations == 0


def _fail_nth(mp: pytest.MonkeyPatch, where: str, k: int, exc: type[BaseException]) -> None:
    """The ``k``-th block write of the batch's copy (or of a swap of the airspace) raises.

    On the airspace only the writes of :meth:`replace` count: a release is not rolled
    back (see the xfail below).
    """
    real = CompiledAirspace._add_blocks
    real_replace = CompiledAirspace.replace
    calls = {"n": 0, "swap": 0}

    def replace(self, *args, **kw):
        calls["swap"] += 1
        try:
            return real_replace(self, *args, **kw)
        finally:
            calls["swap"] -= 1

    def add_blocks(self, times, res, delta):
        is_copy = self.undo_swaps is False
        counted = is_copy or calls["swap"] > 0
        if (where == "copy") == is_copy and counted and times.shape[0]:
            calls["n"] += 1
            if calls["n"] == k:
                msg = "injected"
                raise exc(msg)
        return real(self, times, res, delta)

    mp.setattr(CompiledAirspace, "_add_blocks", add_blocks)
    mp.setattr(CompiledAirspace, "replace", replace)


@pytest.mark.parametrize("when", ["before", "after"])
def test_a_release_that_raises_part_way_changes_nothing(monkeypatch, when):
    """A release whose write raises (before it, or after the counts are written) leaves
    the airspace as it was: the operation holds what it held."""
    fleet = traffic([(5, 9, 0), (0, 24, 0)], "paper")
    air = fleet.air
    before = (_ops_state(air), state(air))
    real = CompiledAirspace._add_blocks

    def add_blocks(self, times, res, delta):
        if delta < 0:
            if when == "after":
                real(self, times, res, delta)
            msg = "injected"
            raise MemoryError(msg)
        return real(self, times, res, delta)

    monkeypatch.setattr(CompiledAirspace, "_add_blocks", add_blocks)
    with pytest.raises(MemoryError):
        air.release("op0")
    monkeypatch.undo()
    assert (_ops_state(air), state(air)) == before
    air.release("op0")  # (and it can be released after)
    assert "op0" not in air.trajectories()


TINY = grid("grid:3x3:20")


@settings(max_examples=examples(40, 4), deadline=None)
@given(
    groups=st.lists(
        st.lists(st.integers(0, 8), min_size=1, max_size=4, unique=True),
        min_size=2,
        max_size=3,
    ),
    traffic_seed=st.integers(0, 2**16),
    box=st.one_of(st.none(), st.tuples(st.integers(0, 2), st.integers(0, 2), st.integers(1, 2))),
    semantics=st.sampled_from(["paper", "skylanes"]),
)
def test_bounds_by_bfs_never_exclude_a_plan_brute_force_finds(
    groups, traffic_seed, box, semantics
):
    """Every group's bounds by BFS (the limit forced to 0): planned iff brute force plans.

    On a 3x3 grid with traffic and maybe a zone; the arrival is brute force's. Requests
    that a drone meets without flying (one vertex in every group) are left to the test
    below.
    """
    assume(not set(groups[0]).intersection(*map(set, groups[1:])))
    air = CompiledAirspace(TINY)
    rng = np.random.default_rng(traffic_seed)
    for k in range(5):
        a, b = (int(v) for v in rng.integers(0, 9, size=2))
        if a != b:
            req = GroupRequest(((a,), (b,)), int(rng.integers(0, 3)), operation_id=f"t{k}")
            fast_plan(air, req, allocate=True)
    if box is not None:
        x, y, w = box
        air.add_zone(square("z", 20 * x - 2, 20 * y - 2, 20 * (x + w) - 18, 20 * (y + w) - 18))
    req = GroupRequest(tuple(tuple(g) for g in groups), 0, operation_id="q", horizon=40)
    oracle = brute_force_plan(air, req, semantics=semantics, max_steps=40)
    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(fast_module, "TABLE_ROWS_MAX", 0)
        for zb in (False, True):
            got = fast_plan(air, req, semantics=semantics, explain=False, zone_bounds=zb)
            assert isinstance(got, Plan) == (oracle.arrival is not None), (zb, oracle)
            if isinstance(got, Plan):
                assert got.trajectory.t_end == oracle.arrival
    finally:
        mp.undo()


@pytest.mark.xfail(
    strict=True,
    reason=(
        "a request met without flying (every group holds the take-off vertex), inside a "
        "zone from its departure: brute force answers the trajectory of one vertex, "
        "which holds no step; fast_plan refuses it, the group being inside the zone"
    ),
)
def test_a_request_met_without_flying_inside_a_zone_plans_as_brute_force():
    air = CompiledAirspace(TINY)
    air.add_zone(square("z", -2, -2, 2, 2))  # vertex 0 from step 0 on
    req = GroupRequest(((0,), (0,)), 0, operation_id="q", horizon=40)
    oracle = brute_force_plan(air, req, semantics="paper", max_steps=40)
    got = fast_plan(air, req, semantics="paper", explain=False)
    assert isinstance(got, Plan) == (oracle.arrival is not None)


def test_a_group_over_the_limit_plans_as_by_table_rows():
    """A group of more than 256 vertices for real (17x17 grid), by BFS and by table."""
    unit = grid("grid:17x17:10")
    air = CompiledAirspace(unit)
    rng = np.random.default_rng(7)
    for k in range(40):
        a, b = (int(v) for v in rng.integers(0, unit.n_vertices, size=2))
        if a != b:
            req = GroupRequest(((a,), (b,)), int(rng.integers(0, 6)), operation_id=f"t{k}")
            fast_plan(air, req, allocate=True)
    air.add_zone(square("z", 48, 48, 112, 112))
    big = tuple(range(unit.n_vertices - 280, unit.n_vertices))
    assert len(big) > fast_module.TABLE_ROWS_MAX
    for first, last in ((0, 16), (16, 272), (272, 0)):
        req = GroupRequest(((first,), big, (last,)), 0, operation_id="q")
        answers = []
        for limit in (fast_module.TABLE_ROWS_MAX, 10**6):
            mp = pytest.MonkeyPatch()
            try:
                mp.setattr(fast_module, "TABLE_ROWS_MAX", limit)
                got = fast_plan(air, req, explain=False, zone_bounds=True)
            finally:
                mp.undo()
            answers.append((got.trajectory.path(), got.visits) if isinstance(got, Plan) else None)
        assert answers[0] is not None
        assert answers[0] == answers[1]


def _old_escape(scratch, split, inside, clocks):
    """The way out before it was kept from entering a zone again (all zones at once)."""
    n_e = scratch.unit.n_edges
    blocked = np.unique(np.concatenate([scratch.zone(z).resources for z in inside]))
    hovers = blocked[blocked >= n_e] - n_e
    exits = np.setdiff1d(np.arange(scratch.unit.n_vertices, dtype=np.int64), hovers)
    if exits.shape[0] == 0:
        return "the zones cover every vertex"
    answer = fast_plan(
        scratch,
        replan_module._diversion(split, tuple(exits.tolist())),
        semantics="paper",
        clocks=clocks,
        explain=False,
        zone_bounds=True,
        disregard=tuple(inside),
    )
    if isinstance(answer, Plan):
        op = split.request.operation_id + replan_module._ESCAPE
        scratch.allocate(op, answer.trajectory, through=tuple(inside))
        return answer.trajectory
    return f"no way out of zone {inside[0]!r}: {answer.message}"


BOX = st.tuples(st.integers(0, 3), st.integers(0, 3), st.integers(1, 3), st.integers(1, 3))


@settings(
    max_examples=examples(100, 3), deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    pairs=PAIRS,
    boxes=st.lists(BOX, min_size=2, max_size=3),
    semantics=st.sampled_from(["paper", "skylanes"]),
    at=st.integers(0, 3),
)
@example(
    pairs=[
        (21, 22, 0),
        (15, 8, 4),
        (16, 18, 3),
        (20, 5, 4),
        (9, 6, 1),
        (24, 3, 1),
        (21, 12, 0),
        (4, 23, 4),
        (18, 8, 0),
        (17, 21, 1),
        (2, 8, 1),
        (9, 10, 1),
        (24, 0, 3),
        (19, 10, 4),
        (24, 5, 0),
        (4, 2, 1),
        (5, 2, 2),
        (16, 20, 1),
        (6, 14, 2),
        (22, 12, 4),
        (2, 23, 2),
        (23, 2, 2),
    ],
    boxes=[(1, 0, 1, 1), (0, 1, 2, 2), (2, 1, 2, 1)],
    semantics="paper",
    at=0,
)
@example(
    pairs=[
        (21, 19, 4), (6, 20, 1), (1, 23, 2), (9, 9, 1), (18, 18, 1), (3, 8, 2), (20, 8, 2),
        (13, 3, 3), (10, 16, 3), (10, 9, 4), (18, 20, 3), (23, 21, 2), (23, 18, 3), (10, 9, 1),
        (1, 16, 4), (23, 10, 4), (17, 7, 3), (5, 22, 3), (16, 17, 4), (21, 11, 0), (22, 21, 2),
        (10, 5, 1),
    ],
    boxes=[(1, 0, 3, 3), (2, 1, 1, 3), (0, 2, 3, 3)],
    semantics="paper",
    at=0,
)  # fmt: skip
def test_overlapping_zones_are_left_without_entering_one_again(pairs, boxes, semantics, at):
    """Zones overlapping at one step, drones inside several: 0 entries, 0 violations.

    A drone inside a single zone gets the way out it got when every zone it was inside
    was left at once.
    """
    zones = [
        square(f"z{i}", 10 * x - 2, 10 * y - 2, 10 * (x + w) + 2, 10 * (y + h) + 2)
        for i, (x, y, w, h) in enumerate(boxes)
    ]
    new_escape = replan_module._escape

    def escape(scratch, split, inside, clocks):
        twin = scratch.copy() if len(inside) == 1 else None
        got = new_escape(scratch, split, inside, clocks)
        if not isinstance(got, str):
            _check_way_out(scratch, got, inside)
        if twin is not None:  # the same airspace and drone: the way out of before
            old = _old_escape(twin, split, inside, clocks)
            assert (old if isinstance(old, str) else old.path()) == (
                got if isinstance(got, str) else got.path()
            )
        return got

    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(replan_module, "_escape", escape)
        fleet = traffic(pairs, semantics)
        fleet.announce(zones, at, 2, semantics=semantics)
    finally:
        mp.undo()
    fleet.check(2)
