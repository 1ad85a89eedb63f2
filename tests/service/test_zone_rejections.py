"""The service's 409: a request the zones alone keep out says so, and names the zones."""

from __future__ import annotations

from tests.zones.helpers import square

from .conftest import FakeClock, add_operators
from .test_zones import node, start

# a strip across the whole 4 x 4 grid of 40 m at x = 60: every way west to east crosses it
WALL = square("wall", 50, -10, 70, 130, reason="closure").to_geojson()
ASIDE = square("aside", 100, 100, 130, 130).to_geojson()  # around (120, 120)


def across(deadline: int | None = None) -> dict:
    body: dict = {
        "waypoint_groups": [[node(0, 40)], [node(120, 40)]],
        "earliest_departure": 30,
    }
    if deadline is not None:
        body["constraints"] = [{"type": "deadline", "group": 1, "at": deadline}]
    return body


def test_a_request_the_zones_keep_out_is_rejected_for_them(db_url):
    keys = add_operators(db_url, {"alice": "operator", "gov": "authority"})
    alice = {"Authorization": f"Bearer {keys['alice']}"}
    with start(db_url, FakeClock()) as client:
        for zone in (ASIDE, WALL):
            r = client.post(
                "/v1/zones", json=zone, headers={"Authorization": f"Bearer {keys['gov']}"}
            )
            assert r.status_code == 201, r.text
        r = client.post("/v1/operations", json=across(), headers=alice)
        assert r.status_code == 409, r.text
        body = r.json()
        assert body["reason"] == "zone" and body["zone"] == "wall" and body["zones"] == ["wall"]
        assert "'wall'" in body["detail"] and body["conflict"] is None
        # a deadline no way can meet, wall or not: the time constraints, no zone named
        r = client.post("/v1/operations", json=across(deadline=32), headers=alice)
        assert r.status_code == 409, r.text
        body = r.json()
        assert body["reason"] == "constraint" and body["zone"] is None and body["zones"] == []
        # west of the wall: approved
        near = {"waypoint_groups": [[node(0, 40)], [node(40, 40)]], "earliest_departure": 30}
        assert client.post("/v1/operations", json=near, headers=alice).status_code == 201
