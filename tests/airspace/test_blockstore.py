"""Kernels of the compiled block store against plain compositions of its simplest ones."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import _blockstore as bs
from tests.airspace.test_holds import check_lists
from tests.nojit import examples

pytestmark = pytest.mark.nojit

N = 3  # resources; each conflicts only with itself, so the entries are what we add
CONF_PTR = np.arange(N + 1, dtype=np.int64)
CONF_IDX = np.arange(N, dtype=np.int32)


HOLDS = st.tuples(st.integers(0, N - 1), st.integers(0, 60), st.sampled_from([1, 1, 1, 2, 5, 9]))
"""``(resource, step, steps)``: a step, or a hold of one resource (runs from 4 steps)."""


def hold(store: bs.BlockStore, r: int, t: int, k: int) -> None:
    store.add(CONF_PTR, CONF_IDX, np.arange(t, t + k), np.full(k, r), +1)


def interval_reference(store: bs.BlockStore, r: int, t: int) -> tuple[int, int]:
    args = (store.head, store.size, store.pool_t)
    if store.count(r, t) == 0:
        return bs.next_blocked(*args, r, t), bs.prev_blocked(*args, r, t) + 1
    if store.count(r, t - 1) == 0:
        return t, bs.prev_blocked(*args, r, t - 1) + 1
    return t, -(t + 2)


@settings(max_examples=examples(80, 20), deadline=None)
@given(st.lists(HOLDS, max_size=80))
def test_interval_at_is_one_search_for_three(entries):
    store = bs.BlockStore(N, reserve=64)
    for r, t, k in entries:  # adding the same step twice counts twice
        hold(store, r, t, k)
    for r in range(N):
        for t in range(1, 64):
            assert bs.interval_at(store.head, store.size, store.pool_t, r, t) == (
                interval_reference(store, r, t)
            ), (r, t)


def test_pool_without_lazy_reservations_starts_small_and_grows(monkeypatch):
    """Where memory cannot be reserved lazily, the pool is real: small first, then copies."""
    monkeypatch.setattr(bs.sys, "platform", "elsewhere")
    store = bs.BlockStore(N, reserve=1 << 40)
    assert store.pool_t.shape[0] == bs._EAGER_MAX  # not a terabyte
    small = bs.BlockStore(N, reserve=8)
    rng = np.random.default_rng(3)
    added: dict[tuple[int, int], int] = {}
    for _ in range(300):
        r, t = int(rng.integers(N)), int(rng.integers(0, 400))
        small.add(CONF_PTR, CONF_IDX, np.array([t]), np.array([r]), +1)
        added[r, t] = added.get((r, t), 0) + 1
    assert small.grown >= 2
    for (r, t), count in added.items():
        assert small.count(r, t) == count
    assert small.copy().count(*next(iter(added))) == next(iter(added.values()))


def test_a_pool_that_cannot_grow_any_more_says_so(monkeypatch):
    monkeypatch.setattr(bs.sys, "platform", "elsewhere")
    monkeypatch.setattr(bs, "_RESERVE_MAX", 64)  # stands for 2**31 - 1
    store = bs.BlockStore(N, reserve=8)

    def fill() -> None:
        for t in range(1000):
            store.add(CONF_PTR, CONF_IDX, np.array([t]), np.array([t % N]), +1)

    with pytest.raises(bs.AirspaceFullError, match="block pool is full"):
        fill()
    assert store.pool_t.shape[0] <= 64
    assert store.pool_t.dtype == np.int32


@settings(max_examples=examples(60, 4), deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_merged_allocation_equals_shifted(seed):
    """One merge per list and one shift per step give the same lists, long ones included
    (many steps into one list at once, several doublings, stale steps dropped)."""
    rng = np.random.default_rng(seed)
    n = 6
    conf = [sorted({r, (r + 1) % n, int(rng.integers(n))}) for r in range(n)]
    ptr = np.array([0, *np.cumsum([len(c) for c in conf])], dtype=np.int64)
    idx = np.array([c for cs in conf for c in cs], dtype=np.int32)
    stores = [bs.BlockStore(n), bs.BlockStore(n)]
    stores[0].merge, stores[1].merge = False, True
    now = 0
    for _ in range(40):
        t0 = now + int(rng.integers(0, 50))
        length = int(rng.integers(1, 120))
        times = np.arange(t0, t0 + length, dtype=np.int64)
        res = rng.integers(0, n, length).astype(np.int64)
        if rng.random() < 0.3:
            res[:] = res[0]  # a long hover: many steps into the same lists at once
        elif rng.random() < 0.4:  # resources used at the same step (one list gets a step twice)
            times = np.sort(rng.integers(t0, t0 + length, length)).astype(np.int64)
        for s in stores:
            s.add(ptr, idx, times, res, +1)
        if rng.random() < 0.2:
            now += int(rng.integers(1, 40))
            for s in stores:
                s.advance(now)
        for s in stores:
            check_lists(s)
        for r in range(n):
            # (stale steps may be dropped at other times, and runs across now cut there)
            for t in range(now, now + 400):
                assert stores[0].count(r, t) == stores[1].count(r, t)


@settings(max_examples=examples(80, 20), deadline=None)
@given(
    st.lists(HOLDS, max_size=120),
    st.lists(st.integers(0, 70), min_size=1, max_size=12),
)
def test_lookups_from_a_hint_equal_the_full_searches(entries, steps):
    """Queries at later and later steps, each searched on from where the last one ended."""
    store = bs.BlockStore(N, reserve=64)
    for r, t, k in entries:
        hold(store, r, t, k)
    args = (store.head, store.size, store.pool_t)
    for r in range(N):
        i = int(store.head[r])  # the list's start is a valid hint for any step
        j = k = i
        free = -1
        for t in sorted(steps):
            i = bs.lower_bound_from(*args, r, t, i)
            assert i == bs.lower_bound(*args, r, t)
            # (next_free's hint holds for steps from the free one on, as the planner asks)
            free, j = bs.next_free_from(*args, r, max(t, free), j)
            assert free == bs.next_free(*args, r, t)
            assert j == bs.lower_bound(*args, r, free)  # a valid hint for what follows
            w_end, iid, k = bs.interval_at_from(*args, r, t, k)
            assert (w_end, iid) == bs.interval_at(*args, r, t)
            assert k == bs.lower_bound(*args, r, t)


def _conflicts(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    conf = [sorted({r, (r + 1) % n, int(rng.integers(n))}) for r in range(n)]
    ptr = np.array([0, *np.cumsum([len(c) for c in conf])], dtype=np.int64)
    return ptr, np.array([c for cs in conf for c in cs], dtype=np.int32)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([False, True]))
def test_the_room_estimates_bound_what_allocations_take(seed, merge):
    """``demand`` bounds what one allocation takes from the top of the pool, and
    ``growth_bound`` of a batch's entries bounds the batch; each allocation's own
    estimate, plus what the batch took before it, stays within twice the batch's."""
    rng = np.random.default_rng(seed)
    n = 5
    ptr, idx = _conflicts(rng, n)
    store = bs.BlockStore(n, reserve=1 << 16)
    store.merge = merge
    starts, lengths = rng.integers(0, 300, 12).tolist(), rng.integers(1, 200, 12).tolist()
    steps = [
        (np.arange(t, t + k, dtype=np.int64), rng.integers(0, n, k).astype(np.int64))
        for t, k in zip(starts, lengths, strict=True)
    ]
    for _, res in steps:  # long holds (hovers) among the flights, some cut by others
        if rng.random() < 0.4:
            first = int(rng.integers(len(res)))
            res[first : first + int(rng.integers(1, 120))] = res[first]
    for times, res in steps[:4]:  # some lists with entries first
        store.add(ptr, idx, times, res, +1)
    batch = steps[4:]
    pairs: dict[int, set[int]] = {}
    for times, res in batch:
        for t, r in zip(times.tolist(), res.tolist(), strict=True):
            for c in idx[ptr[r] : ptr[r + 1]].tolist():
                pairs.setdefault(c, set()).add(t)
    lists = np.array(sorted(pairs), dtype=np.int64)
    bound = store.growth_bound(lists, np.array([len(pairs[c]) for c in lists.tolist()]))
    start = store.pool_used()
    for times, res in batch:
        estimate = store.demand(ptr, idx, times, res, +1)
        before = store.pool_used()
        assert before - start + estimate <= 2 * bound
        store.add(ptr, idx, times, res, +1)
        assert store.pool_used() - before <= estimate
    assert store.pool_used() - start <= bound


def test_a_long_hover_into_long_lists_is_estimated_once_per_list():
    """Once per list, not once per step and list: the estimate of a dwell of 2,000
    steps across a list that already holds 2,000 separate ones (1,000 gaps to fill) is a
    few blocks, not steps x lists x cap."""
    store = bs.BlockStore(N, reserve=1 << 16)
    store.add(CONF_PTR, CONF_IDX, np.arange(0, 4000, 2), np.zeros(2000, np.int64), +1)
    estimate = store.demand(CONF_PTR, CONF_IDX, np.arange(1, 2001), np.zeros(2000, np.int64), +1)
    assert 3000 <= estimate <= 2 * 4096
    dwell = np.zeros(1000, dtype=np.int64)
    lists, added = bs.touched_lists(CONF_PTR, CONF_IDX, dwell)
    assert lists.tolist() == [0]
    assert added.tolist() == [1000]
