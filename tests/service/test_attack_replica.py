"""Attacks on several servers sharing one PostgreSQL database, with an oracle of their own.

Two servers run in this process on one database and one clock; hooks pause a request
between its decision and its commit (or a change between its commit and its
application), so that another server's change falls in between, in a chosen order. The
oracle reads the stored rows straight from the database and checks them twice: with the
brute-force conflict relation of :mod:`.attack_oracle` (written from docs/model.md) and
with the independent separation check of :mod:`skylanes.verify`; and it compares each
server's ``/v1/airspace/occupancy`` (``view=resources``) with what storage says is held.
"""

from __future__ import annotations

import itertools
import os
import socket
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np
import psycopg
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session

from skylanes.service import ServiceSettings, create_app, crud
from skylanes.service.db import (
    OperationRow,
    VersionRow,
    ZoneRow,
    make_engine,
    make_sessionmaker,
)
from skylanes.trajectory import Trajectory
from tests.zones.helpers import LOCAL, square

from . import attack_oracle as oracle
from .conftest import FakeClock, add_operators, new_postgres_database
from .helpers import separation_violations, unit_path
from .test_zones import FIRE, ROUTE, node
from .test_zones import UNIT as PLACED

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

MODEL = oracle.build_model(PLACED)
ACTIVE = ("accepted", "activated", "nonconforming", "contingent")
WAIT_S = 10.0


# -- the oracle ------------------------------------------------------------------------------
def stored_rows(db_url: str) -> list[OperationRow]:
    """Every operation row, straight from the database (the rows of no commit left out)."""
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = s.query(OperationRow).order_by(OperationRow.seq).all()
            return [r for r in rows if r.end_reason != "not_stored"]
    finally:
        engine.dispose()


def stored_zones(db_url: str) -> set[str]:
    """The ids of the zones stored (in force)."""
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            return set(s.scalars(select(ZoneRow.id)))
    finally:
        engine.dispose()


def held_pairs(row: OperationRow) -> list[tuple[int, int]]:
    """The ``(step, resource)`` pairs a stored row holds (model section 4).

    A live operation holds its whole trajectory; an ended one the steps before its
    ``held_until``.
    """
    pairs = oracle.uses(MODEL, row.t0, list(row.vertices), list(row.ground))
    if row.state in ACTIVE:
        return pairs
    until = row.t0 if row.held_until is None else row.held_until
    return [(t, r) for t, r in pairs if t < until]


def kept_pairs(db_url: str) -> dict[str, list[tuple[int, int]]]:
    """What live operations that rejoined their plan hold of their versions before.

    A drone that rejoins the graph at step ``since`` keeps the steps of its version
    before that come before ``since`` (docs: replans); by ``"<id>@<version>"``.
    """
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            live = {r.id for r in s.query(OperationRow) if r.state in ACTIVE}
            versions = s.query(VersionRow).order_by(VersionRow.operation_id, VersionRow.version)
            by_op: dict[str, list[VersionRow]] = {}
            for v in versions:
                by_op.setdefault(v.operation_id, []).append(v)
    finally:
        engine.dispose()
    out = {}
    for op, vs in by_op.items():
        for before, v in itertools.pairwise(vs):
            if op in live and v.rejoined and v.since is not None:
                pairs = oracle.uses(MODEL, before.t0, list(before.vertices), list(before.ground))
                out[f"{op}@{before.version}"] = [(t, r) for t, r in pairs if t < v.since]
    return out


def storage_conflicts(db_url: str) -> list[tuple[str, str, int, int, int]]:
    """Conflicts between stored holdings, by brute force and by skylanes.verify.

    Returns the brute-force conflicts (the stretches a rejoined operation keeps are its
    own: they never conflict with it); asserts that the independent check agrees on
    whether there are any among the live operations' trajectories.
    """
    rows = stored_rows(db_url)
    holdings = {r.id: held_pairs(r) for r in rows} | kept_pairs(db_url)
    found = [
        c
        for c in oracle.pairwise_conflicts(MODEL, holdings)
        if c[0].split("@")[0] != c[1].split("@")[0]
    ]
    live = {r.id: Trajectory(r.t0, r.vertices, r.ground) for r in rows if r.state in ACTIVE}
    live_found = [c for c in found if c[0] in live and c[1] in live]
    assert (separation_violations(PLACED, live) > 0) == bool(live_found), live_found
    return found


def occupancy(client: TestClient, key: str, start: int, stop: int) -> dict[int, set[int]]:
    """What a server's ``/v1/airspace/occupancy`` says is in use, by step."""
    out: dict[int, set[int]] = {}
    frm: int | None = start
    while frm is not None:
        r = client.get(
            "/v1/airspace/occupancy",
            params={"from": frm, "to": stop, "view": "resources"},
            headers={"Authorization": f"Bearer {key}"},
        )
        assert r.status_code == 200, r.text
        body = r.json()
        for s in body["steps"]:
            out[s["step"]] = set(s["resources"])
        frm = body["next"]
    return out


def missing_in_memory(client: TestClient, key: str, db_url: str) -> list[tuple[str, int, int]]:
    """``(operation, step, resource)`` stored as held from now on but not in use on a server.

    A server may hold more than storage says (that is only conservative), never less.
    """
    rows = stored_rows(db_url)
    now = client.app.state.uss.now_step()  # type: ignore[attr-defined]
    holdings = {r.id: held_pairs(r) for r in rows} | kept_pairs(db_url)
    pairs = {op: [(t, x) for t, x in p if t > now] for op, p in holdings.items()}
    stop = max([now + 1] + [t for p in pairs.values() for t, _ in p])
    used = occupancy(client, key, now + 1, stop)
    return [(op, t, x) for op, p in pairs.items() for t, x in p if x not in used.get(t, set())]


def names_a_real_conflict(db_url: str, answer: dict[str, Any]) -> bool:
    """Whether a 409's conflict is with something stored as held."""
    c = answer.get("conflict")
    if c is None:
        return answer.get("zone") in stored_zones(db_url)
    step, resource, blocking = c["step"], c["resource"], c["blocking_resource"]
    if not MODEL.conflict(resource, blocking):
        return False
    held = [held_pairs(r) for r in stored_rows(db_url)] + list(kept_pairs(db_url).values())
    return any((step, blocking) in set(pairs) for pairs in held)


# -- two servers, and hooks ----------------------------------------------------------------------
@pytest.fixture
def two(postgres_url: str) -> Iterator[tuple[TestClient, TestClient, dict[str, str], str]]:
    """Two servers on one fresh database and one fake clock; with the operators' keys."""
    db = new_postgres_database(postgres_url)
    keys = add_operators(db, {"fire": "authority", "alice": "operator", "bob": "operator"})
    clock = FakeClock()
    settings = ServiceSettings(map="grid:4x4:40", db_url=db, sync_poll_s=0.2)
    with (
        TestClient(create_app(settings, unit=PLACED, clock=clock)) as a,
        TestClient(create_app(settings, unit=PLACED, clock=clock)) as b,
    ):
        yield a, b, keys, db


def _as(keys: dict[str, str], who: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {keys[who]}"}


def _uss(client: TestClient) -> Any:
    return client.app.state.uss  # type: ignore[attr-defined]


def _held(client: TestClient) -> set[str]:
    return set(_uss(client).airspace.operations)


def _soon(check: Callable[[], bool], within: float = WAIT_S) -> bool:
    done = threading.Event()
    deadline = within
    step = 0.02
    while deadline > 0:
        if check():
            return True
        done.wait(step)
        deadline -= step
    return check()


class Pause:
    """Wraps a callable so that its calls wait at the gate (before or after it runs)."""

    def __init__(self, fn: Callable[..., Any], *, after: bool = False) -> None:
        self.fn = fn
        self.after = after
        self.reached = threading.Event()
        self.go = threading.Event()

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if not self.after:
            self.reached.set()
            assert self.go.wait(WAIT_S), "the gate was never opened"
            return self.fn(*args, **kwargs)
        out = self.fn(*args, **kwargs)
        self.reached.set()
        assert self.go.wait(WAIT_S), "the gate was never opened"
        return out


def in_thread(fn: Callable[[], Any]) -> Future[Any]:
    """Run ``fn`` in a thread of its own; its future."""
    pool = ThreadPoolExecutor(1)
    try:
        return pool.submit(fn)
    finally:
        pool.shutdown(wait=False)


def _path(departure: int, vertices: list[int]) -> dict[str, Any]:
    return {"path": {"departure": departure, "vertices": vertices}}


def _check(db: str, *clients: TestClient, key: str) -> None:
    """The oracle over storage and every server's memory."""
    assert storage_conflicts(db) == []
    for c in clients:
        assert missing_in_memory(c, key, db) == []


# -- the attacks -------------------------------------------------------------------------------
def test_a_change_met_by_a_pending_approval_and_then_by_a_stale_holding_dooms_the_approval(
    two, monkeypatch
):
    """Another server's new operation meets, on this server, first an approval decided
    here and not yet committed, then a holding of this server's own that storage no
    longer has (an ending committed, not yet released in memory). The approval must
    still be refused at its commit: it conflicts with a stored operation.
    """
    a, b, keys, db = two
    ua = _uss(a)
    # E: the end of the street, held on both servers
    e = a.post("/v1/operations", json=_path(22, ROUTE[2:]), headers=_as(keys, "alice"))
    assert e.status_code == 201, e.text
    eid = e.json()["id"]
    assert _soon(lambda: eid in _held(b))
    # E is ended on a: committed, its resources not given back in a's memory yet
    ended = Pause(ua.quotas.ended)
    monkeypatch.setattr(ua.quotas, "ended", ended)
    ending = in_thread(
        lambda: a.patch(
            f"/v1/operations/{eid}", json={"state": "ended"}, headers=_as(keys, "alice")
        )
    )
    assert ended.reached.wait(WAIT_S)
    # P: the start of the street, decided on a, its commit held
    store = Pause(ua._commit.store)
    monkeypatch.setattr(ua._commit, "store", store)
    pending = in_thread(
        lambda: a.post("/v1/operations", json=_path(20, ROUTE[:2]), headers=_as(keys, "bob"))
    )
    assert store.reached.wait(WAIT_S)
    # X: the whole street, approved on b (which took the ending in, and knows nothing of P)
    assert _soon(lambda: eid not in _held(b))
    x = b.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "alice"))
    assert x.status_code == 201, x.text
    xid = x.json()["id"]
    assert _soon(lambda: xid in _held(a))  # (a applied it: P dropped, then a rebuild)
    store.go.set()
    p = pending.result(WAIT_S)
    ended.go.set()
    assert ending.result(WAIT_S).status_code == 200
    # P meets X: refused (naming a real conflict), never stored beside it
    assert p.status_code == 409, p.text
    assert names_a_real_conflict(db, p.json()), p.text
    _check(db, a, b, key=keys["fire"])


def _corner_zone(zone_id: str) -> dict[str, Any]:
    """A zone in a corner of the grid, away from the street (it reroutes nothing)."""
    return square(zone_id, 100, 100, 120, 120, start=15, end=500, reason="test").to_geojson()


def test_an_approval_whose_departure_passed_before_its_commit_is_checked_by_a_rebuild(
    two, monkeypatch
):
    """An approval decided here, slow to commit, departs before a rebuild (made for
    another server's changes) puts the decided allocations back. It must still be
    checked against those changes: one of them is a new operation it conflicts with.
    """
    a, b, keys, db = two
    ua = _uss(a)
    ua.replica.stop()  # (a applies the others' changes only when asked: at the rebuild)
    store = Pause(ua._commit.store)
    monkeypatch.setattr(ua._commit, "store", store)
    pending = in_thread(
        lambda: a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "bob"))
    )
    assert store.reached.wait(WAIT_S)
    ua.clock.step = 21  # (the approval has taken off: its commit is slow)
    # b, which knows nothing of it, approves the rest of the street, then posts a zone
    x = b.post("/v1/operations", json=_path(23, ROUTE[3:]), headers=_as(keys, "alice"))
    assert x.status_code == 201, x.text
    z = b.post("/v1/zones", json=_corner_zone("corner"), headers=_as(keys, "fire"))
    assert z.status_code == 201, z.text
    rebuilds = ua.replica.rebuilds
    ua.sync()  # (a zone among the changes: a rebuilds its airspace)
    assert ua.replica.rebuilds == rebuilds + 1
    store.go.set()
    p = pending.result(WAIT_S)
    assert p.status_code == 409, p.text
    assert names_a_real_conflict(db, p.json()), p.text
    _check(db, a, b, key=keys["fire"])


def test_an_ending_whose_commit_raised_after_it_landed_frees_the_space(two, monkeypatch):
    """An ending is stored, and its commit raises all the same (the answer lost on the
    way back). The other server takes the ending from the log; the server that made it
    must not keep holding the operation, refusing requests for a conflict storage does
    not have.
    """
    a, b, keys, db = two
    e = a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "alice"))
    assert e.status_code == 201, e.text
    eid = e.json()["id"]
    real = crud.update_operation_state

    def lands_then_raises(*args: Any, **kwargs: Any) -> Any:
        real(*args, **kwargs)
        msg, statement = "the server closed the connection unexpectedly", "COMMIT"
        raise OperationalError(statement, {}, Exception(msg))

    monkeypatch.setattr(crud, "update_operation_state", lands_then_raises)
    r = a.patch(f"/v1/operations/{eid}", json={"state": "ended"}, headers=_as(keys, "alice"))
    monkeypatch.setattr(crud, "update_operation_state", real)
    assert {x.id: x.state for x in stored_rows(db)} == {eid: "ended"}
    assert r.status_code == 200, r.text  # (it was ended)
    assert _soon(lambda: eid not in _held(b))
    # the space is free: asked of either server, the same path is approved
    again = a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "bob"))
    assert again.status_code == 201 or names_a_real_conflict(db, again.json()), again.text
    assert again.status_code == 201, again.text
    _check(db, a, b, key=keys["fire"])


# -- a commit still in flight when its client is cut ----------------------------------------------
GATE = 0x7E57_0001
"""The advisory lock a gated commit waits for, on the database server, once it is sent."""


def _psycopg_url(db_url: str) -> str:
    return db_url.replace("postgresql+psycopg://", "postgresql://")


class CutCommit:
    """Hold the COMMIT of the transaction that logs a change of ``kind`` on the database
    server, cut its client meanwhile, and let the server commit it afterwards.

    A deferred constraint trigger on the log waits, at commit, for an advisory lock the
    test holds: the client has sent COMMIT and waits for the answer when its socket is
    shut. The database server does not notice (it is waiting for the lock) and commits
    once the lock is given: a transaction committed after its client was told it failed.
    """

    def __init__(self, db_url: str, kind: str, monkeypatch: pytest.MonkeyPatch) -> None:
        self.holder = psycopg.connect(_psycopg_url(db_url), autocommit=True)
        self.holder.execute(
            "CREATE FUNCTION skylanes_test_gate() RETURNS trigger AS $$ BEGIN "
            f"IF NEW.kind = '{kind}' THEN PERFORM pg_advisory_lock({GATE}); "
            f"PERFORM pg_advisory_unlock({GATE}); END IF; RETURN NULL; END $$ LANGUAGE plpgsql"
        )
        self.holder.execute(
            "CREATE CONSTRAINT TRIGGER skylanes_test_gate AFTER INSERT ON skylanes_changes "
            "DEFERRABLE INITIALLY DEFERRED FOR EACH ROW EXECUTE FUNCTION skylanes_test_gate()"
        )
        self.holder.execute("SELECT pg_advisory_lock(%s)", (GATE,))
        self.clients: list[Any] = []  # the DBAPI connections that committed
        real = Session.commit

        def commit(session: Session) -> None:
            self.clients.append(session.connection().connection.dbapi_connection)
            real(session)

        monkeypatch.setattr(Session, "commit", commit)

    def _gated(self) -> int | None:
        # (the one waiting for the gate's own lock, not a writer waiting for the log's)
        row = self.holder.execute(
            "SELECT l.pid FROM pg_locks l JOIN pg_database d ON d.oid = l.database "
            "WHERE l.locktype = 'advisory' AND NOT l.granted AND l.classid = 0 "
            "AND l.objid = %s AND d.datname = current_database() AND l.pid <> %s",
            (GATE, self.holder.info.backend_pid),
        ).fetchone()
        return None if row is None else int(row[0])

    def cut(self) -> None:
        """Once the commit waits at the gate, shut its client's socket."""
        assert _soon(lambda: self._gated() is not None), "no commit reached the gate"
        pid = self._gated()
        # (a pooled connection commits more than once: each one counted once)
        (client,) = {id(c): c for c in self.clients if c.info.backend_pid == pid}.values()
        with socket.socket(fileno=os.dup(client.pgconn.socket)) as sock:
            sock.shutdown(socket.SHUT_RDWR)

    def land(self) -> None:
        """Let the database server commit it (it then finds its client gone)."""
        self.holder.execute("SELECT pg_advisory_unlock(%s)", (GATE,))
        assert _soon(lambda: self._gated() is None)

    def close(self) -> None:
        self.holder.execute("DROP TRIGGER skylanes_test_gate ON skylanes_changes")
        self.holder.execute("DROP FUNCTION skylanes_test_gate()")
        self.holder.close()


def _may_preempt(client: TestClient, db: str, who: str, priority: int) -> None:
    admin = add_operators(db, {"admin": "admin"})
    auth = {"Authorization": f"Bearer {admin['admin']}"}
    ops = {o["name"]: o["id"] for o in client.get("/v1/operators", headers=auth).json()}
    r = client.patch(f"/v1/operators/{ops[who]}", json={"max_priority": priority}, headers=auth)
    assert r.status_code == 200, r.text


def test_a_preemption_whose_commit_lands_after_its_client_was_cut_is_held(two, monkeypatch):
    """A preempting request's commit is cut from its client and lands afterwards. The
    server must not answer that nothing was stored and leave it out of its airspace
    (its own change, in the log, is never applied there again): it would approve into
    the space of what storage holds.
    """
    a, b, keys, db = two
    _may_preempt(a, db, "alice", 90)
    bob = a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "bob"))
    assert bob.status_code == 201, bob.text
    street = {"waypoint_groups": [[ROUTE[0]], [ROUTE[-1]]], "earliest_departure": 20}
    gate = CutCommit(db, "preempt", monkeypatch)
    try:
        ems = in_thread(
            lambda: a.post(
                "/v1/operations", json={**street, "priority": 90}, headers=_as(keys, "alice")
            )
        )
        gate.cut()
        _soon(ems.done, within=1.0)  # (answered at once, or waiting for the commit's end)
        gate.land()
        answer = ems.result(WAIT_S)
    finally:
        gate.close()
    rows = {r.id: r for r in stored_rows(db)}
    assert len(rows) == 2  # (the preempting operation landed)
    assert answer.status_code == 201, answer.text
    assert answer.json()["id"] in rows
    assert _soon(lambda: not missing_in_memory(b, keys["fire"], db))
    _check(db, a, b, key=keys["fire"])


def test_a_zone_lifted_by_a_commit_that_lands_after_its_client_was_cut_is_lifted(two, monkeypatch):
    """A zone's deletion is cut from its client and lands afterwards. The server must not
    keep the zone in force (the other servers, and storage, have lifted it): it would
    refuse requests for a zone that is not there.
    """
    a, b, keys, db = two
    z = a.post("/v1/zones", json=_corner_zone("corner"), headers=_as(keys, "fire"))
    assert z.status_code == 201, z.text
    inside = _path(20, unit_path(PLACED, node(100, 100), node(120, 120)))
    gate = CutCommit(db, "zone", monkeypatch)
    try:
        lift = in_thread(lambda: a.delete("/v1/zones/corner", headers=_as(keys, "fire")))
        gate.cut()
        _soon(lift.done, within=1.0)  # (answered at once, or waiting for the commit's end)
        gate.land()
        lifted = lift.result(WAIT_S)
    finally:
        gate.close()
    assert stored_zones(db) == set()
    assert lifted.status_code == 204, lifted.text
    for client in (a, b):  # (the first is approved; the second names it)
        r = client.post("/v1/operations", json=inside, headers=_as(keys, "alice"))
        assert r.status_code == 201 or names_a_real_conflict(db, r.json()), r.text
    _check(db, a, b, key=keys["fire"])


def _cut_and_land(
    db: str, kind: str, monkeypatch: pytest.MonkeyPatch, ask: Callable[[], Any]
) -> Any:
    """``ask()`` in a thread, its commit (logging ``kind``) cut, then landed; the answer."""
    gate = CutCommit(db, kind, monkeypatch)
    try:
        asked = in_thread(ask)
        gate.cut()
        _soon(asked.done, within=1.0)  # (answered at once, or waiting for the commit's end)
        gate.land()
        return asked.result(WAIT_S)
    finally:
        gate.close()
        monkeypatch.undo()


def test_new_operations_endings_and_zones_whose_commits_land_after_a_cut_are_told_true(
    two, monkeypatch
):
    """The group commit of new operations, an ending and a zone's post, each cut from its
    client and landing afterwards: the answer says what storage holds, and the server's
    airspace holds at least what storage does.
    """
    a, b, keys, db = two
    op = _cut_and_land(
        db,
        "op",
        monkeypatch,
        lambda: a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "alice")),
    )
    stored = {r.id: r for r in stored_rows(db)}
    assert len(stored) == 1
    assert op.status_code == 201, op.text
    oid = op.json()["id"]
    assert oid in stored
    _check(db, a, b, key=keys["fire"])
    ended = _cut_and_land(
        db,
        "end",
        monkeypatch,
        lambda: a.patch(
            f"/v1/operations/{oid}", json={"state": "ended"}, headers=_as(keys, "alice")
        ),
    )
    assert stored_rows(db)[0].state == "ended"
    assert ended.status_code == 200, ended.text
    assert oid not in _held(a)
    z = _cut_and_land(
        db,
        "zone",
        monkeypatch,
        lambda: a.post("/v1/zones", json=_corner_zone("corner"), headers=_as(keys, "fire")),
    )
    assert stored_zones(db) == {"corner"}
    assert z.status_code == 201, z.text
    inside = _path(20, unit_path(PLACED, node(100, 100), node(120, 120)))
    for client in (a, b):
        r = client.post("/v1/operations", json=inside, headers=_as(keys, "alice"))
        assert r.status_code == 409, r.text
        assert names_a_real_conflict(db, r.json()), r.text
    _check(db, a, b, key=keys["fire"])


def test_a_rebuild_keeps_an_approval_whose_commit_storage_cannot_tell_yet(two, monkeypatch):
    """A new operation's commit is cut from its client and storage cannot tell yet
    whether it landed (its airspace stays held until it can). A rebuild for another
    server's change meanwhile must keep holding it: the commit lands afterwards, and
    this server never applies its own changes from the log.
    """
    a, b, keys, db = two
    ua = _uss(a)
    ua.replica.stop()  # (a applies the others' changes only when asked: at the rebuild)

    def cannot_tell(*args: Any, **kwargs: Any) -> None:
        msg, statement = "could not connect to server", "INSERT"
        raise OperationalError(statement, {}, Exception(msg))

    gate = CutCommit(db, "op", monkeypatch)
    try:
        monkeypatch.setattr(crud, "insert_unstored", cannot_tell)
        store = Pause(ua._commit.store)
        monkeypatch.setattr(ua._commit, "store", store)
        u = in_thread(
            lambda: a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "alice"))
        )
        assert store.reached.wait(WAIT_S)  # (decided; b's zone is committed before it)
        z = b.post("/v1/zones", json=_corner_zone("corner"), headers=_as(keys, "fire"))
        assert z.status_code == 201, z.text
        store.go.set()
        gate.cut()
        assert u.result(WAIT_S).status_code == 503  # (storage cannot tell)
        assert list(ua._commit.unsettled)
        rebuilds = ua.replica.rebuilds
        ua.sync()  # (the zone: a rebuilds its airspace while the commit is in flight)
        assert ua.replica.rebuilds == rebuilds + 1
        gate.land()
    finally:
        gate.close()
        monkeypatch.undo()
    assert len(stored_rows(db)) == 1  # (it landed)
    again = a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "bob"))
    assert again.status_code == 409, again.text
    assert names_a_real_conflict(db, again.json()), again.text
    _check(db, a, b, key=keys["fire"])


def test_an_ending_on_one_server_reads_the_operation_after_the_others_changes(two, monkeypatch):
    """An operation is ended on two servers at once. The second ending, read before the
    first was committed, must find it ended (409), not end it again over the first.
    """
    a, b, keys, db = two
    ub = _uss(b)
    e = a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "alice"))
    assert e.status_code == 201, e.text
    eid = e.json()["id"]
    ordered = Pause(ub.log_guard)
    monkeypatch.setattr(ub, "log_guard", ordered)
    late = in_thread(
        lambda: b.patch(
            f"/v1/operations/{eid}", json={"state": "ended"}, headers=_as(keys, "alice")
        )
    )
    assert ordered.reached.wait(WAIT_S)
    _uss(a).clock.step = 15
    first = a.patch(f"/v1/operations/{eid}", json={"state": "ended"}, headers=_as(keys, "alice"))
    assert first.status_code == 200, first.text
    ordered.go.set()
    second = late.result(WAIT_S)
    assert second.status_code == 409, second.text
    (row,) = stored_rows(db)
    assert (row.state, row.ended_step) == ("ended", 15)  # (the first ending's)
    _check(db, a, b, key=keys["fire"])


def test_a_preemption_and_an_ending_of_the_operation_it_preempts_do_not_deadlock(two, monkeypatch):
    """A preempting request on one server and an ending of the operation it preempts on
    the other, at once: each waits for the other's lock if the preemption locks the
    operation's row before the log's. Both must be answered for what they did, with no
    storage failure.
    """
    from skylanes.service import _preempt

    a, b, keys, db = two
    _may_preempt(a, db, "alice", 90)
    bob = a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "bob"))
    assert bob.status_code == 201, bob.text
    bid = bob.json()["id"]
    assert _soon(lambda: bid in _held(b))
    checked = Pause(_preempt._check_unchanged, after=True)
    monkeypatch.setattr(_preempt, "_check_unchanged", checked)
    street = {"waypoint_groups": [[ROUTE[0]], [ROUTE[-1]]], "earliest_departure": 20}
    ems = in_thread(
        lambda: a.post(
            "/v1/operations", json={**street, "priority": 90}, headers=_as(keys, "alice")
        )
    )
    assert checked.reached.wait(WAIT_S)
    end = in_thread(
        lambda: b.patch(f"/v1/operations/{bid}", json={"state": "ended"}, headers=_as(keys, "bob"))
    )
    _soon(end.done, within=0.5)  # (it waits for a lock the preemption holds)
    checked.go.set()
    preempting, ended = ems.result(WAIT_S), end.result(WAIT_S)
    assert preempting.status_code == 201, preempting.text
    assert ended.status_code in (200, 409), ended.text  # (ended, or rerouted and then ended)
    _check(db, a, b, key=keys["fire"])


# -- a seeded walk over both servers, neither hearing of the other but when asked -----------------
CORNERS = [(x, y) for x in (0, 40, 80, 120) for y in (0, 40, 80, 120)]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_seeded_walk_over_two_servers_that_catch_up_only_when_asked(two, seed):
    """New operations (paths and groups, some preempting), endings, zones posted and
    lifted, replans and the clock moving, each on one server or the other at random;
    neither listens to the log, and each catches up only when asked (or at a change made
    alone). After every step storage holds no conflict; after a catch-up the server
    holds all storage does; a refusal made just after one names a real conflict.
    """
    a, b, keys, db = two
    rng = np.random.default_rng(seed)
    servers = [a, b]
    for c in servers:
        _uss(c).replica.stop()
    _may_preempt(a, db, "alice", 90)
    clock = _uss(a).clock
    who = ["alice", "bob"]
    zones: list[str] = []
    for step in range(36):
        i = int(rng.integers(2))
        c = servers[i]
        now = int(clock.step)
        caught_up = bool(rng.random() < 0.5)
        if caught_up:
            _uss(c).sync()
            assert missing_in_memory(c, keys["fire"], db) == [], (seed, step)
        act = rng.choice(["path", "groups", "preempt", "end", "zone", "lift", "replan", "tick"])
        r = None
        if act in ("path", "groups", "preempt"):
            (x1, y1), (x2, y2) = (CORNERS[k] for k in rng.choice(len(CORNERS), 2, replace=False))
            vertices = unit_path(PLACED, node(x1, y1), node(x2, y2))
            dep = now + 1 + int(rng.integers(8))
            body: dict[str, Any] = _path(dep, vertices)
            if act != "path":
                body = {
                    "waypoint_groups": [[vertices[0]], [vertices[-1]]],
                    "earliest_departure": dep,
                }
            if act == "preempt":
                body["priority"] = 50
            user = "alice" if act == "preempt" else who[int(rng.integers(2))]
            r = c.post("/v1/operations", json=body, headers=_as(keys, user))
            assert r.status_code in (201, 409, 422), r.text
        elif act in ("end", "replan"):
            live = [x for x in stored_rows(db) if x.state in ACTIVE and x.t_end > now]
            if live:
                x = live[int(rng.integers(len(live)))]
                user = "alice" if x.operator_id == _operator_id(c, keys, "alice") else "bob"
                if act == "end":
                    r = c.patch(
                        f"/v1/operations/{x.id}", json={"state": "ended"}, headers=_as(keys, user)
                    )
                else:
                    r = c.post(f"/v1/operations/{x.id}/replan", headers=_as(keys, user))
                assert r.status_code in (200, 409), r.text
        elif act == "zone":
            x0, y0 = CORNERS[int(rng.integers(len(CORNERS)))]
            zid = f"z{step}"
            start = now + 1 + int(rng.integers(6))
            doc = square(zid, x0 - 10, y0 - 10, x0 + 10, y0 + 10, start=start, end=start + 20)
            r = c.post("/v1/zones", json=doc.to_geojson(), headers=_as(keys, "fire"))
            assert r.status_code == 201, r.text
            zones.append(zid)
        elif act == "lift" and zones:
            zid = zones.pop(int(rng.integers(len(zones))))
            r = c.delete(f"/v1/zones/{zid}", headers=_as(keys, "fire"))
            assert r.status_code == 204, r.text
        elif act == "tick":
            clock.step += int(rng.integers(1, 3))
        assert storage_conflicts(db) == [], (seed, step, act)
        if r is not None and r.status_code == 409 and caught_up and act != "end":
            assert names_a_real_conflict(db, r.json()), (seed, step, act, r.text)
    for c in servers:
        _uss(c).sync()
        assert missing_in_memory(c, keys["fire"], db) == [], seed


def _operator_id(client: TestClient, keys: dict[str, str], who: str) -> int:
    me = client.get("/v1/operators/me", headers=_as(keys, who))
    assert me.status_code == 200, me.text
    return int(me.json()["id"])


def test_a_catch_up_after_a_failed_read_waits_for_the_airspace_alone(two, monkeypatch):
    """A catch-up whose first read of the log fails must not read again and apply what
    it finds while searches hold the airspace shared: an approval decided meanwhile,
    not yet applied to the airspace, is then never met by the change, and is stored
    beside the new operation it conflicts with.
    """
    a, b, keys, db = two
    ua = _uss(a)
    ua.replica.stop()  # (a catches up only when asked)
    reading, done_reading = threading.Event(), threading.Event()

    def long_search() -> None:
        with ua.lock.shared():
            reading.set()
            assert done_reading.wait(WAIT_S)

    search = in_thread(long_search)
    assert reading.wait(WAIT_S)
    store = Pause(ua._commit.store)
    monkeypatch.setattr(ua._commit, "store", store)
    street = {"waypoint_groups": [[ROUTE[0]], [ROUTE[-1]]], "earliest_departure": 20}
    pending = in_thread(lambda: a.post("/v1/operations", json=street, headers=_as(keys, "bob")))
    assert store.reached.wait(WAIT_S)  # (decided beside the search: not applied yet)
    x = b.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "alice"))
    assert x.status_code == 201, x.text
    real, calls = ua.replica.read, []

    def fails_once() -> Any:
        calls.append(1)
        return None if len(calls) == 1 else real()

    monkeypatch.setattr(ua.replica, "read", fails_once)
    catching = in_thread(ua.sync)
    _soon(catching.done, within=0.5)
    done_reading.set()
    search.result(WAIT_S)
    catching.result(WAIT_S)
    monkeypatch.setattr(ua.replica, "read", real)
    store.go.set()
    p = pending.result(WAIT_S)
    assert p.status_code in (201, 409), p.text
    ua.sync()
    _check(db, a, b, key=keys["fire"])


def _lonlat(x: float, y: float) -> tuple[float, float]:
    from pyproj import Transformer

    lon, lat = Transformer.from_crs(LOCAL, "EPSG:4326", always_xy=True).transform(x, y)
    return float(lon), float(lat)


def test_a_commit_on_a_stale_server_meets_what_a_rejoined_operation_keeps(two, monkeypatch):
    """Another server approves an operation and replans it from its drone's position off
    its plan: it rejoins the graph a few steps on, keeping its plan's steps until then.
    An approval decided here, committed after, must meet those kept steps too, not only
    the operation's new trajectory.
    """
    from skylanes.conformance import planned_positions

    a, b, keys, db = two
    ua = _uss(a)
    ua.replica.stop()  # (a hears of nothing)
    store = Pause(ua._commit.store)
    monkeypatch.setattr(ua._commit, "store", store)
    # P: where O will fly at steps 12 to 16, decided on a, its commit held
    pending = in_thread(
        lambda: a.post("/v1/operations", json=_path(12, ROUTE[1:6]), headers=_as(keys, "alice"))
    )
    assert store.reached.wait(WAIT_S)
    o = b.post("/v1/operations", json=_path(11, ROUTE), headers=_as(keys, "bob"))
    assert o.status_code == 201, o.text
    oid = o.json()["id"]
    r = b.patch(f"/v1/operations/{oid}", json={"state": "activated"}, headers=_as(keys, "bob"))
    assert r.status_code == 200, r.text
    ua.clock.step = 14
    x, y, _ = planned_positions(PLACED, Trajectory(11, ROUTE), [14.5])[0]
    lon, lat = _lonlat(float(x), float(y) + 12.0)
    body = {"position": {"lon": lon, "lat": lat, "altitude_m": 0.0}}
    r = b.post(f"/v1/operations/{oid}/replan", json=body, headers=_as(keys, "bob"))
    assert r.status_code == 200, r.text
    assert r.json()["since"]["step"] > 14  # (it keeps its plan's steps until it rejoins)
    assert kept_pairs(db)
    store.go.set()
    p = pending.result(WAIT_S)
    assert p.status_code == 409, p.text
    assert names_a_real_conflict(db, p.json()), p.text
    ua.sync()
    _check(db, a, b, key=keys["fire"])


def test_an_ending_gives_back_what_a_rejoined_operation_keeps(two):
    """An operation replanned from its drone's position off its plan keeps its plan's
    steps until it rejoins the graph; ended, it holds nothing more after the present
    step, on the server that ended it as on the other.
    """
    from skylanes.conformance import planned_positions

    a, b, keys, db = two
    o = a.post("/v1/operations", json=_path(11, ROUTE), headers=_as(keys, "bob"))
    assert o.status_code == 201, o.text
    oid = o.json()["id"]
    r = a.patch(f"/v1/operations/{oid}", json={"state": "activated"}, headers=_as(keys, "bob"))
    assert r.status_code == 200, r.text
    _uss(a).clock.step = 14
    x, y, _ = planned_positions(PLACED, Trajectory(11, ROUTE), [14.5])[0]
    lon, lat = _lonlat(float(x), float(y) + 12.0)
    body = {"position": {"lon": lon, "lat": lat, "altitude_m": 0.0}}
    r = a.post(f"/v1/operations/{oid}/replan", json=body, headers=_as(keys, "bob"))
    assert r.status_code == 200, r.text
    assert r.json()["since"]["step"] == 17  # (it keeps its plan's steps 14 to 16)
    r = a.patch(f"/v1/operations/{oid}", json={"state": "ended"}, headers=_as(keys, "bob"))
    assert r.status_code == 200, r.text
    assert _soon(lambda: not any(k.startswith(oid) for k in _uss(b).airspace.trajectories()))
    # where its plan was at steps 15 and 16: free on both servers
    for c in (a, b):
        free = c.post("/v1/operations", json=_path(15, ROUTE[4:6]), headers=_as(keys, "alice"))
        assert free.status_code == 201 or names_a_real_conflict(db, free.json()), free.text
    _check(db, a, b, key=keys["fire"])


def test_a_change_met_by_an_approval_that_took_off_and_then_by_a_stale_holding_dooms_it(
    two, monkeypatch
):
    """As the test above, the approval's take-off passed meanwhile (its commit slow): it
    cannot be put back in the airspace as it was, and must still be refused.
    """
    a, b, keys, db = two
    ua = _uss(a)
    e = a.post("/v1/operations", json=_path(26, ROUTE[6:]), headers=_as(keys, "alice"))
    assert e.status_code == 201, e.text
    eid = e.json()["id"]
    assert _soon(lambda: eid in _held(b))
    ended = Pause(ua.quotas.ended)
    monkeypatch.setattr(ua.quotas, "ended", ended)
    ending = in_thread(
        lambda: a.patch(
            f"/v1/operations/{eid}", json={"state": "ended"}, headers=_as(keys, "alice")
        )
    )
    assert ended.reached.wait(WAIT_S)
    store = Pause(ua._commit.store)
    monkeypatch.setattr(ua._commit, "store", store)
    pending = in_thread(
        lambda: a.post("/v1/operations", json=_path(20, ROUTE[:5]), headers=_as(keys, "bob"))
    )
    assert store.reached.wait(WAIT_S)
    ua.clock.step = 21  # (it has taken off: its commit is slow)
    assert _soon(lambda: eid not in _held(b))
    x = b.post("/v1/operations", json=_path(22, ROUTE[2:]), headers=_as(keys, "alice"))
    assert x.status_code == 201, x.text
    xid = x.json()["id"]
    assert _soon(lambda: xid in _held(a))
    store.go.set()
    p = pending.result(WAIT_S)
    ended.go.set()
    assert ending.result(WAIT_S).status_code == 200
    assert p.status_code == 409, p.text
    assert names_a_real_conflict(db, p.json()), p.text
    _check(db, a, b, key=keys["fire"])


@pytest.mark.parametrize("cuts", [0, 3])
def test_two_listening_servers_under_concurrent_requests_hold_the_promise(two, cuts):
    """Six clients at once over both servers (which listen to each other): paths and
    groups into a few crossings, some preempting, some ended again; with ``cuts``, every
    connection to the database is killed now and then meanwhile. Then every stored
    holding is free of conflict, every approval is stored, each server holds all
    storage does, and every refusal names a real conflict.
    """
    a, b, keys, db = two
    approved: list[str] = []
    _may_preempt(a, db, "alice", 90)
    clock = _uss(a).clock
    streets = [
        unit_path(PLACED, node(0, 40), node(120, 40)),
        unit_path(PLACED, node(40, 0), node(40, 120)),
        unit_path(PLACED, node(80, 0), node(80, 120)),
        unit_path(PLACED, node(0, 80), node(120, 80)),
    ]
    refusals: list[dict[str, Any]] = []

    def client(k: int) -> None:
        rng = np.random.default_rng(k)
        c, user = (a, b)[k % 2], ("alice", "bob")[(k // 2) % 2]
        mine: list[str] = []
        for _ in range(14):
            street = streets[int(rng.integers(len(streets)))]
            dep = int(clock.step) + 2 + int(rng.integers(6))
            roll = rng.random()
            if roll < 0.15 and mine:
                oid = mine.pop(int(rng.integers(len(mine))))
                r = c.patch(
                    f"/v1/operations/{oid}", json={"state": "ended"}, headers=_as(keys, user)
                )
                assert r.status_code in (200, 409, 503), r.text
                continue
            if roll < 0.55:
                body: dict[str, Any] = _path(dep, street)
            else:
                body = {"waypoint_groups": [[street[0]], [street[-1]]], "earliest_departure": dep}
                if user == "alice" and roll > 0.85:
                    body["priority"] = 60
            r = c.post("/v1/operations", json=body, headers=_as(keys, user))
            assert r.status_code in (201, 409, 503), r.text
            if r.status_code == 201:
                mine.append(r.json()["id"])
                approved.append(r.json()["id"])
            elif r.status_code == 409:
                refusals.append(r.json())

    workers = [in_thread(lambda k=k: client(k)) for k in range(6)]
    with psycopg.connect(_psycopg_url(db), autocommit=True) as killer:
        for _ in range(cuts):
            threading.Event().wait(0.4)
            killer.execute(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE datname = current_database() AND pid <> pg_backend_pid()"
            )
    for w in workers:
        w.result(3 * WAIT_S)
    assert storage_conflicts(db) == []
    stored = {r.id for r in stored_rows(db)}
    assert set(approved) <= stored
    for c in (a, b):
        _uss(c).sync()
        assert _soon(lambda c=c: not missing_in_memory(c, keys["fire"], db))
    # (checked against everything held at some time: a holder may have ended, or been
    # preempted and planned again, since)
    lies = [r for r in refusals if not names_a_conflict_held_once(db, r)]
    assert not lies, lies[:3]


def names_a_conflict_held_once(db_url: str, answer: dict[str, Any]) -> bool:
    """Whether a 409's conflict is with something stored as held at some time."""
    c = answer.get("conflict")
    if c is None:
        return answer.get("zone") is not None
    step, resource, blocking = c["step"], c["resource"], c["blocking_resource"]
    if not MODEL.conflict(resource, blocking):
        return False
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = [r for r in s.query(OperationRow) if r.end_reason != "not_stored"]
            routes = [(r.t0, r.vertices, r.ground) for r in rows]
            routes += [(v.t0, v.vertices, v.ground) for v in s.query(VersionRow)]
    finally:
        engine.dispose()
    return any(
        (step, blocking) in set(oracle.uses(MODEL, t0, list(vs), list(g))) for t0, vs, g in routes
    )


def test_a_server_started_while_a_commit_is_in_flight_takes_it_in(two, monkeypatch):
    """A server starts (reads the log's position, rebuilds from storage) while another
    server's commit of a new operation waits on the database server: once it lands, the
    new server holds it and refuses its space, naming it.
    """
    a, _b, keys, db = two
    ua = _uss(a)
    gate = CutCommit(db, "op", monkeypatch)
    try:
        op = in_thread(
            lambda: a.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "alice"))
        )
        assert _soon(lambda: gate._gated() is not None)
        monkeypatch.undo()  # (the new server's commits are its own)
        with TestClient(create_app(ua.settings, unit=PLACED, clock=ua.clock)) as c:
            gate.land()
            assert op.result(WAIT_S).status_code == 201
            oid = op.result(WAIT_S).json()["id"]
            assert _soon(lambda: oid in _held(c))
            r = c.post("/v1/operations", json=_path(20, ROUTE), headers=_as(keys, "bob"))
            assert r.status_code == 409, r.text
            assert names_a_real_conflict(db, r.json()), r.text
            _check(db, a, c, key=keys["fire"])
    finally:
        gate.close()


def test_a_rebuild_that_fails_to_read_the_zones_keeps_them_in_force(two, monkeypatch):
    """A rebuild (for another server's change) fails while reading the zones back: the
    server keeps its airspace as it was, and its zones with it, listed and liftable.
    """
    from skylanes.service._zones import ZoneBook

    a, b, keys, db = two
    ua = _uss(a)
    ua.replica.stop()  # (a catches up only when asked)
    z = a.post("/v1/zones", json=_corner_zone("corner"), headers=_as(keys, "fire"))
    assert z.status_code == 201, z.text
    other = b.post("/v1/zones", json=FIRE, headers=_as(keys, "fire"))
    assert other.status_code == 201, other.text
    real = ZoneBook.restore

    def fails(self: ZoneBook) -> None:
        msg, statement = "the server closed the connection unexpectedly", "SELECT"
        raise OperationalError(statement, {}, Exception(msg))

    monkeypatch.setattr(ZoneBook, "restore", fails)
    ua.sync()  # (logged: the airspace is kept as it was)
    monkeypatch.setattr(ZoneBook, "restore", real)
    listed = a.get("/v1/zones", headers=_as(keys, "alice")).json()["zones"]
    assert [x["id"] for x in listed] == ["corner"]
    inside = _path(20, unit_path(PLACED, node(100, 100), node(120, 120)))
    r = a.post("/v1/operations", json=inside, headers=_as(keys, "alice"))
    assert r.status_code == 409, r.text
    assert r.json()["zone"] == "corner"
    assert a.delete("/v1/zones/corner", headers=_as(keys, "fire")).status_code == 204
    assert stored_zones(db) == {"fire"}
    _check(db, a, b, key=keys["fire"])
