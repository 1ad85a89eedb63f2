"""Zones whose windows reach past what an instant can say are refused, not a 500."""

from __future__ import annotations

from dataclasses import replace

from fastapi.testclient import TestClient

from skylanes.graph import build_unit_graph, load_map
from skylanes.service import ServiceSettings, create_app
from tests.zones.helpers import LOCAL, lonlat

from .conftest import FakeClock, add_operators

UNIT = replace(build_unit_graph(load_map("grid:4x4:40"), d=10.0), crs=LOCAL)


def test_a_zone_ending_past_the_year_9999_is_refused(db_url: str) -> None:
    keys = add_operators(db_url, {"fire": "authority"})
    auth = {"Authorization": f"Bearer {keys['fire']}"}
    settings = ServiceSettings(map="grid:4x4:40", db_url=db_url)
    (center,) = lonlat([60.0], [40.0]).tolist()
    with TestClient(create_app(settings, unit=UNIT, clock=FakeClock())) as c:
        for end in (10**13, 2**62):
            doc = {
                "type": "Feature",
                "properties": {"id": "z", "radius_m": 20, "end": end},
                "geometry": {"type": "Point", "coordinates": center},
            }
            r = c.post("/v1/zones", json=doc, headers=auth)
            assert r.status_code == 422, r.text
            assert "beyond any instant" in r.json()["detail"]
            listed = c.get("/v1/zones", headers=auth)
            assert listed.status_code == 200 and listed.json()["zones"] == [], listed.text
        doc["properties"]["end"] = 10**9  # (about 32 years at 1 s: fine)
        assert c.post("/v1/zones", json=doc, headers=auth).status_code == 201
