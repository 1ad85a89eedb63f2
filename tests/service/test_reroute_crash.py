"""SIGKILL in the middle of a zone's rerouting batch: each operation has its old version or
its new one, never neither and never both, and the airspace rebuilt equals the stored one.

A real ``skylanes serve`` holds many operations; an authority posts a zone across them
and the server is killed while it answers (at fractions of the time one batch took).
After each restart the stored rows, versions and events are checked against each other,
the occupancy the server reports against an airspace built from the stored trajectories
alone, and the stored trajectories with the independent checks of ``skylanes.verify``
(separation, and no entry into a stored zone after it starts, which is later than the
replans' lead).
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
from sqlalchemy import select

from skylanes.airspace import Airspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.graph.io import save_graph
from skylanes.schedule import schedule_table
from skylanes.service.db import (
    EventRow,
    OperationRow,
    VersionRow,
    ZoneRow,
    make_engine,
    make_sessionmaker,
)
from skylanes.trajectory import Trajectory
from skylanes.verify import zone_incursions
from skylanes.zones import parse_zones
from tests.zones.helpers import LOCAL, square

from .conftest import add_operators
from .helpers import separation_violations
from .server import start_server

if TYPE_CHECKING:
    from pathlib import Path

UNIT = replace(build_unit_graph(load_map("grid:6x6:40"), d=10.0), crs=LOCAL)
LEAD = 3  # the service's default replan_lead_steps
OUTCOME_EVENTS = {"replanned", "diverted", "contingent"}


def _stored(db_url: str) -> tuple[list[Any], dict[str, list[Any]], list[Any], set[str]]:
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = list(s.scalars(select(OperationRow).order_by(OperationRow.seq)))
            versions: dict[str, list[Any]] = defaultdict(list)
            for v in s.scalars(select(VersionRow).order_by(VersionRow.version)):
                versions[v.operation_id].append(v)
            events = list(s.scalars(select(EventRow).order_by(EventRow.id)))
            zones = set(s.scalars(select(ZoneRow.id)))
            return rows, versions, events, zones
    finally:
        engine.dispose()


def _occupancy(url: str, key: str, start: int, stop: int) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    while start <= stop:
        r = httpx.get(
            f"{url}/v1/airspace/occupancy",
            params={"from": start, "to": stop, "view": "resources"},
            headers={"Authorization": f"Bearer {key}"},
            timeout=30,
        )
        r.raise_for_status()
        body = r.json()
        out.update({s["step"]: sorted(s["resources"]) for s in body["steps"]})
        if body["next"] is None:
            break
        start = body["next"]["step"]
    return out


def _check(db_url: str, url: str, key: str, posted: dict[str, dict[str, Any]]) -> int:
    """Check the stored state and the restarted server; the operations replanned."""
    rows, versions, events, zones = _stored(db_url)
    by_op: dict[str, list[Any]] = defaultdict(list)
    for e in events:
        by_op[e.operation_id].append(e)
    for r in rows:
        assert len(r.vertices) == r.t_end - r.t0 + 1 and len(r.ground) == len(r.vertices) - 1
        vs = versions.get(r.id, [])
        if vs:  # numbered 1, 2, ..., the row the newest
            assert [v.version for v in vs] == list(range(1, len(vs) + 1))
            newest = vs[-1]
            assert r.trajectory_version == newest.version
            assert (r.t0, r.vertices, r.ground) == (newest.t0, newest.vertices, newest.ground)
        else:
            assert r.trajectory_version == 1
        changes = [e for e in by_op[r.id] if e.reason in OUTCOME_EVENTS]
        assert [e.trajectory_version for e in changes] == list(range(2, r.trajectory_version + 1))
    # each zone is stored with all its batch's events, or neither: every operation told
    # it crossed a zone has that batch's outcome next, and each changed version is one
    for zid in posted:
        told = [e for e in events if e.reason == "affected_by_zone" and zid in e.detail["zones"]]
        assert told == [] if zid not in zones else True
    for r in rows:
        mine = by_op[r.id]
        for i, e in enumerate(mine):
            if e.reason == "affected_by_zone":
                outcome = mine[i + 1]
                assert outcome.reason in (*OUTCOME_EVENTS, "unchanged")
                assert outcome.detail["cause"] == "zone"
        zone_versions = [v for v in versions.get(r.id, []) if v.cause == "zone"]
        zone_changes = [
            e for e in mine if e.reason in OUTCOME_EVENTS and e.detail["cause"] == "zone"
        ]
        assert len(zone_versions) == len(zone_changes)
    live = {r.id: Trajectory(r.t0, r.vertices, r.ground) for r in rows if r.state != "ended"}
    assert separation_violations(UNIT, live) == 0
    stored_zones = [z for zid, doc in posted.items() if zid in zones for z in parse_zones(doc)]
    if live and stored_zones:
        report = zone_incursions(schedule_table(UNIT, live), stored_zones, crs=LOCAL)
        assert report.zone_incursions == 0, report.examples
    # the airspace the server rebuilt holds exactly the stored trajectories
    now = httpx.get(f"{url}/healthz", headers={"Authorization": f"Bearer {key}"}).json()
    start = now["now"]["step"] + 1
    stop = max([start, *(t.t_end for t in live.values())])
    air = Airspace(UNIT, hover="reserved", now=min([start, *(t.t0 for t in live.values())]))
    for op, tr in live.items():
        air.allocate(op, tr)
    air.advance(start)
    expected = {t: sorted(air.in_use(t)) for t in range(start, stop + 1)}
    assert _occupancy(url, key, start, stop) == expected
    return sum(r.trajectory_version > 1 for r in rows)


def _fill(url: str, keys: list[str], seed: int) -> int:
    """Approve waypoint-group operations across the grid; returns how many."""
    rng = np.random.default_rng(seed)
    border = [
        v for v in range(UNIT.n_vertices) if v < 36 and (v % 6 in (0, 5) or v // 6 in (0, 5))
    ]
    now = _now(url, keys[0])
    approved = 0
    for i in range(90):
        a, b = rng.choice(border, size=2, replace=False).tolist()
        body = {
            "waypoint_groups": [[a], [b]],
            "earliest_departure": now + 2 + int(rng.integers(0, 40)),
        }
        r = httpx.post(
            f"{url}/v1/operations",
            json=body,
            headers={"Authorization": f"Bearer {keys[i % len(keys)]}"},
            timeout=30,
        )
        approved += r.status_code == 201
    return approved


def _now(url: str, key: str) -> int:
    health = httpx.get(f"{url}/healthz", headers={"Authorization": f"Bearer {key}"}).json()
    return int(health["now"]["step"])


def _zone(zid: str, x: float, y: float, now: int) -> dict[str, Any]:
    # it starts after the replans' lead, so no stored trajectory may enter it at all
    return square(zid, x - 30, y - 30, x + 30, y + 30, start=now + LEAD + 2).to_geojson()


def test_sigkill_mid_reroute_leaves_old_or_new_versions_and_the_airspace_equal(
    db_url: str, tmp_path: Path
):
    graph = save_graph(UNIT, tmp_path / "grid.npz")
    keys = add_operators(db_url, {"alice": "operator", "bob": "operator", "fire": "authority"})
    fire = keys["fire"]
    server = start_server(db_url, map_=str(graph), step_seconds=60)
    posted: dict[str, dict[str, Any]] = {}
    try:
        assert _fill(server.url, [keys["alice"], keys["bob"]], 0) > 40
        now = _now(server.url, fire)
        # one batch without a kill: how long it takes
        posted["z0"] = _zone("z0", 100, 100, now)
        t0 = time.perf_counter()
        r = httpx.post(
            f"{server.url}/v1/zones",
            json=posted["z0"],
            headers={"Authorization": f"Bearer {fire}"},
            timeout=60,
        )
        took = time.perf_counter() - t0
        assert r.status_code == 201, r.text
        outcomes = r.json()["outcomes"]
        assert outcomes["affected"] > 0 and outcomes["affected"] == sum(
            v for k, v in outcomes.items() if k != "affected"
        )
    finally:
        server.kill()
    replanned = _check_restarted(db_url, graph, fire, posted)
    assert replanned > 0
    centres = [(60, 60), (140, 140), (60, 140), (140, 60)]
    killed: list[str] = []
    for k, fraction in enumerate((0.1, 0.5, 0.95)):
        server = start_server(db_url, map_=str(graph), step_seconds=60)
        try:
            _fill(server.url, [keys["alice"], keys["bob"]], k + 1)
            now = _now(server.url, fire)
            zid = f"z{k + 1}"
            posted[zid] = _zone(zid, *centres[k], now)
            answered: list[int] = []

            def post(
                doc: dict[str, Any] = posted[zid], url: str = server.url, out: list[int] = answered
            ) -> None:
                try:
                    r = httpx.post(
                        f"{url}/v1/zones",
                        json=doc,
                        headers={"Authorization": f"Bearer {fire}"},
                        timeout=60,
                    )
                    out.append(r.status_code)
                except httpx.TransportError:
                    pass  # killed before it answered

            poster = threading.Thread(target=post)
            poster.start()
            time.sleep(took * fraction)
            server.kill()  # SIGKILL: no shutdown code runs
            poster.join(30)
        finally:
            server.stop()
        _check_restarted(db_url, graph, fire, posted)
        if not answered:
            killed.append(zid)
    # killed before the answer, and at least once before the batch's commit (its zone is
    # not stored, nor anything of its batch)
    assert set(killed) - _stored(db_url)[3]


def _check_restarted(db_url: str, graph: Path, key: str, posted: dict[str, dict[str, Any]]) -> int:
    server = start_server(db_url, map_=str(graph), step_seconds=60)
    try:
        return _check(db_url, server.url, key, posted)
    finally:
        server.stop()
