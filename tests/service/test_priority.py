"""Priority and preemption in the service (SQLite and PostgreSQL)."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from sqlalchemy import create_engine, inspect, text, update

from .helpers import separation_violations

if TYPE_CHECKING:
    from skylanes.trajectory import Trajectory

    from .conftest import Harness


def _node(unit: Any, x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(unit.xyz[:, :2] - np.array([x, y]), axis=1)))


def _street(uss: Harness, **more: Any) -> dict[str, Any]:
    """West to east along y = 40, departing at step 30 (``more``: other fields)."""
    west, east = _node(uss.unit, 0, 40), _node(uss.unit, 120, 40)
    return {"waypoint_groups": [[west], [east]], "earliest_departure": 30, **more}


def _allow(uss: Harness, who: str, max_priority: int) -> None:
    ops = {o["name"]: o["id"] for o in uss.get("admin", "/v1/operators").json()}
    r = uss.client.patch(
        f"/v1/operators/{ops[who]}", json={"max_priority": max_priority}, headers=uss.as_("admin")
    )
    assert r.status_code == 200, r.text
    assert r.json()["max_priority"] == max_priority


def _held(uss: Harness) -> dict[str, Trajectory]:
    return uss.client.app.state.uss.airspace.trajectories()  # type: ignore[attr-defined,no-any-return]


def _path(op: dict[str, Any]) -> tuple[int, list[int]]:
    return op["trajectory"]["departure"]["step"], op["trajectory"]["vertices"]


def _flight(uss: Harness, who: str, body: dict[str, Any]) -> dict[str, Any]:
    r = uss.post(who, "/v1/operations", body)
    assert r.status_code == 201, r.text
    return r.json()  # type: ignore[no-any-return]


def test_an_emergency_takes_a_street_and_the_accepted_flight_is_rerouted(uss: Harness):
    delivery = _flight(uss, "bob", _street(uss))
    _allow(uss, "alice", 90)
    ems = _flight(uss, "alice", _street(uss, priority=90))
    assert _path(ems) == _path(delivery)  # the street, at the delivery's time
    after = uss.get("bob", f"/v1/operations/{delivery['id']}").json()
    assert after["state"] == "accepted"
    assert after["trajectory_version"] == 2
    assert _path(after) != _path(delivery)
    held = _held(uss)
    assert set(held) == {delivery["id"], ems["id"]}
    assert separation_violations(uss.unit, held) == 0
    events = uss.get("bob", f"/v1/operations/{delivery['id']}/events").json()["events"]
    preempted = [e for e in events if e["reason"] == "preempted"]
    assert len(preempted) == 1
    assert preempted[0]["detail"]["outcome"] == "rerouted"
    assert preempted[0]["detail"]["by_priority"] == 90


def test_an_emergency_ends_a_flight_that_cannot_be_rerouted_and_tells_its_operator(uss: Harness):
    first = _flight(uss, "bob", _street(uss))
    arrival = first["trajectory"]["arrival"]["step"]
    r = uss.client.patch(
        f"/v1/operations/{first['id']}", json={"state": "ended"}, headers=uss.as_("bob")
    )
    assert r.status_code == 200, r.text
    deadline = {"type": "deadline", "group": 1, "at": arrival}
    delivery = _flight(uss, "bob", _street(uss, constraints=[deadline]))
    _allow(uss, "alice", 100)
    ems = _flight(uss, "alice", _street(uss, priority=100))
    after = uss.get("bob", f"/v1/operations/{delivery['id']}").json()
    assert after["state"] == "ended"
    assert after["end_reason"] == "preempted"
    held = _held(uss)
    assert set(held) == {ems["id"]}
    assert separation_violations(uss.unit, held) == 0
    events = uss.get("bob", f"/v1/operations/{delivery['id']}/events").json()["events"]
    assert [(e["reason"], e["to_state"]) for e in events][-1] == ("preempted", "ended")


def test_equal_priority_never_preempts(uss: Harness):
    _allow(uss, "alice", 50)
    _allow(uss, "bob", 50)
    delivery = _flight(uss, "bob", _street(uss, priority=50))
    other = _flight(uss, "alice", _street(uss, priority=50))
    after = uss.get("bob", f"/v1/operations/{delivery['id']}").json()
    assert after["trajectory_version"] == 1
    assert _path(after) == _path(delivery)
    assert _path(other) != _path(delivery)
    assert separation_violations(uss.unit, _held(uss)) == 0


def test_an_activated_flight_is_never_preempted(uss: Harness):
    uss.clock.step = 28
    delivery = _flight(uss, "bob", _street(uss))
    r = uss.client.patch(
        f"/v1/operations/{delivery['id']}", json={"state": "activated"}, headers=uss.as_("bob")
    )
    assert r.status_code == 200, r.text
    _allow(uss, "alice", 90)
    ems = _flight(uss, "alice", _street(uss, priority=90))
    after = uss.get("bob", f"/v1/operations/{delivery['id']}").json()
    assert after["state"] == "activated"
    assert after["trajectory_version"] == 1
    assert _path(ems) != _path(delivery)
    assert separation_violations(uss.unit, _held(uss)) == 0


def test_a_priority_above_the_operators_allowance_is_403(uss: Harness):
    r = uss.post("alice", "/v1/operations", _street(uss, priority=1))
    assert r.status_code == 403, r.text
    assert "max_priority" in r.text
    _allow(uss, "alice", 10)
    r = uss.post("alice", "/v1/operations", _street(uss, priority=11))
    assert r.status_code == 403, r.text
    assert uss.post("alice", "/v1/operations", _street(uss, priority=10)).status_code == 201
    r = uss.post("alice", "/v1/operations", _street(uss, priority=101))
    assert r.status_code == 422, r.text
    assert _held(uss).keys() == {
        o["id"] for o in uss.get("alice", "/v1/operations").json()["operations"]
    }


def test_a_database_of_schema_version_3_is_upgraded(db_url: str, grid_unit: Any):
    from .conftest import FakeClock, add_operators, start_uss

    keys = add_operators(db_url, {"admin": "admin", "bob": "operator"})
    with start_uss(db_url, grid_unit, FakeClock()) as c:
        west, east = _node(grid_unit, 0, 40), _node(grid_unit, 120, 40)
        body = {"waypoint_groups": [[west], [east]], "earliest_departure": 30}
        r = c.post("/v1/operations", json=body, headers={"Authorization": f"Bearer {keys['bob']}"})
        assert r.status_code == 201, r.text
        op = r.json()["id"]
    engine = create_engine(db_url)
    with engine.begin() as conn:  # back to version 3: no priorities
        conn.execute(text("ALTER TABLE operations DROP COLUMN priority"))
        conn.execute(text("ALTER TABLE operators DROP COLUMN max_priority"))
        conn.execute(text("UPDATE skylanes_meta SET value = '3' WHERE key = 'schema'"))
    engine.dispose()
    with start_uss(db_url, grid_unit, FakeClock()) as c:
        tables = inspect(c.app.state.uss.engine)  # type: ignore[attr-defined]
        assert "priority" in {col["name"] for col in tables.get_columns("operations")}
        admin = {"Authorization": f"Bearer {keys['admin']}"}
        ops = {o["name"]: o for o in c.get("/v1/operators", headers=admin).json()}
        assert ops["bob"]["max_priority"] == 0
        r = c.patch(f"/v1/operators/{ops['admin']['id']}", json={"max_priority": 5}, headers=admin)
        assert r.status_code == 200, r.text
        r = c.post("/v1/operations", json={**body, "priority": 5}, headers=admin)
        assert r.status_code == 201, r.text
        bob = {"Authorization": f"Bearer {keys['bob']}"}
        events = c.get(f"/v1/operations/{op}/events", headers=bob).json()["events"]
        assert [e["reason"] for e in events] == [None, "preempted"]
        assert [e["reason"] for e in events if e["reason"] == "recorded_at_upgrade"] == []
    engine = create_engine(db_url)
    with engine.connect() as conn:
        schema = conn.execute(text("SELECT value FROM skylanes_meta WHERE key = 'schema'"))
        assert schema.scalar() == "4"
    engine.dispose()


def test_the_published_intent_carries_the_priority(db_url: str, grid_unit: Any):
    from dataclasses import replace

    from tests.zones.helpers import LOCAL

    from .conftest import FakeClock, add_operators, start_uss

    keys = add_operators(db_url, {"admin": "admin"})
    admin = {"Authorization": f"Bearer {keys['admin']}"}
    with start_uss(db_url, replace(grid_unit, crs=LOCAL), FakeClock()) as c:
        me = c.get("/v1/operators/me", headers=admin).json()
        r = c.patch(f"/v1/operators/{me['id']}", json={"max_priority": 42}, headers=admin)
        assert r.status_code == 200, r.text
        west, east = _node(grid_unit, 0, 40), _node(grid_unit, 120, 40)
        for priority in (0, 42):
            body = {"waypoint_groups": [[west], [east]], "priority": priority}
            r = c.post("/v1/operations", json=body, headers=admin)
            assert r.status_code == 201, r.text
            intent = c.get(f"/v1/operations/{r.json()['id']}/intent", headers=admin)
            assert intent.status_code == 200, intent.text
            assert intent.json()["operational_intent"]["details"]["priority"] == priority


def test_the_cli_sets_an_operators_max_priority(tmp_path: Any, capsys: Any, grid_unit: Any):
    from skylanes.cli import main

    from .conftest import FakeClock, start_uss

    url = f"sqlite:///{tmp_path / 'uss.db'}"
    assert main(["operators", "add", "ems", "--db", url, "--json"]) == 0
    key = json.loads(capsys.readouterr().out)["api_key"]
    body = {"waypoint_groups": [[0], [3]], "priority": 80}
    auth = {"Authorization": f"Bearer {key}"}
    with start_uss(url, grid_unit, FakeClock()) as c:
        assert c.post("/v1/operations", json=body, headers=auth).status_code == 403
    assert main(["operators", "priority", "ems", "80", "--db", url]) == 0
    assert "max priority 80" in capsys.readouterr().out
    with start_uss(url, grid_unit, FakeClock()) as c:
        r = c.post("/v1/operations", json=body, headers=auth)
        assert r.status_code == 201, r.text
    assert main(["operators", "priority", "nobody", "5", "--db", url]) == 2
    assert "no operator named 'nobody'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["operators", "priority", "ems", "101", "--db", url])
    assert exc.value.code == 2


def test_a_flight_activated_while_the_emergency_is_planned_is_not_preempted(
    uss: Harness, monkeypatch: pytest.MonkeyPatch
):
    from skylanes.service import _preempt
    from skylanes.service.db import OperationRow, make_engine, make_sessionmaker

    delivery = _flight(uss, "bob", _street(uss))
    _allow(uss, "alice", 90)
    real = _preempt.plan_preempting

    def activated_meanwhile(*args: Any, **kwargs: Any) -> Any:
        answer = real(*args, **kwargs)
        engine = make_engine(uss.db_url)  # (its operator's PATCH, as the batch is decided)
        try:
            with make_sessionmaker(engine)() as s:
                s.execute(
                    update(OperationRow)
                    .where(OperationRow.id == delivery["id"])
                    .values(state="activated")
                )
                s.commit()
        finally:
            engine.dispose()
        return answer

    monkeypatch.setattr(_preempt, "plan_preempting", activated_meanwhile)
    before = _held(uss)
    r = uss.post("alice", "/v1/operations", _street(uss, priority=90))
    assert r.status_code == 503, r.text
    assert "send it again" in r.text
    after = uss.get("bob", f"/v1/operations/{delivery['id']}").json()
    assert (after["state"], after["trajectory_version"]) == ("activated", 1)
    assert _held(uss) == before
    ops = uss.get("alice", "/v1/operations").json()["operations"]
    assert ops == []
    monkeypatch.setattr(_preempt, "plan_preempting", real)
    r = uss.post("alice", "/v1/operations", _street(uss, priority=90))  # (around it now)
    assert r.status_code == 201, r.text
    assert _path(r.json()) != _path(delivery)
    assert separation_violations(uss.unit, _held(uss)) == 0
