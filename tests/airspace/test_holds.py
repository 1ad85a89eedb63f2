"""Long holds stored as runs answer every lookup exactly as one entry per step would.

The brute force is the model itself: a count per ``(resource, step)``, and each lookup
read off those counts step by step. The block lists and the bitmap must answer the same
at every step from ``now`` on (before ``now`` a list may still hold dropped steps: only
what the model says there, that nothing counts any more, is checked).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.airspace import _bitmap as bm
from skylanes.airspace import _blockstore as bs
from skylanes.graph import build_unit_graph, load_map
from skylanes.trajectory import Trajectory
from tests.airspace.test_airspace import random_walk
from tests.nojit import examples

UNIT = build_unit_graph(load_map("grid:3x4:15"), 10.0)
BIG = bs.BIG


def check_lists(store: bs.BlockStore) -> None:
    """The lists are well formed: sorted disjoint pieces, runs long, counts and steps right."""
    for r in range(store.n):
        pieces = store.pieces(r)
        held = 0
        last_seen = -BIG
        for first, last, count in pieces:
            assert first > last_seen, (r, pieces)
            assert count > 0, (r, pieces)
            assert first == last or last - first + 1 >= bs.RUN_MIN, (r, pieces)
            held += last - first + 1
            last_seen = last
        assert held == store.steps[r], (r, pieces, store.steps[r])
        assert store.size[r] <= store.steps[r]  # (never more slots than steps)
        assert store.base[r] <= store.head[r]
        assert store.head[r] + store.size[r] <= store.base[r] + store.cap[r]
        h, end = int(store.head[r]), int(store.head[r] + store.size[r])
        for i in range(h, end):  # the three slots of a run carry its count
            if i + 1 < end and store.pool_t[i + 1] == store.pool_t[i]:
                assert store.pool_c[i - 1] == store.pool_c[i] == store.pool_c[i + 1]


class Model:
    """The counts per ``(list, step)``, brute force."""

    def __init__(self) -> None:
        self.count: defaultdict[tuple[int, int], int] = defaultdict(int)
        self.now = 0

    def add(self, ptr: np.ndarray, idx: np.ndarray, times: np.ndarray, res, delta: int) -> None:
        for t, r in zip(times.tolist(), np.asarray(res).tolist(), strict=True):
            for c in idx[ptr[r] : ptr[r + 1]].tolist():
                self.count[c, t] += delta
                assert self.count[c, t] >= 0

    def at(self, r: int, t: int) -> int:
        return self.count.get((r, t), 0) if t >= self.now else 0


def brute(count, now: int, r: int, t: int, horizon: int) -> dict[str, object]:
    """Every lookup of ``r`` at ``t`` read off the counts (``count(r, u)``), for ``t >= now``.

    Steps from ``horizon`` on are free. ``prev`` answers ``None`` where the model has no
    blocked step from ``now`` on before ``t`` (the lists may answer any earlier step).
    """

    def blocked(u: int) -> bool:
        return u >= now and count(r, u) > 0

    nb = next((u for u in range(t, horizon) if blocked(u)), BIG)
    nf = next(u for u in range(t, horizon + 1) if not blocked(u))
    prev = next((u for u in range(t - 1, now - 1, -1) if blocked(u)), None)
    return {"count": count(r, t), "next_blocked": nb, "next_free": nf, "prev": prev}


def agree(store: bs.BlockStore, count, now: int, horizon: int, bitmap=None) -> None:
    """The lists' (and the bitmap's) lookups against the brute force at every step."""
    lists = (store.head, store.size, store.pool_t)
    for r in range(store.n):
        hint_i = hint_j = hint_k = int(store.head[r])
        free = -BIG
        for t in range(now, horizon + 1):
            want = brute(count, now, r, t, horizon)
            where = (r, t)
            got = bs.count_at(*lists, store.pool_c, r, t)
            assert got == want["count"], where
            assert bs.next_blocked(*lists, r, t) == want["next_blocked"], where
            assert bs.next_free(*lists, r, t) == want["next_free"], where
            prev = bs.prev_blocked(*lists, r, t)
            if want["prev"] is None:
                assert prev < now, where
            else:
                assert prev == want["prev"], where
            w_end, iid = bs.interval_at(*lists, r, t)
            if want["count"] == 0:
                assert w_end == want["next_blocked"], where
                assert iid == prev + 1, where
            else:
                assert w_end == t, where
                if t > now and count(r, t - 1) > 0:
                    assert iid == -(t + 2), where
                elif t > now:
                    assert iid == prev + 1, where
            # the same from hints carried along increasing steps, as the planner asks
            hint_i = bs.lower_bound_from(*lists, r, t, hint_i)
            assert hint_i == bs.lower_bound(*lists, r, t), where
            free, hint_j = bs.next_free_from(*lists, r, max(t, free), hint_j)
            assert free == want["next_free"], where
            assert bs.interval_at_from(*lists, r, t, hint_k)[:2] == (w_end, iid), where
            hint_k = bs.lower_bound(*lists, r, t)
            if bitmap is not None:
                both = (bitmap.bits, bitmap.meta, *lists)
                assert bm.q_blocked(*both, store.pool_c, r, t) == (want["count"] > 0), where
                assert bm.q_next_blocked(*both, r, t) == want["next_blocked"], where
                assert bm.q_next_free(*both, r, t) == want["next_free"], where
                assert bm.q_prev_blocked(*both, r, t) == prev, where
                assert bm.q_interval_at(*both, store.pool_c, r, t) == (w_end, iid), where


def _conflicts(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    conf = [sorted({r, (r + 1) % n, int(rng.integers(n))}) for r in range(n)]
    ptr = np.array([0, *np.cumsum([len(c) for c in conf])], dtype=np.int64)
    return ptr, np.array([c for cs in conf for c in cs], dtype=np.int32)


def _trajectory(rng: np.random.Generator, n: int, t0: int) -> tuple[np.ndarray, np.ndarray]:
    """Steps and resources: short flights, long holds, and both in one trajectory."""
    times: list[int] = []
    res: list[int] = []
    t = t0
    for _ in range(int(rng.integers(1, 4))):
        if rng.random() < 0.5:  # a hold of one resource (a hover)
            length = int(rng.integers(1, 40))
            r = int(rng.integers(n))
            times += range(t, t + length)
            res += [r] * length
            t += length
        else:  # a flight: a resource a step
            length = int(rng.integers(1, 8))
            times += range(t, t + length)
            res += rng.integers(0, n, length).tolist()
            t += length
        t += int(rng.integers(0, 3))
    return np.array(times, dtype=np.int64), np.array(res, dtype=np.int64)


@settings(max_examples=examples(120, 12), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([None, True, False]))
@pytest.mark.nojit
def test_store_with_holds_answers_as_the_counts_per_step(seed, merge):
    """Holds and flights overlapping at random (counts above one, runs cut by steps and by
    other runs), allocated, released whole or from a step on, the past dropped, the pool
    rebuilt, in random orders; every lookup at every step against the brute force, and
    each change's room estimate against what it took."""
    rng = np.random.default_rng(seed)
    n = 5
    ptr, idx = _conflicts(rng, n)
    store = bs.BlockStore(n, reserve=int(rng.choice([64, 1 << 16])))
    store.merge = merge
    model = Model()
    held: list[tuple[np.ndarray, np.ndarray]] = []
    now = 0
    for _ in range(int(rng.integers(5, 30))):
        action = rng.random()
        if action < 0.5:
            times, res = _trajectory(rng, n, now + int(rng.integers(0, 30)))
            change = (ptr, idx, times, res, +1)
            estimate = store.demand(*change)
            before = store.pool_used()
            store.add(*change)
            assert store.pool_used() - before <= estimate
            model.add(*change)
            held.append((times, res))
        elif action < 0.75 and held:
            times, res = held.pop(int(rng.integers(len(held))))
            cut = max(now, int(times[0]) + int(rng.integers(0, len(times) + 1)))
            keep = times >= cut  # (release with since: the steps before cut stay)
            change = (ptr, idx, times[keep], res[keep], -1)
            estimate = store.demand(*change)
            before = store.pool_used()
            store.add(*change)
            assert store.pool_used() - before <= estimate
            model.add(*change)
        elif action < 0.92:
            now += int(rng.integers(1, 20))
            store.advance(now)
            model.now = now
            held = [(t, r) for t, r in held if t[-1] >= now]
        else:
            store.shrink()
        check_lists(store)
    horizon = max([now + 5, *[t + 3 for (_, t), k in model.count.items() if k]])
    agree(store, model.at, now, horizon)
    assert store.entries() == sum(1 for (_, t), k in model.count.items() if k and t >= now)
    assert store.slots() <= store.entries() + 2 * n  # (a run across now counts whole)


def hover_trajectory(rng: np.random.Generator, t0: int) -> Trajectory:
    """A flight with one or two long hovers in it."""
    verts = [int(rng.integers(UNIT.n_vertices))]
    for _ in range(int(rng.integers(1, 3))):
        for _ in range(int(rng.integers(0, 4))):
            out = UNIT.neighbors(verts[-1])
            verts.append(int(out[rng.integers(out.size)]))
        verts += [verts[-1]] * int(rng.integers(4, 60))
    return Trajectory(t0, verts)


@settings(max_examples=examples(40, 3), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([None, True, False]))
@pytest.mark.nojit
def test_airspace_with_long_hovers_answers_as_the_plain_one(seed, merge):
    """Short flights and long hovers on a grid, against the plain airspace (one count per
    step) as the oracle: every lookup of the lists and of the bitmap, at every step, with
    windows small enough that hovers cross their end."""
    rng = np.random.default_rng(seed)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bm, "MIN_STEPS", 64)
        mp.setattr(bm, "MAX_STEPS", int(rng.choice([128, 4096])))
        ref, fast = Airspace(UNIT), CompiledAirspace(UNIT, merge=merge)
        now = 0
        made_at = int(rng.integers(0, 10))
        for k in range(30):
            if k >= made_at and fast._bitmap is None:
                fast.bitmap()
            action = rng.random()
            if action < 0.55:
                t0 = now + int(rng.integers(0, 20))
                tr = (
                    hover_trajectory(rng, t0)
                    if rng.random() < 0.5
                    else random_walk(UNIT, rng, t0, int(rng.integers(1, 10)))
                )
                assert ref.try_allocate(f"o{k}", tr) == fast.try_allocate(f"o{k}", tr)
            elif action < 0.75 and ref.operations:
                op = ref.operations[int(rng.integers(len(ref.operations)))]
                since = now + int(rng.integers(0, 30)) if rng.random() < 0.5 else None
                ref.release(op, since=since)
                fast.release(op, since=since)
            elif action < 0.92:
                now += int(rng.integers(1, 30))
                ref.advance(now)
                fast.advance(now)
            elif action < 0.97:
                fast.compact()
            else:
                ref.clear()
                fast.clear()
            check_lists(fast.store)
        # (steps kept by a release with since end before now + 30)
        last = max([now + 32, *[tr.t_end for tr in ref.trajectories().values()]])
        agree(fast.store, ref.block_count, now, last + 3, fast.bitmap())


def _long_hover(t0: int, steps: int, *, ground: int = 0) -> Trajectory:
    """Ground at 1, a flight 1 -> 2, ``steps`` steps hovering at 2, back to 1, ground."""
    verts = [1] * (ground + 1) + [2] * (steps + 1) + [1] * (ground + 1)
    flags = [True] * ground + [False] * (steps + 2) + [True] * ground
    return Trajectory(t0, verts, flags)


def test_a_long_hover_takes_a_few_slots_per_list_not_one_per_step():
    """20,000 steps hovering: 3 slots in each list of the hover point's conflict set (one
    entry per step took 20,000 each), the same counts as the plain airspace, and a
    release gives them all back."""
    unit = build_unit_graph(load_map("grid:1x3:10"), 10.0)
    fast, ref = CompiledAirspace(unit), Airspace(unit)
    hover = _long_hover(5, 20_000)
    fast.allocate("h", hover)
    ref.allocate("h", hover)
    h2 = unit.n_edges + 2
    conflict_set = unit.conflict_idx[unit.conflict_ptr[h2] : unit.conflict_ptr[h2 + 1]]
    assert fast.store.entries() == sum(len(b) for b in ref._block.values())
    assert fast.store.entries() >= 20_000 * len(conflict_set)
    assert fast.store.pool_used() <= 16 * unit.n_resources
    assert fast.store.slots() <= 3 * len(conflict_set) + 2 * unit.n_resources
    for r in range(unit.n_resources):
        for t in (0, 5, 6, 7, 100, 10_000, 20_005, 20_006, 20_007, 20_008):
            assert fast.block_count(r, t) == ref.block_count(r, t), (r, t)
    fast.release("h")
    assert fast.store.entries() == fast.store.slots() == 0


def test_ground_dwells_cost_no_airspace():
    """Standing on the ground before take-off and after landing holds nothing: neither
    twin stores a step of it, however long it is."""
    unit = build_unit_graph(load_map("grid:1x3:10"), 10.0)
    used = []
    for ground in (1, 20_000):
        fast, ref = CompiledAirspace(unit), Airspace(unit)
        tr = _long_hover(0, 3, ground=ground)
        fast.allocate("g", tr)
        ref.allocate("g", tr)
        steps = sorted({t for t, _ in ref.resources(tr)})
        assert steps == list(range(ground, ground + 5))  # the flight's steps only
        assert sorted(ref._block) == steps
        used.append((fast.store.entries(), fast.store.pool_used()))
        assert fast.available(0, 0) and fast.available(0, ground + 5 + 100)
    assert used[0] == used[1]


def test_the_room_estimate_of_a_long_hover_is_a_few_blocks():
    """Into a list that holds 2,000 separate steps: a hover of 1,000 steps after them
    fits in its block (one entry per step would not), and one across them (a gap between
    every two steps to fill) at most what one entry per step would take."""
    ptr, idx = np.arange(2, dtype=np.int64), np.zeros(1, dtype=np.int32)
    store = bs.BlockStore(1, reserve=1 << 16)
    store.add(ptr, idx, np.arange(0, 4000, 2, dtype=np.int64), np.zeros(2000, np.int64), +1)
    after = store.demand(ptr, idx, np.arange(5000, 6000), np.zeros(1000, np.int64), +1)
    assert after == 0  # (2,012 slots at most: the block of 2,048 holds them)
    across = store.demand(ptr, idx, np.arange(1, 4001), np.zeros(4000, np.int64), +1)
    assert across <= 2 * 8192  # (6,000 steps at most)
    before = store.pool_used()
    store.add(ptr, idx, np.arange(1, 4001), np.zeros(4000, np.int64), +1)
    assert store.pool_used() - before <= across
    assert store.steps[0] == 4001 and store.size[0] <= store.steps[0]
