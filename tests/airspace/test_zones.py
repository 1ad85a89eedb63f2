"""Zones in both airspaces: the compiled one answers every query as the plain twin does.

A zone blocks its resources themselves over its window, from ``now`` on, held by no
operation and lifted whole. The plain twin reads the zones themselves; the compiled one
keeps one run per blocked resource's own list (docs/model.md section 9).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.airspace import _bitmap as bm
from skylanes.airspace import _blockstore as bs
from skylanes.errors import AllocationError, InvalidZoneError, UnknownZoneError
from skylanes.graph import build_unit_graph, load_map
from skylanes.trajectory import Trajectory
from skylanes.zones import Blocked
from tests.airspace.test_airspace import random_walk
from tests.airspace.test_holds import check_lists, hover_trajectory
from tests.nojit import examples
from tests.zones.helpers import grid, square

UNIT = build_unit_graph(load_map("grid:3x4:15"), 10.0)
TWINS = (Airspace, CompiledAirspace)
V1 = int(UNIT.neighbors(0)[0])
V2 = int(next(v for v in UNIT.neighbors(V1).tolist() if v != 0))


def blocked(zone_id: str, resources, unit=UNIT) -> Blocked:
    """A Blocked of the given resource ids (edges and hover points ``E + v``)."""
    res = np.unique(np.asarray(resources, dtype=np.int64))
    edges = res[res < unit.n_edges]
    return Blocked(zone_id, edges, res[res >= unit.n_edges] - unit.n_edges, unit.n_edges)


def _random_zone(
    rng: np.random.Generator, k: int, now: int
) -> tuple[Blocked, int | None, int | None]:
    n = int(rng.integers(1, 12))
    res = rng.choice(UNIT.n_resources, size=n, replace=False)
    start = None if rng.random() < 0.2 else now + int(rng.integers(-10, 40))
    end = (
        None
        if rng.random() < 0.3
        else (start if start is not None else now) + int(rng.integers(1, 90))
    )
    return blocked(f"z{k}", res), start, end


def _agree(
    ref: Airspace, fast: CompiledAirspace, rng: np.random.Generator, now: int, horizon: int
) -> None:
    """Every query of the compiled airspace (and its lists and bitmap) against the plain one."""
    st_ = fast.store
    lists = (st_.head, st_.size, st_.pool_t)
    bitmap = fast.bitmap()
    both = (bitmap.bits, bitmap.meta, *lists)
    assert [z.zone_id for z in ref.zones] == [z.zone_id for z in fast.zones]
    for r in range(UNIT.n_resources):
        counts = [ref.block_count(r, t) for t in range(now, horizon + 1)]
        for t in range(now, horizon + 1):
            where = (r, t)
            want = counts[t - now]
            assert fast.block_count(r, t) == want, where
            assert ref.available(r, t) == fast.available(r, t), where
            assert ref.zones_at(r, t) == fast.zones_at(r, t), where
            assert bm.q_blocked(*both, st_.pool_c, r, t) == (want > 0), where
            nb = next((u for u in range(t, horizon + 1) if counts[u - now]), None)
            got_nb = bm.q_next_blocked(*both, r, t)
            assert got_nb == bs.next_blocked(*lists, r, t), where
            assert got_nb == nb if nb is not None else got_nb > horizon, where
            nf = next((u for u in range(t, horizon + 1) if not counts[u - now]), None)
            got_nf = bm.q_next_free(*both, r, t)
            assert got_nf == bs.next_free(*lists, r, t), where
            assert got_nf == nf if nf is not None else got_nf > horizon, where
            assert bm.q_interval_at(*both, st_.pool_c, r, t) == bs.interval_at(*lists, r, t), where
    for _ in range(20):  # the same first conflict, the zone named when a zone blocks it
        tr = random_walk(UNIT, rng, now + int(rng.integers(0, 30)), int(rng.integers(1, 12)))
        assert ref.first_conflict(tr) == fast.first_conflict(tr)


@settings(max_examples=examples(40, 3), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([None, True, False]))
@pytest.mark.nojit
def test_random_zones_and_allocations_agree_with_the_plain_twin(seed, merge):
    """Zones (permanent, from the beginning, in the past, long, short) added and removed
    among flights, long hovers, releases, advances, compactions and copies: the compiled
    airspace answers every query as the plain one, with windows small enough that zones
    cross the bitmap's end."""
    rng = np.random.default_rng(seed)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bm, "MIN_STEPS", 64)
        mp.setattr(bm, "MAX_STEPS", int(rng.choice([128, 4096])))
        ref, fast = Airspace(UNIT), CompiledAirspace(UNIT, merge=merge)
        now = 0
        made_at = int(rng.integers(0, 10))
        for k in range(40):
            if k >= made_at and fast._bitmap is None:
                fast.bitmap()
            action = rng.random()
            if action < 0.25:
                zone, start, end = _random_zone(rng, k, now)
                ref.add_zone(zone, start=start, end=end)
                fast.add_zone(zone, start=start, end=end)
            elif action < 0.35 and ref.zones:
                zid = ref.zones[int(rng.integers(len(ref.zones)))].zone_id
                ref.remove_zone(zid)
                fast.remove_zone(zid)
            elif action < 0.65:
                t0 = now + int(rng.integers(0, 20))
                tr = (
                    hover_trajectory(rng, t0)
                    if rng.random() < 0.5
                    else random_walk(UNIT, rng, t0, int(rng.integers(1, 10)))
                )
                assert ref.try_allocate(f"o{k}", tr) == fast.try_allocate(f"o{k}", tr)
            elif action < 0.78 and ref.operations:
                op = ref.operations[int(rng.integers(len(ref.operations)))]
                since = now + int(rng.integers(0, 30)) if rng.random() < 0.5 else None
                ref.release(op, since=since)
                fast.release(op, since=since)
            elif action < 0.92:
                now += int(rng.integers(1, 30))
                ref.advance(now)
                fast.advance(now)
            elif action < 0.96:
                fast.compact()
            else:
                ref, fast = ref.copy(), fast.copy()
            check_lists(fast.store)
        last = max([now + 32, *[tr.t_end for tr in ref.trajectories().values()]])
        last = max([last, *[z.end + 2 for z in ref.zones if z.end is not None]])
        _agree(ref, fast, rng, now, last + 3)


@pytest.mark.parametrize("cls", TWINS)
def test_a_zone_is_held_by_no_operation_and_lifted_whole(cls):
    air = cls(UNIT)
    e = UNIT.find_edge(0, V1)
    h = UNIT.hover_resource(5)
    air.add_zone(blocked("crane", [e, h]), start=10, end=20)
    assert air.operations == [] and air.in_use(15) == {}
    assert [(z.zone_id, z.start, z.end) for z in air.zones] == [("crane", 10, 20)]
    assert [air.available(e, t) for t in (9, 10, 19, 20)] == [True, False, False, True]
    # the zone blocks the resource itself, not its conflict set
    others = set(UNIT.conflicts(e).tolist()) - {e}
    assert others and all(air.available(c, 15) for c in others)
    with pytest.raises(AllocationError, match="lies in zone 'crane'") as err:
        air.allocate("a", Trajectory(15, [0, V1]))
    assert err.value.conflict.zone == "crane" and err.value.conflict.holder == ""
    air.allocate("b", Trajectory(20, [0, V1]))  # right after the end
    air.remove_zone("crane")
    assert air.zones == [] and air.available(e, 15) and air.available(h, 15)
    with pytest.raises(UnknownZoneError):
        air.remove_zone("crane")


@pytest.mark.parametrize("cls", TWINS)
def test_a_zone_blocks_over_allocations_and_counts_with_them(cls):
    """Added over an approved flight, a zone leaves it in place; both count."""
    air = cls(UNIT)
    air.allocate("a", Trajectory(5, [0, V1, V2]))
    e = UNIT.find_edge(0, V1)
    before = air.block_count(e, 5)
    air.add_zone(blocked("z", [e]), start=None, end=None)
    assert air.block_count(e, 5) == before + 1
    assert air.block_count(e, 10**9) == 1  # permanent
    assert "a" in air.operations
    air.release("a")
    assert air.block_count(e, 5) == 1
    air.remove_zone("z")
    assert air.block_count(e, 5) == 0


@pytest.mark.parametrize("cls", TWINS)
def test_bad_zones_are_refused_and_change_nothing(cls):
    air = cls(UNIT)
    air.add_zone(blocked("z", [0]), start=0, end=5)
    with pytest.raises(InvalidZoneError, match="already"):
        air.add_zone(blocked("z", [1]), start=0, end=5)
    with pytest.raises(InvalidZoneError, match="ends"):
        air.add_zone(blocked("y", [1]), start=5, end=5)
    with pytest.raises(InvalidZoneError, match="unit edges"):
        air.add_zone(Blocked("x", np.array([0]), np.array([], dtype=np.int64), 3), start=0)
    assert [z.zone_id for z in air.zones] == ["z"] and air.available(1, 0)


def test_a_permanent_zone_costs_no_memory_per_step():
    """A permanent zone and a zone of a million steps take a few slots per resource."""
    fast = CompiledAirspace(UNIT)
    res = np.arange(0, UNIT.n_resources - 1, 3)
    fast.add_zone(blocked("forever", res), start=None, end=None)
    fast.add_zone(blocked("long", res + 1), start=100, end=1_000_000)
    assert fast.store.pool_used() <= 8 * 2 * res.size
    assert fast.store.slots() == 3 * 2 * res.size
    fast.bitmap()
    assert not fast.available(int(res[0]), 10**8) and not fast.available(int(res[0]) + 1, 999_999)
    # room estimates stay those of the lists' slots, not of the zones' steps
    assert fast.growth_bound(res, np.full(res.size, 10)) < 1000 * res.size


@pytest.mark.parametrize("cls", TWINS)
def test_a_zone_from_its_polygon(cls):
    unit = grid("grid:5x5:10")
    air = cls(unit)
    held = air.add_zone(square("mid", 15, 15, 25, 25, start=3, end=8))
    assert held.start == 3 and held.end == 8 and held.resources.size
    centre = unit.n_edges + 12  # the hover point of the grid's middle vertex
    assert centre in held.resources.tolist()
    assert not air.available(centre, 5) and air.available(centre, 8)
    with pytest.raises(InvalidZoneError, match="own window"):
        air.add_zone(square("again", 15, 15, 25, 25), start=1)
