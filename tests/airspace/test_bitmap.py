"""The occupancy bitmap answers every lookup exactly as the block lists do."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import CompiledAirspace
from skylanes.airspace import _bitmap as bm
from skylanes.airspace import _blockstore as bs
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners.fast import fast_plan
from skylanes.requests import GroupRequest
from tests.airspace.test_airspace import random_walk
from tests.nojit import examples

UNIT = build_unit_graph(load_map("grid:3x4:15"), 10.0)


def lists_and_bits_agree(air: CompiledAirspace, first: int, last: int) -> None:
    """Every lookup of the bitmap at every resource and step of ``[first, last]``."""
    st_ = air.store
    lists = (st_.head, st_.size, st_.pool_t)
    bitmap = air.bitmap()
    both = (bitmap.bits, bitmap.meta, *lists)
    for r in range(UNIT.n_resources):
        for t in range(first, last + 1):
            where = (r, t, bitmap.meta.tolist())
            blocked = bs.count_at(*lists, st_.pool_c, r, t) > 0
            assert bm.q_blocked(*both, st_.pool_c, r, t) == blocked, where
            assert bm.q_next_blocked(*both, r, t) == bs.next_blocked(*lists, r, t), where
            assert bm.q_next_free(*both, r, t) == bs.next_free(*lists, r, t), where
            assert bm.q_prev_blocked(*both, r, t) == bs.prev_blocked(*lists, r, t), where
            assert bm.q_interval_at(*both, st_.pool_c, r, t) == bs.interval_at(*lists, r, t), where


@settings(max_examples=examples(60, 3), deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from(["free", "reserved"]),
    st.sampled_from([(64, 128), (64, 4096), (8192, 1 << 20)]),
)
@pytest.mark.nojit
def test_lookups_match_the_lists_through_allocations_releases_and_advances(seed, hover, window):
    """Small windows make the lookups cross into the lists, grow and shift the window."""
    min_steps, max_steps = window
    rng = np.random.default_rng(seed)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bm, "MIN_STEPS", min_steps)
        mp.setattr(bm, "MAX_STEPS", max_steps)
        now = int(rng.integers(-150, 150))  # (steps may be negative)
        air = CompiledAirspace(UNIT, hover=hover, now=now)
        made_at = int(rng.integers(0, 40))  # the bitmap is made from the lists then
        for k in range(70):
            if k >= made_at and air._bitmap is None:  # (again after a clear)
                air.bitmap()
            if k > made_at and rng.random() < 0.1:  # the bitmap kept so far, around now
                first = now + int(rng.integers(-3, 40))
                lists_and_bits_agree(air, first, first + 30)
            action = rng.random()
            if action < 0.6:
                # mostly soon, now and then far ahead (past twice the window: lists only)
                lead = (
                    int(rng.integers(0, 8)) if rng.random() < 0.9 else int(rng.integers(60, 400))
                )
                tr = random_walk(UNIT, rng, now + lead, int(rng.integers(1, 12)))
                air.try_allocate(f"o{k}", tr)
            elif action < 0.8 and air.operations:
                op = air.operations[int(rng.integers(len(air.operations)))]
                since = now + int(rng.integers(0, 4)) if rng.random() < 0.5 else None
                air.release(op, since=since)
            elif action < 0.97:
                now += int(rng.integers(1, 30))
                air.advance(now)
            elif action < 0.985:
                air.store.shrink()  # (the simulator compacts the pool now and then)
            else:
                air.clear()
        lists_and_bits_agree(air, now - 3, now + 300)


def test_the_window_grows_for_nearby_traffic_and_leaves_the_far_future_to_the_lists(monkeypatch):
    monkeypatch.setattr(bm, "MIN_STEPS", 64)
    air = CompiledAirspace(UNIT, hover="reserved")
    first = air.bitmap()
    assert first.end == 64
    air.allocate("near", random_walk(UNIT, np.random.default_rng(1), 100, 10))
    grown = air.bitmap()
    assert grown is not first
    assert grown.end == 128  # twice as long
    air.allocate("far", random_walk(UNIT, np.random.default_rng(2), 5000, 10))
    assert air.bitmap() is grown  # (5,000 is past twice the window: the lists hold it)
    lists_and_bits_agree(air, 0, 200)
    lists_and_bits_agree(air, 4990, 5020)


def test_advancing_shifts_the_rows_by_whole_words(monkeypatch):
    monkeypatch.setattr(bm, "MIN_STEPS", 256)
    air = CompiledAirspace(UNIT, hover="reserved")
    rng = np.random.default_rng(5)
    for k in range(12):
        air.try_allocate(f"o{k}", random_walk(UNIT, rng, 20 * k + 1, 15))
    bitmap = air.bitmap()
    assert (int(bitmap.meta[bm.B0]), bitmap.end) == (0, 256)
    air.advance(70)  # a quarter is 64 steps: one word is dropped
    assert (int(bitmap.meta[bm.B0]), bitmap.end) == (64, 320)
    lists_and_bits_agree(air, 60, 330)
    air.advance(10_000)  # past the whole window
    assert int(bitmap.meta[bm.B0]) == 10_000 - 10_000 % 64
    lists_and_bits_agree(air, 9_990, 10_100)


def test_lookups_cross_the_summary_words_of_a_long_window():
    """With 8,192 steps a row has 128 words and two summary words: jumps cross from one
    summary word to the next (a block 5,000 steps ahead) and back (5,000 steps after one)."""
    air = CompiledAirspace(UNIT, hover="reserved")
    rng = np.random.default_rng(4)
    air.advance(37)  # (not a multiple of 64)
    bitmap = air.bitmap()
    assert int(bitmap.meta[bm.SW]) == 2
    for k, t0 in enumerate((40, 41, 5_000, 5_070, 8_100)):
        air.try_allocate(f"o{k}", random_walk(UNIT, rng, t0, 8))
    assert air.bitmap() is bitmap  # (all within the window)
    lists_and_bits_agree(air, 37, 60)
    lists_and_bits_agree(air, 4_090, 4_110)  # next blocked: 5,000 away, prev: near 40
    lists_and_bits_agree(air, 4_990, 5_090)
    lists_and_bits_agree(air, 8_090, 8_240)  # across the window's end
    air.advance(2_100)  # a quarter past: the rows shift and the summaries are made again
    assert int(bitmap.meta[bm.B0]) == 2_048
    lists_and_bits_agree(air, 2_095, 2_110)
    lists_and_bits_agree(air, 4_990, 5_090)
    lists_and_bits_agree(air, 8_090, 8_240)


@pytest.mark.nojit
def test_a_bitmap_that_cannot_grow_is_dropped_not_left_stale(monkeypatch):
    monkeypatch.setattr(bm, "MIN_STEPS", 64)
    air = CompiledAirspace(UNIT, hover="reserved")
    air.bitmap()

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(bm, "_zeroed_words", no_memory)
    rng = np.random.default_rng(6)
    air.allocate("near", random_walk(UNIT, rng, 100, 10))  # would grow the window
    assert air._bitmap is None and "near" in air.operations
    monkeypatch.undo()
    lists_and_bits_agree(air, 95, 115)


@pytest.mark.nojit
def test_a_pickled_airspace_plans_as_the_original():
    air = CompiledAirspace(UNIT, hover="reserved")
    rng = np.random.default_rng(9)
    for k in range(10):
        air.try_allocate(f"o{k}", random_walk(UNIT, rng, int(rng.integers(0, 10)), 12))
    request = GroupRequest(((0,), (UNIT.n_vertices - 1,)), 1, operation_id="p")
    before = fast_plan(air, request, semantics="skylanes", allocate=False)
    copy = pickle.loads(pickle.dumps(air))
    assert copy._bitmap is None  # made again when asked
    after = fast_plan(copy, request, semantics="skylanes", allocate=False)
    assert after.trajectory.path() == before.trajectory.path()
    assert air.copy().bitmap() is not air.bitmap()


def test_a_copy_takes_its_own_bitmap_along() -> None:
    rng = np.random.default_rng(4)
    air = CompiledAirspace(UNIT)
    for k in range(6):
        tr = random_walk(UNIT, rng, int(rng.integers(0, 5)), 12)
        if air.fits(tr):
            air.allocate(f"a{k}", tr)
    original = air.bitmap()
    before = original.bits.copy()
    other = air.copy()
    assert isinstance(other, CompiledAirspace)
    assert other._bitmap is not None and other._bitmap is not original
    other.release(other.operations[0])
    for k in range(20):
        tr = random_walk(UNIT, rng, 1, 12)
        if other.fits(tr):
            other.allocate(f"b{k}", tr)
            break
    lists_and_bits_agree(other, 0, 30)  # kept in step with the copy's changes
    assert np.array_equal(air.bitmap().bits, before)  # and the original's untouched
    lists_and_bits_agree(air, 0, 30)
