"""GET /v1/events over a real server: a Server-Sent Events stream, resumable across restarts."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import httpx

from skylanes.graph import build_unit_graph, load_map

from .conftest import add_operators
from .helpers import unit_path
from .server import start_server

UNIT = build_unit_graph(load_map("grid:4x4:40"), d=10.0)


def _read_events(response: httpx.Response, until: int | None = None) -> list[dict[str, Any]]:
    """The events of a stream (``id``, ``event``, ``data``) until it ends or ``until`` came."""
    out: list[dict[str, Any]] = []
    event: dict[str, Any] = {}
    for line in response.iter_lines():
        if not line:
            if "data" in event:
                out.append(event)
                if until is not None and len(out) >= until:
                    return out
            event = {}
        elif line.startswith(":"):
            continue
        else:
            field, _, value = line.partition(": ")
            event[field] = json.loads(value) if field == "data" else value
    return out


def _events(url: str, key: str, **kwargs: Any) -> list[dict[str, Any]]:
    headers = {"Authorization": f"Bearer {key}", **kwargs.pop("headers", {})}
    with httpx.stream(
        "GET", f"{url}/v1/events", headers=headers, params={"wait": 0, **kwargs}, timeout=30
    ) as r:
        assert r.status_code == 200, r.read()
        assert r.headers["content-type"].startswith("text/event-stream")
        return _read_events(r)


def _path_op(client: httpx.Client, departure_in: int, a: int, b: int) -> str:
    now = client.get("/healthz").json()["now"]["step"]
    body = {"path": {"departure": now + departure_in, "vertices": unit_path(UNIT, a, b)}}
    r = client.post("/v1/operations", json=body)
    assert r.status_code == 201, r.text
    return str(r.json()["id"])


def test_each_operator_streams_its_own_events_and_resumes_after_a_restart(tmp_path):
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    keys = add_operators(url, {"alice": "operator", "bob": "operator"})
    server = start_server(url, step_seconds=60)
    try:
        alice = httpx.Client(
            base_url=server.url, headers={"Authorization": f"Bearer {keys['alice']}"}, timeout=30
        )
        bob = httpx.Client(
            base_url=server.url, headers={"Authorization": f"Bearer {keys['bob']}"}, timeout=30
        )
        mine = _path_op(alice, 5, 0, 15)
        theirs = _path_op(bob, 40, 3, 12)
        r = alice.post(f"/v1/operations/{mine}/replan")
        assert r.status_code == 200, r.text
        got = _events(server.url, keys["alice"])
        assert [(e["event"], e["data"]["operation"]) for e in got] == [
            ("accepted", mine),
            ("unchanged", mine),
        ]
        assert [int(e["id"]) for e in got] == [e["data"]["id"] for e in got]
        assert got[1]["data"]["detail"]["outcome"] == "unchanged"
        assert [e["data"]["operation"] for e in _events(server.url, keys["bob"])] == [theirs]
        last = got[-1]["id"]

        # a live stream gets an event as it is stored
        live: list[dict[str, Any]] = []

        def listen() -> None:
            with httpx.stream(
                "GET",
                f"{server.url}/v1/events",
                headers={"Authorization": f"Bearer {keys['alice']}", "Last-Event-ID": last},
                params={"wait": 20},
                timeout=30,
            ) as r:
                live.extend(_read_events(r, until=1))

        listener = threading.Thread(target=listen)
        listener.start()
        time.sleep(0.5)
        assert alice.delete(f"/v1/operations/{mine}").status_code == 200
        listener.join(25)
        assert not listener.is_alive()
        assert [(e["event"], e["data"]["to_state"]) for e in live] == [("ended", "ended")]
        ended_id = live[0]["id"]
    finally:
        server.kill()  # (no shutdown code runs: the events are in storage already)
    server = start_server(url, step_seconds=60)
    try:
        resumed = _events(server.url, keys["alice"], headers={"Last-Event-ID": last})
        assert [e["id"] for e in resumed] == [ended_id]
        assert _events(server.url, keys["alice"], headers={"Last-Event-ID": ended_id}) == []
        assert len(_events(server.url, keys["alice"], after=0)) == 3
        r = httpx.get(
            f"{server.url}/v1/events",
            headers={"Authorization": f"Bearer {keys['alice']}", "Last-Event-ID": "x1"},
        )
        assert r.status_code == 422, r.text
    finally:
        server.stop()
