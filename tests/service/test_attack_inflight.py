"""A real server under concurrent replans, off-plan replans, zone posts and new requests.

Threads hit one ``skylanes serve`` at once; then the stored rows and versions are read
back and checked by an oracle of this file's own (the unit graph's conflict sets and
shapely, nothing of the service's or ``skylanes.verify``'s):

* each operation's current trajectory is its last version's, numbered 1, 2, ... without
  a gap;
* a version not rejoined keeps the previous one's steps before its ``since``, and
  ``since`` is at least its planning step plus the lead;
* what the drones fly (each version from its ``since`` to the next one's) never puts two
  of them on conflicting resources at one step, and is what the server holds;
* from each zone's announcement plus the lead, no flown chord meets its polygon, but the
  way out of a drone inside it at the step its version starts.
"""

from __future__ import annotations

import contextlib
import itertools
import threading
from collections import defaultdict
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest
from pyproj import Transformer
from shapely.geometry import LineString, Point, box
from sqlalchemy import select

from skylanes.graph import build_unit_graph, load_map
from skylanes.graph.io import save_graph
from skylanes.service.db import OperationRow, VersionRow, make_engine, make_sessionmaker
from skylanes.zones import blocked_resources
from tests.zones.helpers import LOCAL, square

from .conftest import add_operators
from .server import start_server

if TYPE_CHECKING:
    from pathlib import Path


class Model:
    """The model data of one unit graph: positions, conflict sets, edge ids."""

    def __init__(self, unit: Any) -> None:
        self.unit = unit
        self.xy = np.asarray(unit.xyz, dtype=float)[:, :2]
        self.n_e = n_e = unit.n_edges
        ptr, idx = unit.conflict_ptr, unit.conflict_idx
        self.conf = [set(idx[ptr[r] : ptr[r + 1]].tolist()) for r in range(n_e + unit.n_vertices)]
        pairs = zip(unit.edge_src, unit.edge_dst, strict=True)
        self.edge = {(int(u), int(v)): e for e, (u, v) in enumerate(pairs)}


UNIT = replace(build_unit_graph(load_map("grid:5x5:40"), d=10.0), crs=LOCAL)
M = Model(UNIT)
XY = M.xy
LEAD = 3  # the service's default replan_lead_steps
BOXES = [(50.0, 50.0, 110.0, 110.0), (90.0, 90.0, 150.0, 150.0), (0.0, 60.0, 40.0, 100.0)]
_TO_LONLAT = Transformer.from_crs(LOCAL, "EPSG:4326", always_xy=True)


def _node(x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(XY - np.array([x, y]), axis=1)))


BORDER = sorted({_node(x, y) for x in (0, 80, 160) for y in (0, 80, 160)} - {_node(80, 80)})


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _now(url: str, key: str) -> int:
    return int(httpx.get(f"{url}/healthz", headers=_auth(key)).json()["now"]["step"])


def _stored(db_url: str) -> tuple[dict[str, Any], dict[str, list[Any]]]:
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = {r.id: r for r in s.scalars(select(OperationRow))}
            versions: dict[str, list[Any]] = defaultdict(list)
            for v in s.scalars(select(VersionRow).order_by(VersionRow.version)):
                versions[v.operation_id].append(v)
    finally:
        engine.dispose()
    return rows, versions


def _uses(m: Model, t0: int, verts: list[int], ground: list[int]) -> dict[int, int]:
    out = {}
    for i in range(len(verts) - 1):
        if not ground[i]:
            u, v = verts[i], verts[i + 1]
            out[t0 + i] = m.n_e + u if u == v else m.edge[u, v]
    return out


def _flown(m: Model, rows: dict[str, Any], versions: dict[str, list[Any]]) -> dict[str, Any]:
    """op -> (step -> resource, step -> vertex, steps exempt from the zones, off-graph)."""
    out: dict[str, Any] = {}
    for op, row in rows.items():
        vs = versions.get(op) or []
        if row.state == "ended" and row.end_reason == "cancelled":
            continue
        if not vs:
            out[op] = (_uses(m, row.t0, row.vertices, row.ground), {}, [], set())
            continue
        steps: dict[int, int] = {}
        where: dict[int, int] = {}
        off: set[int] = set()
        sinces = [v.since if v.since is not None else -(10**9) for v in vs]
        for k, v in enumerate(vs):
            lo, hi = sinces[k], sinces[k + 1] if k + 1 < len(vs) else 10**12
            uses = _uses(m, v.t0, v.vertices, v.ground)
            steps.update({t: r for t, r in uses.items() if lo <= t < hi})
            where.update(
                {v.t0 + i: int(x) for i, x in enumerate(v.vertices) if lo <= v.t0 + i < hi}
            )
            if v.rejoined and v.step is not None:
                off.update(range(v.step, v.since))
        out[op] = (steps, where, sinces, off)
    return out


def _occupancy(url: str, key: str, start: int, stop: int) -> dict[int, set[int]]:
    out: dict[int, set[int]] = {}
    while start <= stop:
        r = httpx.get(
            f"{url}/v1/airspace/occupancy",
            params={"from": start, "to": stop, "view": "resources"},
            headers=_auth(key),
            timeout=30,
        )
        r.raise_for_status()
        body = r.json()
        out.update({s["step"]: set(s["resources"]) for s in body["steps"]})
        if body["next"] is None:
            break
        start = body["next"]["step"]
    return out


def _check(
    m: Model, rows: dict[str, Any], versions: dict[str, list[Any]], zones: list[Any]
) -> int:
    """The oracle; returns how many versions replanned something."""
    changed = 0
    for op, vs in versions.items():
        row = rows[op]
        assert [v.version for v in vs] == list(range(1, len(vs) + 1)), op
        assert row.trajectory_version == vs[-1].version, op
        cur = vs[-1]
        if not (row.state == "ended" and row.end_reason == "cancelled"):
            assert (row.t0, row.vertices, row.ground) == (cur.t0, cur.vertices, cur.ground), op
        for old, new in itertools.pairwise(vs):
            changed += 1
            assert new.since is not None
            if new.step is not None:
                assert new.since >= new.step + LEAD, (op, new.step, new.since)
            if not new.rejoined and new.outcome != "cancelled":
                n = new.since - old.t0
                if n == 0:  # replanned from its take-off: nothing kept, it may go later
                    assert new.t0 >= old.t0, op
                    continue
                assert new.t0 == old.t0, op
                assert new.vertices[: n + 1] == old.vertices[: n + 1], (op, new.since)
                assert new.ground[:n] == old.ground[:n], (op, new.since)
    flown = _flown(m, rows, versions)
    at: dict[int, list[tuple[str, int]]] = defaultdict(list)
    for op, (steps, *_) in flown.items():
        for t, r in steps.items():
            at[t].append((op, r))
    for t, uses in at.items():
        for i, (a, ra) in enumerate(uses):
            for b, rb in uses[i + 1 :]:
                assert rb not in m.conf[ra], f"{a} and {b} conflict at step {t}"
    for zone, poly, announce in zones:
        hovers = set(blocked_resources(m.unit, zone).vertices.tolist())
        for op, (steps, where, sinces, off) in flown.items():
            exempt: set[int] = set()
            for s in sinces:
                t = s
                while where.get(t) in hovers:  # inside when its version starts: the way out
                    exempt.add(t)
                    t += 1
            for t, v in where.items():
                if t < announce + LEAD or t not in steps or t in exempt or t in off:
                    continue
                nxt = where.get(t + 1, v)
                chord = Point(m.xy[v]) if nxt == v else LineString([m.xy[v], m.xy[nxt]])
                assert not chord.intersects(poly), f"{op} enters {zone.id} at step {t}"
    return changed


def test_concurrent_replans_zone_posts_and_requests_keep_every_promise(
    tmp_path: Path,
) -> None:
    db_url = f"sqlite:///{tmp_path / 'uss.db'}"
    graph = save_graph(UNIT, tmp_path / "grid.npz")
    keys = add_operators(db_url, {"alice": "operator", "bob": "operator", "fire": "authority"})
    server = start_server(db_url, map_=str(graph), step_seconds=60)
    rng = np.random.default_rng(7)
    owner: dict[str, str] = {}
    zones: list[Any] = []
    errors: list[str] = []
    try:
        url = server.url
        now = _now(url, keys["fire"])
        for i in range(30):
            a, b = rng.choice(BORDER, size=2, replace=False).tolist()
            who = "alice" if i % 2 else "bob"
            body = {"waypoint_groups": [[a], [b]], "earliest_departure": now + int(i % 4)}
            r = httpx.post(f"{url}/v1/operations", json=body, headers=_auth(keys[who]))
            if r.status_code == 201:
                owner[r.json()["id"]] = who
        assert len(owner) > 10
        ops = sorted(owner)

        def replans(seed: int) -> None:
            g = np.random.default_rng(seed)
            with httpx.Client(base_url=url, timeout=60) as c:
                for _ in range(12):
                    op = str(g.choice(ops))
                    body: dict[str, Any] = {}
                    if g.random() < 0.5:  # off its plan, up to the reach limit and beyond
                        x, y = XY[int(g.choice(BORDER))] + g.uniform(-35, 35, 2)
                        lon, lat = _TO_LONLAT.transform(float(x), float(y))
                        body = {"position": {"lon": lon, "lat": lat, "altitude_m": 0.0}}
                    r = c.post(
                        f"/v1/operations/{op}/replan", json=body, headers=_auth(keys[owner[op]])
                    )
                    if r.status_code not in (200, 409, 422):
                        errors.append(f"replan {r.status_code}: {r.text}")

        def posts() -> None:
            with httpx.Client(base_url=url, timeout=60) as c:
                for k, b in enumerate(BOXES):
                    zone = square(f"z{k}", *b, start=now)
                    step = _now(url, keys["fire"])
                    r = c.post("/v1/zones", json=zone.to_geojson(), headers=_auth(keys["fire"]))
                    if r.status_code != 201:
                        errors.append(f"zone {r.status_code}: {r.text}")
                    else:
                        zones.append((zone, box(*b), step))

        def requests() -> None:  # new crossing requests while zones and replans go on
            g = np.random.default_rng(99)
            with httpx.Client(base_url=url, timeout=60) as c:
                for _ in range(8):
                    a, b = g.choice(BORDER, size=2, replace=False).tolist()
                    # the next step as of now (a loaded machine may take a step to get here)
                    soon = _now(url, keys["fire"]) + 1
                    body = {"waypoint_groups": [[a], [b]], "earliest_departure": soon}
                    r = c.post("/v1/operations", json=body, headers=_auth(keys["alice"]))
                    if r.status_code not in (201, 409):
                        errors.append(f"request {r.status_code}: {r.text}")

        threads = [threading.Thread(target=replans, args=(s,)) for s in range(3)]
        threads += [threading.Thread(target=posts), threading.Thread(target=requests)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert not errors, errors[:3]
        assert len(zones) == len(BOXES)
        end = _now(url, keys["fire"])
        rows, versions = _stored(db_url)
        changed = _check(M, rows, versions, zones)
        assert changed > 0
        # the server holds exactly what the drones fly from now on
        flown = _flown(M, rows, versions)
        want: dict[int, set[int]] = defaultdict(set)
        for steps, *_ in flown.values():
            for t, r in steps.items():
                if t >= end:
                    want[t].add(r)
        last = max(want) if want else end
        got = _occupancy(url, keys["fire"], end, last)
        got = {t: r for t, r in got.items() if r}
        assert got == dict(want)
    finally:
        server.stop()


# -- a fault half-way through a zone's batch, in process ---------------------------------
def _in_process(db_url: str) -> Any:
    from .test_inflight import Uss

    return Uss(db_url, monitor_seconds=0)


def _held(c: Any) -> dict[str, tuple[int, list[int], list[int]]]:
    air = c.app.state.uss.airspace
    return {
        op: (tr.t0, tr.vertices.tolist(), tr.ground_flags.astype(int).tolist())
        for op, tr in air.trajectories().items()
    }


@pytest.mark.parametrize("where", ["planning", "storing"])
def test_a_fault_half_way_through_a_zone_batch_changes_nothing_then_the_batch_goes_in(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    from skylanes.planners import reroute as reroute_lib
    from skylanes.service import crud

    from .test_inflight import UNIT as SMALL
    from .test_inflight import node

    db_url = f"sqlite:///{tmp_path / 'uss.db'}"
    uss = _in_process(db_url)
    ends = [((0, 40), (120, 40)), ((0, 80), (120, 80)), ((40, 0), (40, 120)), ((80, 0), (80, 120))]
    with uss.client() as c:
        for i in range(8):
            a, b = (node(*e) for e in ends[i % 4][:: 1 if i < 4 else -1])
            body = {
                "waypoint_groups": [[a], [b]],
                "earliest_departure": int(uss.clock.step) + 2 + i,
            }
            who = "alice" if i % 2 else "bob"
            r = c.post("/v1/operations", json=body, headers=uss.as_(who))
            assert r.status_code == 201, r.text
        before = _held(c)
        rows0, versions0 = _stored(db_url)
        zone = square("storm", 30, 30, 90, 90, start=int(uss.clock.step)).to_geojson()
        calls: list[int] = []
        real_replan, real_store = reroute_lib._replan, crud.store_replans

        def failing_replan(*args: Any, **kwargs: Any) -> Any:
            calls.append(1)
            if len(calls) == 2:  # the second of the batch
                msg = "injected"
                raise MemoryError(msg)
            return real_replan(*args, **kwargs)

        def failing_store(session: Any, **kwargs: Any) -> Any:
            calls.append(2)
            real_store(session, **kwargs)
            session.flush()  # half of it written, then the fault
            msg = "injected"
            raise OSError(msg)

        if where == "planning":
            monkeypatch.setattr(reroute_lib, "_replan", failing_replan)
        else:
            monkeypatch.setattr(crud, "store_replans", failing_store)
        with contextlib.suppress(MemoryError, OSError):
            r = c.post("/v1/zones", json=zone, headers=uss.as_("fire"))
            assert r.status_code >= 500, r.text
        monkeypatch.undo()
        assert len(calls) >= 2 if where == "planning" else calls == [2], calls
        assert _held(c) == before, "the airspace changed after a failed batch"
        assert c.app.state.uss.airspace.zones == [], "the zone stayed in force"
        rows1, versions1 = _stored(db_url)
        assert {k: v.trajectory_version for k, v in rows1.items()} == {
            k: v.trajectory_version for k, v in rows0.items()
        }
        assert sum(map(len, versions1.values())) == sum(map(len, versions0.values()))
        # the same zone again, without the fault: it goes in, checked by the oracle
        r = c.post("/v1/zones", json=zone, headers=uss.as_("fire"))
        assert r.status_code == 201, r.text
        assert r.json()["outcomes"]["affected"] > 1
        rows, versions = _stored(db_url)
        held = _held(c)
        for op, row in rows.items():
            if op in held:
                assert held[op] == (row.t0, row.vertices, [int(g) for g in row.ground]), op
        z = square("storm", 30, 30, 90, 90, start=int(uss.clock.step))
        step = int(uss.clock.step)
        assert _check(Model(SMALL), rows, versions, [(z, box(30, 30, 90, 90), step)]) > 1


def test_a_drone_rejoined_off_its_plan_then_crossed_by_a_zone_at_the_same_step_stays_flying(
    tmp_path: Path,
) -> None:
    from .test_inflight import ROUTE, _lonlat, node

    uss = _in_process(f"sqlite:///{tmp_path / 'uss.db'}")
    with uss.client() as c:
        body = {"path": {"departure": 20, "vertices": ROUTE}}
        r = c.post("/v1/operations", json=body, headers=uss.as_("bob"))
        assert r.status_code == 201, r.text
        op = r.json()["id"]
        uss.clock.step = 21
        lon, lat = _lonlat(0.0, 52.0)  # off its plan, by the vertex (0, 50)
        body = {"position": {"lon": lon, "lat": lat, "altitude_m": 0.0}}
        r = c.post(f"/v1/operations/{op}/replan", json=body, headers=uss.as_("bob"))
        assert r.status_code == 200, r.text
        assert r.json()["operation"]["trajectory"]["vertices"][0] == node(0, 50)
        air = c.app.state.uss.airspace
        flying = {t: dict(air.in_use(t)) for t in range(21, 24)}
        assert all(op in u.values() for u in flying.values())
        # at the same step, a zone over its destination: it cannot get there any more
        zone = square("dest", 110, 30, 130, 50, start=21).to_geojson()
        r = c.post("/v1/zones", json=zone, headers=uss.as_("fire"))
        assert r.status_code == 201, r.text
        assert r.json()["outcomes"]["cancelled"] == 0, r.json()["outcomes"]
        row = c.get(f"/v1/operations/{op}", headers=uss.as_("bob")).json()
        assert row["state"] != "ended", row
        assert {t: dict(air.in_use(t)) for t in range(21, 24)} == flying
