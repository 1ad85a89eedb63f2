"""What one request may cost the USS: work budgets, the planner queue, what is shown."""

from __future__ import annotations

import threading
import time
from typing import Any

from .conftest import FakeClock, add_operators, start_uss
from .helpers import separation_violations, trajectories_of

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
        assert "20000 labels" in r.json()["detail"]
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
