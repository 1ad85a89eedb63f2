"""The compiled airspace agrees with the plain reference airspace."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.airspace._blockstore import BlockStore
from skylanes.errors import InvalidRequestError, SkylanesError
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import validate_path
from skylanes.trajectory import Trajectory
from tests.airspace.test_airspace import random_walk
from tests.nojit import examples

UNIT = build_unit_graph(load_map("grid:3x4:15"), 10.0)


def same_state(ref: Airspace, fast: CompiledAirspace, horizon: int) -> None:
    for t in range(ref.now, horizon):
        for r in range(UNIT.n_resources):
            assert ref.block_count(r, t) == fast.block_count(r, t), (r, t)
    assert ref.operations == fast.operations


@settings(max_examples=examples(90, 6), deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from(["free", "reserved"]),
    st.sampled_from([None, True, False]),
)
@pytest.mark.nojit
def test_random_allocate_release_advance(seed, hover, merge):
    """Against the plain airspace; allocations by merge, by shift, or chosen by length."""
    rng = np.random.default_rng(seed)
    ref, fast = Airspace(UNIT, hover=hover), CompiledAirspace(UNIT, hover=hover)
    fast.store.merge = merge
    now = 0
    for k in range(80):
        action = rng.random()
        if action < 0.65:
            tr = random_walk(UNIT, rng, now + int(rng.integers(0, 6)), int(rng.integers(1, 10)))
            if rng.random() < 0.3:  # try_allocate: the same verdict as a full conflict scan
                fits = ref.first_conflict(tr) is None
                assert ref.fits(tr) is fits
                assert fast.fits(tr) is fits  # (and nothing changes)
                assert ref.try_allocate(f"o{k}", tr) is fits
                assert fast.try_allocate(f"o{k}", tr) is fits
                assert (f"o{k}" in ref.operations) is fits  # nothing held when it does not
                continue
            a, b = (
                validate_path(ref, f"o{k}", tr, allocate=True),
                validate_path(fast, f"o{k}", tr, allocate=True),
            )
            assert a.approved == b.approved
            if not a.approved:
                assert a.conflict == b.conflict  # the same step, resources and holder
        elif action < 0.85 and ref.operations:
            op = ref.operations[int(rng.integers(len(ref.operations)))]
            assert ref.holdings(op) == fast.holdings(op)
            since = now + int(rng.integers(0, 4)) if rng.random() < 0.5 else None
            ref.release(op, since=since)  # with since: the steps before it stay in use
            fast.release(op, since=since)
        elif action < 0.98:
            now += int(rng.integers(1, 4))
            ref.advance(now)
            fast.advance(now)
        else:  # empty both (the fast one keeps its pool and reuses it)
            ref.clear()
            fast.clear()
            assert not fast.operations
            assert fast.store.entries() == 0
    same_state(ref, fast, now + 20)
    assert ref.in_use_between(now - 3, now + 20) == fast.in_use_between(now - 3, now + 20)
    for t in range(now, now + 20):
        assert ref.in_use(t) == fast.in_use(t)
    copy = fast.copy()
    assert copy.in_use_between(now, now + 20) == fast.in_use_between(now, now + 20)
    if fast.operations:
        fast.release(fast.operations[0])
        assert copy.operations != fast.operations


def test_pool_growth_and_shrink_keep_counts():
    fast = CompiledAirspace(UNIT, hover="reserved")
    fast.store = BlockStore(UNIT.n_resources, reserve=64)  # force copies into larger pools
    ref = Airspace(UNIT, hover="reserved")
    rng = np.random.default_rng(5)
    now = 0
    for k in range(400):
        tr = random_walk(UNIT, rng, now + int(rng.integers(0, 5)), int(rng.integers(1, 12)))
        assert (
            validate_path(ref, f"o{k}", tr, allocate=True).approved
            == validate_path(fast, f"o{k}", tr, allocate=True).approved
        )
        if k % 20 == 19:
            now += 5
            ref.advance(now)
            fast.advance(now)
    assert fast.store.grown >= 2
    same_state(ref, fast, now + 20)
    assert fast.store.entries() == sum(len(blocks) for t, blocks in ref._block.items() if t >= now)
    fast.store.shrink()  # drops the steps before now and the free blocks
    assert fast.store.entries() == sum(len(blocks) for blocks in ref._block.values())
    same_state(ref, fast, now + 20)
    clone = pickle.loads(pickle.dumps(fast.store))
    assert clone.pool_t.shape == fast.store.pool_t.shape
    for r in range(UNIT.n_resources):
        assert [clone.count(r, t) for t in range(now, now + 20)] == [
            fast.store.count(r, t) for t in range(now, now + 20)
        ]


def test_pool_reuses_blocks_under_steady_traffic():
    """Stationary traffic: the pool stops growing (free lists and dropped past steps)."""
    fast = CompiledAirspace(UNIT, hover="reserved")
    rng = np.random.default_rng(11)
    now, used = 0, []
    for k in range(3000):
        tr = random_walk(UNIT, rng, now + int(rng.integers(0, 4)), int(rng.integers(2, 12)))
        validate_path(fast, f"o{k}", tr, allocate=True)
        if k % 10 == 9:
            now += 2
            fast.advance(now)
        if k % 1000 == 999:
            used.append(fast.store.pool_used())
    assert used[2] <= 1.25 * used[0], used


def test_compiled_errors():
    fast = CompiledAirspace(UNIT)
    from skylanes.trajectory import Trajectory

    with pytest.raises(InvalidRequestError, match="not a unit edge"):
        fast.allocate("x", Trajectory(0, [0, 5]))
    with pytest.raises(InvalidRequestError, match="unknown unit vertex"):
        fast.allocate("x", Trajectory(0, [0, 10_000]))
    # the pool keeps int32 steps: a step beyond them is refused, and nothing is held
    from skylanes.airspace._blockstore import STEP_LIMIT

    u, v = int(UNIT.edge_src[0]), int(UNIT.edge_dst[0])
    with pytest.raises(InvalidRequestError, match="steps must lie within"):
        fast.allocate("far", Trajectory(STEP_LIMIT, [u, v]))
    assert fast.operations == []
    fast.allocate("near", Trajectory(STEP_LIMIT - 1, [u, v]))  # its one step is inside
    assert fast.block_count(0, STEP_LIMIT - 1) == 1
    assert fast.block_count(0, STEP_LIMIT - 2) == 0


@settings(max_examples=examples(80, 6), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["free", "reserved"]))
@pytest.mark.nojit
def test_allocate_all_at_once_equals_one_by_one(seed, hover):
    """A rebuild's bulk load: the same counts, owners and order as allocating in turn.

    Random walks are offered in turn to a plain airspace; the ones it accepts are then
    loaded at once into an empty compiled airspace. Offered all together, with one that
    the plain airspace refused among them, nothing is kept and the error is the one
    allocating in order gives.
    """
    rng = np.random.default_rng(seed)
    now = int(rng.integers(0, 5))
    ref = Airspace(UNIT, hover=hover, now=now)
    accepted, refused = [], []
    for k in range(int(rng.integers(1, 40))):
        walk = random_walk(UNIT, rng, now + int(rng.integers(0, 12)), int(rng.integers(1, 12)))
        stays = walk.vertices[:-1] == walk.vertices[1:]  # some of them on the ground
        tr = Trajectory(walk.t0, walk.vertices, stays & (rng.random(stays.shape[0]) < 0.5))
        if ref.try_allocate(f"o{k}", tr):
            accepted.append((f"o{k}", tr))
        else:
            refused.append((f"o{k}", tr))
    fast = CompiledAirspace(UNIT, hover=hover, now=now)
    fast.allocate_all(accepted)
    same_state(ref, fast, now + 30)
    assert fast.trajectories().keys() == ref.trajectories().keys()
    assert fast.in_use_between(now, now + 30) == ref.in_use_between(now, now + 30)
    for op, _ in accepted:
        assert fast.holdings(op) == ref.holdings(op)
    later = now + int(rng.integers(1, 15))
    ref.advance(later)  # landings are forgotten alike
    fast.advance(later)
    same_state(ref, fast, later + 30)
    if refused:
        mixed = list(accepted)
        mixed.insert(int(rng.integers(0, len(mixed) + 1)), refused[0])
        one_by_one = Airspace(UNIT, hover=hover, now=now)
        with pytest.raises(SkylanesError) as expected:
            one_by_one.allocate_all(mixed)
        assert not one_by_one.operations  # all or nothing
        empty = CompiledAirspace(UNIT, hover=hover, now=now)
        with pytest.raises(type(expected.value)) as got:
            empty.allocate_all(mixed)
        assert str(got.value) == str(expected.value)
        assert not empty.operations
        assert empty.store.entries() == 0
        assert empty.fits(refused[0][1])  # nothing is left blocked


def _hovering_walk(rng: np.random.Generator, t0: int) -> Trajectory:
    """A random walk with hovers of 1 to 12 steps (long ones are written as runs)."""
    v = int(rng.integers(UNIT.n_vertices))
    verts = [v]
    for _ in range(int(rng.integers(1, 6))):
        verts += [v] * int(rng.integers(1, 13))  # a hover
        for _ in range(int(rng.integers(1, 4))):
            out = UNIT.neighbors(v)
            v = int(out[rng.integers(out.size)])
            verts.append(v)
    stays = np.array(verts[:-1]) == np.array(verts[1:])
    return Trajectory(t0, verts, stays & (rng.random(stays.shape[0]) < 0.1))


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("hover", ["reserved", "free"])
def test_allocate_all_with_long_hovers_loads_at_once(monkeypatch, seed, hover):
    """Trajectories that hover (held as runs) are loaded at once too, as one by one.

    Loaded at once, nothing goes through :meth:`CompiledAirspace.allocate`; the counts,
    owners and order are those of allocating in turn, and the airspace goes on from there
    (a release and an allocation). Offered with one that conflicts (a hover against a
    hover or a step, before or after it), the error is the one allocating in order gives.
    """
    rng = np.random.default_rng(1000 + seed)
    ref = Airspace(UNIT, hover=hover)
    accepted, refused = [], []
    for k in range(60):
        tr = _hovering_walk(rng, int(rng.integers(0, 40)))
        (accepted if ref.try_allocate(f"o{k}", tr) else refused).append((f"o{k}", tr))
    assert refused
    fast = CompiledAirspace(UNIT, hover=hover)

    def one_by_one(*_args: object) -> None:
        msg = "allocated one by one"
        raise AssertionError(msg)

    with monkeypatch.context() as m:
        m.setattr(CompiledAirspace, "allocate", one_by_one)
        fast.allocate_all(accepted)
    if hover == "reserved":  # (a free hover holds nothing)
        assert fast.store.steps.sum() > fast.store.size.sum()  # (it holds runs)
    same_state(ref, fast, 120)
    for op, _ in accepted:
        assert fast.holdings(op) == ref.holdings(op)
    for air in (ref, fast):
        air.release(accepted[0][0])
        air.try_allocate(*refused[0])
    same_state(ref, fast, 120)
    for at in (0, len(accepted) // 2, len(accepted)):
        mixed = list(accepted)
        mixed.insert(at, refused[-1])
        plain = Airspace(UNIT, hover=hover)
        with pytest.raises(SkylanesError) as expected:
            plain.allocate_all(mixed)
        empty = CompiledAirspace(UNIT, hover=hover)
        with pytest.raises(type(expected.value)) as got:
            empty.allocate_all(mixed)
        assert str(got.value) == str(expected.value)
        assert not empty.operations
        assert empty.store.entries() == 0


def test_allocate_all_into_an_airspace_in_use_goes_one_by_one():
    rng = np.random.default_rng(5)
    fast = CompiledAirspace(UNIT, hover="reserved")
    ref = Airspace(UNIT, hover="reserved")
    first = random_walk(UNIT, rng, 0, 6)
    fast.allocate("a", first)
    ref.allocate("a", first)
    more = [(f"b{k}", random_walk(UNIT, rng, 10 + 8 * k, 5)) for k in range(3)]
    fast.allocate_all(more)
    ref.allocate_all(more)
    same_state(ref, fast, 50)
    with pytest.raises(InvalidRequestError):  # an id already held
        fast.allocate_all([("a", random_walk(UNIT, rng, 60, 3))])


@pytest.mark.parametrize("merge", [True, False])
def test_kernels_get_read_only_steps(monkeypatch, merge):
    """Allocations, releases and replans hand the kernels read-only ``(times, resources)``.

    The airspace's stored arrays are read-only and the ones made for a call (a release's
    steps from now on, a replan's old tail) are not; numba compiles a kernel again for
    each, so the store and the bitmap pass both as read-only (one compile each).
    """
    from skylanes.airspace import _bitmap, _blockstore

    seen: list[tuple[str, bool, bool]] = []
    # where (times, resources) are among each kernel's arguments, counted from the end:
    # apply(..., times, resources, delta, now, room_made), allocate_merged(..., times,
    # resources, now), update(..., times, resources, delta)
    where = {"apply": -5, "allocate_merged": -3, "update": -3}
    kernels = [(_blockstore, "apply"), (_blockstore, "allocate_merged"), (_bitmap, "update")]
    for module, name in kernels:
        kernel = getattr(module, name)

        def wrapper(*args, _kernel=kernel, _name=name):
            times, resources = args[where[_name]], args[where[_name] + 1]
            assert times.dtype == resources.dtype == np.int64
            seen.append((_name, times.flags.writeable, resources.flags.writeable))
            return _kernel(*args)

        monkeypatch.setattr(module, name, wrapper)
    air = CompiledAirspace(UNIT, merge=merge)
    air.bitmap()  # (so that changes update it)
    a, b = int(UNIT.edge_src[0]), int(UNIT.edge_dst[0])
    tr = Trajectory(2, np.array([a, b, a, b, a]), np.zeros(4, dtype=bool))
    air.allocate("x", tr)
    air.advance(3)
    air.release("x", since=3)  # (a release of the steps from now on: a fresh array)
    air.allocate("y", Trajectory(4, np.array([a, b, a]), np.zeros(2, dtype=bool)))
    air.replace("y", Trajectory(4, np.array([a, b, b, a]), np.zeros(3, dtype=bool)), since=5)
    names = {name for name, _, _ in seen}
    assert "update" in names
    assert names & {"apply", "allocate_merged"}
    assert [s for s in seen if s[1] or s[2]] == []


def test_a_bulk_load_leaves_room_on_both_sides_of_each_list():
    """Loaded at once, each list sits with half its block's room before it (as a list
    that grew is placed), so that the next allocations shift the fewer entries; the
    counts are those of allocating one by one, and allocating and releasing more after
    the load keeps them so.
    """
    rng = np.random.default_rng(3)
    ref = Airspace(UNIT, hover="reserved")
    accepted = []
    for k in range(80):
        tr = random_walk(UNIT, rng, int(rng.integers(0, 40)), int(rng.integers(1, 10)))
        if ref.try_allocate(f"o{k}", tr):
            accepted.append((f"o{k}", tr))
    fast = CompiledAirspace(UNIT, hover="reserved")
    fast.allocate_all(accepted)
    st_ = fast.store
    used = np.flatnonzero(st_.size)
    assert used.size
    front = st_.head[used] - st_.base[used]
    assert (front == (st_.cap[used] - st_.size[used]) // 2).all()
    assert (front > 0).any()
    same_state(ref, fast, 60)
    for k in range(40):
        tr = random_walk(UNIT, rng, int(rng.integers(0, 40)), int(rng.integers(1, 10)))
        assert ref.try_allocate(f"n{k}", tr) == fast.try_allocate(f"n{k}", tr)
    for op, _ in accepted[::3]:
        ref.release(op)
        fast.release(op)
    same_state(ref, fast, 60)
