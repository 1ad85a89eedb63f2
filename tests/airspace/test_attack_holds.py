"""Long holds (hovers) in the compiled airspace, against an oracle written from the model.

The oracle is model section 3 read literally, in plain numpy: the resources each kept
operation uses at each step, and for every resource ``r`` and step ``t`` the number of
resources in use at ``t`` that lie in the conflict set of ``r`` (the unit graph's
conflict sets are the only thing taken from skylanes). Every lookup (the block lists',
the compiled airspace's and the bitmap's) is read off those counts over whole ranges of
steps, with hovers long enough to cross bitmap words, summary words and windows, counts
above one, releases from every step of a hover, the present moving on, compaction, tiny
pools and each merge mode.
"""

from __future__ import annotations

import numba
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import CompiledAirspace
from skylanes.airspace import _bitmap as bm
from skylanes.airspace import _blockstore as bs
from skylanes.graph import build_unit_graph, load_map
from skylanes.trajectory import Trajectory
from tests.nojit import JIT_DISABLED, examples

UNIT = build_unit_graph(load_map("grid:3x4:15"), 10.0)
BIG = 1 << 60


# -- the oracle: counts per (resource, step), from the model alone ----------------------
def resources_of(unit, tr: Trajectory) -> list[tuple[int, int]]:
    """``(step, resource)`` pairs a trajectory uses under ``reserved`` (model section 4)."""
    out = []
    verts = [int(v) for v in tr.vertices]
    ground = [bool(g) for g in tr.ground_flags]
    for i in range(len(verts) - 1):
        u, v = verts[i], verts[i + 1]
        if ground[i]:
            continue
        if u == v:
            out.append((tr.t0 + i, unit.n_edges + u))
            continue
        edges = [
            int(e)
            for e in unit.out_edge[unit.out_ptr[u] : unit.out_ptr[u + 1]]
            if int(unit.edge_dst[e]) == v
        ]
        out.append((tr.t0 + i, min(edges)))
    return out


class Oracle:
    """What is in use at each step, and the counts it implies (model section 3)."""

    def __init__(self, unit) -> None:
        self.unit = unit
        self.held: dict[str, list[tuple[int, int]]] = {}  # op -> (step, resource)
        self.residual: list[tuple[int, int]] = []  # released in flight, until passed
        self.now = 0

    def conflict_set(self, r: int) -> np.ndarray:
        u = self.unit
        return np.asarray(u.conflict_idx[u.conflict_ptr[r] : u.conflict_ptr[r + 1]])

    def pairs(self) -> list[tuple[int, int]]:
        every = [p for ps in self.held.values() for p in ps] + self.residual
        return [(t, r) for t, r in every if t >= self.now]

    def counts(self, lo: int, hi: int) -> np.ndarray:
        """``counts[r, t - lo]`` for ``t`` in ``[lo, hi)``."""
        out = np.zeros((self.unit.n_resources, hi - lo), dtype=np.int64)
        for t, r in self.pairs():
            if lo <= t < hi:
                out[self.conflict_set(r), t - lo] += 1
        return out

    def fits(self, pairs: list[tuple[int, int]]) -> bool:
        asked = {t for t, _ in pairs}
        use: dict[int, set[int]] = {}
        for t, r in self.pairs():
            if t in asked:
                use.setdefault(t, set()).add(r)
        for t, r in pairs:
            if t < self.now:
                return False
            if use.get(t, set()) & set(self.conflict_set(r).tolist()):
                return False
        return True

    def release(self, op: str, since: int | None) -> None:
        cut = self.now if since is None else max(self.now, since)
        self.residual += [(t, r) for t, r in self.held.pop(op) if self.now <= t < cut]

    def advance(self, now: int) -> None:
        self.now = now
        self.residual = [(t, r) for t, r in self.residual if t >= now]
        for op in [op for op, ps in self.held.items() if max(t for t, _ in ps) < now]:
            del self.held[op]


def expected(counts: np.ndarray, lo: int) -> dict[str, np.ndarray]:
    """Every lookup at every step of ``[lo, lo + width)`` read off the counts.

    The last column must be free everywhere (the range reaches past every block).
    ``prev`` is ``-BIG`` where no step of ``[lo, t)`` is blocked (the store may then
    answer any step before ``lo``).
    """
    n, width = counts.shape
    blocked = counts > 0
    assert not blocked[:, -1].any()
    steps = np.arange(lo, lo + width, dtype=np.int64)
    at = np.broadcast_to(steps, (n, width))
    nb = np.where(blocked, at, BIG)
    nb = np.minimum.accumulate(nb[:, ::-1], axis=1)[:, ::-1]
    nf = np.where(~blocked, at, BIG)
    nf = np.minimum.accumulate(nf[:, ::-1], axis=1)[:, ::-1]
    last = np.maximum.accumulate(np.where(blocked, at, -BIG), axis=1)
    prev = np.concatenate([np.full((n, 1), -BIG), last[:, :-1]], axis=1)
    before_blocked = prev == at - 1
    w_end = np.where(blocked, at, nb)
    iid = np.where(blocked & before_blocked, -(at + 2), prev + 1)
    return {
        "count": counts,
        "next_blocked": nb,
        "next_free": nf,
        "prev": prev,
        "w_end": w_end,
        "iid": iid,
        "known_before": prev > -BIG,
    }


# -- the sweep: the implementation's answers at every (resource, step) ------------------
@numba.njit(cache=False)
def _sweep(head, size, pool_t, pool_c, bits, meta, lo, width, out):  # pragma: no cover
    for r in range(head.shape[0]):
        for k in range(width):
            t = lo + k
            out[0, r, k] = bs.count_at(head, size, pool_t, pool_c, r, t)
            out[1, r, k] = bs.next_blocked(head, size, pool_t, r, t)
            out[2, r, k] = bs.next_free(head, size, pool_t, r, t)
            out[3, r, k] = bs.prev_blocked(head, size, pool_t, r, t)
            w, i = bs.interval_at(head, size, pool_t, r, t)
            out[4, r, k] = w
            out[5, r, k] = i
            if meta.shape[0] > 0:
                out[6, r, k] = (
                    1 if bm.q_blocked(bits, meta, head, size, pool_t, pool_c, r, t) else 0
                )
                out[7, r, k] = bm.q_next_blocked(bits, meta, head, size, pool_t, r, t)
                out[8, r, k] = bm.q_next_free(bits, meta, head, size, pool_t, r, t)
                out[9, r, k] = bm.q_prev_blocked(bits, meta, head, size, pool_t, r, t)
                w, i = bm.q_interval_at(bits, meta, head, size, pool_t, pool_c, r, t)
                out[10, r, k] = w
                out[11, r, k] = i


def compare(
    store: bs.BlockStore,
    bitmap: bm.Bitmap | None,
    counts: np.ndarray,
    lo: int,
    answers: list[np.ndarray] | None = None,
) -> int:
    """Assert every lookup of ``store`` (and ``bitmap``) at ``[lo, lo + width)``; checks made.

    ``answers``, if given, receives the array of every answer.
    """
    want = expected(counts, lo)
    n, width = counts.shape
    out = np.zeros((12, n, width), dtype=np.int64)
    if bitmap is None:
        bits, meta = np.zeros(1, dtype=np.uint64), np.zeros(0, dtype=np.int64)
    else:
        bits, meta = bitmap.bits, bitmap.meta
    _sweep(store.head, store.size, store.pool_t, store.pool_c, bits, meta, lo, width, out)
    known = want["known_before"]
    if answers is not None:
        answers.append(out)

    def same(got: np.ndarray, exp: np.ndarray, what: str, mask: np.ndarray | None = None) -> None:
        bad = got != exp if mask is None else (got != exp) & mask
        if bad.any():
            r, k = (int(x) for x in np.argwhere(bad)[0])
            msg = f"{what} of resource {r} at step {lo + k}: {got[r, k]}, the model {exp[r, k]}"
            raise AssertionError(msg)

    planes = [(0, 1, 2, 3, 4, 5, "lists")]
    if bitmap is not None:
        planes.append((6, 7, 8, 9, 10, 11, "bitmap"))
    for c, nb, nf, pb, we, ii, name in planes:
        if name == "bitmap":
            same(out[c].astype(bool), counts > 0, f"{name} blocked")
        else:
            same(out[c], counts, f"{name} count")
        same(out[nb], want["next_blocked"], f"{name} next_blocked")
        same(out[nf], want["next_free"], f"{name} next_free")
        same(out[pb], want["prev"], f"{name} prev_blocked", known)
        assert (out[pb][~known] < lo).all(), name
        same(out[we], want["w_end"], f"{name} interval_at w_end")
        same(out[ii], want["iid"], f"{name} interval_at iid", known)
    return 6 * len(planes) * n * width


# -- hostile traffic ---------------------------------------------------------------------
HOT = [0, 1, 5, 6]  # a few vertices most hovers go to (the same and neighbouring points)
LENGTHS = [4, 5, 62, 63, 64, 65, 127, 128, 129, 4095, 4096, 4097, 8191, 8192, 8193]


def hover_length(rng: np.random.Generator, longest: int) -> int:
    """4 .. ``longest`` steps, often right at a word's, a summary word's or a window's end."""
    pick = rng.random()
    if pick < 0.4:
        return int(rng.integers(4, 12))
    if pick < 0.7:
        fits = [x for x in LENGTHS if x <= longest]
        return int(rng.choice(fits)) + int(rng.integers(-1, 2))
    return int(rng.integers(4, longest + 1))


def hostile_trajectory(unit, rng: np.random.Generator, t0: int, longest: int) -> Trajectory:
    """Short flights, hovers of 4 .. ``longest`` steps (on a few vertices mostly), ground."""
    v = int(rng.choice(HOT)) if rng.random() < 0.6 else int(rng.integers(unit.n_vertices))
    verts = [v]
    ground: list[bool] = []
    if rng.random() < 0.2:  # waiting on the ground at the start holds nothing
        wait = int(rng.integers(1, 30))
        verts += [v] * wait
        ground += [True] * wait
    for _ in range(int(rng.integers(1, 4))):
        for _ in range(int(rng.integers(0, 5))):
            out = unit.neighbors(verts[-1])
            verts.append(int(out[rng.integers(out.size)]))
            ground.append(False)
        if rng.random() < 0.7:
            length = hover_length(rng, longest) if rng.random() < 0.8 else int(rng.integers(1, 4))
            verts += [verts[-1]] * length
            ground += [False] * length
    if len(verts) == 1:
        verts.append(verts[0])
        ground.append(False)
    return Trajectory(t0, verts, ground)


def run_airspace(seed: int, merge: bool | None, longest: int, n_ops: int) -> int:
    """Random traffic on a compiled airspace and the oracle side by side; checks made."""
    rng = np.random.default_rng(seed)
    air = CompiledAirspace(UNIT, merge=merge)
    if rng.random() < 0.5:  # a tiny pool: it must grow (copied) on the way
        air.store = bs.BlockStore(UNIT.n_resources, reserve=int(rng.choice([16, 64, 256])))
        air.store.merge = merge
    oracle = Oracle(UNIT)
    now = 0
    checks = 0
    made_at = int(rng.integers(0, n_ops))
    for k in range(n_ops):
        if k == made_at:
            air.bitmap()
        action = rng.random()
        if action < 0.5:
            t0 = now + int(rng.integers(0, 40))
            tr = hostile_trajectory(UNIT, rng, t0, longest)
            pairs = resources_of(UNIT, tr)
            want = oracle.fits(pairs)
            before = air.store.pool_used()
            times = np.array([t for t, _ in pairs], dtype=np.int64)
            res = np.array([r for _, r in pairs], dtype=np.int64)
            estimate = air.store.demand(UNIT.conflict_ptr, UNIT.conflict_idx, times, res, +1)
            lists, added = bs.touched_lists(UNIT.conflict_ptr, UNIT.conflict_idx, res)
            bound = air.growth_bound(lists, added)
            assert estimate <= 2 * bound
            got = air.try_allocate(f"o{k}", tr)
            assert got == want, (k, tr)
            assert air.store.pool_used() - before <= (estimate if got else 0)
            checks += 1
            if got and pairs:  # (one all on the ground holds nothing)
                oracle.held[f"o{k}"] = pairs
        elif action < 0.75 and oracle.held:
            op = sorted(oracle.held)[int(rng.integers(len(oracle.held)))]
            steps = [t for t, _ in oracle.held[op]]
            since = None
            if rng.random() < 0.7:  # from any step of it, or past its ends
                since = int(rng.integers(steps[0] - 2, steps[-1] + 3))
            kept = [(t, r) for t, r in oracle.held[op] if t >= max(now, since or now)]
            times = np.array([t for t, _ in kept], dtype=np.int64)
            res = np.array([r for _, r in kept], dtype=np.int64)
            estimate = air.store.demand(UNIT.conflict_ptr, UNIT.conflict_idx, times, res, -1)
            before = air.store.pool_used()
            air.release(op, since=since)
            assert air.store.pool_used() - before <= estimate
            oracle.release(op, since)
        elif action < 0.9:
            now += int(rng.choice([1, 2, 63, 64, 65, int(rng.integers(1, 3000))]))
            air.advance(now)
            oracle.advance(now)
        elif action < 0.97:
            air.compact()
        else:
            air.clear()
            oracle = Oracle(UNIT)
            oracle.now = now
    ends = [t for t, _ in oracle.pairs()]
    hi = max([now + 70, *[t + 70 for t in ends]])
    counts = oracle.counts(now, hi)
    bitmap = air.bitmap() if rng.random() < 0.8 or air._bitmap is not None else None
    checks += compare(air.store, bitmap, counts, now)
    for r in range(UNIT.n_resources):  # the public API, at a few steps per resource
        for t in rng.integers(now, hi, 20).tolist():
            assert air.block_count(r, t) == counts[r, t - now], (r, t)
            assert air.available(r, t) == (counts[r, t - now] == 0), (r, t)
            checks += 2
    return checks


def raw_change(rng: np.random.Generator, n: int, t0: int, longest: int) -> list[tuple[int, int]]:
    """``(step, resource)`` pairs of one change: holds and flights, overlapping anything."""
    pairs: list[tuple[int, int]] = []
    t = t0
    for _ in range(int(rng.integers(1, 4))):
        if rng.random() < 0.6:
            r = int(rng.choice([UNIT.n_edges + v for v in HOT])) if rng.random() < 0.7 else None
            r = int(rng.integers(n)) if r is None else r
            length = hover_length(rng, longest) if rng.random() < 0.85 else int(rng.integers(1, 4))
            pairs += [(t + i, r) for i in range(length)]
            t += length
        else:
            length = int(rng.integers(1, 8))
            pairs += [(t + i, int(rng.integers(n))) for i in range(length)]
            t += length
        t += int(rng.integers(0, 3))
    return pairs


def run_store(
    seed: int,
    merge: bool | None,
    longest: int,
    n_ops: int,
    window: int,
    answers: list[np.ndarray] | None = None,
) -> int:
    """Raw changes on a block store and its bitmap (counts above one on one resource too)."""
    rng = np.random.default_rng(seed)
    n = UNIT.n_resources
    ptr, idx = UNIT.conflict_ptr, UNIT.conflict_idx
    store = bs.BlockStore(n, reserve=int(rng.choice([8, 64, 1 << 12, 1 << 16])))
    store.merge = merge
    oracle = Oracle(UNIT)
    held: list[list[tuple[int, int]]] = []
    bitmap: bm.Bitmap | None = None
    made_at = int(rng.integers(0, n_ops))
    now = 0
    checks = 0

    def change(pairs: list[tuple[int, int]], delta: int) -> None:
        nonlocal bitmap, checks
        times = np.array([t for t, _ in pairs], dtype=np.int64)
        res = np.array([r for _, r in pairs], dtype=np.int64)
        estimate = store.demand(ptr, idx, times, res, delta)
        before = store.pool_used()
        store.add(ptr, idx, times, res, delta)
        assert store.pool_used() - before <= estimate, (delta, pairs[:3], len(pairs))
        if bitmap is not None and times.size:
            bitmap = bitmap.add(store, ptr, idx, times, res, delta)
        checks += 1

    for k in range(n_ops):
        if k == made_at:
            bitmap = bm.Bitmap.build(store, min_steps=window)
        action = rng.random()
        if action < 0.45:
            if held and rng.random() < 0.3:  # the very same change again: counts of two
                pairs = [p for p in held[int(rng.integers(len(held)))] if p[0] >= now]
            else:
                pairs = raw_change(rng, n, now + int(rng.integers(0, 40)), longest)
            if pairs:
                change(pairs, +1)
                held.append(pairs)
                oracle.held[f"o{k}"] = pairs
        elif action < 0.75 and held:
            j = int(rng.integers(len(held)))
            pairs = held.pop(j)
            op = next(o for o, ps in oracle.held.items() if ps is pairs)
            cut = max(now, int(rng.integers(pairs[0][0] - 2, pairs[-1][0] + 3)))
            change([p for p in pairs if p[0] >= cut], -1)
            oracle.release(op, cut)
        elif action < 0.92:
            now += int(rng.choice([1, 3, 63, 64, 65, int(rng.integers(1, 2 * window))]))
            store.advance(now)
            if bitmap is not None:
                bitmap.advance(store, now)
            oracle.advance(now)
            held = [ps for ps in held if ps[-1][0] >= now]
        else:
            store.shrink()
    ends = [t for t, _ in oracle.pairs()]
    hi = max([now + 70, *[t + 70 for t in ends]])
    counts = oracle.counts(now, hi)
    checks += compare(store, bitmap, counts, now, answers)
    if bitmap is None:
        checks += compare(store, bm.Bitmap.build(store, min_steps=window), counts, now, answers)
    if answers is not None:
        answers.append(np.array([p for r in range(n) for p in store.pieces(r)]).reshape(-1))
    assert store.entries() == int((counts > 0).sum())
    return checks


def separated(unit, ops: dict[str, list[tuple[int, int]]]) -> int:
    """Assert no two operations use conflicting resources at one step; pairs checked."""
    by_step: dict[int, list[tuple[int, str]]] = {}
    for op, pairs in ops.items():
        for t, r in pairs:
            by_step.setdefault(t, []).append((r, op))
    checks = 0
    for t, used in by_step.items():
        for i, (r, op) in enumerate(used):
            conf = set(unit.conflict_idx[unit.conflict_ptr[r] : unit.conflict_ptr[r + 1]].tolist())
            for s, other in used[i + 1 :]:
                checks += 1
                assert s not in conf, f"{op} ({r}) and {other} ({s}) conflict at step {t}"
    return checks


def run_planner(seed: int, semantics: str, longest: int, n_requests: int) -> tuple[int, dict]:
    """Long hovers first, then ``fast_plan(allocate=True)`` requests with hovering dwells."""
    from skylanes.planners import fast_plan
    from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight

    rng = np.random.default_rng(seed)
    air = CompiledAirspace(UNIT)
    oracle = Oracle(UNIT)
    approved: dict[str, Trajectory] = {}
    for k in range(int(rng.integers(5, 25))):
        tr = hostile_trajectory(UNIT, rng, int(rng.integers(0, 60)), longest)
        pairs = resources_of(UNIT, tr)
        fits = oracle.fits(pairs)
        assert air.try_allocate(f"h{k}", tr) == fits
        if fits:
            approved[f"h{k}"] = tr
            oracle.held[f"h{k}"] = pairs
    air.bitmap()
    for k in range(n_requests):
        n_groups = int(rng.integers(2, 5))
        groups = [
            tuple(int(v) for v in rng.choice(UNIT.n_vertices, int(rng.integers(1, 4))))
            for _ in range(n_groups)
        ]
        constraints: list = []
        if n_groups > 2 and rng.random() < 0.8:  # a dwell on a waypoint, hovering mostly
            steps = hover_length(rng, min(longest, 300)) if rng.random() < 0.7 else 2
            constraints.append(Dwell(1, steps, ground=bool(rng.random() < 0.2)))
        if rng.random() < 0.3:
            constraints.append(MaxFlight(0, n_groups - 1, int(rng.integers(5, 400))))
        t_s = int(rng.integers(0, 200))
        if rng.random() < 0.3:
            constraints.append(Deadline(n_groups - 1, t_s + int(rng.integers(20, 2000))))
        request = GroupRequest(tuple(groups), t_s, tuple(constraints), f"p{k}", horizon=3000)
        plan = fast_plan(air, request, semantics=semantics, allocate=True)
        if plan.approved:
            pairs = resources_of(UNIT, plan.trajectory)
            assert oracle.fits(pairs), (request, plan.trajectory)
            approved[f"p{k}"] = plan.trajectory
            oracle.held[f"p{k}"] = pairs
    return separated(UNIT, oracle.held), approved


# -- the tests ---------------------------------------------------------------------------
@settings(max_examples=examples(25, 3), deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from([None, True, False]),
    st.sampled_from([(64, 128), (64, 1 << 20), (4096, 8192)]),
)
@pytest.mark.nojit
def test_raw_holds_answer_every_lookup_as_the_model(seed, merge, window):
    """Holds of up to 3,000 steps (often at a word's end), the same hold twice (counts of
    two on one resource), flights, releases from any step, the present moving by words,
    compaction, pools of 8 entries and up: every lookup of the lists and of the bitmap
    (windows of one word to many, hovers across their end) at every step from ``now``."""
    start, most = window
    longest = 300 if JIT_DISABLED else 3000
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bm, "MAX_STEPS", most)
        assert run_store(seed, merge, longest, 12 if JIT_DISABLED else 40, start) > 0


@settings(max_examples=examples(12, 2), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([None, True, False]))
@pytest.mark.nojit
def test_airspace_with_hostile_hovers_answers_as_the_model(seed, merge):
    """Approvals (against the model's own availability), releases with ``since`` before,
    inside and after a hover, ``advance``, ``compact``, ``clear``, a bitmap made at any
    point and tiny pools: every lookup at every step, the room each change took within
    its estimate, each estimate within twice the growth bound of its steps."""
    longest = 200 if JIT_DISABLED else 10_000
    assert run_airspace(seed, merge, longest, 10 if JIT_DISABLED else 40) > 0


@pytest.mark.parametrize("seed", [0, 1])
def test_one_hover_of_50000_steps_among_others(seed):
    """The longest hovers asked for: 50,000 steps, and others across it and its ends."""
    rng = np.random.default_rng(seed)
    air = CompiledAirspace(UNIT)
    oracle = Oracle(UNIT)
    v = HOT[seed]
    hover = Trajectory(3, [v] * 50_001)
    assert air.try_allocate("long", hover)
    oracle.held["long"] = resources_of(UNIT, hover)
    air.bitmap()
    for k in range(60):
        t0 = int(rng.choice([0, 1, 2, 49_990, 50_000, 50_003, int(rng.integers(0, 51_000))]))
        tr = hostile_trajectory(UNIT, rng, t0, 300)
        pairs = resources_of(UNIT, tr)
        fits = oracle.fits(pairs)
        assert air.try_allocate(f"o{k}", tr) == fits
        if fits and pairs:
            oracle.held[f"o{k}"] = pairs
    assert compare(air.store, air.bitmap(), oracle.counts(0, 51_100), 0) > 0
    since = int(rng.integers(10, 50_000))
    air.release("long", since=since)  # the steps before since stay in use (still flying)
    oracle.release("long", since)
    air.advance(since - 5)
    oracle.advance(since - 5)
    assert compare(air.store, air.bitmap(), oracle.counts(since - 5, 51_100), since - 5) > 0


@pytest.mark.parametrize(("seed", "semantics"), [(0, "paper"), (1, "skylanes"), (2, "skylanes")])
def test_fast_plans_among_long_hovers_never_conflict(seed, semantics):
    """``fast_plan(allocate=True)`` on an airspace full of hovers of up to 3,000 steps,
    with hovering dwells of its own: no two operations use conflicting resources at one
    step (the model, from the conflict sets), nor fail the separation check."""
    from skylanes.schedule import schedule_table
    from skylanes.verify import check_separation

    pairs, approved = run_planner(seed, semantics, 3000, 30)
    assert pairs > 0
    report = check_separation(schedule_table(UNIT, approved), d=UNIT.d)
    assert report.violations == 0, report.examples


_DIGEST = """
import hashlib, sys
import numpy as np
sys.path.insert(0, {root!r})
from tests.airspace.test_attack_holds import run_store
answers = []
run_store({seed}, {merge}, 300, 25, 64, answers)
print(hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in answers)).hexdigest())
"""


@pytest.mark.parametrize(("seed", "merge"), [(11, None), (12, True), (13, False)])
def test_compiled_and_plain_kernels_give_the_same_answers(seed, merge):
    """The same changes with ``NUMBA_DISABLE_JIT=1`` and without: every answer, and the
    lists' pieces, bit for bit."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[2])
    code = _DIGEST.format(root=root, seed=seed, merge=merge)
    digests = []
    for disabled in ("0", "1"):
        env = {**os.environ, "NUMBA_DISABLE_JIT": disabled}
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
        digests.append(out.stdout.strip())
    assert digests[0] == digests[1]
    assert len(digests[0]) == 64
