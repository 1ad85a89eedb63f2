"""Per-operator quotas: live operations held, and requests per second (429, Retry-After)."""

from __future__ import annotations

from typing import Any

from skylanes.service._quota import Quotas

from .conftest import FakeClock, add_operators, start_uss
from .helpers import unit_path


def _path(unit: Any, departure: int, a: int, b: int) -> dict[str, Any]:
    return {"path": {"departure": departure, "vertices": unit_path(unit, a, b)}}


def test_an_operator_past_its_live_operations_gets_429_until_one_ends_or_lands(
    db_url: str, grid_unit: Any
):
    keys = add_operators(db_url, {"alice": "operator", "bob": "operator"})
    auth = {who: {"Authorization": f"Bearer {key}"} for who, key in keys.items()}
    clock = FakeClock()
    routes = [(0, 3), (12, 15), (0, 12), (3, 15)]
    with start_uss(db_url, grid_unit, clock, max_live_operations_per_operator=2) as client:
        first = client.post(
            "/v1/operations", json=_path(grid_unit, 20, 0, 3), headers=auth["alice"]
        )
        second = client.post(
            "/v1/operations", json=_path(grid_unit, 40, 12, 15), headers=auth["alice"]
        )
        assert first.status_code == second.status_code == 201
        landing = first.json()["trajectory"]["arrival"]["step"]
        third = client.post(
            "/v1/operations", json=_path(grid_unit, 60, 0, 12), headers=auth["alice"]
        )
        assert third.status_code == 429, third.text
        assert third.json()["reason"] == "quota"
        # the first lands at its arrival: that is when to try again
        assert int(third.headers["Retry-After"]) == landing - 10
        planned = {"waypoint_groups": [[0], [15]]}
        assert (
            client.post("/v1/operations", json=planned, headers=auth["alice"]).status_code == 429
        )
        # another operator is not held up
        other = client.post(
            "/v1/operations", json=_path(grid_unit, 80, 3, 15), headers=auth["bob"]
        )
        assert other.status_code == 201
        # a cancellation gives the slot back
        assert (
            client.delete(
                f"/v1/operations/{second.json()['id']}", headers=auth["alice"]
            ).status_code
            == 200
        )
        again = client.post(
            "/v1/operations", json=_path(grid_unit, 100, 0, 12), headers=auth["alice"]
        )
        assert again.status_code == 201, again.text
        assert (
            client.post(
                "/v1/operations", json=_path(grid_unit, 120, 12, 15), headers=auth["alice"]
            ).status_code
            == 429
        )
    # after a restart the operations held still count; a landing gives a slot back
    with start_uss(db_url, grid_unit, clock, max_live_operations_per_operator=2) as client:
        late = _path(grid_unit, 140, *routes[3])
        assert client.post("/v1/operations", json=late, headers=auth["alice"]).status_code == 429
        clock.step = landing + 1
        assert client.post("/v1/operations", json=late, headers=auth["alice"]).status_code == 201


def test_an_operator_past_its_request_rate_gets_429_with_retry_after(db_url: str, grid_unit: Any):
    keys = add_operators(db_url, {"alice": "operator", "bob": "operator"})
    auth = {who: {"Authorization": f"Bearer {key}"} for who, key in keys.items()}
    overrides = {"operator_requests_per_second": 0.01, "operator_burst": 3}
    with start_uss(db_url, grid_unit, FakeClock(), **overrides) as client:
        for _ in range(3):  # the burst
            assert client.get("/v1/operations", headers=auth["alice"]).status_code == 200
        r = client.get("/v1/operations", headers=auth["alice"])
        assert r.status_code == 429
        assert r.json()["reason"] == "quota"
        assert 90 <= int(r.headers["Retry-After"]) <= 100  # one token per 100 s
        body = _path(grid_unit, 20, 0, 3)
        assert client.post("/v1/operations", json=body, headers=auth["alice"]).status_code == 429
        assert client.get("/v1/operations", headers=auth["bob"]).status_code == 200
        assert client.get("/healthz").status_code == 200  # (no key, no quota)


def test_a_moved_landing_counts_until_the_new_step_and_once():
    q = Quotas(max_live=5, rate=1.0, burst=1, step_seconds=1.0, clock=lambda: 0.0)
    q.load([(1, "a", 10), (1, "b", 10)])
    q.moved("a", 20)  # later
    q.moved("b", 5)  # earlier
    assert q.held(1, 4) == 2
    assert q.held(1, 5) == 1  # b landed at its new step
    assert q.held(1, 15) == 1  # a still flies past its first landing
    q.moved("a", 30)
    assert q.held(1, 25) == 1
    assert q.held(1, 30) == 0
    q.load([(2, "c", 10)])
    q.moved("c", 40)
    q.ended("c")
    assert q.held(2, 10) == q.held(2, 50) == 0
    q.moved("gone", 99)  # not live: nothing to move
    assert q.held(3, 0) == 0
