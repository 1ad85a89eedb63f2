"""Crash safety: SIGKILL mid-stream loses nothing acknowledged and leaves nothing half there."""

from __future__ import annotations

import threading
from typing import Any

import httpx
import numpy as np

from skylanes.airspace import Airspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.service.db import OperationRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory

from .conftest import add_operators
from .helpers import separation_violations, unit_path
from .server import start_server

UNIT = build_unit_graph(load_map("grid:4x4:40"), d=10.0)
CORNERS = [0, 3, 12, 15, 5, 10]


def _stored(db_url: str) -> list[OperationRow]:
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            return list(s.query(OperationRow).order_by(OperationRow.seq).all())
    finally:
        engine.dispose()


def _occupancy(url: str, key: str, start: int, stop: int) -> dict[int, list[int]]:
    r = httpx.get(
        f"{url}/v1/airspace/occupancy",
        params={"from": start, "to": stop, "view": "resources"},
        headers={"Authorization": f"Bearer {key}"},
        timeout=30,
    )
    r.raise_for_status()
    return {s["step"]: s["resources"] for s in r.json()["steps"]}


def _stream(
    url: str, key: str, seed: int, acked: list[dict[str, Any]], stop: threading.Event
) -> None:
    """Post requests until ``stop`` or until the server dies; keep what was acknowledged."""
    rng = np.random.default_rng(seed)
    h = {"Authorization": f"Bearer {key}"}
    with httpx.Client(base_url=url, headers=h, timeout=30) as client:
        while not stop.is_set():
            a, b = rng.choice(CORNERS, size=2, replace=False).tolist()
            try:
                if rng.random() < 0.5:
                    body: dict[str, Any] = {"waypoint_groups": [[a], [b]], "horizon_steps": 400}
                else:
                    now = client.get("/healthz").json()["now"]["step"]
                    dep = now + 2 + int(rng.integers(0, 30))
                    body = {"path": {"departure": dep, "vertices": unit_path(UNIT, a, b)}}
                r = client.post("/v1/operations", json=body)
            except httpx.TransportError:
                return  # the server was killed mid-request: this one is not acknowledged
            if r.status_code == 201:
                acked.append(r.json())


def _check_consistent(db_url: str, unit: Any) -> list[OperationRow]:
    rows = _stored(db_url)
    for r in rows:  # no operation is half there
        assert len(r.vertices) == r.t_end - r.t0 + 1
        assert len(r.ground) == len(r.vertices) - 1
        assert r.state == "accepted"
        if r.kind == "groups":
            assert len(r.visits) == 2
    trajs = {r.id: Trajectory(r.t0, r.vertices, r.ground) for r in rows}
    assert separation_violations(unit, trajs) == 0
    return rows


def _expected_occupancy(rows: list[OperationRow], start: int, stop: int) -> dict[int, list[int]]:
    """The occupancy an airspace holding exactly the stored operations has."""
    t_min = min([start, *(r.t0 for r in rows)])
    air = Airspace(UNIT, hover="reserved", now=t_min)
    for r in rows:
        air.allocate(r.id, Trajectory(r.t0, r.vertices, r.ground))
    air.advance(start)
    return {t: sorted(air.in_use(t)) for t in range(start, stop + 1)}


def test_sigkill_mid_stream_keeps_every_acknowledged_operation(db_url: str):
    names = {f"op{i}": "operator" for i in range(4)}
    keys = add_operators(db_url, {**names, "watch": "authority"})
    server = start_server(db_url, step_seconds=60)
    acked: list[dict[str, Any]] = []
    stop = threading.Event()
    try:
        threads = [
            threading.Thread(target=_stream, args=(server.url, k, i, acked, stop))
            for i, k in enumerate(keys.values())
        ]
        for t in threads:
            t.start()
        while len(acked) < 40:  # crash in the middle of the stream, requests in flight
            threading.Event().wait(0.01)
        server.kill()
        stop.set()
        for t in threads:
            t.join(30)
    finally:
        server.stop()

    rows = _check_consistent(db_url, UNIT)
    stored = {r.id: r for r in rows}
    assert {o["id"] for o in acked} <= set(stored)  # every acknowledged one is there
    assert len(stored) <= len(acked) + len(keys)  # at most one unacknowledged per client
    for o in acked:
        r = stored[o["id"]]
        assert r.vertices == o["trajectory"]["vertices"]
        assert r.t0 == o["trajectory"]["departure"]["step"]

    # restart: the rebuilt airspace holds exactly the stored operations
    server = start_server(db_url, step_seconds=60)
    key = keys["watch"]
    try:
        auth = {"Authorization": f"Bearer {key}"}
        now = httpx.get(f"{server.url}/healthz", headers=auth).json()["now"]["step"]
        window = (now + 2, now + 62)  # steps of 60 s: safe from a tick of the clock
        assert _occupancy(server.url, key, *window) == _expected_occupancy(rows, *window)
        # a quiet crash: the airspace after restart equals the one before, step by step
        more: list[dict[str, Any]] = []
        _stream_n(server.url, keys["op1"], 7, more, 10)
        before = _occupancy(server.url, key, *window)
        server.kill()
    finally:
        server.stop()
    server = start_server(db_url, step_seconds=60)
    try:
        after = _occupancy(server.url, key, *window)
    finally:
        server.stop()
    assert after == before
    assert any(before.values())  # the window is not trivially empty
    rows = _check_consistent(db_url, UNIT)
    assert {o["id"] for o in more} <= {r.id for r in rows}


def _stream_n(url: str, key: str, seed: int, acked: list[dict[str, Any]], n: int) -> None:
    stop = threading.Event()
    t = threading.Thread(target=_stream, args=(url, key, seed, acked, stop))
    t.start()
    while len(acked) < n and t.is_alive():
        threading.Event().wait(0.01)
    stop.set()
    t.join(30)
