"""Zones in the compiled airspace, attacked with oracles written from docs/model.md.

* Room: every change of the block store (an allocation, a release at any ``since``, a
  zone added or lifted) takes no more fresh pool room than its own estimate
  (``demand``, ``range_demand``), and a batch of decided allocations never needs more
  than twice the ``growth_bound`` the service reserved for it, with zones in the lists.
* Counts: an independent model, the block count of ``(r, t)`` read off the operations'
  holdings (each blocks its resource's conflict set) plus the active zones on ``r``
  itself, against every lookup of the compiled airspace, its lists and its bitmap.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import CompiledAirspace
from skylanes.airspace import _bitmap as bm
from skylanes.airspace import _blockstore as bs
from skylanes.graph import build_unit_graph, load_map
from skylanes.trajectory import Trajectory
from skylanes.zones import Blocked
from tests.airspace.test_airspace import random_walk
from tests.airspace.test_holds import check_lists
from tests.nojit import examples

UNIT = build_unit_graph(load_map("grid:3x4:15"), 10.0)
E = UNIT.n_edges


class MeteredStore(bs.BlockStore):
    """A block store that checks each change against its own room estimate."""

    checks = 0

    def add(self, conf_ptr, conf_idx, times, resources, delta) -> None:  # type: ignore[override]
        estimate = self.demand(conf_ptr, conf_idx, times, resources, delta)
        before = self.pool_used()
        super().add(conf_ptr, conf_idx, times, resources, delta)
        taken = self.pool_used() - before
        assert taken <= estimate, ("add", delta, taken, estimate)
        MeteredStore.checks += 1

    def add_ranges(self, rows, first, last, delta) -> None:  # type: ignore[override]
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        a = max(first, self.now)
        estimate = 0
        if a <= last and rows.size:
            estimate = int(
                bs.range_demand(self.head, self.size, self.cap, self.pool_t, rows, a, last, delta)
            )
        before = self.pool_used()
        super().add_ranges(rows, first, last, delta)
        taken = self.pool_used() - before
        assert taken <= estimate, ("zone", delta, taken, estimate)
        MeteredStore.checks += 1


def metered(reserve: int, merge: bool | None, now: int = 0) -> CompiledAirspace:
    """A compiled airspace on a metered store with a tiny first pool."""
    air = CompiledAirspace(UNIT, now=now, merge=merge)
    store = MeteredStore(UNIT.n_resources, reserve=reserve)
    store.now = air.now
    store.merge = merge
    air.store = store
    return air


def blocked(zone_id: str, resources) -> Blocked:
    res = np.unique(np.asarray(resources, dtype=np.int64))
    return Blocked(zone_id, res[res < E], res[res >= E] - E, E)


def hovering(rng: np.random.Generator, t0: int) -> Trajectory:
    """A short flight with long hovers (runs) in it, over one of a few vertices."""
    verts = [int(rng.integers(UNIT.n_vertices))]
    for _ in range(int(rng.integers(1, 4))):
        for _ in range(int(rng.integers(0, 3))):
            out = UNIT.neighbors(verts[-1])
            verts.append(int(out[rng.integers(out.size)]))
        verts += [verts[-1]] * int(rng.integers(1, 80))
    return Trajectory(t0, verts)


class Model:
    """Block counts from the model's definitions, sharing nothing with the airspace."""

    def __init__(self) -> None:
        self.held: dict[str, list[tuple[int, int]]] = {}  # op -> (step, resource)
        self.residual: list[tuple[int, int]] = []  # released in flight, kept until passed
        self.zones: dict[str, tuple[set[int], int | None, int | None]] = {}
        self.now = 0
        self._by_step: dict[int, list[int]] | None = None

    @staticmethod
    def pairs(tr: Trajectory) -> list[tuple[int, int]]:
        out = []
        v = tr.vertices.tolist()
        ground = tr.ground_flags.tolist()
        for i in range(len(v) - 1):
            if ground[i]:
                continue
            r = E + v[i] if v[i] == v[i + 1] else UNIT.find_edge(v[i], v[i + 1])
            out.append((tr.t0 + i, r))
        return out

    def uses_at(self, t: int) -> list[int]:
        """The resources in use at ``t`` (an operation uses one a step)."""
        if self._by_step is None:
            self._by_step = {}
            for ps in [*self.held.values(), self.residual]:
                for u, q in ps:
                    self._by_step.setdefault(u, []).append(q)
        return self._by_step.get(t, [])

    def changed(self) -> None:
        self._by_step = None

    def count(self, r: int, t: int) -> int:
        if t < self.now:
            return 0
        conf = set(UNIT.conflict_idx[UNIT.conflict_ptr[r] : UNIT.conflict_ptr[r + 1]].tolist())
        n = sum(q in conf for q in self.uses_at(t))
        for res, start, end in self.zones.values():
            if r in res and (start is None or start <= t) and (end is None or t < end):
                n += 1
        return n


def _random_zone(rng: np.random.Generator, k: int, now: int, hot: list[int]):
    n = int(rng.integers(1, 8))
    pick = rng.choice(hot, size=min(n, len(hot)), replace=False).tolist()
    res = sorted(set(pick) | set(rng.choice(UNIT.n_resources, size=2).tolist()))
    kind = rng.random()
    start: int | None
    end: int | None
    if kind < 0.2:  # permanent, from the beginning
        start, end = None, None
    elif kind < 0.35:  # permanent from a step (maybe in the past)
        start, end = now + int(rng.integers(-30, 60)), None
    elif kind < 0.5:  # short: 1 to 3 steps (stored step by step)
        start = now + int(rng.integers(-3, 80))
        end = start + int(rng.integers(1, 4))
    elif kind < 0.6:  # from the beginning to a step
        start, end = None, now + int(rng.integers(1, 90))
    else:  # long, maybe starting in the past
        start = now + int(rng.integers(-40, 80))
        end = start + int(rng.integers(4, 200))
    return blocked(f"z{k}", res), start, end


@settings(max_examples=examples(60, 4), deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from([None, True, False]),
    st.sampled_from([5, 100, 3000]),
)
@pytest.mark.nojit
def test_every_change_takes_no_more_room_than_its_estimate_and_counts_follow_the_model(
    seed, merge, reserve
):
    """Zones of every kind among long hovers and flights crossing them, releases at every
    ``since``, advances and compactions, from a tiny pool: each change within its own
    estimate, the lists well formed, every count and lookup as the model says."""
    rng = np.random.default_rng(seed)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(bm, "MIN_STEPS", 64)
        mp.setattr(bm, "MAX_STEPS", int(rng.choice([128, 4096])))
        air = metered(reserve, merge)
        model = Model()
        hot = rng.choice(UNIT.n_resources, size=6, replace=False).tolist()
        now = 0
        made_at = int(rng.integers(0, 15))
        for k in range(45):
            if k >= made_at and air._bitmap is None:
                air.bitmap()
            action = rng.random()
            if action < 0.22:
                zone, start, end = _random_zone(rng, k, now, hot)
                air.add_zone(zone, start=start, end=end)
                model.zones[zone.zone_id] = (set(zone.resources.tolist()), start, end)
            elif action < 0.32 and model.zones:
                zid = list(model.zones)[int(rng.integers(len(model.zones)))]
                air.remove_zone(zid)
                del model.zones[zid]
            elif action < 0.62:
                tr = hovering(rng, now + int(rng.integers(0, 40)))
                pairs = model.pairs(tr)
                free = all(model.count(r, t) == 0 for t, r in pairs)
                assert air.try_allocate(f"o{k}", tr) == free, k
                if free:
                    model.held[f"o{k}"] = pairs
            elif action < 0.8 and model.held:
                op = list(model.held)[int(rng.integers(len(model.held)))]
                tr = air.trajectories()[op]
                since = int(rng.integers(now, tr.t_end + 2)) if rng.random() < 0.7 else None
                air.release(op, since=since)
                cut = now if since is None else max(now, since)
                model.residual += [(t, r) for t, r in model.held.pop(op) if t < cut]
            elif action < 0.92:
                now += int(rng.integers(1, 25))
                air.advance(now)
                model.now = now
                model.residual = [(t, r) for t, r in model.residual if t >= now]
                for op in [op for op in model.held if op not in air.operations]:
                    assert all(t < now for t, _ in model.held.pop(op))
            else:
                air.compact()
            check_lists(air.store)
            model.changed()
        horizon = max(
            [now + 40]
            + [t for ps in model.held.values() for t, _ in ps]
            + [z[2] + 2 for z in model.zones.values() if z[2] is not None]
        )
        st_ = air.store
        lists = (st_.head, st_.size, st_.pool_t)
        bitmap = air.bitmap()
        both = (bitmap.bits, bitmap.meta, *lists)
        for r in sorted(set(hot) | set(rng.choice(UNIT.n_resources, size=8).tolist())):
            for t in range(now, horizon + 2):
                want = model.count(r, t)
                assert air.block_count(r, t) == want, (r, t)
                assert bm.q_blocked(*both, st_.pool_c, r, t) == (want > 0), (r, t)
                zones_here = [
                    z
                    for z, (res, a, b) in model.zones.items()
                    if r in res and (a is None or a <= t) and (b is None or t < b)
                ]
                assert air.zones_at(r, t) == zones_here, (r, t)


def test_a_zone_released_hover_and_since_cuts_stay_within_the_estimate():
    """A hand-made worst case: hovers nested in a permanent zone's run of one list, each
    released at a step inside it (every release cuts a run), from a pool of 5 slots."""
    air = metered(5, None)
    v = 0
    e = UNIT.find_edge(v, int(UNIT.neighbors(v)[0]))
    air.add_zone(blocked("z", [e]), start=None, end=None)
    # the zone blocks the edge itself, not h(v): hovers at v are allowed and block the
    # edge (a conflict), each as a run cutting the zone's
    checks = MeteredStore.checks
    for k in range(12):
        assert air.try_allocate(f"h{k}", Trajectory(10 * k, [v] * 9))
    for k in range(12):
        air.release(f"h{k}", since=10 * k + 1 + (k % 7))
    check_lists(air.store)
    assert MeteredStore.checks - checks == 24
    assert air.block_count(e, 10**6) == 1
    assert air.block_count(e, 5) == 1


class _Decider:
    """The service's decision of room (skylanes.service._overlay), kept as it counts."""

    def __init__(self, air: CompiledAirspace) -> None:
        self.air = air
        self.decided = CompiledAirspace(UNIT, hover=air.hover, now=air.now)
        self.room = 0
        self.order: list[tuple[str, Trajectory]] = []

    def decide(self, op: str, tr: Trajectory) -> bool:
        if not self.air.fits(tr):
            return False
        lists = self.air.lists_of(tr)
        before = self.decided.list_lengths(lists)
        if not self.decided.try_allocate(op, tr):
            return False
        after = self.decided.list_lengths(lists)
        self.room += self.air.growth_bound(lists, after) - self.air.growth_bound(lists, before)
        self.order.append((op, tr))
        return True


def _apply_within_room(air: CompiledAirspace, decider: _Decider, start: int) -> None:
    """Each decided allocation, applied in order, within twice the room reserved."""
    ptr, idx = UNIT.conflict_ptr, UNIT.conflict_idx
    for op, tr in decider.order:
        times, res = air.step_resources(tr)
        estimate = air.store.demand(ptr, idx, times, res, +1)
        used = air.store.pool_used() - start
        assert used + estimate <= 2 * decider.room, (op, used, estimate, decider.room)
        air.allocate(op, tr)


@settings(max_examples=examples(60, 4), deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([None, True, False]))
@pytest.mark.nojit
def test_decided_allocations_fit_the_room_reserved_for_them_among_zones(seed, merge):
    """The overlay's promise with zones in the lists: allocations decided against an
    airspace holding zones (permanent, long, short) and hovers that cut them are applied
    within twice the growth bound reserved while deciding."""
    rng = np.random.default_rng(seed)
    air = metered(int(rng.choice([5, 300])), merge)
    hot = rng.choice(UNIT.n_resources, size=6, replace=False).tolist()
    for k in range(int(rng.integers(1, 6))):
        zone, start, end = _random_zone(rng, k, 0, hot)
        air.add_zone(zone, start=start, end=end)
    for k in range(int(rng.integers(0, 15))):
        air.try_allocate(f"pre{k}", hovering(rng, int(rng.integers(0, 60))))
    for k in range(int(rng.integers(0, 60))):  # traffic far ahead: lists with spare room
        air.try_allocate(f"far{k}", random_walk(UNIT, rng, int(rng.integers(300, 900)), 10))
    now = int(rng.integers(0, 20))
    air.advance(now)
    decider = _Decider(air)
    for k in range(int(rng.integers(1, 25))):
        t0 = now + int(rng.integers(0, 60))
        tr = hovering(rng, t0) if rng.random() < 0.5 else random_walk(UNIT, rng, t0, 30)
        decider.decide(f"d{k}", tr)
    _apply_within_room(air, decider, air.store.pool_used())


def _cut_zone(n_cuts: int) -> CompiledAirspace:
    """A permanent zone on edge 0, its run cut by ``n_cuts`` flights far ahead."""
    air = CompiledAirspace(UNIT)
    air.add_zone(blocked("z", [0]), start=None, end=None)
    for k in range(n_cuts):  # 12 -> 1 conflicts with edge 0 (they meet at vertex 12)
        assert air.try_allocate(f"pre{k}", Trajectory(3000 + 10 * k, [12, 1]))
    return air


@pytest.mark.parametrize("kind", ["zone", "hover"])
def test_a_decision_reserves_the_room_its_own_application_may_take(kind):
    """One step of a flight decided next to a zone's run (list 0: 15 slots in a block
    of 16) or a long hover's run: the allocation's own estimate, which is what applying
    it checks, within twice the room reserved for it."""
    if kind == "zone":
        air = _cut_zone(3)
    else:
        air = CompiledAirspace(UNIT)
        assert air.try_allocate("hover", Trajectory(0, [0] * 1001))
        assert air.try_allocate("other", Trajectory(3000, [12, 1]))  # the other lists
    decider = _Decider(air)
    assert decider.decide("hop", Trajectory(500, [12, 1]))
    _apply_within_room(air, decider, air.store.pool_used())


def test_the_overlay_never_decides_what_it_cannot_apply(monkeypatch):
    """End to end through the service's overlay, with a pool that cannot grow past what
    the decision reserved: deciding passes, so applying must too."""
    from skylanes.errors import AirspaceFullError
    from skylanes.service._overlay import Overlay
    from skylanes.service.metrics import ServiceMetrics

    top = _cut_zone(3).store.pool_used()
    limit = top + 32  # the decision below reserves 16 (twice: 32)
    monkeypatch.setattr(bs, "_RESERVE_MAX", limit)
    air = CompiledAirspace(UNIT)
    air.store = bs.BlockStore(UNIT.n_resources, reserve=limit)
    air.add_zone(blocked("z", [0]), start=None, end=None)
    for k in range(3):
        assert air.try_allocate(f"pre{k}", Trajectory(3000 + 10 * k, [12, 1]))
    assert air.store.pool_used() == top
    overlay = Overlay(air, lambda: 0, ServiceMetrics())
    try:
        verdict = overlay.decide("hop", Trajectory(500, [12, 1]))
    except AirspaceFullError:  # refused when deciding: the promise holds
        return
    assert verdict == 0  # FITS: answered 201 by the service
    overlay.advance()  # applying it must not fail
    assert "hop" in air.operations
