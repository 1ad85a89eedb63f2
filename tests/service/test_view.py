"""The viewer in the service: ``/view`` and the columns it reads, role by role.

An operator sees its own operations in full and the rest as occupancy; an authority every
trajectory (other operators' without their ids or names); an admin everything. The page
itself is opened in headless Chromium against a running ``skylanes serve``.
"""

from __future__ import annotations

import base64
from dataclasses import replace

import httpx
import numpy as np
from fastapi.testclient import TestClient

from skylanes.graph import build_unit_graph, load_map
from skylanes.graph.io import save_graph
from skylanes.service import ServiceSettings, create_app
from tests.browser import open_page
from tests.zones.helpers import LOCAL, square

from .conftest import FakeClock, add_operators
from .helpers import unit_path
from .server import start_server
from .test_zones import UNIT, node

FIRE = square("fire", 30, 30, 50, 50, start=15, end=500, reason="fire").to_geojson()
GRID = replace(build_unit_graph(load_map("grid:6x6:40"), d=10.0), crs=LOCAL)
LEAD = 3  # the service's default replan_lead_steps
ROLES = {"admin": "admin", "alice": "operator", "bob": "operator", "fire": "authority"}


def node6(x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(GRID.xyz[:, :2] - np.array([x, y]), axis=1)))


def _dec(text: str, dtype: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype=dtype)


def _rows(traffic: dict) -> dict[str, list[int]]:
    lengths = _dec(traffic["lengths"], "<i4")
    verts = _dec(traffic["vertices"], {"u16": "<u2", "i32": "<i4"}[traffic["vertex_type"]])
    cuts = np.cumsum(lengths)[:-1]
    return {i: v.tolist() for i, v in zip(traffic["ids"], np.split(verts, cuts), strict=True)}


def test_each_role_sees_what_it_may(tmp_path):
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    keys = add_operators(url, ROLES)

    def as_(who):
        return {"Authorization": f"Bearer {keys[who]}"}

    settings = ServiceSettings(map="grid:4x4:40", db_url=url)
    with TestClient(create_app(settings, unit=UNIT, clock=FakeClock())) as client:
        routes = {
            "alice": [unit_path(UNIT, node(0, 0), node(120, 0)), unit_path(UNIT, 0, 5)],
            "bob": [unit_path(UNIT, node(0, 120), node(120, 120))],
        }
        made: dict[str, list[str]] = {"alice": [], "bob": []}
        for who, paths in routes.items():
            for k, route in enumerate(paths):
                body = {"path": {"departure": 20 + 3 * k, "vertices": route}}
                r = client.post("/v1/operations", json=body, headers=as_(who))
                assert r.status_code == 201, r.text
                made[who].append(r.json()["id"])
        assert client.get("/v1/view/traffic").status_code == 401
        mine = client.get("/v1/view/traffic", headers=as_("alice")).json()
        assert (mine["scope"], mine["caller"], mine["now"]) == ("own", "alice", 10)
        got = _rows(mine["traffic"])
        assert set(got) == set(made["alice"])
        for op, route in zip(made["alice"], routes["alice"], strict=True):
            assert got[op] == route
        t0 = _dec(mine["traffic"]["t0"], "<i4").tolist()
        assert t0 == [20, 23]
        air = np.unpackbits(_dec(mine["traffic"]["airborne"], "u1"), bitorder="little")
        n = len(routes["alice"][0])
        assert air[: n - 1].all() and not air[n - 1]  # flown, then landed
        assert mine["traffic"]["info"]["operator"] == ["alice", "alice"]

        seen = client.get("/v1/view/traffic", headers=as_("fire")).json()
        assert seen["scope"] == "all" and seen["traffic"]["count"] == 3
        assert not set(seen["traffic"]["ids"]) & {*made["alice"], *made["bob"]}
        assert seen["traffic"]["info"]["operator"] == [None, None, None]
        assert sorted(_rows(seen["traffic"]).values()) == sorted(
            [*routes["alice"], *routes["bob"]]
        )
        everything = client.get("/v1/view/traffic", headers=as_("admin")).json()
        assert everything["traffic"]["ids"] == [*made["alice"], *made["bob"]]
        assert everything["traffic"]["info"]["operator"] == ["alice", "alice", "bob"]

        # a window that excludes them; a window backwards
        later = client.get("/v1/view/traffic", params={"from": 100}, headers=as_("admin"))
        assert later.json()["traffic"]["count"] == 0
        r = client.get("/v1/view/traffic", params={"from": 50, "to": 40}, headers=as_("bob"))
        assert r.status_code == 422

        graph = client.get("/v1/view/graph").json()  # public, like /v1/graph
        xy = _dec(graph["xy"], "<f4").reshape(-1, 2)
        assert np.allclose(xy + graph["origin"], UNIT.xyz[:, :2], atol=1e-3)
        pieces = _dec(graph["pieces"], "<i4").reshape(-1, 2)
        assert pieces.tolist() == np.column_stack([UNIT.edge_src, UNIT.edge_dst])[0::2].tolist()

        # a zone posted: what it reroutes is shown as flown now, with its versions (to
        # its operator, and to an authority without whose they are)
        assert mine["traffic"]["versions"] is None
        assert client.post("/v1/zones", json=FIRE, headers=as_("fire")).status_code == 201
        mine = client.get("/v1/view/traffic", headers=as_("alice")).json()["traffic"]
        version = dict(zip(mine["ids"], _dec(mine["version"], "<i4").tolist(), strict=True))
        changed = [op for op in made["alice"] if version[op] > 1]
        assert changed  # (the fire crosses alice's first route)
        old = mine["versions"]
        assert old is not None
        owners = [mine["ids"][k] for k in _dec(old["op"], "<i4").tolist()]
        assert sorted(set(owners)) == sorted(changed)
        numbers = _dec(old["version"], "<i4").tolist()
        verts = _dec(old["vertices"], {"u16": "<u2", "i32": "<i4"}[mine["vertex_type"]])
        pieces = np.split(verts, np.cumsum(_dec(old["lengths"], "<i4"))[:-1])
        for op, number, path, outcome in zip(owners, numbers, pieces, old["outcome"], strict=True):
            stored = client.get(f"/v1/operations/{op}/versions", headers=as_("alice")).json()
            (same,) = [v for v in stored["versions"] if v["version"] == number]
            assert path.tolist() == same["trajectory"]["vertices"]
            assert outcome == same["outcome"]
        marks = _dec(mine["marks"][old["outcome"][-1]], "<i4")
        assert marks[mine["ids"].index(owners[-1])] == _dec(old["since"], "<i4")[-1]
        # an authority sees the same versions and marks, without alice's ids
        seen = client.get("/v1/view/traffic", headers=as_("fire")).json()["traffic"]
        assert seen["versions"] is not None
        assert not set(seen["ids"]) & set(made["alice"])
        assert _dec(seen["versions"]["version"], "<i4").tolist() == numbers
        assert seen["versions"]["outcome"] == old["outcome"]
        k = _dec(seen["versions"]["op"], "<i4")[-1]
        assert _dec(seen["marks"][old["outcome"][-1]], "<i4")[k] == _dec(old["since"], "<i4")[-1]

        assert client.get("/v1/view/zones").status_code == 401
        (zone,) = client.get("/v1/view/zones", headers=as_("bob")).json()["zones"]
        listed = client.get("/v1/zones/fire", headers=as_("bob")).json()
        assert (zone["id"], zone["start"], zone["end"]) == ("fire", 15, 500)
        assert 2 * _dec(zone["pieces"], "<i4").size == listed["blocked_edges"]
        assert _dec(zone["hover"], "<i4").size == listed["blocked_hover_points"]
        ring = _dec(zone["rings"][0], "<f4").reshape(-1, 2) + graph["origin"]
        assert np.allclose(ring.min(axis=0), [30, 30], atol=0.5)

        page = client.get("/view")
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert "skylanes-data" in page.text and "<script src" not in page.text


def test_the_page_reads_the_uss_it_is_served_by(tmp_path):
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    keys = add_operators(url, {"alice": "operator", "bob": "operator"})
    server = start_server(url)
    try:
        with httpx.Client(base_url=server.url, timeout=30) as http:
            now = http.get("/healthz", headers={"Authorization": f"Bearer {keys['alice']}"})
            start = now.json()["now"]["step"] + 5
            unit = http.get("/v1/view/graph").json()
            n = unit["n_vertices"]
            made = []
            for who, (a, b) in (("alice", (0, n - 1)), ("alice", (3, n - 4)), ("bob", (1, 2))):
                body = {"waypoint_groups": [[a], [b]], "earliest_departure": start}
                r = http.post(
                    "/v1/operations", json=body, headers={"Authorization": f"Bearer {keys[who]}"}
                )
                assert r.status_code == 201, r.text
                made.append((who, r.json()["id"]))
        with open_page(tmp_path / "profile") as page:
            page.goto(f"{server.url}/view")
            page.fill("#key", keys["alice"])
            page.click("#connect button")
            page.wait_for_function("() => window.skylanesViewer.state().ready")
            state = page.evaluate("window.skylanesViewer.state()")
            assert state["mode"] == "live" and state["operations"] == 2
            assert "your operations in full" in page.inner_text("#summary")
            assert state["layers"]["heat"]  # the others' traffic: as occupancy
            page.wait_for_function("() => window.skylanesViewer.state().drawn === 2")
    finally:
        server.stop()


def test_the_live_page_shows_a_replan_from_the_event_stream_without_a_reload(tmp_path):
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    keys = add_operators(url, {"alice": "operator", "fire": "authority"})
    graph = save_graph(GRID, tmp_path / "grid.npz")
    # each stream ends after a second: the page opens the next after the last event read
    env = {"SKYLANES_EVENTS_STREAM_SECONDS": "1"}
    server = start_server(url, map_=str(graph), step_seconds=60, env=env)
    try:
        alice = httpx.Client(
            base_url=server.url, headers={"Authorization": f"Bearer {keys['alice']}"}, timeout=30
        )
        now = alice.get("/healthz").json()["now"]["step"]
        # straight across the middle of the grid, from the next step on
        route = unit_path(GRID, node6(0, 100), node6(200, 100))
        body = {"path": {"departure": now + 1, "vertices": route}}
        r = alice.post("/v1/operations", json=body)
        assert r.status_code == 201, r.text
        op = r.json()["id"]
        with open_page(tmp_path / "profile") as page:
            page.goto(f"{server.url}/view")
            page.fill("#key", keys["alice"])
            page.click("#connect button")
            page.wait_for_function("() => window.skylanesViewer.state().ready")
            page.wait_for_function("() => window.skylanesViewer.state().live.streaming")
            page.evaluate("window.notReloaded = true")
            first = page.evaluate("id => window.skylanesViewer.operation(id)", op)
            assert first["version"] == 1 and first["versions"] == [] and first["event"] is None
            page.wait_for_function("() => window.skylanesViewer.state().live.opened >= 3")
            live = page.evaluate("window.skylanesViewer.state().live")
            assert live["events"] == 1  # its approval, read once: each stream resumed after it
            assert live["lastEventId"] is not None

            # an authority closes the middle of the grid: the flight is rerouted
            now = alice.get("/healthz").json()["now"]["step"]
            storm = square("storm", 70, 70, 130, 130, start=now + LEAD + 2).to_geojson()
            r = httpx.post(
                f"{server.url}/v1/zones",
                json=storm,
                headers={"Authorization": f"Bearer {keys['fire']}"},
                timeout=60,
            )
            assert r.status_code == 201, r.text
            assert r.json()["outcomes"]["rerouted"] == 1
            # the stream's events refresh the page at once (its polling, while the
            # stream is open, is every 30 s)
            page.wait_for_function(
                "id => (window.skylanesViewer.operation(id) || {}).version === 2",
                arg=op,
                timeout=10_000,
            )
            # (version 2 may come first with a refresh the zone's own event asks for;
            # the operation's event follows on the same stream)
            page.wait_for_function(
                "id => (window.skylanesViewer.operation(id) || {}).event != null",
                arg=op,
                timeout=10_000,
            )
            got = page.evaluate("id => window.skylanesViewer.operation(id)", op)
            stored = alice.get(f"/v1/operations/{op}/versions").json()["versions"]
            assert got["versions"] == [[1, "approved"], [2, "rerouted"]]
            assert got["marks"]["rerouted"] == stored[1]["since"]["step"]
            assert got["event"] in {"rerouted", "affected"}
            assert page.evaluate("window.notReloaded") is True
            stored_events = alice.get(f"/v1/operations/{op}/events").json()
            page.wait_for_function(
                "n => window.skylanesViewer.state().live.events === n",
                arg=len(stored_events["events"]),
            )
            page.wait_for_function(
                "() => window.skylanesViewer.state().zones.includes('storm')", timeout=10_000
            )
    finally:
        server.stop()
