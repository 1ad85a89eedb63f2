"""SIGKILL while a real ``skylanes serve`` takes a peer's notification and reroutes for it.

A peer's intent (``POST /uss/v1/operational_intents``) becomes zones and a rerouting batch
of our operations that cross it, stored in one transaction. The server is killed at
fractions of the time one such notification took; after each restart the peer's intent
is in force whole (every volume a stored zone, the crossing operations rerouted) or not
at all, the rebuilt airspace equals storage, and ``skylanes.verify`` finds no separation
violation and no entry into a stored zone.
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
from tests.service.test_reroute_crash import LEAD, UNIT, _check, _fill, _now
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
    env = {
        "SKYLANES_USS_PUBLIC_KEY": str(pem),
        "SKYLANES_USS_BASE_URL": "https://uss1.example/skylanes",
    }
    ops = add_operators(db_url, {"alice": "operator", "bob": "operator", "fire": "authority"})
    who = [ops["alice"], ops["bob"]]

    def peer() -> dict[str, str]:  # (a fresh token each time: the test runs for minutes)
        return {"Authorization": f"Bearer {token(keys[0])}"}

    volumes: dict[str, int] = {}

    def start() -> Any:
        return start_server(db_url, map_=str(graph), step_seconds=STEP_S, env=env)

    server = start()
    try:
        assert _fill(server.url, who, 0) > 40
        epoch, now = _epoch(server.url, ops["fire"]), _now(server.url, ops["fire"])
        eid, body = _notification("p0", epoch, now + LEAD + 2)
        volumes[eid] = len(body["operational_intent"]["details"]["volumes"])
        t0 = time.perf_counter()
        r = httpx.post(
            f"{server.url}/uss/v1/operational_intents", json=body, headers=peer(), timeout=120
        )
        took = time.perf_counter() - t0
        assert r.status_code == 204, r.text
    finally:
        server.kill()
    assert len(_peer_zones(db_url)[eid]) == volumes[eid]
    _check_peers(db_url, volumes)
    server = start()
    try:
        rerouted = _check(db_url, server.url, ops["fire"], {})
    finally:
        server.stop()
    assert rerouted > 0  # (the notification rerouted some of ours: the kills land in that)
    outcomes = []
    for k, (fraction, row) in enumerate(((0.1, 40), (0.6, 160))):
        server = start()
        try:  # (another row each time: operations the earlier intents did not reroute)
            now = _now(server.url, ops["fire"])
            eid, body = _notification(f"p{k + 1}", epoch, now + LEAD + 2, row)
            volumes[eid] = len(body["operational_intent"]["details"]["volumes"])
            answered: list[int] = []

            def post(
                doc: dict[str, Any] = body, url: str = server.url, out: list[int] = answered
            ) -> None:
                try:
                    r = httpx.post(
                        f"{url}/uss/v1/operational_intents", json=doc, headers=peer(), timeout=120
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
        _check_peers(db_url, volumes)
        outcomes.append((bool(answered), eid in _peer_zones(db_url)))
        server = start()
        try:
            _check(db_url, server.url, ops["fire"], {})
            # after the restart the intent is in force as stored: the same again is a no-op
            # or puts it in force now, whole
            r = httpx.post(
                f"{server.url}/uss/v1/operational_intents", json=body, headers=peer(), timeout=120
            )
            assert r.status_code == 204, r.text
        finally:
            server.kill()
        _check_peers(db_url, volumes)
        assert eid in _peer_zones(db_url)
    # at least one kill landed before the notification's commit (nothing of it stored)
    assert (False, False) in outcomes, outcomes
