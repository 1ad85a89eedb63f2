"""Several servers on one PostgreSQL database: one airspace, whichever server is asked."""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from skylanes.airspace import Airspace
from skylanes.service import ServiceSettings, create_app
from skylanes.service.db import OperationRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory

from .conftest import FakeClock, add_operators, new_postgres_database
from .helpers import separation_violations, unit_path
from .server import Server, start_server
from .test_concurrency import CROSS, _client
from .test_durability import UNIT
from .test_zones import FIRE, ROUTE, path
from .test_zones import UNIT as PLACED  # (the grid with a CRS: zones can be placed)

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator


@pytest.fixture
def pg_db(postgres_url: str) -> str:
    """A fresh PostgreSQL database."""
    return new_postgres_database(postgres_url)


def _stored(db_url: str) -> list[OperationRow]:
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = s.query(OperationRow).order_by(OperationRow.seq).all()
            return [r for r in rows if r.end_reason != "not_stored"]
    finally:
        engine.dispose()


def _servers(db_url: str, n: int) -> list[Server]:
    """``n`` servers on one database, started at once."""
    out: list[Server | BaseException] = [RuntimeError("not started")] * n

    def one(i: int) -> None:
        try:
            out[i] = start_server(db_url, step_seconds=60)
        except RuntimeError as exc:  # (raised below)
            out[i] = exc

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    servers = [s for s in out if isinstance(s, Server)]
    if len(servers) < n:
        for s in servers:
            s.stop()
        raise next(e for e in out if isinstance(e, BaseException))
    return servers


def test_eight_clients_over_two_servers_never_share_a_resource(pg_db: str):
    keys = add_operators(pg_db, {f"op{i}": "operator" for i in range(8)})
    servers = _servers(pg_db, 2)
    log: list[dict[str, Any]] = []
    try:
        auth = {"Authorization": f"Bearer {keys['op0']}"}
        now = httpx.get(f"{servers[0].url}/healthz", headers=auth).json()["now"]["step"]
        threads = [
            threading.Thread(target=_client, args=(servers[i % 2].url, k, i, now, log))
            for i, k in enumerate(keys.values())
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    finally:
        for s in servers:
            s.stop()

    assert len(log) == 8 * 25
    stored = _stored(pg_db)
    n_ok = sum(e["status"] == 201 for e in log)
    assert n_ok == len(stored)
    assert {e["answer"]["id"] for e in log if e["status"] == 201} == {r.id for r in stored}
    assert 0 < n_ok < len(log)  # crowded: some win, some lose
    trajs = {r.id: Trajectory(r.t0, r.vertices, r.ground) for r in stored}
    assert separation_violations(UNIT, trajs) == 0

    # every rejected path names a real conflict with a stored operation
    air = Airspace(UNIT, hover="reserved", now=now)
    for oid, tr in trajs.items():
        air.allocate(oid, tr)
    conf_ptr, conf_idx = UNIT.conflict_ptr, UNIT.conflict_idx
    rejected = [e for e in log if e["status"] == 409]
    assert rejected
    for e in rejected:
        c = e["answer"]["conflict"]
        assert c is not None, e["answer"]
        assert c["blocking_resource"] in air.in_use(c["step"])
        assert (
            c["blocking_resource"]
            in conf_idx[conf_ptr[c["resource"]] : conf_ptr[c["resource"] + 1]]
        )
        if "path" in e["body"]:
            p = e["body"]["path"]
            proposed = Trajectory(p["departure"], p["vertices"])
            assert (c["step"], c["resource"]) in set(air.resources(proposed))
            assert air.first_conflict(proposed) is not None


# -- propagation, two servers in this process (one clock) ---------------------------------
@pytest.fixture
def two(pg_db: str) -> Iterator[tuple[TestClient, TestClient, dict[str, str]]]:
    keys = add_operators(pg_db, {"fire": "authority", "alice": "operator", "bob": "operator"})
    clock = FakeClock()
    settings = ServiceSettings(map="grid:4x4:40", db_url=pg_db, sync_poll_s=0.2)
    with (
        TestClient(create_app(settings, unit=PLACED, clock=clock)) as a,
        TestClient(create_app(settings, unit=PLACED, clock=clock)) as b,
    ):
        yield a, b, keys


def _as(keys: dict[str, str], who: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {keys[who]}"}


def _soon(check: Callable[[], bool], within: float = 1.0) -> bool:
    """Whether ``check()`` holds within ``within`` seconds."""
    deadline = time.monotonic() + within
    while True:
        if check():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)


def _zones(client: TestClient, keys: dict[str, str]) -> list[str]:
    zones = client.get("/v1/zones", headers=_as(keys, "alice")).json()["zones"]
    return [z["id"] for z in zones]


def _held(client: TestClient) -> set[str]:
    return set(client.app.state.uss.airspace.operations)  # type: ignore[attr-defined]


def test_an_approval_on_one_server_holds_its_space_on_the_other(two):
    a, b, keys = two
    op = a.post("/v1/operations", json=path(20), headers=_as(keys, "alice"))
    assert op.status_code == 201, op.text
    oid = op.json()["id"]
    # refused on the other server at once (its commit checks the log), naming the holder
    r = b.post("/v1/operations", json=path(20), headers=_as(keys, "alice"))
    assert r.status_code == 409, r.text
    assert r.json()["conflict"]["holder_operation"] == oid
    # and its airspace takes it without waiting for a write of its own
    assert _soon(lambda: oid in _held(b))


def test_a_cancellation_on_one_server_frees_the_space_on_the_other(two):
    a, b, keys = two
    op = a.post("/v1/operations", json=path(20), headers=_as(keys, "alice")).json()
    assert _soon(lambda: op["id"] in _held(b))
    r = a.patch(f"/v1/operations/{op['id']}", json={"state": "ended"}, headers=_as(keys, "alice"))
    assert r.status_code == 200, r.text
    assert _soon(lambda: op["id"] not in _held(b))
    again = b.post("/v1/operations", json=path(20), headers=_as(keys, "bob"))
    assert again.status_code == 201, again.text


def test_a_zone_posted_on_one_server_is_in_force_on_the_other(two):
    a, b, keys = two
    r = a.post("/v1/zones", json=FIRE, headers=_as(keys, "fire"))
    assert r.status_code == 201, r.text
    through = b.post("/v1/operations", json=path(40), headers=_as(keys, "alice"))
    assert through.status_code == 409, through.text
    assert through.json()["zone"] == "fire"
    assert _soon(lambda: _zones(b, keys) == ["fire"])
    # lifted on the other one: free again on the first
    assert b.delete("/v1/zones/fire", headers=_as(keys, "fire")).status_code == 204
    assert _soon(lambda: _zones(a, keys) == [])
    assert a.post("/v1/operations", json=path(40), headers=_as(keys, "alice")).status_code == 201


def test_a_reroute_made_by_one_server_is_held_on_the_other(two):
    a, b, keys = two
    op = a.post("/v1/operations", json=path(20), headers=_as(keys, "alice")).json()
    assert op["trajectory"]["vertices"] == ROUTE
    # the zone is posted on the other server: it reroutes the operation approved on the first
    r = b.post("/v1/zones", json=FIRE, headers=_as(keys, "fire"))
    assert r.status_code == 201, r.text
    after = a.get(f"/v1/operations/{op['id']}", headers=_as(keys, "alice")).json()
    tr = after["trajectory"]
    assert tr["vertices"] != ROUTE  # (rerouted around the fire)

    def holds_new() -> bool:
        held = a.app.state.uss.airspace.trajectories().get(op["id"])  # type: ignore[attr-defined]
        return held is not None and held.vertices.tolist() == tr["vertices"]

    assert _soon(holds_new)
    # the new trajectory's space is taken on the first server too
    body = {"path": {"departure": tr["departure"]["step"], "vertices": tr["vertices"]}}
    taken = a.post("/v1/operations", json=body, headers=_as(keys, "alice"))
    assert taken.status_code == 409, taken.text
    assert taken.json()["conflict"]["holder_operation"] == op["id"], taken.text


def test_an_approval_planned_on_a_stale_airspace_is_planned_again_at_its_commit(two):
    a, b, keys = two
    b.app.state.uss.replica.stop()  # type: ignore[attr-defined]  # (b hears of nothing)
    first = a.post("/v1/operations", json=path(20), headers=_as(keys, "alice"))
    assert first.status_code == 201, first.text
    oid = first.json()["id"]
    assert oid not in _held(b)  # b's airspace does not know it yet
    # planned on b's airspace, the fastest way is the one a approved: its commit finds
    # a's change, b catches up and plans it again, around a's operation
    body = {"waypoint_groups": [[ROUTE[0]], [ROUTE[-1]]], "earliest_departure": 20}
    r = b.post("/v1/operations", json=body, headers=_as(keys, "alice"))
    assert r.status_code == 201, r.text
    assert oid in _held(b)
    assert (
        r.json()["trajectory"]["vertices"] != ROUTE
        or r.json()["trajectory"]["departure"]["step"] != 20
    )
    both = {x.id: Trajectory(x.t0, x.vertices, x.ground) for x in _stored(_db(b))}
    assert set(both) == {oid, r.json()["id"]}
    assert separation_violations(PLACED, both) == 0


def _unseen_part(stale: TestClient, tr: dict[str, Any]) -> Trajectory:
    """The end of ``tr`` that ``stale``'s airspace, not knowing ``tr``, admits."""
    air = stale.app.state.uss.airspace  # type: ignore[attr-defined]
    dep, vertices = tr["departure"]["step"], tr["vertices"]
    for k in range(len(vertices) - 1):
        part = Trajectory(dep + k, vertices[k:])
        if air.first_conflict(part) is None:
            return part
    msg = "every part of the trajectory meets what the stale server holds"
    raise AssertionError(msg)


def _commit_check(stale: TestClient, claim: Trajectory) -> dict[str, Any]:
    """What the stale server's commit-time check says of a new trajectory ``claim``."""
    uss = stale.app.state.uss  # type: ignore[attr-defined]
    with uss.session() as s:
        lost = uss.replica.guard(s, [("probe", claim)])
        s.rollback()
    return lost  # type: ignore[no-any-return]


def test_a_commit_on_a_stale_server_meets_the_reroutes_of_a_zone_posted_on_another(two):
    a, b, keys = two
    op = a.post("/v1/operations", json=path(20), headers=_as(keys, "alice")).json()
    assert _soon(lambda: op["id"] in _held(b))
    a.app.state.uss.replica.stop()  # type: ignore[attr-defined]  # (a hears of nothing)
    r = b.post("/v1/zones", json=FIRE, headers=_as(keys, "fire"))
    assert r.status_code == 201, r.text
    tr = b.get(f"/v1/operations/{op['id']}", headers=_as(keys, "alice")).json()["trajectory"]
    assert tr["vertices"] != ROUTE  # (rerouted around the fire, in the zone's change)
    # a still holds the old route: the end of the new one looks free to it, but is not
    part = _unseen_part(a, tr)
    lost = _commit_check(a, part)
    assert set(lost) == {"probe"}
    assert lost["probe"].holder == op["id"]
    # and a request for it, planned once a has caught up, is refused naming the holder
    again = {"path": {"departure": part.t0, "vertices": part.vertices.tolist()}}
    taken = a.post("/v1/operations", json=again, headers=_as(keys, "alice"))
    assert taken.status_code == 409, taken.text
    assert taken.json()["conflict"]["holder_operation"] == op["id"], taken.text


def test_a_commit_on_a_stale_server_meets_a_preemption_made_on_another(two):
    a, b, keys = two
    admin = {"admin": add_operators(_db(a), {"admin": "admin"})["admin"]}
    ops = {o["name"]: o["id"] for o in a.get("/v1/operators", headers=_as(admin, "admin")).json()}
    r = a.patch(
        f"/v1/operators/{ops['alice']}", json={"max_priority": 90}, headers=_as(admin, "admin")
    )
    assert r.status_code == 200, r.text
    bob = a.post("/v1/operations", json=path(20), headers=_as(keys, "bob")).json()
    assert _soon(lambda: bob["id"] in _held(b))
    a.app.state.uss.replica.stop()  # type: ignore[attr-defined]  # (a hears of nothing)
    street = {"waypoint_groups": [[ROUTE[0]], [ROUTE[-1]]], "earliest_departure": 20}
    ems = b.post("/v1/operations", json={**street, "priority": 90}, headers=_as(keys, "alice"))
    assert ems.status_code == 201, ems.text
    after = b.get(f"/v1/operations/{bob['id']}", headers=_as(keys, "bob")).json()
    assert after["trajectory_version"] == 2  # (preempted and rerouted)
    # both new trajectories of the preemption's change are met by a's commits
    new = [(ems.json()["id"], ems.json()["trajectory"]), (bob["id"], after["trajectory"])]
    for holder, tr in new:
        if tr["vertices"] == ROUTE:  # (the emergency takes bob's old route: a holds it)
            lost = _commit_check(a, Trajectory(tr["departure"]["step"], tr["vertices"]))
            assert set(lost) == {"probe"}
            continue
        lost = _commit_check(a, _unseen_part(a, tr))
        assert set(lost) == {"probe"}
        assert lost["probe"].holder == holder
    stored = {x.id: Trajectory(x.t0, x.vertices, x.ground) for x in _stored(_db(a))}
    assert separation_violations(PLACED, stored) == 0


def _db(client: TestClient) -> str:
    return str(client.app.state.uss.settings.db_url)  # type: ignore[attr-defined]


def test_a_server_behind_the_log_says_so_and_approves_nothing_until_it_catches_up(pg_db):
    keys = add_operators(pg_db, {"admin": "admin", "alice": "operator"})
    clock = FakeClock()
    settings = ServiceSettings(
        map="grid:4x4:40", db_url=pg_db, sync_poll_s=0.1, max_lag_s=0.5, metrics="public"
    )
    with (
        TestClient(create_app(settings, unit=PLACED, clock=clock)) as a,
        TestClient(create_app(settings, unit=PLACED, clock=clock)) as b,
    ):
        health = b.get("/healthz", headers=_as(keys, "admin")).json()
        assert health["status"] == "ok"
        assert health["log_lag_seconds"] <= 0.5
        b.app.state.uss.replica.stop()  # type: ignore[attr-defined]  # (it hears nothing)
        assert (
            a.post("/v1/operations", json=path(20), headers=_as(keys, "alice")).status_code == 201
        )
        time.sleep(0.7)
        r = b.get("/healthz", headers=_as(keys, "admin"))
        assert r.status_code == 503 and r.json()["status"] == "lagging", r.text
        assert r.json()["log_lag_seconds"] > 0.5
        assert b.get("/healthz").status_code == 503  # (a load balancer's probe, no key)
        assert "skylanes_log_lag_seconds" in b.get("/metrics").text
        refused = b.post("/v1/operations", json=path(60), headers=_as(keys, "alice"))
        assert refused.status_code == 503 and refused.json()["reason"] == "lagging"
        b.app.state.uss.sync()  # type: ignore[attr-defined]  # caught up
        r = b.get("/healthz", headers=_as(keys, "admin"))
        assert r.status_code == 200 and r.json()["log_lag_seconds"] == 0, r.text
        assert (
            b.post("/v1/operations", json=path(60), headers=_as(keys, "alice")).status_code == 201
        )
        # and a's health is untouched
        assert a.get("/healthz").status_code == 200


# -- failover ---------------------------------------------------------------------------
def _load(
    urls: list[str],
    key: str,
    seed: int,
    now: int,
    stop: threading.Event,
    acked: list[str],
    answered: list[int],
) -> None:
    """Path requests into the crossing, round robin; one that gets no answer is retried."""
    rng = np.random.default_rng(seed)
    headers = {"Authorization": f"Bearer {key}"}
    turn = seed
    while not stop.is_set():
        a, b = CROSS[int(rng.integers(len(CROSS)))]
        dep = now + 2 + int(rng.integers(0, 40))
        body = {"path": {"departure": dep, "vertices": unit_path(UNIT, a, b)}}
        for _ in range(len(urls)):
            turn += 1
            try:
                r = httpx.post(
                    f"{urls[turn % len(urls)]}/v1/operations",
                    json=body,
                    headers=headers,
                    timeout=10,
                )
            except httpx.TransportError:  # (the server is gone: the other one)
                continue
            assert r.status_code in (201, 409), r.text
            answered.append(r.status_code)
            if r.status_code == 201:
                acked.append(r.json()["id"])
            break


def test_a_server_killed_under_load_loses_nothing_acknowledged(pg_db: str):
    keys = add_operators(pg_db, {f"op{i}": "operator" for i in range(4)} | {"me": "operator"})
    first, second = _servers(pg_db, 2)
    urls = [first.url, second.url]
    me = {"Authorization": f"Bearer {keys['me']}"}
    stop = threading.Event()
    acked: list[str] = []
    answered: list[int] = []
    restarted = None
    try:
        now = httpx.get(f"{first.url}/healthz", headers=me).json()["now"]["step"]
        clients = [
            threading.Thread(
                target=_load, args=(urls, keys[f"op{i}"], i, now, stop, acked, answered)
            )
            for i in range(4)
        ]
        for c in clients:
            c.start()
        time.sleep(0.5)
        # an approval on the first server, which then dies at once
        body = {"path": {"departure": now + 60, "vertices": unit_path(UNIT, 0, 15)}}
        r = httpx.post(f"{first.url}/v1/operations", json=body, headers=me, timeout=10)
        assert r.status_code == 201, r.text
        first.kill()
        # the first request to the survivor for the same space is refused, naming it
        again = httpx.post(f"{second.url}/v1/operations", json=body, headers=me, timeout=10)
        assert again.status_code == 409, again.text
        assert again.json()["conflict"]["holder_operation"] == r.json()["id"]
        # it keeps answering the load, and approving
        n = len(answered)
        time.sleep(0.5)
        assert len(answered) > n
        later = {"path": {"departure": now + 300, "vertices": unit_path(UNIT, 3, 12)}}
        ok = httpx.post(f"{second.url}/v1/operations", json=later, headers=me, timeout=10)
        assert ok.status_code == 201, ok.text
        acked.append(ok.json()["id"])
        # the killed one restarts, catches up and rejoins while the other goes on
        restarted = start_server(pg_db, step_seconds=60)
        urls[0] = restarted.url
        time.sleep(0.5)
        taken = httpx.post(f"{restarted.url}/v1/operations", json=body, headers=me, timeout=10)
        assert taken.status_code == 409, taken.text
        stop.set()
        for c in clients:
            c.join(30)
        fresh = {"path": {"departure": now + 70, "vertices": unit_path(UNIT, 15, 0)}}
        made = httpx.post(f"{restarted.url}/v1/operations", json=fresh, headers=me, timeout=10)
        if made.status_code == 201:  # (the crossing may be taken by the load by then)
            seen = httpx.post(f"{second.url}/v1/operations", json=fresh, headers=me, timeout=10)
            assert seen.status_code == 409, seen.text
    finally:
        stop.set()
        for s in (first, second, restarted):
            if s is not None:
                s.stop()
    stored = _stored(pg_db)
    ids = {x.id for x in stored}
    assert set(acked) <= ids  # no acknowledged operation lost
    assert r.json()["id"] in ids
    trajs = {x.id: Trajectory(x.t0, x.vertices, x.ground) for x in stored}
    assert separation_violations(UNIT, trajs) == 0
