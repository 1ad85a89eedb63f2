"""Eight clients at once into one crowded area: no two win the same space-time resource."""

from __future__ import annotations

import threading
from typing import Any

import httpx
import numpy as np

from skylanes.airspace import Airspace
from skylanes.trajectory import Trajectory

from .conftest import add_operators
from .helpers import separation_violations, trajectories_of, unit_path
from .server import start_server
from .test_durability import UNIT

CROSS = [(1, 13), (13, 1), (4, 7), (7, 4), (5, 10), (10, 5), (6, 9), (9, 6)]


def _client(url: str, key: str, seed: int, now: int, log: list[dict[str, Any]]) -> None:
    rng = np.random.default_rng(seed)
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {key}"}, timeout=60) as c:
        for _ in range(25):
            a, b = CROSS[int(rng.integers(len(CROSS)))]
            if rng.random() < 0.7:
                dep = now + 2 + int(rng.integers(0, 10))
                body: dict[str, Any] = {
                    "path": {"departure": dep, "vertices": unit_path(UNIT, a, b)}
                }
            else:
                body = {
                    "waypoint_groups": [[a], [5, 6, 9, 10], [b]],
                    "earliest_departure": now + 2,
                    "horizon_steps": 300,
                }
            r = c.post("/v1/operations", json=body)
            assert r.status_code in (201, 409), r.text
            log.append({"key": key, "body": body, "status": r.status_code, "answer": r.json()})


def test_eight_concurrent_clients_never_share_a_resource(db_url: str):
    keys = add_operators(db_url, {f"op{i}": "operator" for i in range(8)})
    server = start_server(db_url, step_seconds=60)
    log: list[dict[str, Any]] = []
    try:
        auth = {"Authorization": f"Bearer {keys['op0']}"}
        now = httpx.get(f"{server.url}/healthz", headers=auth).json()["now"]["step"]
        threads = [
            threading.Thread(target=_client, args=(server.url, k, i, now, log))
            for i, k in enumerate(keys.values())
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        approved = []
        for k in keys.values():
            r = httpx.get(
                f"{server.url}/v1/operations",
                params={"limit": 1000, "trajectory": "full"},
                headers={"Authorization": f"Bearer {k}"},
            )
            approved += r.json()["operations"]
    finally:
        server.stop()

    assert len(log) == 8 * 25
    n_ok = sum(e["status"] == 201 for e in log)
    assert n_ok == len(approved)
    assert 0 < n_ok < len(log)  # crowded: some win, some lose
    trajs = trajectories_of(approved)
    assert separation_violations(UNIT, trajs) == 0

    # every rejected path names a real conflict with an approved operation
    air = Airspace(UNIT, hover="reserved", now=now)
    for oid, tr in trajs.items():
        air.allocate(oid, tr)
    conf_ptr, conf_idx = UNIT.conflict_ptr, UNIT.conflict_idx
    rejected_paths = [e for e in log if e["status"] == 409 and "path" in e["body"]]
    assert rejected_paths
    for e in rejected_paths:
        c = e["answer"]["conflict"]
        p = e["body"]["path"]
        proposed = Trajectory(p["departure"], p["vertices"])
        assert (c["step"], c["resource"]) in set(air.resources(proposed))
        assert c["blocking_resource"] in air.in_use(c["step"])
        assert (
            c["blocking_resource"]
            in conf_idx[conf_ptr[c["resource"]] : conf_ptr[c["resource"] + 1]]
        )
        assert air.first_conflict(proposed) is not None
