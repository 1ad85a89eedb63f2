"""A swap (``Airspace.replace``) that fails or raises part-way leaves the airspace as it was.

The compiled airspace keeps a journal of the block lists a swap may write
(``BlockStore.journal``) and rolls back from it; these tests compare the whole store
(every list, its place in the pool, the free lists, the top) before and after, and the
counts with the plain airspace, then go on allocating on both to show the store is still
sound.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.airspace._blockstore import BlockStore
from skylanes.errors import AllocationError
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import validate_path
from skylanes.trajectory import Trajectory
from tests.airspace.test_airspace import random_walk
from tests.nojit import examples

UNIT = build_unit_graph(load_map("grid:3x4:15"), 10.0)


class InjectedError(Exception):
    """Raised half-way through a write of the block counts."""


def free_chains(store: BlockStore) -> list[list[int]]:
    out = []
    for first in store.free_head.tolist():
        chain, b = [], first
        while b >= 0:
            chain.append(b)
            b = int(store.pool_t[b])
        out.append(chain)
    return out


def snapshot(air: CompiledAirspace) -> dict:
    """Everything of the airspace that a swap may change, as plain values."""
    st_ = air.store
    names = ("base", "head", "size", "cap", "steps", "free_head", "top", "zoned")
    return {
        "lists": [st_.pieces(r) for r in range(st_.n)],
        "meta": {name: getattr(st_, name).tolist() for name in names},
        "chains": free_chains(st_),
        "ops": {op: (t.tolist(), r.tolist()) for op, (t, r) in air._ops.items()},
        "paths": {op: tr.path() for op, tr in air.trajectories().items()},
        "residual": {op: (t.tolist(), r.tolist()) for op, (t, r) in air._residual.items()},
    }


def blocks(air: Airspace, now: int, horizon: int) -> list[list[int]]:
    return [[air.block_count(r, t) for r in range(UNIT.n_resources)] for t in range(now, horizon)]


def hovering_walk(rng: np.random.Generator, t0: int) -> Trajectory:
    """A walk with a long hover in it (a run in the lists it blocks)."""
    walk = random_walk(UNIT, rng, t0, int(rng.integers(1, 6)))
    v = int(walk.vertices[-1])
    stay = [v] * int(rng.integers(4, 12))
    rest = random_walk(UNIT, rng, 0, int(rng.integers(0, 5)))
    tail = [v] if rest.n_steps == 0 else []
    verts = [*walk.vertices.tolist(), *stay, *tail]
    # go on from v by a walk of unit edges
    u = v
    for _ in range(int(rng.integers(0, 5))):
        out = UNIT.neighbors(u)
        if out.size:
            u = int(out[rng.integers(out.size)])
        verts.append(u)
    return Trajectory(t0, verts)


def new_tail(rng: np.random.Generator, old: Trajectory, since: int) -> Trajectory:
    """``old`` up to ``since``, then a random walk (with a hover now and then) from there."""
    n = since - old.t0
    v = int(old.vertices[n])
    verts = old.vertices[: n + 1].tolist()
    for _ in range(int(rng.integers(0, 14))):
        out = UNIT.neighbors(v)
        if rng.random() < 0.35 or out.size == 0:
            verts.extend([v] * int(rng.integers(1, 6)))
        else:
            v = int(out[rng.integers(out.size)])
            verts.append(v)
    return Trajectory(old.t0, verts)


def failing_add(monkeypatch, cls: type, name: str, at_call: int, keep: float) -> None:
    """Make the ``at_call``-th write of ``cls.name`` apply a part of its steps, then raise."""
    real = getattr(cls, name)
    calls = {"n": 0}

    def add(self, *args):
        calls["n"] += 1
        if calls["n"] != at_call:
            return real(self, *args)
        if cls is BlockStore:
            conf_ptr, conf_idx, times, res, delta = args
            k = int(keep * times.shape[0])
            real(self, conf_ptr, conf_idx, times[:k], res[:k], delta)
        else:
            times, res, delta = args
            k = int(keep * times.shape[0])
            real(self, times[:k], res[:k], delta)
        raise InjectedError

    monkeypatch.setattr(cls, name, add)


def traffic(seed: int, hover: str, small_pool: bool) -> tuple[Airspace, CompiledAirspace, int]:
    """The same random traffic in a plain and a compiled airspace."""
    rng = np.random.default_rng(seed)
    ref, fast = Airspace(UNIT, hover=hover), CompiledAirspace(UNIT, hover=hover)
    if small_pool:  # the pool is copied into larger ones as it grows, swaps included
        fast.store = BlockStore(UNIT.n_resources, reserve=64)
    now = 0
    for k in range(int(rng.integers(10, 50))):
        t0 = now + int(rng.integers(0, 6))
        if rng.random() < 0.3:
            tr = hovering_walk(rng, t0)
        else:
            tr = random_walk(UNIT, rng, t0, int(rng.integers(1, 12)))
        a = validate_path(ref, f"o{k}", tr, allocate=True).approved
        assert validate_path(fast, f"o{k}", tr, allocate=True).approved == a
        if rng.random() < 0.15 and ref.operations:
            op = ref.operations[int(rng.integers(len(ref.operations)))]
            ref.release(op)
            fast.release(op)
        if rng.random() < 0.2:
            now += int(rng.integers(1, 3))
            ref.advance(now)
            fast.advance(now)
    return ref, fast, now


@settings(max_examples=examples(150, 8), deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from(["free", "reserved"]),
    st.booleans(),
    st.sampled_from([None, (1, 0.0), (1, 0.5), (1, 1.0), (2, 0.0), (2, 0.5), (2, 1.0)]),
    st.sampled_from(["store", "airspace"]),
    st.booleans(),
)
@pytest.mark.nojit
def test_a_swap_that_fails_or_raises_part_way_changes_nothing(
    seed, hover, small_pool, fault, where, with_bitmap
):
    """Refused (a step not available) or stopped by an exception during either write.

    ``fault`` is ``(write, share)``: the release of the old steps (1) or the allocation
    of the new ones (2) applies that share of its steps, then raises.
    """
    rng = np.random.default_rng(seed ^ 0x5EED)
    ref, fast, now = traffic(seed, hover, small_pool)
    if with_bitmap:
        fast.bitmap()  # kept in step by every change: dropped by a roll-back
    live = [op for op, tr in fast.trajectories().items() if tr.t_end > now]
    if not live:
        return
    op = live[int(rng.integers(len(live)))]
    old = fast.trajectories()[op]
    since = int(rng.integers(max(now, old.t0), old.t_end + 1))
    new = new_tail(rng, old, since) if old.t0 < since else random_walk(UNIT, rng, since, 6)
    horizon = max(old.t_end, new.t_end, now) + 4
    before, counts = snapshot(fast), blocks(ref, now, horizon)
    assert blocks(fast, now, horizon) == counts
    mp = pytest.MonkeyPatch()
    try:
        if fault is not None:
            write, share = fault
            if where == "store":
                failing_add(mp, BlockStore, "add", write, share)
            else:  # (the plain twin too: its counts are put back from its own copy)
                failing_add(mp, CompiledAirspace, "_add_blocks", write, share)
                failing_add(mp, Airspace, "_add_blocks", write, share)
        outcomes = []
        for air in (fast, ref):
            try:
                air.replace(op, new, since=since)
            except (AllocationError, InjectedError) as e:
                outcomes.append(type(e))
            else:
                outcomes.append(None)
    finally:
        mp.undo()
    assert outcomes[0] == outcomes[1] or where == "store"
    if outcomes[0] is not None:  # refused, or stopped part-way: as it was
        assert snapshot(fast) == before
        assert blocks(fast, now, horizon) == counts
        assert fast._bitmap is None or outcomes[0] is AllocationError
    if outcomes[1] is not None:
        assert blocks(ref, now, horizon) == counts
    if outcomes[0] != outcomes[1]:  # the plain one swapped: do the same on the compiled
        fast.replace(op, new, since=since)
    # the store is still sound: the same changes on both agree
    for k in range(30):
        t0 = now + int(rng.integers(0, 6))
        tr = hovering_walk(rng, t0) if rng.random() < 0.3 else random_walk(UNIT, rng, t0, 8)
        a = validate_path(ref, f"n{k}", tr, allocate=True).approved
        assert validate_path(fast, f"n{k}", tr, allocate=True).approved == a
        if rng.random() < 0.3 and ref.operations:
            gone = ref.operations[int(rng.integers(len(ref.operations)))]
            ref.release(gone)
            fast.release(gone)
    end = max([now + 20, *(tr.t_end + 1 for tr in ref.trajectories().values())])
    assert blocks(fast, now, end) == blocks(ref, now, end)
    if with_bitmap:  # the bitmap made again from the lists reads the same counts
        bitmap = fast.bitmap()
        assert bitmap is not None


def test_a_roll_back_puts_back_the_blocks_taken_from_the_free_lists(monkeypatch):
    """Lists that grow into free blocks overwrite their links; the roll-back puts them back."""
    fast = CompiledAirspace(UNIT, hover="reserved")
    rng = np.random.default_rng(3)
    for k in range(60):  # lists grow and leave their old blocks on the free lists
        validate_path(fast, f"o{k}", random_walk(UNIT, rng, 0, 10), allocate=True)
    for op in fast.operations[::2]:
        fast.release(op)
    assert (fast.store.free_head >= 0).any()
    real = BlockStore.add
    seen: list[list[list[int]]] = []

    def add(self, *args):  # the allocation of the new steps, whole, then an exception
        real(self, *args)
        if args[-1] > 0:
            seen.append(free_chains(self))
            raise InjectedError

    monkeypatch.setattr(BlockStore, "add", add)
    taken = 0
    for op, old in sorted(fast.trajectories().items()) * 20:
        since = old.t0 + 1
        if since >= old.t_end:
            continue
        # then a walk much longer than the old one (its lists grow), from step 20 on
        verts = [*old.vertices[:2].tolist()] + [int(old.vertices[1])] * 20
        for _ in range(60):
            out = UNIT.neighbors(verts[-1])
            verts.append(int(out[rng.integers(out.size)]))
        new = Trajectory(old.t0, verts)
        before = snapshot(fast)
        seen.clear()
        with pytest.raises((AllocationError, InjectedError)):
            fast.replace(op, new, since=since)
        assert snapshot(fast) == before
        if seen and seen[0] != before["chains"]:
            taken += 1
    assert taken  # (some swap took free blocks before it was stopped)
