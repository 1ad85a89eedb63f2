"""SIGKILL while a real ``skylanes serve`` takes a peer's notification and reroutes for it.

A peer's intent (``POST /uss/v1/operational_intents``) becomes zones and a rerouting batch
of our operations that cross it, stored in one transaction. The server is killed inside
that transaction, its rows written but not committed (``paused_serve`` stops there);
after the restart the peer's intent is not in force at all, the rebuilt airspace equals
storage, and the same notification again puts it in force whole (every volume a stored
zone, the crossing operations rerouted), with no separation violation and no entry into
a stored zone (``skylanes.verify``).
"""

from __future__ import annotations

import datetime as dt
import json
import threading
import time
import uuid
from typing import TYPE_CHECKING, Any

import httpx
from cryptography.hazmat.primitives import serialization
from sqlalchemy import select

from skylanes.graph.io import save_graph
from skylanes.intents import IntentConfig, entity_id, intent_status, operational_intent
from skylanes.plans import Plan
from skylanes.schedule import schedule_table
from skylanes.service.db import OperationRow, ZoneRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory
from skylanes.verify import zone_incursions
from skylanes.zones import parse_zones
from tests.service.conftest import add_operators
from tests.service.helpers import unit_path
from tests.service.server import start_server
from tests.service.test_reroute_crash import LEAD, UNIT, _check, _now
from tests.zones.helpers import LOCAL

from .conftest import token

if TYPE_CHECKING:
    from pathlib import Path

STEP_S = 60.0


def _epoch(url: str, key: str) -> dt.datetime:
    now = httpx.get(f"{url}/healthz", headers={"Authorization": f"Bearer {key}"}).json()["now"]
    when = dt.datetime.fromisoformat(now["time"].replace("Z", "+00:00"))
    return when - dt.timedelta(seconds=now["step"] * STEP_S)


def _node(x: float, y: float) -> int:
    import numpy as np

    return int(np.argmin(np.linalg.norm(UNIT.xyz[:, :2] - np.array([x, y]), axis=1)))


def _notification(
    name: str, epoch: dt.datetime, t0: int, y: float = 100
) -> tuple[str, dict[str, Any]]:
    """A peer's intent flying back and forth along the grid's row ``y`` from ``t0``."""
    there = unit_path(UNIT, _node(0, y), _node(200, y))
    route = there + there[::-1][1:] + there[1:] + there[::-1][1:]
    config = IntentConfig(epoch, step_s=STEP_S, manager="uss2", crs=LOCAL)
    eid = entity_id(name, "uss2")
    intent = operational_intent(
        Plan(name, Trajectory(t0, route)), UNIT, config, status=intent_status(eid, 0, "accepted")
    )
    body = {
        "operational_intent_id": eid,
        "operational_intent": json.loads(json.dumps(intent)),
        "subscriptions": [{"subscription_id": str(uuid.uuid4()), "notification_index": 1}],
    }
    return eid, body


def _peer_zones(db_url: str) -> dict[str, list[Any]]:
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = list(s.scalars(select(ZoneRow).where(ZoneRow.id.like("f3548.%"))))
            out: dict[str, list[Any]] = {}
            for r in rows:
                out.setdefault(r.id.split(".")[1], []).append(r.feature)
            return out
    finally:
        engine.dispose()


def _live(db_url: str) -> dict[str, Trajectory]:
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = s.scalars(select(OperationRow).where(OperationRow.state != "ended"))
            return {r.id: Trajectory(r.t0, r.vertices, r.ground) for r in rows}
    finally:
        engine.dispose()


def _check_peers(db_url: str, volumes: dict[str, int]) -> None:
    """Each notified intent whole or absent, and no stored trajectory entering its zones."""
    held = _peer_zones(db_url)
    for eid, features in held.items():
        assert len(features) == volumes[eid], (eid, len(features), volumes[eid])
    zones = [
        z
        for features in held.values()
        for z in parse_zones({"type": "FeatureCollection", "features": features})
    ]
    live = _live(db_url)
    if live and zones:
        report = zone_incursions(schedule_table(UNIT, live), zones, crs=LOCAL)
        assert report.zone_incursions == 0, report.examples


def _fill(url: str, keys: list[str], now: int) -> int:
    """Operations up the grid's columns, across its row y = 100; how many approved."""
    approved = 0
    for k, x in enumerate((0, 40, 80, 120, 160, 200)):
        body = {
            "waypoint_groups": [[_node(x, 0)], [_node(x, 200)]],
            "earliest_departure": now + LEAD + 3 + 2 * k,
        }
        r = httpx.post(
            f"{url}/v1/operations",
            json=body,
            headers={"Authorization": f"Bearer {keys[k % len(keys)]}"},
            timeout=30,
        )
        approved += r.status_code == 201
    return approved


def test_sigkill_mid_notification_applies_the_peer_intent_whole_or_not_at_all(
    db_url: str, tmp_path: Path, keys: Any
):
    graph = save_graph(UNIT, tmp_path / "grid.npz")
    pem = tmp_path / "authority.pem"
    pem.write_bytes(
        keys[0]
        .public_key()
        .public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    )
    mark = tmp_path / "paused"
    env = {
        "SKYLANES_USS_PUBLIC_KEY": str(pem),
        "SKYLANES_USS_BASE_URL": "https://uss1.example/skylanes",
        "SKYLANES_TEST_MARK": str(mark),
    }
    ops = add_operators(db_url, {"alice": "operator", "bob": "operator", "fire": "authority"})
    peer = {"Authorization": f"Bearer {token(keys[0])}"}

    def start(module: str = "skylanes.cli") -> Any:
        return start_server(db_url, map_=str(graph), step_seconds=STEP_S, env=env, module=module)

    server = start("tests.service.uss.paused_serve")
    try:
        fire = ops["fire"]
        epoch, now = _epoch(server.url, fire), _now(server.url, fire)
        assert _fill(server.url, [ops["alice"], ops["bob"]], now) >= 4
        eid, body = _notification("p0", epoch, now + LEAD + 2)
        volumes = {eid: len(body["operational_intent"]["details"]["volumes"])}
        answered: list[int] = []

        def post() -> None:
            try:
                r = httpx.post(
                    f"{server.url}/uss/v1/operational_intents", json=body, headers=peer, timeout=60
                )
                answered.append(r.status_code)
            except httpx.TransportError:
                pass  # killed before it answered

        poster = threading.Thread(target=post)
        poster.start()
        deadline = time.monotonic() + 60
        while not mark.exists():  # (the batch's rows written, not committed)
            assert time.monotonic() < deadline, "the notification's batch was never stored"
            time.sleep(0.02)
        server.kill()  # SIGKILL: no shutdown code runs
        poster.join(30)
    finally:
        server.stop()
    assert answered == []
    assert eid not in _peer_zones(db_url)  # (not in force at all)
    _check_peers(db_url, volumes)
    server = start()
    try:
        assert _check(db_url, server.url, ops["fire"], {}) == 0  # (nothing rerouted)
        r = httpx.post(
            f"{server.url}/uss/v1/operational_intents", json=body, headers=peer, timeout=60
        )
        assert r.status_code == 204, r.text
        _check_peers(db_url, volumes)
        assert eid in _peer_zones(db_url)  # (in force now, whole)
        assert _check(db_url, server.url, ops["fire"], {}) > 0  # (ours rerouted around it)
    finally:
        server.kill()
    _check_peers(db_url, volumes)
