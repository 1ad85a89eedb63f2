"""Preemption in the service attacked: restarts, races and half-done commits."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from .conftest import FakeClock, add_operators, start_uss
from .helpers import separation_violations

if TYPE_CHECKING:
    from collections.abc import Iterator

    from skylanes.trajectory import Trajectory


def _node(unit: Any, x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(unit.xyz[:, :2] - np.array([x, y]), axis=1)))


class Server:
    """A server on ``db_url`` that a test stops and starts again."""

    def __init__(self, db_url: str, unit: Any) -> None:
        self.url, self.unit, self.clock = db_url, unit, FakeClock()
        self.keys = add_operators(
            db_url, {"admin": "admin", "alice": "operator", "bob": "operator"}
        )
        self.client: Any = None

    def start(self) -> Any:
        self.client = start_uss(self.url, self.unit, self.clock).__enter__()
        return self.client

    def stop(self) -> None:
        self.client.__exit__(None, None, None)

    def call(self, method: str, who: str, path: str, body: Any = None) -> Any:
        headers = {"Authorization": f"Bearer {self.keys[who]}"}
        return self.client.request(method, path, json=body, headers=headers)

    def allow(self, who: str, max_priority: int) -> None:
        ops = {o["name"]: o["id"] for o in self.call("GET", "admin", "/v1/operators").json()}
        body = {"max_priority": max_priority}
        r = self.call("PATCH", "admin", f"/v1/operators/{ops[who]}", body)
        assert r.status_code == 200, r.text


def _held(client: Any) -> dict[str, Trajectory]:
    return client.app.state.uss.airspace.trajectories()  # type: ignore[no-any-return]


def _paths(held: dict[str, Trajectory], now: int) -> dict[str, list[tuple[int, int]]]:
    """What each operation holds from ``now`` on."""
    return {op: [p for p in tr.path() if p[1] >= now] for op, tr in held.items()}


@pytest.fixture
def server(db_url: str, grid_unit: Any) -> Iterator[Server]:
    srv = Server(db_url, grid_unit)
    srv.start()
    yield srv
    srv.stop()


def _street(uss: Server, y: float, t0: int, **more: Any) -> dict[str, Any]:
    west, east = _node(uss.unit, 0, y), _node(uss.unit, 120, y)
    return {"waypoint_groups": [[west], [east]], "earliest_departure": t0, **more}


def _op(uss: Server, who: str, op: str) -> dict[str, Any]:
    return uss.call("GET", who, f"/v1/operations/{op}").json()  # type: ignore[no-any-return]


@pytest.mark.parametrize("deadline", [True, False])
def test_after_a_preemption_a_restart_holds_what_the_live_airspace_held(
    server: Server, deadline: bool
):
    """The preempted flight ended (its deadline) or rerouted; storage says the same."""
    uss = server
    uss.clock.step = 20
    more = {"constraints": [{"type": "deadline", "group": 1, "at": 42}]} if deadline else {}
    r = uss.call("POST", "bob", "/v1/operations", _street(uss, 40, 30, **more))
    assert r.status_code == 201, r.text
    delivery = r.json()
    assert delivery["trajectory"]["arrival"]["step"] == 42  # (the deadline leaves no slack)
    uss.allow("alice", 90)
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=90))
    assert r.status_code == 201, r.text
    after = _op(uss, "bob", delivery["id"])
    if deadline:
        assert (after["state"], after["end_reason"]) == ("ended", "preempted")
    else:
        assert (after["state"], after["trajectory_version"]) == ("accepted", 2)
        assert (
            after["trajectory"]["departure"]["step"]
            >= 20 + uss.client.app.state.uss.settings.replan_lead_steps
        )
    live = _held(uss.client)
    assert separation_violations(uss.unit, live) == 0
    uss.stop()
    rebuilt = _held(uss.start())
    assert _paths(rebuilt, 20) == _paths(live, 20)
    for later in (25, 30, 36, 50):  # (and as the clock moves on, past the ends)
        uss.clock.step = later
        uss.stop()
        rebuilt = _held(uss.start())
        assert separation_violations(uss.unit, rebuilt) == 0


def _lossy_sessions(core: Any, monkeypatch: pytest.MonkeyPatch, *, land: bool) -> None:
    """Every commit of the USS's own sessions raises; it went through first if ``land``."""
    from sqlalchemy.exc import OperationalError

    real = core.session

    def lossy() -> Any:
        s = real()
        commit = s.commit

        def fails() -> None:
            if land:
                commit()
            statement, msg = "COMMIT", "connection lost during COMMIT"
            raise OperationalError(statement, {}, ConnectionError(msg))

        s.commit = fails
        return s

    monkeypatch.setattr(core, "session", lossy)


def _traffic(uss: Server) -> list[dict[str, Any]]:
    """Two accepted deliveries on the street an emergency wants (one with no slack)."""
    uss.clock.step = 20
    out = []
    for t0, more in (
        (30, {"constraints": [{"type": "deadline", "group": 1, "at": 42}]}),
        (31, {}),
    ):
        r = uss.call("POST", "bob", "/v1/operations", _street(uss, 40, t0, **more))
        assert r.status_code == 201, r.text
        out.append(r.json())
    uss.allow("alice", 90)
    return out


def _stored_equals_live(uss: Server) -> dict[str, Trajectory]:
    live = _held(uss.client)
    assert separation_violations(uss.unit, live) == 0
    uss.stop()
    rebuilt = _held(uss.start())
    assert _paths(rebuilt, int(uss.clock.step)) == _paths(live, int(uss.clock.step))
    return rebuilt


@pytest.mark.parametrize("land", [True, False])
def test_a_preemption_whose_commit_raises_is_all_or_nothing(
    server: Server, monkeypatch: pytest.MonkeyPatch, land: bool
):
    uss = server
    ops = _traffic(uss)
    before = _held(uss.client)
    _lossy_sessions(uss.client.app.state.uss, monkeypatch, land=land)
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=90))
    monkeypatch.undo()
    stored = uss.call("GET", "alice", "/v1/operations").json()["operations"]
    if land:  # stored: the answer stands, and the live airspace took it
        assert len(stored) == 1
        assert r.status_code == 201, r.text
        assert stored[0]["id"] in _held(uss.client)
    else:
        assert r.status_code == 503, r.text
        assert "stored" in r.text
        assert _held(uss.client) == before
        assert [_op(uss, "bob", o["id"])["trajectory_version"] for o in ops] == [1, 1]
        assert uss.call("GET", "alice", "/v1/operations").json()["operations"] == []
    _stored_equals_live(uss)


def test_an_exception_half_way_through_a_preemption_stores_nothing(
    server: Server, monkeypatch: pytest.MonkeyPatch
):
    from skylanes.service import crud

    uss = server
    ops = _traffic(uss)
    before = _held(uss.client)

    def half_way(*_args: Any, **_kwargs: Any) -> None:
        msg = "the disk is full"
        raise OSError(msg)

    monkeypatch.setattr(crud, "store_replans", half_way)
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=90))
    monkeypatch.undo()
    assert r.status_code == 503, r.text
    assert _held(uss.client) == before
    assert [_op(uss, "bob", o["id"])["state"] for o in ops] == ["accepted", "accepted"]
    assert uss.call("GET", "alice", "/v1/operations").json()["operations"] == []
    _stored_equals_live(uss)
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=90))
    assert r.status_code == 201, r.text
    _stored_equals_live(uss)


@pytest.mark.parametrize("plain", [False, True])
def test_preempting_requests_at_once_keep_separation(server: Server, plain: bool):
    """Emergencies of 99 and 100 at once (with plain requests among them if ``plain``)."""
    from concurrent.futures import ThreadPoolExecutor

    uss = server
    _traffic(uss)
    uss.allow("bob", 99)
    uss.allow("alice", 100)
    for y, t0 in ((0, 30), (80, 31), (120, 32)):
        r = uss.call("POST", "bob", "/v1/operations", _street(uss, y, t0))
        assert r.status_code == 201, r.text
    asks = [
        ("alice", 100, 40, 30),
        ("bob", 99, 40, 30),
        ("alice", 100, 80, 31),
        ("bob", 99, 0, 30),
        ("alice", 100, 0, 30),
        ("bob", 99, 120, 32),
    ]

    def ask(a: tuple[str, int, float, int]) -> Any:
        who, p, y, t0 = a
        return uss.call("POST", who, "/v1/operations", _street(uss, y, t0, priority=p))

    with ThreadPoolExecutor(len(asks)) as pool:
        answers = list(pool.map(ask, asks))
    for r in answers:
        assert r.status_code in (201, 503), r.text
        if r.status_code == 503:
            assert r.json()["detail"], r.text
    held = _stored_equals_live(uss)
    assert separation_violations(uss.unit, held) == 0
    assert sum(r.status_code == 201 for r in answers) >= 1


@pytest.mark.parametrize("bad", [101, -1, 2.5, "high", [5]])
def test_a_max_priority_outside_0_to_100_is_refused_and_changes_nothing(server: Server, bad: Any):
    uss = server
    uss.allow("alice", 40)
    ops = {o["name"]: o["id"] for o in uss.call("GET", "admin", "/v1/operators").json()}
    r = uss.call("PATCH", "admin", f"/v1/operators/{ops['alice']}", {"max_priority": bad})
    assert 400 <= r.status_code < 500, r.text
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=41))
    assert r.status_code == 403, r.text
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=40))
    assert r.status_code == 201, r.text


def test_an_operator_cannot_raise_its_own_allowance(server: Server):
    uss = server
    ops = {o["name"]: o["id"] for o in uss.call("GET", "admin", "/v1/operators").json()}
    r = uss.call("PATCH", "alice", f"/v1/operators/{ops['alice']}", {"max_priority": 100})
    assert r.status_code in (403, 404), r.text
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=1))
    assert r.status_code == 403, r.text
    uss.allow("alice", 90)
    uss.allow("alice", 0)  # (an allowance taken back)
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=1))
    assert r.status_code == 403, r.text


@pytest.mark.parametrize("land", [True, False])
def test_a_preemption_storage_cannot_settle_stops_approvals_until_a_restart(
    server: Server, monkeypatch: pytest.MonkeyPatch, land: bool
):
    from sqlalchemy.exc import OperationalError

    uss = server
    ops = _traffic(uss)
    core = uss.client.app.state.uss
    before = _held(uss.client)
    real_session, real_sessions = core.session, core.sessions
    lost = []

    def lossy() -> Any:
        s = real_session()
        commit = s.commit

        def fails() -> None:
            if land:
                commit()
            lost.append(True)
            statement, msg = "COMMIT", "connection lost during COMMIT"
            raise OperationalError(statement, {}, ConnectionError(msg))

        s.commit = fails
        return s

    def unreadable() -> Any:
        if lost:
            statement, msg = "SELECT", "the database is gone"
            raise OperationalError(statement, {}, ConnectionError(msg))
        return real_sessions()

    monkeypatch.setattr(core, "session", lossy)
    monkeypatch.setattr(core, "sessions", unreadable)
    r = uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=90))
    monkeypatch.undo()
    assert r.status_code == 503, r.text
    assert r.json()["detail"]
    assert _held(uss.client) == before  # (the old plans kept until storage says)
    r = uss.call("POST", "bob", "/v1/operations", _street(uss, 80, 30))
    assert r.status_code == 503, r.text  # (nothing more approved until a restart)
    uss.stop()
    rebuilt = _held(uss.start())
    assert separation_violations(uss.unit, rebuilt) == 0
    stored = uss.call("GET", "alice", "/v1/operations").json()["operations"]
    assert len(stored) == (1 if land else 0)
    states = [_op(uss, "bob", o["id"])["state"] for o in ops]
    if not land:
        assert states == ["accepted", "accepted"]
        assert _paths(rebuilt, 20) == _paths(before, 20)


@pytest.mark.parametrize("round_", range(2))
def test_an_activation_racing_a_preemption_never_leaves_an_activated_flight_preempted(
    server: Server, round_: int
):
    from concurrent.futures import ThreadPoolExecutor

    uss = server
    uss.clock.step = 28
    r = uss.call("POST", "bob", "/v1/operations", _street(uss, 40, 30))
    assert r.status_code == 201, r.text
    delivery = r.json()
    uss.allow("alice", 90)
    path = f"/v1/operations/{delivery['id']}"

    def activate() -> Any:
        return uss.call("PATCH", "bob", path, {"state": "activated"})

    def emergency() -> Any:
        return uss.call("POST", "alice", "/v1/operations", _street(uss, 40, 30, priority=90))

    with ThreadPoolExecutor(2) as pool:
        first, second = (activate, emergency) if round_ % 2 else (emergency, activate)
        a, b = pool.submit(first), pool.submit(second)
        answers = [a.result(), b.result()]
    for r in answers:
        assert r.status_code < 500 or (r.status_code == 503 and r.json()["detail"]), r.text
    after = _op(uss, "bob", delivery["id"])
    held = _held(uss.client)
    assert separation_violations(uss.unit, held) == 0
    if after["state"] == "activated":  # (then it flies what the airspace holds for it)
        assert delivery["id"] in held
    _stored_equals_live(uss)
