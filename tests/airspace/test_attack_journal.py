"""Attacks on the swap's journal roll-back and the zone-free lists kept in step.

Independent of the store's own reports: the state before a swap is a plain snapshot of
every list, its place, the free lists, the top (``snapshot``), and an occupancy book of
``(resource, step)`` rebuilt from the trajectories held through the unit graph's conflict
sets gives every block count the airspace must read.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections import Counter
from typing import TYPE_CHECKING

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import CompiledAirspace
from skylanes.airspace import _blockstore as bs
from skylanes.airspace._blockstore import BlockStore, count_at
from skylanes.errors import AllocationError, SkylanesError
from skylanes.trajectory import Trajectory
from tests.airspace.test_airspace import random_walk
from tests.airspace.test_journal import UNIT, hovering_walk, new_tail, snapshot, traffic
from tests.nojit import examples
from tests.zones.helpers import grid, square

if TYPE_CHECKING:
    from skylanes.zones import Zone

ZUNIT = grid("grid:3x4:15", d=10.0)  # the same grid, in the zones' local frame

N_E = UNIT.n_edges
CONF = [
    UNIT.conflict_idx[UNIT.conflict_ptr[r] : UNIT.conflict_ptr[r + 1]].tolist()
    for r in range(UNIT.n_resources)
]


class InjectedFaultError(Exception):
    """An injected failure."""


def book(air: CompiledAirspace, now: int) -> Counter:
    """``(resource, step) -> count`` from the trajectories held (no zones)."""
    out: Counter = Counter()
    for op, (times, res) in air._ops.items():
        del op
        for t, r in zip(times.tolist(), res.tolist(), strict=True):
            if t >= now:
                for c in CONF[r]:
                    out[c, t] += 1
    return out


def read_all(air: CompiledAirspace, now: int, horizon: int) -> Counter:
    out: Counter = Counter()
    for t in range(now, horizon):
        for r in range(UNIT.n_resources):
            k = air.block_count(r, t)
            if k:
                out[r, t] = k
    return out


def horizon_of(air: CompiledAirspace, now: int) -> int:
    return max([now + 30, *(tr.t_end + 2 for tr in air.trajectories().values())])


def fail_at(
    monkeypatch, target, name: str, k: int, exc: BaseException, *, after: bool = False
) -> dict:
    """Make the ``k``-th call of ``target.name`` raise ``exc`` (before it, or ``after``)."""
    real = getattr(target, name)
    calls = {"n": 0}

    def wrapped(*args, **kw):
        calls["n"] += 1
        if calls["n"] == k:
            if after:
                real(*args, **kw)
            raise exc
        return real(*args, **kw)

    monkeypatch.setattr(target, name, wrapped)
    return calls


def swap_case(seed: int, hover: str):
    rng = np.random.default_rng(seed ^ 0xA77AC)
    _, fast, now = traffic(seed, hover, True)
    live = [op for op, tr in fast.trajectories().items() if tr.t_end > now]
    if not live:
        return None
    op = live[int(rng.integers(len(live)))]
    old = fast.trajectories()[op]
    since = int(rng.integers(max(now, old.t0), old.t_end + 1))
    if old.t0 < since:
        new = new_tail(rng, old, since)
        # long hovers far apart: many runs, the lists grow (and move) more than once
        v = int(new.vertices[-1])
        verts = [*new.vertices.tolist()]
        for _ in range(int(rng.integers(0, 6))):
            verts += [v] * int(rng.integers(3, 9))
            out = UNIT.neighbors(v)
            v = int(out[rng.integers(out.size)])
            verts.append(v)
        new = Trajectory(new.t0, verts)
    else:
        new = hovering_walk(rng, since)
    return fast, now, op, new, since


@settings(max_examples=examples(40, 6), deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from(["free", "reserved"]),
    st.sampled_from(["_reserve", "apply", "allocate_merged", "journal_take"]),
    st.integers(1, 4),
    st.sampled_from([MemoryError, InjectedFaultError, KeyboardInterrupt]),
    st.sampled_from([None, True, False]),
    st.booleans(),
)
def test_a_fault_in_a_kernel_or_the_pool_growth_leaves_the_store_exactly(
    seed, hover, where, k, exc, merge, after
):
    """The ``k``-th call of a kernel wrapper (or of the pool's reservation) raises.

    Before it does anything, or (``after``) once it has done all of it; allocations
    merged into the lists or applied entry by entry (``merge``).
    """
    case = swap_case(seed, hover)
    if case is None:
        return
    fast, now, op, new, since = case
    if merge is not None:
        fast.store.merge = merge
    fast.bitmap()
    before = snapshot(fast)
    horizon = max(horizon_of(fast, now), new.t_end + 2)
    counts = read_all(fast, now, horizon)
    assert counts == book(fast, now)
    mp = pytest.MonkeyPatch()
    try:
        # the store's module calls its kernels by name: patch them there
        fail_at(mp, bs, where, k, exc("injected"), after=after)
        raised = None
        try:
            fast.replace(op, new, since=since)
        except (AllocationError, InjectedFaultError, MemoryError, KeyboardInterrupt) as e:
            raised = e
    finally:
        mp.undo()
    if raised is not None:
        assert snapshot(fast) == before
        assert read_all(fast, now, horizon) == counts
    else:  # swapped whole: the book of the trajectories says what it holds
        assert read_all(fast, now, horizon) == book(fast, now)
    # still sound: more changes read as the book says
    rng = np.random.default_rng(seed)
    for j in range(15):
        tr = hovering_walk(rng, now + int(rng.integers(0, 5)))
        with contextlib.suppress(SkylanesError):
            fast.allocate(f"x{j}", tr)
        if j % 4 == 3 and fast.operations:
            fast.release(fast.operations[int(rng.integers(len(fast.operations)))])
    end = horizon_of(fast, now)
    assert read_all(fast, now, end) == book(fast, now)


def _zone(rng: np.random.Generator, zid: str, now: int) -> Zone:
    x, y = int(rng.integers(0, 3)), int(rng.integers(0, 2))
    z = square(zid, 15 * x - 2, 15 * y - 2, 15 * x + 17, 15 * y + 17)
    start = now + int(rng.integers(0, 4))
    return dataclasses.replace(z, start=start, end=start + int(rng.integers(3, 30)))


def zone_traffic(rng: np.random.Generator, hover: str) -> tuple[CompiledAirspace, int]:
    fast = CompiledAirspace(ZUNIT, hover=hover)
    fast.store = BlockStore(ZUNIT.n_resources, reserve=64)
    now = int(rng.integers(0, 4))
    fast.advance(now)
    for k in range(int(rng.integers(10, 40))):
        t0 = now + int(rng.integers(0, 6))
        tr = hovering_walk(rng, t0) if rng.random() < 0.3 else random_walk(ZUNIT, rng, t0, 9)
        with contextlib.suppress(SkylanesError):
            fast.allocate(f"o{k}", tr)
    return fast, now


def zone_free(air: CompiledAirspace, ids, now: int, horizon: int) -> dict:
    lists = air.zone_free_lists(ids)
    out = {}
    for r in np.flatnonzero(lists.zmap >= 0).tolist():
        row = int(lists.zmap[r])
        out[r] = [
            int(count_at(lists.head, lists.size, lists.pool_t, lists.pool_c, row, t))
            for t in range(now, horizon)
        ]
    return out


@settings(max_examples=examples(30, 5), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["free", "reserved"]), st.integers(1, 6))
def test_the_zone_free_lists_kept_follow_failed_swaps_and_zone_changes(seed, hover, k):
    """Kept lists after refused / part-way swaps, zones added and removed, equal fresh ones.

    And equal the book of the trajectories (the zones taken out leave only operations).
    """
    rng = np.random.default_rng(seed)
    fast, now = zone_traffic(rng, hover)
    try:
        fast.add_zone(_zone(rng, "z1", now))
        fast.add_zone(_zone(rng, "z2", now))
    except SkylanesError:
        return
    horizon = horizon_of(fast, now) + 10
    zone_free(fast, None, now, horizon)  # kept from here on
    for step in range(12):
        live = [op for op, tr in fast.trajectories().items() if tr.t_end > now]
        action = rng.integers(4)
        if action == 0 and live:
            op = live[int(rng.integers(len(live)))]
            old = fast.trajectories()[op]
            since = int(rng.integers(max(now, old.t0), old.t_end + 1))
            new = new_tail(rng, old, since) if old.t0 < since else hovering_walk(rng, since)
            mp = pytest.MonkeyPatch()
            try:
                if step % 2:
                    fail_at(mp, BlockStore, "add", k, InjectedFaultError())
                fast.replace(op, new, since=since, through=("z1", "z2"))
            except (AllocationError, InjectedFaultError):
                pass
            finally:
                mp.undo()
        elif action == 1:
            with contextlib.suppress(SkylanesError):
                fast.allocate(f"n{step}", hovering_walk(rng, now + 1), through=("z1",))
        elif action == 2 and live:
            fast.release(live[int(rng.integers(len(live)))])
        else:
            zid = f"w{step}"
            try:
                fast.add_zone(_zone(rng, zid, now))
            except SkylanesError:
                continue
            if rng.random() < 0.5:
                fast.remove_zone(zid)
        horizon = max(horizon, horizon_of(fast, now) + 10)
        kept = zone_free(fast, None, now, horizon)
        fresh = zone_free(fast.copy(), None, now, horizon)
        assert kept == fresh, step
        ops = book(fast, now)
        for r, counts in kept.items():
            assert counts == [ops[r, t] for t in range(now, horizon)], (step, r)
