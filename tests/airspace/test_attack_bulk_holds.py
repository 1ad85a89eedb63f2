"""The bulk load of hovering trajectories (``CompiledAirspace.allocate_all``), attacked.

The oracle is model section 3 and 4 read literally, with no code of
:mod:`skylanes.airspace`: a dict ``{step: {resource: holder}}``, the resources a
trajectory uses read off the unit graph's edges, and a resource blocked at a step when a
resource in use there lies in its conflict set (the unit graph's conflict sets are the
only thing taken from skylanes). It says which trajectory allocating in order refuses
first and what every lookup answers after the load. The inputs are hostile but valid:
hovers of thousands of steps, at the first and last step, hovers of one vertex by many
trajectories in adjacent or overlapping windows (lists that grow past their room),
hovers beside each other's conflict sets exactly at run boundaries, ``now`` moved before
and after the load, a conflicting trajectory anywhere in the order, then allocations,
releases, replans and advances after the load against a plain airspace loaded one by one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.errors import AllocationError, SkylanesError
from skylanes.graph import build_unit_graph, load_map
from skylanes.trajectory import Trajectory
from tests.nojit import examples
from tests.zones.helpers import two_layers

GRAPHS = {
    "grid:3x3": build_unit_graph(load_map("grid:3x3:10"), d=10.0),
    "grid:4x4": build_unit_graph(load_map("grid:4x4:10"), d=10.0),
    "two layers": two_layers(),
}
LONG = (4, 5, 7, 63, 64, 65, 500, 3000)  # hold lengths (RUN_MIN is 4): runs, words, long


# -- the oracle ---------------------------------------------------------------------------
class Oracle:
    """Resources in use per step with their holder, from the model alone."""

    def __init__(self, unit: Any, hover: str, now: int) -> None:
        self.unit = unit
        self.hover = hover
        self.now = now
        self.use: dict[int, dict[int, str]] = {}
        self.ops: dict[str, list[tuple[int, int]]] = {}
        self.ends: dict[str, int] = {}
        n = unit.n_edges
        self.edge = {(int(unit.edge_src[e]), int(unit.edge_dst[e])): e for e in range(n)}
        ptr, idx = unit.conflict_ptr, unit.conflict_idx
        self.conf = [[int(c) for c in idx[ptr[r] : ptr[r + 1]]] for r in range(unit.n_resources)]

    def uses(self, tr: Trajectory) -> list[tuple[int, int]]:
        out = []
        verts = [int(v) for v in tr.vertices]
        for i, g in enumerate(tr.ground_flags.tolist()):
            u, v = verts[i], verts[i + 1]
            if g:
                continue
            if u == v:
                if self.hover == "reserved":
                    out.append((tr.t0 + i, self.unit.n_edges + u))
                continue
            out.append((tr.t0 + i, self.edge[u, v]))
        return out

    def count(self, r: int, t: int) -> int:
        at = self.use.get(t, {})
        return sum(c in at for c in self.conf[r])

    def conflict(self, tr: Trajectory) -> tuple[int, int, int, str] | None:
        """``(step, resource, blocking resource, holder)`` of the first conflict."""
        for t, r in self.uses(tr):
            at = self.use.get(t, {})
            for c in self.conf[r]:  # (sorted: the first in the set is named)
                if c in at:
                    return t, r, c, at[c]
        return None

    def allocate(self, op: str, tr: Trajectory) -> None:
        assert tr.t0 >= self.now
        assert self.conflict(tr) is None
        self.ops[op] = [(t, r) for t, r in self.uses(tr)]
        self.ends[op] = tr.t_end
        for t, r in self.ops[op]:
            self.use.setdefault(t, {})[r] = op

    def release(self, op: str) -> None:
        for t, r in self.ops.pop(op):
            if t >= self.now:
                del self.use[t][r]
        del self.ends[op]

    def replace(self, op: str, tr: Trajectory) -> None:
        """``op`` flies ``tr`` from now on (its own prefix, checked by the caller)."""
        for t, r in self.ops.pop(op):
            if t >= self.now:
                del self.use[t][r]
        self.ops[op] = self.uses(tr)
        self.ends[op] = tr.t_end
        for t, r in self.ops[op]:
            if t >= self.now:
                self.use.setdefault(t, {})[r] = op

    def advance(self, now: int) -> None:
        self.now = now
        self.use = {t: u for t, u in self.use.items() if t >= now}
        for op in [op for op, end in self.ends.items() if end <= now]:
            del self.ops[op], self.ends[op]

    def available(self, r: int, t: int) -> bool:
        if t < self.now:
            return False
        if self.hover == "free" and r >= self.unit.n_edges:
            return True
        return self.count(r, t) == 0


# -- drawing trajectories -----------------------------------------------------------------
def neighbours(unit: Any, v: int) -> list[int]:
    return sorted(
        {int(unit.edge_dst[e]) for e in unit.out_edge[unit.out_ptr[v] : unit.out_ptr[v + 1]]}
    )


@st.composite
def trajectories(draw: Any, unit: Any, t_lo: int, t_hi: int) -> Trajectory:
    """A legal trajectory: flights and hovers (short and long, first and last step)."""
    v = draw(st.integers(0, unit.n_vertices - 1))
    verts, ground = [v], []
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["hold", "short", "move", "move", "ground"]))
        if kind == "move":
            for _ in range(draw(st.integers(1, 3))):
                v = draw(st.sampled_from(neighbours(unit, v)))
                verts.append(v)
                ground.append(False)
        else:
            n = draw(st.sampled_from(LONG)) if kind == "hold" else draw(st.integers(1, 3))
            verts += [v] * n
            ground += [kind == "ground"] * n
    return Trajectory(draw(st.integers(t_lo, t_hi)), verts, ground)


@st.composite
def queue(draw: Any, unit: Any, t_lo: int) -> list[Trajectory]:
    """Many trajectories hovering one vertex (or its neighbour) in adjacent windows.

    The windows touch exactly at the run boundaries; with ``overlap`` one of them starts
    one step early (a conflict at the boundary).
    """
    v = draw(st.integers(0, unit.n_vertices - 1))
    others = [v, *neighbours(unit, v)]
    t = draw(st.integers(t_lo, t_lo + 5))
    out = []
    for _ in range(draw(st.integers(2, 40))):
        n = draw(st.sampled_from((1, 2, 3, 4, 5, 9, 70)))
        w = draw(st.sampled_from(others))
        start = t - draw(st.sampled_from((0, 0, 0, 0, 1)))  # 1: overlaps the last window
        out.append(Trajectory(max(start, t_lo), [w] * (n + 1)))
        t += n + draw(st.sampled_from((0, 0, 1)))
    return out


def check_lookups(oracle: Oracle, air: Airspace, steps: set[int], ops: list[str]) -> None:
    unit = oracle.unit
    for t in sorted(steps):
        if t < oracle.now:
            continue
        assert air.in_use(t) == oracle.use.get(t, {}), t
        for r in range(unit.n_resources):
            assert air.block_count(r, t) == oracle.count(r, t), (r, t)
            assert air.available(r, t) == oracle.available(r, t), (r, t)
    assert sorted(air.operations) == sorted(oracle.ops)
    for op in ops:
        if op in oracle.ops:
            want = [(t, r) for t, r in oracle.ops[op] if t >= oracle.now]
            assert air.holdings(op) == want


def interesting_steps(trs: list[Trajectory], rng: np.random.Generator) -> set[int]:
    """Every step within two of a take-off, a landing or a hold's boundary, and a sample."""
    out: set[int] = set()
    for tr in trs:
        verts = tr.vertices
        change = np.flatnonzero(verts[1:] != verts[:-1]) + 1
        for k in [0, tr.n_steps, *change.tolist()]:
            out.update(range(tr.t0 + k - 2, tr.t0 + k + 3))
    hi = max(tr.t_end for tr in trs) + 3
    out.update(rng.integers(0, hi, size=8).tolist())
    return {t for t in out if t >= 0}


def refused_first(oracle: Oracle, ops: list[tuple[str, Trajectory]]) -> int:
    """Index of the first operation that allocating in order refuses (-1: none); loads."""
    for k, (op, tr) in enumerate(ops):
        if tr.t0 < oracle.now or oracle.conflict(tr) is not None:
            return k
        oracle.allocate(op, tr)
    return -1


# -- the attack ---------------------------------------------------------------------------
@settings(
    max_examples=examples(55, 3),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(
    name=st.sampled_from(sorted(GRAPHS)),
    hover=st.sampled_from(["reserved", "reserved", "free"]),
    now=st.sampled_from([0, 0, 3, 40]),
    data=st.data(),
)
def test_bulk_load_with_holds_against_the_oracle(name, hover, now, data):
    unit = GRAPHS[name]
    trs = data.draw(st.lists(trajectories(unit, now - 2, now + 30), min_size=1, max_size=12))
    if data.draw(st.booleans()):
        trs += data.draw(queue(unit, now))
    order = data.draw(st.permutations(range(len(trs))))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))

    # the ones allocating in order keeps (others drawn in turn), then maybe a conflict
    pick = Oracle(unit, hover, now)
    kept = []
    for k in order:
        tr = trs[k]
        if tr.t0 >= now and pick.conflict(tr) is None:
            pick.allocate(f"o{k}", tr)
            kept.append((f"o{k}", tr))
    ops = list(kept)
    bad = data.draw(st.sampled_from(["none", "none", "conflict", "past"]))
    if bad != "none":
        refused = [(f"o{k}", trs[k]) for k in order if f"o{k}" not in pick.ops]
        if bad == "past" and now > 0:
            refused.append(("past", Trajectory(now - 1, [0, 0, 0, 0, 0, 0])))
        if refused:
            ops.insert(data.draw(st.integers(0, len(ops))), data.draw(st.sampled_from(refused)))
    if not ops:
        return

    oracle = Oracle(unit, hover, now)
    k_bad = refused_first(oracle, ops)
    plain = Airspace(unit, hover=hover, now=now)
    fast = CompiledAirspace(unit, hover=hover, now=now)
    fast.store.merge = data.draw(st.sampled_from([None, True, False]))  # how lists grow
    if k_bad >= 0:
        with pytest.raises(SkylanesError) as want:
            plain.allocate_all(ops)
        with pytest.raises(type(want.value)) as got:
            fast.allocate_all(ops)
        assert str(got.value) == str(want.value)
        assert not fast.operations
        assert fast.store.entries() == 0
        tr = ops[k_bad][1]
        if isinstance(want.value, AllocationError):
            c = want.value.conflict
            assert (c.step, c.resource, c.blocking_resource, c.holder) == oracle.conflict(tr)
        else:
            assert tr.t0 < now
        # the airspace refused is empty: every kept one goes in after it
        fast.allocate_all(kept)
        plain.allocate_all(kept)
        oracle = Oracle(unit, hover, now)
        assert refused_first(oracle, kept) == -1
    else:
        plain.allocate_all(ops)
        fast.allocate_all(ops)
        kept = ops
    if not kept:
        return
    steps = interesting_steps([tr for _, tr in kept], rng)
    names = [op for op, _ in kept]
    check_lookups(oracle, fast, steps, names)
    check_lookups(oracle, plain, steps, names)
    assert fast.operations == plain.operations

    # the airspace goes on: allocations, releases, replans and advances
    horizon = max(tr.t_end for _, tr in kept) + 3
    for step in range(8):
        x = data.draw(st.sampled_from(["alloc", "alloc", "release", "advance", "replace"]))
        live = list(oracle.ops)
        if x == "alloc" or (x in ("release", "replace") and not live):
            tr = data.draw(trajectories(unit, fast.now, fast.now + 20))
            if rng.random() < 0.3 and live:  # a copy shifted by one: at a run boundary
                old = plain.trajectories()[live[int(rng.integers(len(live)))]]
                tr = Trajectory(max(old.t0 + int(rng.choice([-1, 1])), fast.now), old.vertices)
            want = oracle.conflict(tr) is None
            assert plain.try_allocate(f"n{step}", tr) is want
            assert fast.try_allocate(f"n{step}", tr) is want
            if want:
                oracle.allocate(f"n{step}", tr)
            else:
                c = fast.first_conflict(tr)
                assert c is not None
                assert (c.step, c.resource, c.blocking_resource, c.holder) == oracle.conflict(tr)
            steps |= interesting_steps([tr], rng)
        elif x == "release":
            op = live[int(rng.integers(len(live)))]
            plain.release(op)
            fast.release(op)
            oracle.release(op)
        elif x == "replace":
            op = live[int(rng.integers(len(live)))]
            old = plain.trajectories()[op]
            since = max(fast.now, old.t0 + int(rng.integers(0, old.n_steps + 1)))
            if since < old.t0 or since > old.t_end:
                continue
            k = since - old.t0
            v = int(old.vertices[k])
            new_verts = [*old.vertices[: k + 1].tolist(), *[v] * int(rng.choice(LONG[:5]))]
            new_ground = [*old.ground_flags[:k].tolist()]
            new_ground += [False] * (len(new_verts) - 1 - len(new_ground))
            new = Trajectory(old.t0, new_verts, new_ground)
            outcome = []
            for air in (plain, fast):
                try:
                    air.replace(op, new, since=since)
                    outcome.append("ok")
                except SkylanesError as exc:
                    outcome.append(f"{type(exc).__name__}: {exc}")
            assert outcome[0] == outcome[1]
            if outcome[0] == "ok":
                oracle.replace(op, new)
                steps |= interesting_steps([new], rng)
        else:
            to = fast.now + int(rng.choice([1, 3, 64, 700]))
            plain.advance(to)
            fast.advance(to)
            oracle.advance(to)
        if fast.now < horizon and step % 4 == 3:
            check_lookups(oracle, fast, steps, names)
        assert fast.operations == plain.operations
    check_lookups(oracle, plain, steps, names)


# -- the service's rebuild from storage -----------------------------------------------------
def _hovering(unit: Any, rng: np.random.Generator, t0: int) -> Trajectory:
    """A random walk with holds of up to 3,000 steps, at its first and last steps too."""
    v = int(rng.integers(unit.n_vertices))
    verts, ground = [v], []
    for _ in range(int(rng.integers(1, 5))):
        if rng.random() < 0.5:
            n = int(rng.choice(LONG))
            verts += [v] * n
            ground += [bool(rng.random() < 0.1)] * n
        for _ in range(int(rng.integers(0, 3))):
            v = int(rng.choice(neighbours(unit, v)))
            verts.append(v)
            ground.append(False)
    if len(verts) == 1:
        verts.append(v)
        ground.append(False)
    return Trajectory(t0, verts, ground)


@pytest.mark.parametrize("seed", range(6))
def test_a_restarted_service_holds_the_stored_hovering_operations(tmp_path, seed):
    """Rows with long hovers, some begun before ``now`` and some landed, rebuilt at ``now``."""
    from skylanes.service import ServiceSettings, crud
    from skylanes.service._startup import rebuild
    from skylanes.service.db import make_engine, make_sessionmaker
    from tests.service.conftest import add_operators

    spec = "grid:4x4:10"
    unit = GRAPHS["grid:4x4"]
    rng = np.random.default_rng(seed)
    now = 40
    pick = Oracle(unit, "reserved", 0)
    kept: list[tuple[str, Trajectory]] = []
    for k in range(40):
        t0 = now + int(rng.integers(-30, 20))
        tr = _hovering(unit, rng, t0)
        if k % 5 == 0 and kept:  # the same vertex right after another's hover ends
            last = kept[int(rng.integers(len(kept)))][1]
            v = int(last.vertices[-1])
            tr = Trajectory(last.t_end, [v] * int(rng.choice((2, 5, 70)) + 1))
        if pick.conflict(tr) is None:
            pick.allocate(f"s{k}", tr)
            kept.append((f"s{k}", tr))
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    add_operators(url, {"alice": "operator"})
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    try:
        with sessions() as s:
            operator = crud.list_operators(s)[0].id
            rows = [
                crud.operation_values(
                    operation_id=op,
                    operator_id=operator,
                    kind="path",
                    route=crud.Route(
                        tr.t0, tr.vertices.tolist(), [int(g) for g in tr.ground_flags]
                    ),
                    request={},
                )
                for op, tr in kept
            ]
            crud.insert_operations(s, rows=rows)
            s.commit()
        air = rebuild(sessions, unit, ServiceSettings(map=spec, db_url="sqlite://"), now)
    finally:
        engine.dispose()
    live = [(op, tr) for op, tr in kept if tr.t_end > now]
    oracle = Oracle(unit, "reserved", 0)
    for op, tr in live:
        oracle.allocate(op, tr)
    oracle.advance(now)
    assert air.now == now
    assert sorted(air.operations) == sorted(op for op, _ in live)
    steps = interesting_steps([tr for _, tr in live], rng) if live else set()
    check_lookups(oracle, air, steps, [op for op, _ in live])
    for op, tr in live:  # each holds what it stored: offered again, it is refused
        k = max(0, now - tr.t0)
        again = Trajectory(tr.t0 + k, tr.vertices[k:], tr.ground_flags[k:])
        assert air.fits(again) is (not any(t >= now for t, _ in oracle.ops[op]))
