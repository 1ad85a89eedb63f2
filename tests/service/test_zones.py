"""Zones in the service: an authority posts and lifts them, operators plan around them."""

from __future__ import annotations

import json
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.exc import OperationalError

from skylanes.cli import main
from skylanes.graph import build_unit_graph, load_map
from skylanes.service import ServiceSettings, create_app
from skylanes.service.db import ZoneRow, make_engine, make_sessionmaker
from tests.zones.helpers import LOCAL, square

from .conftest import FakeClock, add_operators
from .helpers import unit_path

if TYPE_CHECKING:
    import pytest

UNIT = replace(build_unit_graph(load_map("grid:4x4:40"), d=10.0), crs=LOCAL)


def node(x: float, y: float) -> int:
    d = np.linalg.norm(UNIT.xyz[:, :2] - np.array([x, y]), axis=1)
    return int(np.argmin(d))


FIRE = square("fire", 30, 30, 50, 50, start=15, end=500, reason="fire").to_geojson()
ROUTE = unit_path(UNIT, node(0, 40), node(120, 40))  # along y = 40, through (40, 40)


def start(url: str, clock: FakeClock) -> TestClient:
    settings = ServiceSettings(map="grid:4x4:40", db_url=url)
    return TestClient(create_app(settings, unit=UNIT, clock=clock))


def path(departure: int) -> dict:
    return {"path": {"departure": departure, "vertices": ROUTE}}


def test_an_authority_closes_and_lifts_a_zone(db_url):
    url = db_url
    keys = add_operators(
        url, {"admin": "admin", "alice": "operator", "bob": "operator", "fire": "authority"}
    )

    def as_(who):
        return {"Authorization": f"Bearer {keys[who]}"}

    clock = FakeClock()
    with start(url, clock) as client:
        before = client.post("/v1/operations", json=path(20), headers=as_("bob"))
        assert before.status_code == 201, before.text
        # an operator may not post a zone
        r = client.post("/v1/zones", json=FIRE, headers=as_("alice"))
        assert r.status_code == 403
        r = client.post("/v1/zones", json=FIRE, headers=as_("fire"))
        assert r.status_code == 201, r.text
        (zone,) = r.json()["zones"]
        assert zone["id"] == "fire" and zone["reason"] == "fire"
        assert zone["blocked_edges"] > 0 and zone["blocked_hover_points"] > 0
        assert zone["start"]["step"] == 15 and zone["end"]["step"] == 500
        # bob's operation, approved before, was rerouted around it before the answer
        assert r.json()["outcomes"]["affected"] == 1
        assert r.json()["outcomes"]["rerouted"] == 1
        assert zone["crossing_operations"] == 0
        ops = client.get("/v1/operations", headers=as_("bob")).json()["operations"]
        assert [(o["affected_by"], o["trajectory_version"]) for o in ops] == [([], 2)]
        # alice's request through it is rejected with the zone's id
        r = client.post("/v1/operations", json=path(40), headers=as_("alice"))
        assert r.status_code == 409, r.text
        assert r.json()["reason"] == "zone" and r.json()["zone"] == "fire"
        body = {
            "waypoint_groups": [[node(0, 40)], [node(40, 40)]],
            "earliest_departure": 30,
            "constraints": [{"type": "deadline", "group": 1, "at": 200}],
        }
        r = client.post("/v1/operations", json=body, headers=as_("alice"))
        assert r.status_code == 409 and r.json()["zone"] == "fire", r.text
        # bad zones: 422 with a reason, nothing changes
        bad = json.loads(json.dumps(FIRE))
        bad["properties"].update(id="low", lower_m=50, upper_m=10)
        r = client.post("/v1/zones", json=bad, headers=as_("fire"))
        assert r.status_code == 422 and "low" in r.json()["detail"]
        r = client.post("/v1/zones", json=FIRE, headers=as_("admin"))  # the same id again
        assert r.status_code == 422 and "already" in r.json()["detail"]
        r = client.post("/v1/zones", json={"type": "Point"}, headers=as_("fire"))
        assert r.status_code == 422
        listed = client.get("/v1/zones", headers=as_("alice")).json()["zones"]
        assert [z["id"] for z in listed] == ["fire"]
        assert client.get("/v1/zones/fire", headers=as_("bob")).json()["id"] == "fire"
        assert client.get("/v1/zones/nope", headers=as_("bob")).status_code == 404
        assert client.get("/v1/zones").status_code == 401
    # a restart keeps it, before any request is served
    with start(url, clock) as client:
        assert [z["id"] for z in client.get("/v1/zones", headers=as_("bob")).json()["zones"]] == [
            "fire"
        ]
        r = client.post("/v1/operations", json=path(40), headers=as_("alice"))
        assert r.status_code == 409 and r.json()["zone"] == "fire"
        ops = client.get("/v1/operations", headers=as_("bob")).json()["operations"]
        assert [(o["affected_by"], o["trajectory_version"]) for o in ops] == [([], 2)]
        assert client.delete("/v1/zones/fire", headers=as_("alice")).status_code == 403
        assert client.delete("/v1/zones/fire", headers=as_("fire")).status_code == 204
        assert client.delete("/v1/zones/fire", headers=as_("fire")).status_code == 404
        # lifted: its resources are free again
        r = client.post("/v1/operations", json=path(40), headers=as_("alice"))
        assert r.status_code == 201, r.text
        ops = client.get("/v1/operations", headers=as_("bob")).json()["operations"]
        assert [o["affected_by"] for o in ops] == [[]]
    with start(url, clock) as client:
        assert client.get("/v1/zones", headers=as_("bob")).json()["zones"] == []


def test_zones_with_instants_use_the_service_epoch(db_url):
    url = db_url
    keys = add_operators(url, {"fire": "authority"})
    doc = json.loads(json.dumps(FIRE))
    doc["properties"].update(start="2026-12-01T12:00:30Z", end="2026-12-01T12:01:00Z")
    with start(url, FakeClock()) as client:
        r = client.post(
            "/v1/zones",
            json={"type": "FeatureCollection", "features": [doc]},
            headers={"Authorization": f"Bearer {keys['fire']}"},
        )
        assert r.status_code == 201, r.text
        (zone,) = r.json()["zones"]
        assert (zone["start"]["step"], zone["end"]["step"]) == (30, 60)


def test_operators_add_an_authority(db_url, capsys):
    url = db_url
    code = main(["operators", "add", "fire", "--role", "authority", "--db", url, "--json"])
    out = capsys.readouterr().out
    assert code == 0 and json.loads(out)["role"] == "authority"


# -- commits that raise: the airspace and storage agree, and a stored zone is in force --
def _stored_zone_ids(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as s:
            return set(s.scalars(select(ZoneRow.id)))
    finally:
        engine.dispose()


def _commits(state: Any, monkeypatch: pytest.MonkeyPatch, *, land: bool) -> None:
    """Every commit of the USS's sessions raises; it went through first if ``land``."""
    real = state.session

    def lossy() -> Any:
        s = real()
        commit = s.commit

        def fails() -> None:
            if land:
                commit()
            statement, msg = "COMMIT", "connection lost during COMMIT"
            raise OperationalError(statement, {}, ConnectionError(msg))

        s.commit = fails
        return s

    monkeypatch.setattr(state, "session", lossy)


def _in_force_here(client: TestClient, key: str) -> bool:
    """Whether the airspace keeps a path through the fire out (reason ``zone``)."""
    r = client.post("/v1/operations", json=path(40), headers={"Authorization": f"Bearer {key}"})
    if r.status_code == 201:  # give the airspace back for the next question
        client.delete(
            f"/v1/operations/{r.json()['id']}", headers={"Authorization": f"Bearer {key}"}
        )
        return False
    assert r.status_code == 409 and r.json()["zone"] == "fire", r.text
    return True


def test_a_zone_whose_commit_raises_after_it_landed_is_in_force(db_url, monkeypatch):
    keys = add_operators(db_url, {"fire": "authority", "alice": "operator"})
    clock = FakeClock()
    auth = {"Authorization": f"Bearer {keys['fire']}"}
    with start(db_url, clock) as client:
        _commits(client.app.state.uss, monkeypatch, land=True)
        r = client.post("/v1/zones", json=FIRE, headers=auth)
        monkeypatch.undo()
        assert _stored_zone_ids(db_url) == {"fire"}
        # stored, so in force: no path through it (before: lifted from the airspace, 503)
        assert _in_force_here(client, keys["alice"])
        assert r.status_code == 201, r.text
        assert [z["id"] for z in client.get("/v1/zones", headers=auth).json()["zones"]] == ["fire"]
    with start(db_url, clock) as client:  # and a restart agrees
        assert _in_force_here(client, keys["alice"])


def test_a_zone_whose_commit_fails_is_in_force_wherever_it_may_be_stored(db_url, monkeypatch):
    keys = add_operators(db_url, {"fire": "authority", "alice": "operator"})
    clock = FakeClock()
    auth = {"Authorization": f"Bearer {keys['fire']}"}
    with start(db_url, clock) as client:
        _commits(client.app.state.uss, monkeypatch, land=False)
        r = client.post("/v1/zones", json=FIRE, headers=auth)
        monkeypatch.undo()
        assert r.status_code == 503, r.text
        stored = _stored_zone_ids(db_url)
        assert stored == set()
        # SQLite (this process its only writer) proves it absent: nothing changed; a
        # server-side database cannot, so the zone stays in force here (the safe side)
        assert _in_force_here(client, keys["alice"]) is db_url.startswith("postgresql")
        # posted again: stored and in force
        again = client.post("/v1/zones", json=FIRE, headers=auth)
        if db_url.startswith("postgresql"):
            assert again.status_code == 422 and "already" in again.text
            assert client.delete("/v1/zones/fire", headers=auth).status_code == 204
            again = client.post("/v1/zones", json=FIRE, headers=auth)
        assert again.status_code == 201, again.text
        assert _stored_zone_ids(db_url) == {"fire"}
        assert _in_force_here(client, keys["alice"])


def test_a_lift_whose_commit_raises_after_it_landed_lifts_the_zone(db_url, monkeypatch):
    keys = add_operators(db_url, {"fire": "authority", "alice": "operator"})
    clock = FakeClock()
    auth = {"Authorization": f"Bearer {keys['fire']}"}
    with start(db_url, clock) as client:
        assert client.post("/v1/zones", json=FIRE, headers=auth).status_code == 201
        _commits(client.app.state.uss, monkeypatch, land=True)
        r = client.delete("/v1/zones/fire", headers=auth)
        monkeypatch.undo()
        assert _stored_zone_ids(db_url) == set()
        assert r.status_code == 204, r.text
        assert not _in_force_here(client, keys["alice"])
        assert client.get("/v1/zones", headers=auth).json()["zones"] == []
