"""What one request may cost the USS: work budgets, the planner queue, what is shown."""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

from .conftest import FakeClock, Harness, add_operators, start_uss
from .helpers import separation_violations, trajectories_of, unit_path

HELD = 5


def _auth(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _crowded_request(unit: Any) -> dict[str, Any]:
    """A goal whose hover point is held for a long time: Pareto labels pile up meanwhile."""
    starts = [v for v in range(unit.n_vertices) if v != HELD]
    return {
        "waypoint_groups": [starts, [HELD]],
        "earliest_departure": 12,
        "constraints": [{"type": "max_flight", "start": 0, "end": 1, "steps": 60}],
        "horizon_steps": 500,
    }


def test_a_request_over_its_work_budget_is_refused(db_url: str, grid_unit: Any):
    keys = add_operators(db_url, {"alice": "operator", "bob": "operator"})
    with start_uss(
        db_url, grid_unit, FakeClock(), clocks="pareto", max_search_labels=20_000
    ) as client:
        hold = {"path": {"departure": 12, "vertices": [HELD] * 400}}
        assert (
            client.post("/v1/operations", json=hold, headers=_auth(keys["bob"])).status_code == 201
        )
        r = client.post(
            "/v1/operations", json=_crowded_request(grid_unit), headers=_auth(keys["alice"])
        )
        assert r.status_code == 422, r.text
        assert r.json()["reason"] == "work_budget"
        assert "20000 labels" in r.json()["detail"], r.text
        # refused up front: more start vertices than labels to seed them
        few = {"waypoint_groups": [list(range(40)), [60]], "earliest_departure": 12}
    with start_uss(db_url, grid_unit, FakeClock(), max_search_labels=30) as client:
        r = client.post("/v1/operations", json=few, headers=_auth(keys["alice"]))
        assert r.status_code == 422, r.text
        assert r.json()["reason"] == "work_budget"
        assert "at least 41 labels" in r.json()["detail"]
        ops = client.get("/v1/operations", headers=_auth(keys["alice"])).json()
        assert ops["count"] == 0


def test_waiting_for_a_planner_holds_no_worker_thread(db_url: str, grid_unit: Any, monkeypatch):
    """Planning blocked: queued requests hold no thread, a full queue answers 503."""
    from skylanes.service import core

    keys = add_operators(db_url, {"alice": "operator", "bob": "operator"})
    real_plan = core.fast_plan
    release = threading.Event()
    planning = threading.Event()

    def slow(*args, **kwargs):
        if args[1].operation_id != "warm-up":
            planning.set()
            release.wait(20)
        return real_plan(*args, **kwargs)

    monkeypatch.setattr(core, "fast_plan", slow)
    answers: list[Any] = []
    with start_uss(
        db_url, grid_unit, FakeClock(), worker_threads=2, planning_threads=1, planning_queue=2
    ) as client:

        def post(v: int) -> None:
            body = {"waypoint_groups": [[v], [15]], "earliest_departure": 12 + v}
            answers.append(client.post("/v1/operations", json=body, headers=_auth(keys["alice"])))

        threads = [threading.Thread(target=post, args=(v,)) for v in range(6)]
        try:
            threads[0].start()
            assert planning.wait(10)
            for t in threads[1:]:
                t.start()
            deadline = time.monotonic() + 10
            while len(answers) < 3 and time.monotonic() < deadline:
                time.sleep(0.01)
            busy = [a for a in answers if a.status_code == 503]
            # one plans, two wait, three are refused at once; the server's two threads
            # still serve other requests (the search holds one, the waiting ones none)
            assert len(busy) == 3, [a.status_code for a in answers]
            assert all(a.headers["Retry-After"] == "1" for a in busy)
            assert all(a.json()["reason"] == "busy" for a in busy)
            t0 = time.monotonic()
            for _ in range(3):
                r = client.get("/v1/operations", headers=_auth(keys["bob"]))
                assert r.status_code == 200, r.text
            assert time.monotonic() - t0 < 5
        finally:
            release.set()
            for t in threads:
                t.join(20)
    assert sorted(a.status_code for a in answers) == [201, 201, 201, 503, 503, 503]
    approved = [a.json() for a in answers if a.status_code == 201]
    assert separation_violations(grid_unit, trajectories_of(approved)) == 0


def test_occupancy_does_not_stop_planning(uss: Harness):
    """The occupancy is read beside searches (the lock held shared), not alone."""
    route = unit_path(uss.unit, 0, 3)
    uss.post("alice", "/v1/operations", {"path": {"departure": 20, "vertices": route}})
    state = uss.client.app.state.uss
    answers: list[Any] = []
    window = {"from": 20, "to": 40}
    with state.lock.shared():  # a search in progress
        reader = threading.Thread(
            target=lambda: answers.append(uss.get("bob", "/v1/airspace/occupancy", **window))
        )
        reader.start()
        reader.join(5)
        answered = bool(answers)
    reader.join(10)
    assert answered, "the occupancy waited for the search to end"
    assert answers[0].status_code == 200


def test_operators_see_counts_per_street_not_trajectories(uss: Harness):
    route = unit_path(uss.unit, 0, 3)
    uss.post("alice", "/v1/operations", {"path": {"departure": 20, "vertices": route}})
    window = {"from": 20, "to": 40, "interval": 10}
    # counts per step and street would trace a lone drone: operators get intervals
    assert uss.get("bob", "/v1/airspace/occupancy", **window).status_code == 422
    assert uss.get("bob", "/v1/airspace/occupancy", interval=60).status_code == 200
    r = uss.get("admin", "/v1/airspace/occupancy", **window)
    assert r.status_code == 200, r.text
    occ = r.json()
    assert occ["view"] == "streets"
    assert occ["steps"] is None
    assert "resources" not in r.text
    edges = [uss.unit.find_edge(a, b) for a, b in itertools.pairwise(route)]
    for i, interval in enumerate(occ["intervals"]):
        start = interval["start"]["step"]
        assert start == 20 + 10 * i
        flown = {int(uss.unit.edge_spatial[e]) for e in edges[start - 20 : start - 10]}
        assert set(interval["streets"]) == flown
        assert interval["operations"] == [1] * len(flown)  # one operation, however long
    assert uss.get("bob", "/v1/airspace/occupancy", view="resources").status_code == 403
    detail = uss.get("admin", "/v1/airspace/occupancy", view="resources", **{"from": 20})
    assert detail.status_code == 200
    assert detail.json()["steps"][0]["resources"] == [edges[0]]


def test_an_authority_reads_every_resource_page_by_page(db_url: str, grid_unit: Any):
    keys = add_operators(db_url, {"alice": "operator", "watch": "authority"})
    with start_uss(db_url, grid_unit, FakeClock(), occupancy_page_entries=100) as client:
        for i, (a, b) in enumerate([(0, 3), (12, 15), (3, 0)]):  # (the last, later)
            body = {"path": {"departure": 20 + 40 * i, "vertices": unit_path(grid_unit, a, b)}}
            assert (
                client.post("/v1/operations", json=body, headers=_auth(keys["alice"])).status_code
                == 201
            )
        whole, pages, start = {}, 0, 20
        while start is not None:
            params = {"from": start, "to": 400, "view": "resources"}
            page = client.get(
                "/v1/airspace/occupancy", params=params, headers=_auth(keys["watch"])
            )
            assert page.status_code == 200, page.text
            body = page.json()
            assert sum(1 + len(s["resources"]) for s in body["steps"]) <= 100
            whole.update({s["step"]: s["resources"] for s in body["steps"]})
            start, pages = body["next"], pages + 1
        assert pages > 1
        assert sorted(whole) == list(range(20, 401))
        state = client.app.state.uss
        with state.lock:
            expected = {t: sorted(state.airspace.in_use(t)) for t in range(20, 401)}
        assert whole == expected


def test_listing_returns_summaries_compact_runs_and_pages_by_bytes(db_url: str, grid_unit: Any):
    keys = add_operators(db_url, {"alice": "operator"})
    hover = [70] * 3000  # hovering: one run of 3,000 steps
    with start_uss(db_url, grid_unit, FakeClock(), max_list_bytes=40_000) as client:
        for i in range(4):
            body = {"path": {"departure": 20 + 3001 * i, "vertices": hover}}
            assert (
                client.post("/v1/operations", json=body, headers=_auth(keys["alice"])).status_code
                == 201
            )
        listing = client.get("/v1/operations", headers=_auth(keys["alice"])).json()
        assert listing["count"] == 4
        assert listing["next_offset"] is None
        summary = listing["operations"][0]["trajectory"]
        assert summary["vertices"] is None and summary["vertex_runs"] is None
        assert (summary["departure"]["step"], summary["arrival"]["step"]) == (20, 3019)
        compact = client.get(
            "/v1/operations", params={"trajectory": "compact"}, headers=_auth(keys["alice"])
        ).json()
        assert compact["operations"][0]["trajectory"]["vertex_runs"] == [[70, 3000]]
        assert compact["operations"][0]["trajectory"]["ground_runs"] == [[False, 2999]]
        # full trajectories: a page stops at the byte budget, the next goes on from there
        seen, offset, pages = [], 0, 0
        while offset is not None:
            params = {"trajectory": "full", "offset": offset}
            r = client.get("/v1/operations", params=params, headers=_auth(keys["alice"]))
            assert len(r.content) <= 40_000 + 500
            page = r.json()
            assert page["count"] >= 1
            seen += page["operations"]
            offset, pages = page["next_offset"], pages + 1
        assert pages == 4
        assert [len(o["trajectory"]["vertices"]) for o in seen] == [3000] * 4
        one = client.get(f"/v1/operations/{seen[0]['id']}", headers=_auth(keys["alice"])).json()
        assert one["trajectory"]["vertices"] == hover


def test_health_without_a_key_is_minimal_and_metrics_need_a_key(uss: Harness):
    assert uss.client.get("/healthz").json() == {"status": "ok"}
    assert uss.client.get("/healthz", headers={"Authorization": "Bearer sky.x.y"}).json() == {
        "status": "ok"
    }
    assert "now" in uss.get("bob", "/healthz").json()
    assert uss.client.get("/metrics").status_code == 401
    assert uss.get("bob", "/metrics").status_code == 403
    r = uss.get("admin", "/metrics")
    assert r.status_code == 200
    assert "skylanes_http_requests_total" in r.text


def test_metrics_on_a_listener_of_their_own(db_url: str, grid_unit: Any):
    import socket

    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    keys = add_operators(db_url, {"admin": "admin"})
    with start_uss(db_url, grid_unit, FakeClock(), metrics="off", metrics_port=port) as client:
        assert client.get("/metrics", headers=_auth(keys["admin"])).status_code == 404
        text = httpx.get(f"http://127.0.0.1:{port}/metrics", timeout=5).text
        assert "skylanes_http_requests_total" in text
    public = start_uss(db_url, grid_unit, FakeClock(), metrics="public")
    with public as client:
        assert client.get("/metrics").status_code == 200
