"""Attacks on the start-up rebuild (``allocate_all``), against an independent oracle.

Stored operations are hand-made (random walks with hovers and ground stops, edges with
their reverse, crossings at an intersection, a hover beside an edge, swaps), some live,
some ended or landed, then the airspace is rebuilt from them. The oracle
(:mod:`.attack_oracle`, written from docs/model.md with no code of
:mod:`skylanes.airspace`) says which operation one-by-one allocation refuses first, and
what every block count must be after the rebuild.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from sqlalchemy import update

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.errors import AllocationError, ServiceStateError
from skylanes.graph import build_unit_graph, load_map
from skylanes.service import ServiceSettings, crud
from skylanes.service._startup import rebuild
from skylanes.service.db import OperationRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory

from .attack_oracle import Model, Occupancy, build_model, first_refused, uses
from .conftest import FakeClock, add_operators, start_uss

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

MAPS = ("grid:4x4:40", "grid:3x3:25")  # the second has 5 m remainder pieces


@pytest.fixture(scope="module")
def graphs() -> dict[str, tuple[Any, Model]]:
    out = {}
    for spec in MAPS:
        unit = build_unit_graph(load_map(spec), d=10.0)
        out[spec] = (unit, build_model(unit))
    return out


def _walk(rng: np.random.Generator, m: Model, t0: int, n: int) -> tuple[list[int], list[int]]:
    """A random legal trajectory of ``n`` steps: flights, hovers and ground stops."""
    out_edges: dict[int, list[int]] = {}
    for e in range(m.n_edges):
        out_edges.setdefault(m.src[e], []).append(e)
    v = int(rng.integers(m.n_vertices))
    verts, ground = [v], []
    for _ in range(n):
        x = rng.random()
        if x < 0.15:
            verts.append(v)
            ground.append(0)
        elif x < 0.2:
            verts.append(v)
            ground.append(1)
        else:
            e = int(rng.choice(out_edges[v]))
            v = m.dst[e]
            verts.append(v)
            ground.append(0)
    del t0
    return verts, ground


def _crafted(m: Model, rng: np.random.Generator, base: int) -> list[tuple[int, list[int]]]:
    """Pairs made to meet through the conflict sets: reverse, crossing, hover beside, swap."""
    e = int(rng.integers(m.n_edges))
    u, v = m.src[e], m.dst[e]
    pairs: list[tuple[int, list[int]]] = [(base, [u, v]), (base, [v, u])]  # reverse: compatible
    # into a vertex from two sides at the same step (they meet at the vertex)
    ins = [f for f in range(m.n_edges) if m.dst[f] == v and f != e]
    if ins:
        f = int(rng.choice(ins))
        pairs.append((base + 1, [u, v]))
        pairs.append((base + 1, [m.src[f], v]))
    # a hover at u while another flies the edge out of u
    pairs.append((base + 2, [u, u]))
    pairs.append((base + 2, [u, v]))
    # a swap over two steps: each flies the other's edge back (reverse, then the ends)
    pairs.append((base + 3, [u, v, v]))
    pairs.append((base + 3, [v, u, u]))
    return pairs


def _ops(rng: np.random.Generator, m: Model, now: int) -> list[dict[str, Any]]:
    """Stored operations: ``id``, ``t0``, ``vertices``, ``ground``, ``state``."""
    ops = []
    for i in range(int(rng.integers(2, 9))):
        t0 = now + int(rng.integers(-6, 12))
        verts, ground = _walk(rng, m, t0, int(rng.integers(1, 14)))
        ops.append({"id": f"w{i}", "t0": t0, "vertices": verts, "ground": ground})
    if rng.random() < 0.6:
        crafted = _crafted(m, rng, now + int(rng.integers(-2, 6)))
        for j in rng.choice(
            len(crafted), size=int(rng.integers(1, len(crafted) + 1)), replace=False
        ):
            t0, verts = crafted[int(j)]
            ops.append(
                {"id": f"c{j}", "t0": t0, "vertices": verts, "ground": [0] * (len(verts) - 1)}
            )
    order = rng.permutation(len(ops))
    ops = [ops[int(i)] for i in order]
    for op in ops:
        op["state"] = str(rng.choice(["accepted", "accepted", "activated", "ended"]))
    return ops


def _live(ops: list[dict[str, Any]], now: int) -> list[dict[str, Any]]:
    """The operations a rebuild at ``now`` holds, as the model of storage says."""
    return [
        op
        for op in ops
        if op["state"] in ("accepted", "activated") and op["t0"] + len(op["vertices"]) - 1 > now
    ]


def _expect(m: Model, live: list[dict[str, Any]], hover: str) -> tuple[str | None, Any]:
    return first_refused(
        m,
        [
            (
                op["id"],
                uses(m, op["t0"], op["vertices"], op["ground"], reserved=hover == "reserved"),
            )
            for op in live
        ],
    )


def _check_counts(air: Any, m: Model, occ: Any, now: int, last: int) -> int:
    """Every block count of ``air`` from ``now`` to ``last`` equals the oracle's."""
    checks = 0
    for t in range(now, last + 1):
        for r in range(m.n_edges + m.n_vertices):
            assert air.block_count(r, t) == occ.block_count(r, t), (t, r)
            checks += 1
    return checks


# -- allocate_all itself, against the plain twin and the oracle -----------------------------
@pytest.mark.parametrize("spec", MAPS)
@pytest.mark.parametrize("hover", ["reserved", "free"])
def test_allocate_all_refuses_and_rebuilds_exactly_as_the_oracle(
    graphs: dict[str, tuple[Any, Model]], spec: str, hover: str
):
    unit, m = graphs[spec]
    rng = np.random.default_rng(7 + len(spec) + len(hover))
    refused = rebuilt = 0
    for _ in range(150):
        now = 50
        ops = _live(_ops(rng, m, now), -1)  # every one live: allocated from their start
        if not ops:
            continue
        start = min(op["t0"] for op in ops)
        bad, occ = _expect(m, ops, hover)
        trs = [(op["id"], Trajectory(op["t0"], op["vertices"], op["ground"])) for op in ops]
        compiled = CompiledAirspace(unit, hover=hover, now=start)  # type: ignore[arg-type]
        plain = Airspace(unit, hover=hover, now=start)  # type: ignore[arg-type]
        errors = []
        for air in (compiled, plain):
            try:
                air.allocate_all(trs)
                errors.append(None)
            except AllocationError as exc:
                errors.append(exc)
        if bad is None:
            assert errors == [None, None]
            rebuilt += 1
            assert compiled.operations == plain.operations == [op["id"] for op in ops]
            last = max(op["t0"] + len(op["vertices"]) for op in ops)
            _check_counts(compiled, m, occ, start, last)
            _check_counts(plain, m, occ, start, last)
            for op, _ in trs:
                assert compiled.holdings(op) == plain.holdings(op)
            # what a planner reads: the bitmap made from the loaded lists
            bitmap = compiled.bitmap()
            del bitmap
            for op, tr in trs:  # each trajectory that holds something is refused again
                held = uses(
                    m,
                    tr.t0,
                    tr.vertices.tolist(),
                    tr.ground_flags.tolist(),
                    reserved=hover == "reserved",
                )
                assert compiled.fits(tr) == (not held), op
        else:
            refused += 1
            assert errors[0] is not None and errors[1] is not None
            assert str(errors[0]) == str(errors[1])
            assert compiled.n_operations == plain.n_operations == 0
            last = max(op["t0"] + len(op["vertices"]) for op in ops)
            for air in (compiled, plain):  # nothing kept
                _check_counts(air, m, Occupancy(m), start, last)
            # the first refused is the oracle's: all before it allocate one by one
            names = [op for op, _ in trs]
            k = names.index(bad)
            again = CompiledAirspace(unit, hover=hover, now=start)  # type: ignore[arg-type]
            again.allocate_all(trs[:k])
            with pytest.raises(AllocationError):
                again.allocate(*trs[k])
    assert refused > 10 and rebuilt > 10


# -- the service's rebuild from stored rows -------------------------------------------------
@pytest.fixture
def stored(tmp_path: Path) -> Iterator[Any]:
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    add_operators(url, {"alice": "operator"})
    engine = make_engine(url)
    try:
        yield url, make_sessionmaker(engine)
    finally:
        engine.dispose()


def _store(sessions: Any, ops: list[dict[str, Any]]) -> None:
    with sessions() as s:
        operator = crud.list_operators(s)[0].id
        rows = [
            crud.operation_values(
                operation_id=op["id"],
                operator_id=operator,
                kind="path",
                route=crud.Route(op["t0"], op["vertices"], op["ground"]),
                request={},
            )
            for op in ops
        ]
        crud.insert_operations(s, rows=rows)
        for op in ops:
            if op["state"] != "accepted":
                s.execute(
                    update(OperationRow)
                    .where(OperationRow.id == op["id"])
                    .values(state=op["state"], end_reason="ended_early", held_until=op["t0"] + 1)
                )
        s.commit()


@pytest.mark.parametrize("spec", MAPS)
def test_the_rebuild_from_storage_refuses_by_name_or_rebuilds_as_the_oracle(
    graphs: dict[str, tuple[Any, Model]], spec: str, tmp_path: Path
):
    unit, m = graphs[spec]
    settings = ServiceSettings(map=spec, db_url="sqlite://")
    rng = np.random.default_rng(11 + len(spec))
    refused = rebuilt = 0
    for case in range(30):
        url = f"sqlite:///{tmp_path / f'case{case}.db'}"
        add_operators(url, {"alice": "operator"})
        engine = make_engine(url)
        sessions = make_sessionmaker(engine)
        try:
            now = 40
            ops = _ops(rng, m, now)
            for op in ops:
                op["id"] = f"{case}-{op['id']}"
            _store(sessions, ops)
            live = _live(ops, now)
            bad, occ = _expect(m, live, settings.hover)
            if bad is not None:
                refused += 1
                with pytest.raises(ServiceStateError, match=f"stored operation {bad} cannot"):
                    rebuild(sessions, unit, settings, now)
                continue
            rebuilt += 1
            air = rebuild(sessions, unit, settings, now)
            assert air.now == now
            assert sorted(air.operations) == sorted(op["id"] for op in live)
            last = max([now, *(op["t0"] + len(op["vertices"]) for op in live)])
            _check_counts(air, m, occ, now, last)
        finally:
            engine.dispose()
    assert refused > 3 and rebuilt > 3


def test_a_service_started_on_two_conflicting_stored_operations_refuses_naming_one(
    graphs: dict[str, tuple[Any, Model]], stored: Any
):
    """Two rows that meet through a conflict set only (not the same resource)."""
    url, sessions = stored
    unit, m = graphs["grid:4x4:40"]
    e = next(
        e for e in range(m.n_edges) if any(m.conflict(e, f) and f != e for f in range(m.n_edges))
    )
    f = next(f for f in sorted(m.conflicts[e]) if f != e and f < m.n_edges)
    ops = [
        {
            "id": "first",
            "t0": 30,
            "vertices": [m.src[e], m.dst[e]],
            "ground": [0],
            "state": "accepted",
        },
        {
            "id": "second",
            "t0": 30,
            "vertices": [m.src[f], m.dst[f]],
            "ground": [0],
            "state": "activated",
        },
    ]
    _store(sessions, ops)
    with (
        pytest.raises(ServiceStateError, match="stored operation second cannot"),
        start_uss(url, unit, FakeClock()),
    ):
        pass


def test_rows_whose_lengths_disagree_with_their_arrival_are_not_spliced_together(
    graphs: dict[str, tuple[Any, Model]], stored: Any
):
    """The rebuild reads every row's list as written, as one-by-one allocation does.

    Two rows whose ``t_end`` disagrees with their vertex lists (one a step longer, one a
    step shorter) have the right total: read as one run of numbers cut by ``t_end``,
    the second row's trajectory starts with the first row's last vertex.
    """
    _, sessions = stored
    unit, m = graphs["grid:4x4:40"]
    chain = _legal_chain(m, 8)
    path_a, path_b = chain[:5], chain[5:]  # b starts where a's last step would end
    ops = [
        {"id": "a", "t0": 30, "vertices": path_a, "ground": [0] * 4, "state": "accepted"},
        {"id": "b", "t0": 60, "vertices": path_b, "ground": [0] * 2, "state": "accepted"},
    ]
    _store(sessions, ops)
    with sessions() as s:  # a says it arrives a step early, b a step late
        s.execute(update(OperationRow).where(OperationRow.id == "a").values(t_end=33))
        s.execute(update(OperationRow).where(OperationRow.id == "b").values(t_end=63))
        s.commit()
    settings = ServiceSettings(map="grid:4x4:40", db_url="sqlite://")
    one_by_one = CompiledAirspace(unit, now=20)
    for op in ops:
        one_by_one.allocate(op["id"], Trajectory(op["t0"], op["vertices"], op["ground"]))
    try:
        air = rebuild(sessions, unit, settings, 20)
    except ServiceStateError:
        return  # refused as inconsistent storage: fine
    held = {op: tr.vertices.tolist() for op, tr in air.trajectories().items()}
    assert held == {"a": path_a, "b": path_b}
    assert air.holdings("a") == one_by_one.holdings("a")


def _legal_chain(m: Model, n: int, avoid: set[int] | None = None) -> list[int]:
    """``n`` vertices joined by unit edges, without going back."""
    avoid = avoid or set()
    for start in range(m.n_vertices):
        if start in avoid:
            continue
        chain = [start]
        while len(chain) < n:
            nxt = [m.dst[e] for e in range(m.n_edges) if m.src[e] == chain[-1]]
            nxt = [v for v in nxt if v not in chain and v not in avoid]
            if not nxt:
                break
            chain.append(nxt[0])
        if len(chain) == n:
            return chain
    raise AssertionError
