"""Zones in the service: an authority posts and lifts them, operators plan around them."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
from fastapi.testclient import TestClient

from skylanes.cli import main
from skylanes.graph import build_unit_graph, load_map
from skylanes.service import ServiceSettings, create_app
from tests.zones.helpers import LOCAL, square

from .conftest import FakeClock, add_operators
from .helpers import unit_path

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
        assert zone["crossing_operations"] == 1
        assert zone["start"]["step"] == 15 and zone["end"]["step"] == 500
        # bob's operation, approved before, keeps its plan and is flagged
        ops = client.get("/v1/operations", headers=as_("bob")).json()["operations"]
        assert [o["affected_by"] for o in ops] == [["fire"]]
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
        assert [o["affected_by"] for o in ops] == [["fire"]]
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
