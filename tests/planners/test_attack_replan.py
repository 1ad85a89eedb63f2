"""Hostile but valid inputs for in-flight replanning, against a brute-force oracle.

The oracle is written from docs/model.md alone and shares no code with
:mod:`skylanes.airspace`: the conflict sets come from the unit graph's coordinates
(PRUNE-RULE and its three exceptions), the resources of a trajectory from its moves, and
the block count of a resource at a step is the number of resources in use then whose
conflict set holds it, plus the zones whose own resources hold it then.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np
import pytest

from skylanes.airspace import Airspace, CompiledAirspace, _blockstore
from skylanes.airspace._bitmap import Bitmap
from skylanes.errors import AirspaceFullError, AllocationError, InvalidRequestError
from skylanes.planners import fast_plan
from skylanes.planners.replan import replan
from skylanes.plans import Plan
from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_separation
from skylanes.zones import Blocked
from tests.zones.helpers import grid, two_layers

EPS = 1e-6
GRID = grid("grid:4x4:10")
LAYERS = two_layers()


# -- the oracle ---------------------------------------------------------------------------
def _seg_dist(p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray) -> float:
    """Least 3D distance between segments [p1, q1] and [p2, q2] (points allowed)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = float(d1 @ d1), float(d2 @ d2), float(d2 @ r)
    if a <= 1e-18 and e <= 1e-18:
        return float(np.linalg.norm(r))
    if a <= 1e-18:
        s, t = 0.0, min(max(f / e, 0.0), 1.0)
    else:
        c = float(d1 @ r)
        if e <= 1e-18:
            s, t = min(max(-c / a, 0.0), 1.0), 0.0
        else:
            b = float(d1 @ d2)
            den = a * e - b * b
            s = min(max((b * f - c * e) / den, 0.0), 1.0) if den > 1e-18 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = min(max(-c / a, 0.0), 1.0), 0.0
            elif t > 1.0:
                s, t = min(max((b - c) / a, 0.0), 1.0), 1.0
    return float(np.linalg.norm((p1 + d1 * s) - (p2 + d2 * t)))


def _follow_ok(a: np.ndarray, u: np.ndarray, v: np.ndarray, d: float) -> bool:
    """Two drones flying (a, u) and (u, v) in the same step stay at least d - eps apart."""
    # gap(s) = (u - a) + s ((v - u) - (u - a)): linear in s, its norm is convex
    g0, g1 = u - a, (v - u) - (u - a)
    den = float(g1 @ g1)
    s = 0.0 if den == 0 else min(max(-float(g0 @ g1) / den, 0.0), 1.0)
    return float(np.linalg.norm(g0 + s * g1)) >= d - EPS


class Oracle:
    """The model's resources and conflicts of one unit graph, by brute force."""

    def __init__(self, unit: Any) -> None:
        self.unit = unit
        xyz = np.asarray(unit.xyz, dtype=float)
        src, dst = np.asarray(unit.edge_src), np.asarray(unit.edge_dst)
        n_e, n_v, d = len(src), len(xyz), float(unit.d)
        self.n_edges, self.n = n_e, n_e + n_v
        self.edge = {(int(u), int(v)): e for e, (u, v) in enumerate(zip(src, dst, strict=True))}
        ends = [(int(src[e]), int(dst[e])) for e in range(n_e)] + [(v, v) for v in range(n_v)]
        length = [float(np.linalg.norm(xyz[b] - xyz[a])) for a, b in ends]
        conf: list[set[int]] = [set() for _ in range(self.n)]
        for i in range(self.n):
            a1, b1 = ends[i]
            for j in range(i, self.n):
                a2, b2 = ends[j]
                if _seg_dist(xyz[a1], xyz[b1], xyz[a2], xyz[b2]) >= d - EPS:
                    continue
                if i < n_e and j < n_e and i != j:
                    if a1 == b2 and b1 == a2:  # an edge and its reverse
                        continue
                    full = abs(length[i] - d) <= EPS and abs(length[j] - d) <= EPS
                    if full and b1 == a2 and _follow_ok(xyz[a1], xyz[b1], xyz[b2], d):
                        continue
                    if full and b2 == a1 and _follow_ok(xyz[a2], xyz[b2], xyz[b1], d):
                        continue
                conf[i].add(j)
                conf[j].add(i)
        self.conf = conf

    def uses(self, tr: Trajectory) -> list[tuple[int, int]]:
        """``(step, resource)`` of every airborne step (hover points reserved)."""
        verts, ground = tr.vertices.tolist(), tr.ground_flags.tolist()
        out = []
        for i in range(len(verts) - 1):
            if ground[i]:
                continue
            u, v = verts[i], verts[i + 1]
            out.append((tr.t0 + i, self.n_edges + u if u == v else self.edge[(u, v)]))
        return out

    def counts(
        self,
        held: dict[str, Trajectory],
        zones: list[tuple[set[int], int, int]],
        first: int,
        last: int,
    ) -> np.ndarray:
        """Block counts ``[t - first, r]`` over ``[first, last)``."""
        out = np.zeros((last - first, self.n), dtype=np.int64)
        for tr in held.values():
            for t, r in self.uses(tr):
                if first <= t < last:
                    out[t - first, sorted(self.conf[r])] += 1
        for res, start, end in zones:
            for t in range(max(first, start), min(last, end)):
                out[t - first, sorted(res)] += 1
        return out

    def separation_faults(self, held: dict[str, Trajectory]) -> list[tuple[int, str, str]]:
        """Steps at which two operations use conflicting resources."""
        at: dict[int, list[tuple[str, int]]] = defaultdict(list)
        for op, tr in held.items():
            for t, r in self.uses(tr):
                at[t].append((op, r))
        out = []
        for t, uses in at.items():
            for i, (a, ra) in enumerate(uses):
                out += [(t, a, b) for b, rb in uses[i + 1 :] if b != a and rb in self.conf[ra]]
        return out


ORACLE = {id(GRID): Oracle(GRID), id(LAYERS): Oracle(LAYERS)}


def air_counts(air: Airspace, n: int, first: int, last: int) -> np.ndarray:
    return np.array([[air.block_count(r, t) for r in range(n)] for t in range(first, last)])


def state(air: Airspace, n: int, last: int = 80) -> tuple[Any, ...]:
    """Everything a failed change must leave as it was."""
    trs = air.trajectories()
    return (
        air_counts(air, n, air.now, last).tobytes(),
        sorted(air.operations),
        {op: (tr.t0, tr.vertices.tolist(), tr.ground_flags.tolist()) for op, tr in trs.items()},
        {op: sorted(air.holdings(op)) for op in trs},
        {t: air.in_use(t) for t in range(air.now, last)},
    )


def test_the_oracle_conflicts_are_the_graphs() -> None:
    """The oracle's own conflict sets are the unit graph's (a check of both)."""
    for unit in (GRID, LAYERS):
        oracle = ORACLE[id(unit)]
        for r in range(unit.n_resources):
            assert set(unit.conflicts(r).tolist()) == oracle.conf[r], r


# -- random traffic -------------------------------------------------------------------------
def _pieces(unit: Any) -> list[np.ndarray]:
    seen: dict[tuple[int, int], list[int]] = {}
    for e, (u, v) in enumerate(zip(unit.edge_src.tolist(), unit.edge_dst.tolist(), strict=True)):
        seen.setdefault((min(u, v), max(u, v)), []).append(e)
    return [np.array(sorted(es)) for es in seen.values()]


def random_request(
    rng: np.random.Generator, unit: Any, k: int, *, start_dwell: bool = True
) -> GroupRequest:
    n = unit.n_vertices
    n_groups = int(rng.integers(2, 4))
    groups = tuple(
        tuple(sorted({int(v) for v in rng.choice(n, size=int(rng.integers(1, 3)), replace=False)}))
        for _ in range(n_groups)
    )
    t_s = int(rng.integers(0, 8))
    cons: list[Any] = []
    if n_groups > 2 and rng.random() < 0.5:
        cons.append(Dwell(1, int(rng.integers(1, 4)), ground=bool(rng.random() < 0.5)))
    if start_dwell and rng.random() < 0.3:  # a dwell at the start (on the ground: charging)
        cons.append(Dwell(0, int(rng.integers(1, 5)), ground=True))
    if rng.random() < 0.4:
        cons.append(MaxFlight(0, n_groups - 1, int(rng.integers(8, 30))))
    if rng.random() < 0.3:
        cons.append(Deadline(n_groups - 1, t_s + int(rng.integers(8, 30))))
    return GroupRequest(groups, t_s, tuple(cons), operation_id=f"op{k}")


def random_zone(rng: np.random.Generator, unit: Any, name: str, announce: int) -> Blocked:
    pieces = _pieces(unit)
    pick = rng.choice(len(pieces), size=int(rng.integers(1, 5)), replace=False)
    edges = np.unique(np.concatenate([pieces[i] for i in pick]))
    hovers = np.unique(rng.choice(unit.n_vertices, size=int(rng.integers(0, 3))))
    return Blocked(name, edges, hovers.astype(np.int64), unit.n_edges)


class World:
    """A compiled airspace, its plain twin and what the oracle needs to know."""

    def __init__(self, unit: Any, semantics: str = "paper") -> None:
        self.unit, self.oracle = unit, ORACLE[id(unit)]
        self.air, self.twin = CompiledAirspace(unit), Airspace(unit)
        self.requests: dict[str, GroupRequest] = {}
        self.visits: dict[str, Any] = {}
        self.zones: list[tuple[set[int], int, int]] = []
        self.semantics = semantics

    def traffic(self, rng: np.random.Generator, n: int, *, start_dwell: bool = True) -> None:
        for k in range(n):
            req = random_request(rng, self.unit, k, start_dwell=start_dwell)
            plan = fast_plan(self.air, req, semantics=self.semantics, allocate=True)
            if isinstance(plan, Plan):
                self.twin.allocate(req.operation_id, plan.trajectory)
                self.requests[req.operation_id] = req
                self.visits[req.operation_id] = plan.visits
                self.check_request(req.operation_id, plan.trajectory, plan.visits)  # (the check)

    def zone(self, blocked: Blocked, start: int, end: int) -> None:
        self.air.add_zone(blocked, start=start, end=end)
        self.twin.add_zone(blocked, start=start, end=end)
        self.zones.append((set(blocked.resources.tolist()), start, end))

    def check(self, last: int = 90) -> int:
        """Both twins' counts are the oracle's; no two operations conflict."""
        held = self.air.trajectories()
        expect = self.oracle.counts(held, self.zones, self.air.now, last)
        got = air_counts(self.air, self.oracle.n, self.air.now, last)
        assert np.array_equal(got, expect), np.argwhere(got != expect)[:5]
        assert np.array_equal(air_counts(self.twin, self.oracle.n, self.air.now, last), expect)
        assert self.oracle.separation_faults(held) == []
        if held and self.unit is GRID:
            assert check_separation(schedule_table(self.unit, held)).violations == 0
        return 3

    def clock(self, visit: Any) -> int:
        return int(visit.departure if self.semantics == "skylanes" else visit.arrival)

    def check_request(self, op: str, tr: Trajectory, visits: Any) -> None:
        """The model's request invariant (section 6), from the visits and the trajectory."""
        req = self.requests[op]
        assert [v.group for v in visits] == list(range(len(req.groups)))
        verts, t0 = tr.vertices.tolist(), tr.t0
        for v, prev in zip(visits, (None, *visits[:-1]), strict=True):
            assert v.vertex in req.groups[v.group]
            assert verts[v.arrival - t0] == v.vertex
            assert v.departure - v.arrival == req.dwell(v.group)[0]
            assert set(verts[v.arrival - t0 : v.departure - t0 + 1]) == {v.vertex}
            if prev is not None:
                assert v.arrival >= prev.departure
        assert visits[-1].arrival == tr.t_end
        assert tr.t0 >= req.earliest_departure
        for c in req.constraints:
            if isinstance(c, Deadline):
                assert visits[c.group].arrival <= c.step, (op, c, visits)
            elif isinstance(c, MaxFlight):
                start = self.clock(visits[c.start])
                assert visits[c.end].arrival - start <= c.steps, (op, c, visits)

    def zone_entries(self, tr: Trajectory, since: int) -> list[tuple[int, int]]:
        """Zone steps from ``since`` on, but the way out of a drone inside one then."""
        out = [
            (t, r)
            for t, r in self.oracle.uses(tr)
            if t >= since and any(r in res and s <= t < e for res, s, e in self.zones)
        ]
        if not tr.t0 <= since <= tr.t_end:
            return out
        here = self.unit.n_edges + int(tr.vertices[since - tr.t0])
        if any(here in res and s <= since < e for res, s, e in self.zones):
            while out and out[0][0] == since:  # inside at since: its way out
                out.pop(0)
                since += 1
        return out

    def replan(self, op: str, now: int, lead: int, **kw: Any) -> Any:
        held = self.air.trajectories()[op]
        visits = self.visits[op]
        before = state(self.air, self.oracle.n)
        try:
            answer = replan(
                self.air,
                self.requests[op],
                held,
                now,
                lead=lead,
                visits=visits,
                semantics=self.semantics,
                **kw,
            )
        except (InvalidRequestError, AllocationError):
            assert state(self.air, self.oracle.n) == before
            raise
        if answer.outcome == "cancelled":  # not taken off: it holds nothing any more
            assert op not in self.air.trajectories()
            assert held.t0 >= answer.since or not (~held.ground_flags).any()
            self.twin.release(op)
            return answer
        new = self.air.trajectories()[op]
        assert new is answer.trajectory
        since = answer.since
        assert since >= min(now + lead, max(held.t0, now + lead))
        # the steps before since are the drone's, unchanged
        if held.t0 < since:
            n = min(since, held.t_end) - held.t0
            assert new.t0 == held.t0
            assert new.vertices[: n + 1].tolist() == held.vertices[: n + 1].tolist()
            assert new.ground_flags[:n].tolist() == held.ground_flags[:n].tolist()
        if answer.outcome == "rerouted":
            self.check_request(op, new, answer.visits)
        if answer.outcome == "diverted":  # a started battery lasts until the landing
            req, seen = self.requests[op], self.visits[op]
            j = len(answer.visits) - 1
            assert int(new.vertices[-1]) == answer.landing
            for c in req.max_flights():
                if c.start <= j < c.end:
                    assert new.t_end - self.clock(seen[c.start]) <= c.steps, (op, answer)
        if answer.changed:
            assert self.zone_entries(new, since) == [], (op, answer)
            self.twin.replace(
                op, new, since=since, rejoin=answer.rejoined, through=answer.left_zones
            )
            self.visits[op] = answer.visits
        return answer


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("order", ["random", "id", "earliest"])
def test_random_traffic_and_zones_replanned_in_every_order(seed: int, order: str) -> None:
    rng = np.random.default_rng(1000 * seed + len(order))
    world = World(GRID, "paper" if seed % 2 else "skylanes")
    world.traffic(rng, 8)
    checks = world.check()
    for z in range(2):
        announce = int(rng.integers(0, 10))
        start = announce + int(rng.integers(0, 4))
        blocked = random_zone(rng, GRID, f"z{z}", announce)
        world.zone(blocked, start, start + int(rng.integers(5, 40)))
        ops = world.air.operations_in_zone(f"z{z}")
        if order == "random":
            ops = [ops[i] for i in rng.permutation(len(ops))]
        elif order == "earliest":
            ops = sorted(ops, key=lambda o: (world.air.trajectories()[o].t0, o))
        lead = int(rng.choice([1, 2, 3, 10]))
        for op in ops:
            if op not in world.air.trajectories():
                continue
            world.replan(op, announce, lead)
            checks += world.check()
            # the same operation again, at once: nothing left to move, or moved again
            if op in world.air.trajectories() and len(world.visits[op]) == len(
                world.requests[op].groups
            ):
                again = world.replan(op, announce, lead)
                assert again.outcome == "unchanged" or again.since > announce + lead - 1
                checks += world.check()
    assert checks > 0


# -- fault injection: the swap fails part-way ---------------------------------------------
WEST_EAST = GroupRequest(((4,), (7,)), 0, operation_id="a")  # along the row y = 10


def _crossed() -> tuple[World, Trajectory, Trajectory, int]:
    """An operation, a zone across it, and the new trajectory a replan would swap in."""
    world = World(GRID)
    world.traffic(np.random.default_rng(7), 5, start_dwell=False)  # (a full pool bites here)
    plan = fast_plan(world.air, WEST_EAST, allocate=True)
    assert isinstance(plan, Plan)
    world.twin.allocate("a", plan.trajectory)
    world.requests["a"], world.visits["a"] = WEST_EAST, plan.visits
    old = plan.trajectory
    u, v = old.vertices[2:4].tolist()
    piece = np.array(sorted([GRID.find_edge(u, v), GRID.find_edge(v, u)]))
    world.zone(Blocked("x", piece, np.array([], dtype=np.int64), GRID.n_edges), 0, 50)
    probe = world.air.copy()
    answer = replan(probe, WEST_EAST, old, 0, lead=1, visits=plan.visits)
    assert answer.outcome == "rerouted"
    return world, old, answer.trajectory, answer.since


class _FailingBlocks(dict):  # type: ignore[type-arg]
    """The plain twin's per-step block dicts: one MemoryError after ``left`` more steps."""

    left = 10**9

    def setdefault(self, key: Any, default: Any = None) -> Any:
        _FailingBlocks.left -= 1
        if _FailingBlocks.left == -1:  # once: the memory is there again after
            raise MemoryError
        return super().setdefault(key, default)


@pytest.mark.parametrize("after", [0, 1, 2, 3])
def test_plain_replace_that_runs_out_of_memory_part_way_changes_nothing(after: int) -> None:
    world, _, new, since = _crossed()
    twin = world.twin
    n = world.oracle.n
    twin._block = _FailingBlocks(twin._block)
    before = state(twin, n)
    times = twin._ops["a"][0]
    released = int((times >= since).sum())  # the old steps go first, one step each
    added = len([t for t, _ in world.oracle.uses(new) if t >= since])
    assert added > after
    _FailingBlocks.left = released + after  # fail on the new steps, after `after` of them
    with pytest.raises(MemoryError):
        twin.replace("a", new, since=since)
    _FailingBlocks.left = 10**9
    assert state(twin, n) == before


def test_compiled_replace_whose_bitmap_update_fails_changes_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    world, _, new, since = _crossed()
    air, n = world.air, world.oracle.n
    air.bitmap()  # the planners' bitmap, followed by every change
    before = state(air, n)
    calls = []

    def fail(self: Bitmap, *args: Any) -> Bitmap:
        calls.append(args[-1])
        if args[-1] > 0:
            raise KeyboardInterrupt
        return original(self, *args)

    original = Bitmap.add
    monkeypatch.setattr(Bitmap, "add", fail)
    with pytest.raises(KeyboardInterrupt):
        air.replace("a", new, since=since)
    monkeypatch.setattr(Bitmap, "add", original)
    assert calls[:2] == [-1, 1]
    assert state(air, n) == before


def test_compiled_replace_with_a_full_pool_changes_nothing(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    world, _, new, since = _crossed()
    n, fulls, swapped = world.oracle.n, 0, 0
    for room in range(0, 400, 10):  # from no room at all to enough for the swap
        air = world.air.copy()
        assert isinstance(air, CompiledAirspace)
        store, top = air.store, int(air.store.top[0])
        before = state(air, n)
        with monkeypatch.context() as m:
            m.setattr(_blockstore, "_RESERVE_MAX", top + room)
            m.setattr(store, "pool_t", store.pool_t[: top + room].copy())
            m.setattr(store, "pool_c", store.pool_c[: top + room].copy())
            try:
                air.replace("a", new, since=since)
            except AirspaceFullError:
                fulls += 1
                assert state(air, n) == before, room
            else:
                swapped += 1
                world_after = World(GRID)
                world_after.air, world_after.twin = air, air
                world_after.zones = world.zones
                world_after.check()
    assert fulls and swapped


# -- the moments of a flight: before take-off, at it, in a dwell, before landing -----------
def _dwelling(semantics: str, ground: bool, tight: int | None) -> tuple[World, str]:
    """One operation 4 -> 6 (dwell) -> 3 ... on the 4x4 grid, with traffic around it."""
    world = World(GRID, semantics)
    world.traffic(np.random.default_rng(3), 4)
    cons: list[Any] = [Dwell(1, 3, ground=ground)]
    req = GroupRequest(((0,), (10,), (15,)), 2, tuple(cons), operation_id="a")
    plan = fast_plan(world.air, req, semantics=semantics, allocate=True)
    assert isinstance(plan, Plan)
    if tight is not None:  # a battery with `tight` steps to spare over the approved flight
        world.air.release("a")
        start = plan.visits[0].departure if semantics == "skylanes" else plan.visits[0].arrival
        steps = plan.trajectory.t_end - start + tight
        req = GroupRequest(req.groups, 2, (*cons, MaxFlight(0, 2, steps)), operation_id="a")
        plan = fast_plan(world.air, req, semantics=semantics, allocate=True)
        assert isinstance(plan, Plan)
    world.twin.allocate("a", plan.trajectory)
    world.requests["a"], world.visits["a"] = req, plan.visits
    return world, "a"


def _moments(world: World, op: str) -> set[int]:
    tr, visits = world.air.trajectories()[op], world.visits[op]
    dwell = visits[1]
    return {
        max(0, tr.t0 - 1),
        tr.t0,
        dwell.arrival,
        dwell.arrival + 1,
        dwell.departure - 1,
        dwell.departure,
        tr.t_end - 1,
    }


@pytest.mark.parametrize("semantics", ["paper", "skylanes"])
@pytest.mark.parametrize("ground", [False, True])
@pytest.mark.parametrize("tight", [None, 0, 1, 3])
def test_replans_at_every_moment_of_a_flight_with_lead_1_and_10(
    semantics: str, ground: bool, tight: int | None
) -> None:
    checks = 0
    base, op = _dwelling(semantics, ground, tight)
    for lead in (1, 2, 10):
        for now in sorted(_moments(base, op)):
            for zone_at in ("all", "after"):
                world, _ = _dwelling(semantics, ground, tight)
                tr = world.air.trajectories()[op]
                # block every piece and hover point the operation uses from `start` on
                start = now if zone_at == "all" else now + lead
                uses = [r for t, r in world.oracle.uses(tr) if t >= start]
                if not uses:
                    continue
                edges = sorted({e for r in uses if r < GRID.n_edges for e in _piece_of(r)})
                hovers = sorted({r - GRID.n_edges for r in uses if r >= GRID.n_edges})
                blocked = Blocked(
                    "z",
                    np.array(edges, dtype=np.int64),
                    np.array(hovers, dtype=np.int64),
                    GRID.n_edges,
                )
                world.zone(blocked, now, now + 60)
                answer = world.replan(op, now, lead)
                checks += world.check()
                assert answer.since >= now + lead or answer.since >= tr.t_end
                if answer.outcome == "diverted":
                    assert answer.landing in (0,)
                # tight batteries: the remainder keeps the clock
                if tight is not None and answer.outcome in ("rerouted", "diverted"):
                    new = answer.trajectory
                    visits = world.visits[op] if answer.outcome == "rerouted" else None
                    if visits is not None:
                        first = visits[0]
                        clock = first.departure if semantics == "skylanes" else first.arrival
                        mf = world.requests[op].max_flights()[0]
                        assert new.t_end - clock <= mf.steps, (now, lead, answer)
    assert checks > 0


def _piece_of(e: int) -> list[int]:
    u, v = int(GRID.edge_src[e]), int(GRID.edge_dst[e])
    return [e, GRID.find_edge(v, u)]


# -- a holding operation must be replanned again before its hold ends ----------------------
def test_a_holding_operation_can_be_replanned_again_when_the_zone_is_lifted() -> None:
    world, op = _dwelling("paper", False, 0)
    everything = Blocked("z", np.arange(GRID.n_edges), np.array([], dtype=np.int64), GRID.n_edges)
    world.zone(everything, 5, 10)
    answer = world.replan(op, 5, 1)
    assert answer.outcome == "holding"
    world.air.remove_zone("z")
    world.twin.remove_zone("z")
    world.zones = []
    again = world.replan(op, 6, 1)
    assert again.outcome == "rerouted"
    world.check()


# -- the airspace moved on to `now`, on the 2D grid and on two layers ----------------------
@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("unit", [GRID, LAYERS], ids=["grid", "layers"])
def test_random_replans_after_the_airspace_advanced(seed: int, unit: Any) -> None:
    rng = np.random.default_rng(50 + seed)
    world = World(unit, "skylanes" if seed % 2 else "paper")
    world.traffic(rng, 10)
    checks = world.check()
    now = 0
    for z in range(3):
        now += int(rng.integers(0, 5))
        world.air.advance(now)
        world.twin.advance(now)
        start = now + int(rng.integers(0, 3))
        world.zone(random_zone(rng, unit, f"z{z}", now), start, start + int(rng.integers(3, 30)))
        checks += world.check()
        lead = int(rng.integers(1, 11))
        for op in world.air.operations_in_zone(f"z{z}"):
            if len(world.visits[op]) != len(world.requests[op].groups):
                continue  # (a holding or diverted operation: see above)
            answer = world.replan(op, now, lead, hold=int(rng.integers(0, 6)))
            checks += world.check()
            if answer.outcome == "holding":
                assert answer.trajectory.t_end <= answer.since + 6
    assert checks > 0


@pytest.mark.parametrize("spare", [0, 1, 2, 5])
@pytest.mark.parametrize("lead", [1, 3, 10])
def test_a_nearly_missed_deadline_is_kept_or_the_drone_diverts(spare: int, lead: int) -> None:
    for now in range(12):
        world = World(GRID)
        world.traffic(np.random.default_rng(11), 4)
        probe = GroupRequest(((0,), (10,), (15,)), 1, (Dwell(1, 2, ground=True),))
        plan = fast_plan(world.air, probe)
        assert isinstance(plan, Plan)
        due = plan.trajectory.t_end + spare
        req = GroupRequest(
            probe.groups, 1, (*probe.constraints, Deadline(2, due)), operation_id="a"
        )
        plan = fast_plan(world.air, req, allocate=True)
        assert isinstance(plan, Plan)
        world.twin.allocate("a", plan.trajectory)
        world.requests["a"], world.visits["a"] = req, plan.visits
        tr = plan.trajectory
        later = [r for t, r in world.oracle.uses(tr) if t >= now + lead]
        if not later:
            continue
        edges = sorted({e for r in later if r < GRID.n_edges for e in _piece_of(r)})
        world.zone(
            Blocked("z", np.array(edges[:2]), np.array([], dtype=np.int64), GRID.n_edges),
            now,
            now + 40,
        )
        answer = world.replan("a", now, lead)
        world.check()
        if answer.outcome == "rerouted":
            assert answer.trajectory.t_end <= due
            assert answer.trajectory.vertices[-1] == 15
        elif answer.outcome == "diverted":
            assert answer.reason is not None


# -- Airspace.replace alone, against the oracle -------------------------------------------
def _walk(rng: np.random.Generator, unit: Any, start: int, n: int) -> tuple[list[int], list[bool]]:
    verts, ground = [start], []
    for _ in range(n):
        u = verts[-1]
        nbrs = unit.neighbors(u).tolist()
        if rng.random() < 0.2 or not nbrs:
            verts.append(u)
            ground.append(bool(rng.random() < 0.3))
        else:
            verts.append(int(rng.choice(nbrs)))
            ground.append(False)
    return verts, ground


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("unit", [GRID, LAYERS], ids=["grid", "layers"])
@pytest.mark.parametrize("merge", [None, True, False], ids=["auto", "merged", "in-place"])
def test_replace_accepts_exactly_what_the_oracle_finds_free(
    seed: int, unit: Any, merge: bool | None
) -> None:
    rng = np.random.default_rng(900 + seed)
    oracle = ORACLE[id(unit)]
    airs = [CompiledAirspace(unit, merge=merge), Airspace(unit)]
    zones: list[tuple[set[int], int, int]] = []
    held: dict[str, Trajectory] = {}
    for k in range(12):  # traffic by random walks, kept where the oracle finds it free
        verts, ground = _walk(rng, unit, int(rng.integers(unit.n_vertices)), 12)
        tr = Trajectory(int(rng.integers(0, 10)), verts, ground=ground)
        ok = airs[0].fits(tr)
        assert ok == airs[1].fits(tr)
        if ok:
            for air in airs:
                air.allocate(f"w{k}", tr)
            held[f"w{k}"] = tr
    blocked = random_zone(rng, unit, "z", 0)
    for air in airs:
        air.add_zone(blocked, start=3, end=15)
    zones.append((set(blocked.resources.tolist()), 3, 15))
    accepted = refused = now = 0
    for _ in range(60):
        if rng.random() < 0.15:  # time moves on: landed operations are forgotten
            now += int(rng.integers(1, 3))
            for air in airs:
                air.advance(now)
            held = {o: t for o, t in held.items() if t.t_end > now}
            if not held:
                break
        op = sorted(held)[int(rng.integers(len(held)))]
        old = held[op]
        since = int(rng.integers(max(old.t0, now), old.t_end + 1))
        i = since - old.t0
        tail_v, tail_g = _walk(rng, unit, int(old.vertices[i]), int(rng.integers(0, 10)))
        new = Trajectory(
            old.t0,
            [*old.vertices[:i].tolist(), *tail_v],
            ground=[*old.ground_flags[:i].tolist(), *tail_g],
        )
        others = {o: t for o, t in held.items() if o != op}
        free = oracle.counts(others, zones, 0, 40)  # (rows before now are not read)
        want = all(free[t, r] == 0 for t, r in oracle.uses(new) if t >= since)
        befores = [state(air, oracle.n, 40) for air in airs]
        outcomes = []
        for air, before in zip(airs, befores, strict=True):
            try:
                air.replace(op, new, since=since)
            except (AllocationError, InvalidRequestError) as e:
                outcomes.append(type(e).__name__)
                assert state(air, oracle.n, 40) == before
            else:
                outcomes.append("ok")
        assert outcomes[0] == outcomes[1], outcomes
        assert (outcomes[0] == "ok") == want, (op, since, outcomes)
        if want:
            held[op] = new
            accepted += 1
        else:
            refused += 1
        expect = oracle.counts(held, zones, now, 40)
        for air in airs:
            assert np.array_equal(air_counts(air, oracle.n, now, 40), expect)
            assert sorted(air.operations) == sorted(held)
        assert oracle.separation_faults(held) == []
    assert accepted and refused


@pytest.mark.parametrize("fault", [MemoryError, AirspaceFullError, KeyboardInterrupt])
def test_a_replan_whose_swap_fails_leaves_the_airspace_as_it_was(
    monkeypatch: pytest.MonkeyPatch, fault: type[BaseException]
) -> None:
    world, old, _, _ = _crossed()
    air, n = world.air, world.oracle.n
    air.bitmap()
    before = state(air, n)
    live, add = air.store, _blockstore.BlockStore.add

    def failing(self: _blockstore.BlockStore, *args: Any) -> None:
        add(self, *args)
        if self is live and args[-1] > 0:  # the new steps, after the old ones were released
            raise fault

    monkeypatch.setattr(_blockstore.BlockStore, "add", failing)
    with pytest.raises(fault):
        replan(air, WEST_EAST, old, 0, lead=1, visits=world.visits["a"])
    monkeypatch.setattr(_blockstore.BlockStore, "add", add)
    assert state(air, n) == before
    assert air.trajectories()["a"] is old
    # and the airspace still works: the same replan goes through now
    answer = replan(air, WEST_EAST, old, 0, lead=1, visits=world.visits["a"])
    assert answer.outcome == "rerouted"
    world.twin.replace("a", answer.trajectory, since=answer.since)
    world.check()
