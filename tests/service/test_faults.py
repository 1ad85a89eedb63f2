"""Faults at the edges of a decision: two approved operations never conflict.

Each test injects a fault (a pool near its limit, an exception while the overlay is
applied, a commit that raises after it succeeded, a lookup that fails, a killed lock
connection) and then checks the promise independently: the separation check over every
operation stored as live, and a restart that rebuilds the airspace from storage.
"""

from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any

import pytest
from fastapi.testclient import TestClient

from skylanes.airspace import _blockstore
from skylanes.service import ServiceSettings, create_app, crud
from skylanes.service.db import OperationRow, make_engine, make_sessionmaker
from skylanes.service.security import parse_key
from skylanes.trajectory import Trajectory

from .conftest import FakeClock, add_operators, start_uss
from .helpers import separation_violations, unit_path

if TYPE_CHECKING:
    from collections.abc import Iterator

WHO = {"admin": "admin", "alice": "operator", "bob": "operator", "carol": "operator"}


class Uss:
    """A started USS and its operators' keys."""

    def __init__(self, client: TestClient, keys: dict[str, str]) -> None:
        self.client = client
        self.keys = keys
        self.state: Any = client.app.state.uss  # type: ignore[attr-defined]

    def post(self, who: str, body: dict[str, Any], path: str = "/v1/operations") -> Any:
        auth = {"Authorization": f"Bearer {self.keys[who]}"}
        return self.client.post(path, json=body, headers=auth)

    def patch(self, who: str, op: str, body: dict[str, Any]) -> Any:
        auth = {"Authorization": f"Bearer {self.keys[who]}"}
        return self.client.patch(f"/v1/operations/{op}", json=body, headers=auth)


@pytest.fixture
def started(db_url: str, grid_unit: Any) -> Iterator[tuple[Uss, FakeClock]]:
    keys = add_operators(db_url, WHO)
    clock = FakeClock()
    with start_uss(db_url, grid_unit, clock) as client:
        # errors of the server come back as answers, the way a client sees them
        quiet = TestClient(client.app, raise_server_exceptions=False)
        yield Uss(quiet, keys), clock


def _live(db_url: str) -> list[OperationRow]:
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = s.query(OperationRow).order_by(OperationRow.seq).all()
            return [r for r in rows if r.state in crud.ACTIVE_STATES]
    finally:
        engine.dispose()


def _promise_holds(db_url: str, unit: Any, clock: FakeClock, uss: Uss | None) -> int:
    """Separation over everything stored as live, and a restart that rebuilds it all.

    Returns how many operations the restarted airspace holds.
    """
    rows = _live(db_url)
    stored = {r.id: Trajectory(r.t0, r.vertices, r.ground) for r in rows}
    assert separation_violations(unit, stored) == 0
    if uss is not None:  # stop the running server (its lock) before the restart
        uss.state.writer.release()
    with start_uss(db_url, unit, clock) as again:
        held = set(again.app.state.uss.airspace.operations)  # type: ignore[attr-defined]
    assert held == {r.id for r in rows if r.t_end > clock.step}
    return len(held)


def _path(op: dict[str, Any]) -> dict[str, Any]:
    """A path request for exactly the trajectory of ``op``."""
    tr = op["trajectory"]
    departure = tr["departure"]["step"]
    return {"path": {"departure": departure, "vertices": tr["vertices"], "ground": tr["ground"]}}


# -- long hovers: the room estimate, room checked when deciding, nothing lost on apply --
HOVER = 2000  # steps (the case found had 20,000 and a pool of 2**31 entries)
POOL = 1 << 24  # entries the pool may grow to here (stands for 2**31 - 1)


def _long_dwell(vertex: int, after: int) -> dict[str, Any]:
    """A waypoint-group request hovering ``HOVER // 2`` steps at ``vertex``, far ahead."""
    return {
        "waypoint_groups": [[1], [vertex], [15]],
        "earliest_departure": after,
        "constraints": [{"type": "dwell", "group": 1, "steps": HOVER // 2, "ground": False}],
        "horizon_steps": HOVER,
    }


def test_a_long_hover_then_a_long_dwell_decided_during_a_search_is_kept(
    started: tuple[Uss, FakeClock], db_url: str, grid_unit: Any, monkeypatch
):
    """The room an allocation may take is counted once per list it changes.

    Counted once per step and conflicting list, the estimate for the dwell grows with the
    hover's lists far beyond the pool, and applying the overlay failed: the dwell, stored
    and answered 201, was lost, and its trajectory was approved again to another operator.
    """
    uss, clock = started
    monkeypatch.setattr(_blockstore, "_RESERVE_MAX", POOL)
    hover = {"path": {"departure": 15, "vertices": [0] * (HOVER + 1)}}
    assert uss.post("alice", hover).status_code == 201
    with uss.state.lock.shared():  # a search runs meanwhile
        r = uss.post("bob", _long_dwell(0, 15 + HOVER + 10))
        assert r.status_code == 201, r.text
        victim = r.json()
        assert uss.state._overlay.operations == [victim["id"]]
    for _ in range(2):  # (the first one applies the overlay)
        r = uss.post("carol", _path(victim))
        assert r.status_code == 409, r.text
    assert victim["id"] in uss.state.airspace.operations
    assert _promise_holds(db_url, grid_unit, clock, uss) == 2


def test_a_decision_the_pool_has_no_room_for_is_refused_not_lost(
    started: tuple[Uss, FakeClock], db_url: str, grid_unit: Any, monkeypatch
):
    """Room is checked when deciding: a 503 then, never a 201 lost when applied."""
    uss, clock = started
    hover = {"path": {"departure": 15, "vertices": [0] * (HOVER + 1)}}
    assert uss.post("alice", hover).status_code == 201
    # the pool may now grow only a little past what it holds
    monkeypatch.setattr(_blockstore, "_RESERVE_MAX", uss.state.airspace.store.pool_used() + 1000)
    with uss.state.lock.shared():
        r = uss.post("bob", _long_dwell(0, 15 + HOVER + 10))
        assert r.status_code == 503, r.text
        assert r.json()["reason"] == "unavailable"
        assert uss.state._overlay.operations == []
    assert [row.kind for row in _live(db_url)] == ["path"]
    assert _promise_holds(db_url, grid_unit, clock, uss) == 1


def test_an_exception_while_applying_loses_nothing_decided(
    started: tuple[Uss, FakeClock], db_url: str, grid_unit: Any, monkeypatch
):
    """What is not applied stays in the overlay, held; the request that happened to
    apply it is not the one that failed, and its own allocation does not leak."""
    uss, clock = started
    air = uss.state.airspace
    with uss.state.lock.shared():  # a search runs: both are decided into the overlay
        first = uss.post("alice", {"waypoint_groups": [[0], [15]], "earliest_departure": 12})
        second = uss.post("bob", {"waypoint_groups": [[3], [12]], "earliest_departure": 60})
    assert first.status_code == second.status_code == 201
    b = second.json()
    real = air.allocate
    failed: list[str] = []

    def out_of_memory_once(op: str, trajectory: Trajectory) -> None:
        if op == b["id"] and not failed:
            failed.append(op)
            raise MemoryError
        real(op, trajectory)

    monkeypatch.setattr(air, "allocate", out_of_memory_once)
    # an unrelated request leaves the airspace last: it applies the overlay, which fails
    other = uss.post("carol", {"waypoint_groups": [[5], [6]], "earliest_departure": 100})
    assert failed == [b["id"]]
    assert other.status_code == 201, other.text
    c = other.json()["id"]
    assert first.json()["id"] in air.operations
    assert set(uss.state._overlay.operations) == {b["id"], c}  # kept, held
    # the victim's trajectory stays taken, and goes into the airspace next time
    assert uss.post("carol", _path(b)).status_code == 409
    assert {b["id"], c} <= set(air.operations)
    assert uss.state._overlay.operations == []
    assert _promise_holds(db_url, grid_unit, clock, uss) == 3


def test_a_draft_that_is_refused_still_applies_the_overlay(started: tuple[Uss, FakeClock]):
    """A 422 raised while drafting (holding the lock shared) does not skip applying."""
    uss, _ = started
    with uss.state.lock.shared():
        r = uss.post("alice", {"waypoint_groups": [[0], [15]], "earliest_departure": 12})
        assert r.status_code == 201
    decided = r.json()["id"]
    assert uss.state._overlay.operations == [decided]  # nobody has left the airspace since
    late = uss.post("bob", {"waypoint_groups": [[3], [12]], "earliest_departure": 5})
    assert late.status_code == 422, late.text  # the departure has passed
    assert uss.state._overlay.operations == []
    assert decided in uss.state.airspace.operations


# -- commits whose outcome is unknown ------------------------------------------------------
def test_a_commit_that_raises_after_succeeding_and_a_failing_lookup_keep_the_allocation(
    started: tuple[Uss, FakeClock], db_url: str, grid_unit: Any, monkeypatch
):
    uss, clock = started
    real_insert, real_get = crud.insert_operations, crud.get_operation
    route = unit_path(grid_unit, 0, 3)
    body = {"path": {"departure": 20, "vertices": route}}

    def stored_then_lost(*args: Any, **kwargs: Any) -> Any:  # the COMMIT went through
        real_insert(*args, **kwargs)
        msg = "connection lost during COMMIT"
        raise ConnectionError(msg)

    def cannot_tell(*_args: Any, **_kwargs: Any) -> Any:
        msg = "connection refused"
        raise ConnectionError(msg)

    monkeypatch.setattr(crud, "insert_operations", stored_then_lost)
    monkeypatch.setattr(crud, "get_operation", cannot_tell)
    r = uss.post("alice", body)
    monkeypatch.setattr(crud, "insert_operations", real_insert)
    monkeypatch.setattr(crud, "get_operation", real_get)
    # it is stored: its airspace stays held ...
    assert uss.post("bob", {"path": {"departure": 20, "vertices": route[::-1]}}).status_code == 409
    assert r.status_code == 503, r.text  # ... though nobody could tell the operator so
    assert len(uss.state._commit.unsettled) == 1
    # the next commit settles it: stored, so kept
    elsewhere = {"path": {"departure": 60, "vertices": unit_path(grid_unit, 12, 15)}}
    assert uss.post("bob", elsewhere).status_code == 201
    assert uss.state._commit.unsettled == {}
    assert uss.post("bob", {"path": {"departure": 20, "vertices": route[::-1]}}).status_code == 409
    assert _promise_holds(db_url, grid_unit, clock, uss) == 2


def test_an_unknown_outcome_found_not_stored_later_gives_the_airspace_back(
    started: tuple[Uss, FakeClock], db_url: str, grid_unit: Any, monkeypatch
):
    uss, clock = started
    real_insert, real_get = crud.insert_operations, crud.get_operation
    route = unit_path(grid_unit, 0, 3)

    def lost(*_args: Any, **_kwargs: Any) -> Any:
        msg = "connection lost"
        raise ConnectionError(msg)

    monkeypatch.setattr(crud, "insert_operations", lost)
    monkeypatch.setattr(crud, "get_operation", lost)
    r = uss.post("alice", {"path": {"departure": 20, "vertices": route}})
    monkeypatch.setattr(crud, "insert_operations", real_insert)
    monkeypatch.setattr(crud, "get_operation", real_get)
    again = {"path": {"departure": 20, "vertices": route[::-1]}}
    assert uss.post("bob", again).status_code == 409  # held while nobody can tell
    assert r.status_code == 503, r.text
    elsewhere = {"path": {"departure": 60, "vertices": unit_path(grid_unit, 12, 15)}}
    assert uss.post("bob", elsewhere).status_code == 201  # settles it: never stored
    assert uss.state._commit.unsettled == {}
    assert uss.post("bob", again).status_code == 201
    assert _promise_holds(db_url, grid_unit, clock, uss) == 2


# -- the connection to the database cut -----------------------------------------------
def test_connections_cut_under_load_answer_503_and_keep_nothing_half_done(
    db_url: str, grid_unit: Any, postgres_url: str
):
    if not db_url.startswith("postgresql"):
        pytest.skip("SQLite has no connection to cut")
    import psycopg
    from sqlalchemy.engine import make_url

    keys = add_operators(db_url, WHO)
    clock = FakeClock()
    u = make_url(postgres_url)
    conninfo = f"host={u.host} port={u.port} user={u.username} dbname={u.database}"
    with start_uss(db_url, grid_unit, clock) as client:
        uss = Uss(TestClient(client.app, raise_server_exceptions=False), keys)
        answers: list[int] = []
        stop = threading.Event()

        def load(who: str, a: int, b: int) -> None:
            dep = 20
            while not stop.is_set():
                body = {"waypoint_groups": [[a], [b]], "earliest_departure": dep}
                answers.append(uss.post(who, body).status_code)
                dep += 3

        workers = [
            threading.Thread(target=load, args=("alice", 0, 15)),
            threading.Thread(target=load, args=("bob", 15, 0)),
        ]
        for w in workers:
            w.start()
        time.sleep(0.3)
        with psycopg.connect(conninfo, autocommit=True) as conn:  # every connection cut
            for _ in range(3):
                conn.execute(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE datname = %s AND pid <> pg_backend_pid()",
                    (make_url(db_url).database,),
                )
                time.sleep(0.1)
        time.sleep(0.3)
        stop.set()
        for w in workers:
            w.join(30)
        assert set(answers) <= {201, 409, 503}, answers  # (never a 500)
        assert 201 in answers
        # and it goes on approving once the database answers again
        r = uss.post("bob", {"waypoint_groups": [[5], [6]], "earliest_departure": 400})
        assert r.status_code == 201, r.text
        held = set(client.app.state.uss.airspace.operations)  # type: ignore[attr-defined]
    # everything stored is separated, and held by a restart; what was not stored is
    # not held either (the airspace held nothing that storage does not)
    assert held >= {r.id for r in _live(db_url) if r.t_end > clock.step}
    _promise_holds(db_url, grid_unit, clock, None)


# -- the rest ------------------------------------------------------------------------------
def test_a_state_change_waiting_for_storage_does_not_hold_the_airspace(
    started: tuple[Uss, FakeClock], monkeypatch
):
    uss, _ = started
    op = uss.post("alice", {"waypoint_groups": [[0], [15]], "earliest_departure": 12}).json()
    real = crud.update_operation_state
    busy, done = threading.Event(), threading.Event()

    def slow(*args: Any, **kwargs: Any) -> Any:
        busy.set()
        done.wait(10)  # the database takes its time
        return real(*args, **kwargs)

    monkeypatch.setattr(crud, "update_operation_state", slow)
    answers: list[Any] = []
    change = threading.Thread(
        target=lambda: answers.append(uss.patch("alice", op["id"], {"state": "ended"}))
    )
    change.start()
    assert busy.wait(10)
    try:
        searched = threading.Event()

        def search() -> None:
            with uss.state.lock.shared():
                searched.set()

        threading.Thread(target=search, daemon=True).start()
        assert searched.wait(2), "a search waited for the database"
    finally:
        done.set()
        change.join(10)
    assert answers[0].status_code == 200, answers[0].text
    assert op["id"] not in uss.state.airspace.operations  # released once stored


def test_an_in_memory_database_serves_from_worker_threads(grid_unit: Any):
    app = create_app(
        ServiceSettings(map="grid:4x4:40", db_url="sqlite://"), unit=grid_unit, clock=FakeClock()
    )
    uss = app.state.uss
    with uss.session() as s:
        _, key = crud.create_operator(s, name="alice", role="operator")
    with TestClient(app) as client:  # (each request runs in a worker thread)
        auth = {"Authorization": f"Bearer {key}"}
        body = {"path": {"departure": 20, "vertices": unit_path(grid_unit, 0, 3)}}
        r = client.post("/v1/operations", json=body, headers=auth)
        assert r.status_code == 201, r.text
        assert client.get(f"/v1/operations/{r.json()['id']}", headers=auth).status_code == 200
        assert client.post("/v1/operations", json=body, headers=auth).status_code == 409


def test_a_key_disabled_while_it_is_looked_up_is_not_cached(
    started: tuple[Uss, FakeClock], monkeypatch
):
    """The disabling lands between the cache's check and its store: nothing stale stays."""
    from skylanes.service import core

    uss, _ = started
    state = uss.state
    key_id = parse_key(uss.keys["alice"])[0]  # type: ignore[index]
    alice = state.operator_for_key(key_id)
    assert alice is not None
    assert not alice.disabled
    state.forget_keys()
    real = time.monotonic
    armed = [True]

    def disable() -> None:
        with state.session() as s:
            crud.set_operator_disabled(s, operator_id=alice.id, disabled=True)
        state.forget_keys()

    def racing() -> float:
        if armed:
            armed.clear()
            t = threading.Thread(target=disable)
            t.start()
            t.join(0.3)
        return real()

    monkeypatch.setattr(core.time, "monotonic", racing)
    state.operator_for_key(key_id)  # read before the change: may still say enabled
    monkeypatch.setattr(core.time, "monotonic", real)
    time.sleep(0.5)
    record = state.operator_for_key(key_id)
    assert record is not None
    assert record.disabled
