"""Records an audit can trust: when and why an operation ended and what it held; arrivals
recorded by themselves; the audit log of every state change; who may read what; a
database of the previous schema upgraded."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import pytest
from sqlalchemy import create_engine, text

from skylanes.service.db import make_engine

from .conftest import FakeClock, add_operators, start_uss
from .helpers import unit_path

if TYPE_CHECKING:
    from .conftest import Harness


def _fly(uss: Harness, who: str, departure: int, a: int = 0, b: int = 3) -> dict[str, Any]:
    body = {"path": {"departure": departure, "vertices": unit_path(uss.unit, a, b)}}
    r = uss.post(who, "/v1/operations", body)
    assert r.status_code == 201, r.text
    return dict(r.json())


def _events(uss: Harness, who: str, oid: str) -> list[dict[str, Any]]:
    r = uss.get(who, f"/v1/operations/{oid}/events")
    assert r.status_code == 200, r.text
    return list(r.json()["events"])


def test_an_operation_cancelled_before_departure_held_nothing(uss: Harness):
    op = _fly(uss, "alice", 20)
    assert op["end"] is None
    assert op["held_until"] == op["trajectory"]["arrival"]  # all of it, while not ended
    uss.clock.step = 15
    r = uss.client.delete(f"/v1/operations/{op['id']}", headers=uss.as_("alice"))
    ended = r.json()
    assert (ended["state"], ended["end_reason"]) == ("ended", "cancelled")
    assert ended["end"]["step"] == 15
    assert ended["held_until"]["step"] == 20  # nothing: up to its departure, excluded
    assert ended == uss.get("alice", f"/v1/operations/{op['id']}").json()


def test_an_operation_ended_in_flight_records_the_part_it_held(uss: Harness):
    op = _fly(uss, "alice", 20)
    h = uss.as_("alice")
    uss.client.patch(f"/v1/operations/{op['id']}", json={"state": "activated"}, headers=h)
    uss.clock.step = 24
    r = uss.client.delete(f"/v1/operations/{op['id']}", headers=h)  # DELETE: the same
    ended = r.json()
    assert (ended["end_reason"], ended["end"]["step"], ended["held_until"]["step"]) == (
        "ended_early",
        24,
        25,
    )
    assert ended["trajectory"] == op["trajectory"]  # the plan stays, as planned


def test_a_landed_operation_is_completed_by_itself_at_its_arrival(uss: Harness):
    op = _fly(uss, "alice", 20)
    other = _fly(uss, "alice", 200)
    arrival = op["trajectory"]["arrival"]["step"]
    uss.clock.step = arrival - 1
    assert uss.get("alice", f"/v1/operations/{op['id']}").json()["state"] == "accepted"
    uss.clock.step = arrival
    for read in (
        uss.get("alice", f"/v1/operations/{op['id']}").json(),
        uss.get("admin", f"/v1/operations/{op['id']}").json(),
        *uss.get("alice", "/v1/operations", state="ended").json()["operations"],
    ):
        assert (read["id"], read["state"], read["end_reason"]) == (op["id"], "ended", "completed")
        assert read["end"]["step"] == arrival
        assert read["held_until"]["step"] == arrival
    listed = uss.get("alice", "/v1/operations", state="accepted").json()["operations"]
    assert [o["id"] for o in listed] == [other["id"]]
    last = _events(uss, "alice", op["id"])[-1]
    assert (last["from_state"], last["to_state"], last["reason"]) == (
        "accepted",
        "ended",
        "completed",
    )
    assert last["actor"] is None  # the USS itself
    assert last["step"]["step"] == arrival
    # it cannot be ended again, nor activated
    h = uss.as_("alice")
    r = uss.client.patch(f"/v1/operations/{op['id']}", json={"state": "ended"}, headers=h)
    assert r.status_code == 409


def test_every_state_change_is_in_the_audit_log(uss: Harness):
    a = _fly(uss, "alice", 20)
    b = _fly(uss, "bob", 20, 12, 15)
    h = uss.as_("alice")
    uss.clock.step = 19
    uss.client.patch(f"/v1/operations/{a['id']}", json={"state": "activated"}, headers=h)
    uss.clock.step = 22
    uss.client.patch(f"/v1/operations/{a['id']}", json={"state": "ended"}, headers=h)
    events = _events(uss, "alice", a["id"])
    assert [(e["from_state"], e["to_state"], e["reason"], e["actor"]) for e in events] == [
        (None, "accepted", None, "alice"),
        ("accepted", "activated", None, "alice"),
        ("activated", "ended", "ended_early", "alice"),
    ]
    assert [e["step"] and e["step"]["step"] for e in events] == [None, 19, 22]
    assert {e["trajectory_version"] for e in events} == {1}
    assert all(e["operation"] == a["id"] and e["operator"] == "alice" for e in events)
    assert all(e["at"].endswith(("Z", "+00:00")) for e in events)
    # the admin reads every operator's log; operators read their own only
    log = uss.get("admin", "/v1/audit").json()["events"]
    assert {e["operation"] for e in log} == {a["id"], b["id"]}
    assert len(log) == 4
    assert [e["id"] for e in log] == sorted(e["id"] for e in log)
    assert uss.get("alice", "/v1/audit").status_code == 403
    assert uss.get("bob", f"/v1/operations/{a['id']}/events").status_code == 404
    assert _events(uss, "admin", a["id"]) == events
    assert len(uss.get("admin", "/v1/audit", limit=1, offset=3).json()["events"]) == 1


def test_the_end_reasons_are_all_in_the_schema(uss: Harness):
    schema = uss.client.get("/openapi.json").json()["components"]["schemas"]
    reason = schema["OperationPublic"]["properties"]["end_reason"]
    values = {v for option in reason["anyOf"] for v in option.get("enum", [])}
    assert {"completed", "ended_early", "cancelled", "preempted", "diverted"} <= values


def test_an_admin_reads_everything_and_changes_only_its_own(uss: Harness):
    a = _fly(uss, "alice", 20)
    b = _fly(uss, "bob", 20, 12, 15)
    mine = _fly(uss, "admin", 100)
    listed = uss.get("admin", "/v1/operations").json()["operations"]
    assert [(o["id"], o["operator"]) for o in listed] == [
        (a["id"], "alice"),
        (b["id"], "bob"),
        (mine["id"], "admin"),
    ]
    assert [o["id"] for o in uss.get("alice", "/v1/operations").json()["operations"]] == [a["id"]]
    assert uss.get("admin", f"/v1/operations/{b['id']}").json()["operator"] == "bob"
    assert uss.get("alice", f"/v1/operations/{b['id']}").status_code == 404
    h = uss.as_("admin")
    r = uss.client.patch(f"/v1/operations/{a['id']}", json={"state": "ended"}, headers=h)
    assert r.status_code == 403
    assert "only reads" in r.json()["detail"]
    assert uss.client.delete(f"/v1/operations/{b['id']}", headers=h).status_code == 403
    assert uss.get("alice", f"/v1/operations/{a['id']}").json()["state"] == "accepted"
    assert uss.client.delete(f"/v1/operations/{mine['id']}", headers=h).status_code == 200


# -- a database of the previous schema -----------------------------------------------------
_V1 = {
    "sqlite": [
        (
            "CREATE TABLE operators (id INTEGER NOT NULL, name VARCHAR(128) NOT NULL, "
            "role VARCHAR(16) NOT NULL, key_id VARCHAR(32) NOT NULL, "
            "key_hash VARCHAR(64) NOT NULL, "
            "disabled BOOLEAN NOT NULL, created_at DATETIME NOT NULL, PRIMARY KEY (id), "
            "UNIQUE (name), UNIQUE (key_id))"
        ),
        (
            'CREATE TABLE skylanes_meta ("key" VARCHAR(64) NOT NULL, '
            "value VARCHAR(1024) NOT NULL, "
            'PRIMARY KEY ("key"))'
        ),
        (
            "CREATE TABLE operations (seq INTEGER NOT NULL, id VARCHAR(36) NOT NULL, "
            "operator_id INTEGER NOT NULL, kind VARCHAR(16) NOT NULL, state VARCHAR(16) NOT NULL, "
            "end_reason VARCHAR(16), t0 BIGINT NOT NULL, t_end BIGINT NOT NULL, "
            "vertices JSON NOT NULL, ground JSON NOT NULL, visits JSON NOT NULL, "
            "delivery_case INTEGER, request JSON NOT NULL, created_at DATETIME NOT NULL, "
            "updated_at DATETIME NOT NULL, PRIMARY KEY (seq), UNIQUE (id), "
            "FOREIGN KEY(operator_id) REFERENCES operators (id))"
        ),
    ],
    "postgresql": [
        (
            "CREATE TABLE operators (id SERIAL NOT NULL, name VARCHAR(128) NOT NULL, "
            "role VARCHAR(16) NOT NULL, key_id VARCHAR(32) NOT NULL, "
            "key_hash VARCHAR(64) NOT NULL, "
            "disabled BOOLEAN NOT NULL, created_at TIMESTAMP WITH TIME ZONE NOT NULL, "
            "PRIMARY KEY (id), UNIQUE (name), UNIQUE (key_id))"
        ),
        (
            "CREATE TABLE skylanes_meta (key VARCHAR(64) NOT NULL, value VARCHAR(1024) NOT NULL, "
            "PRIMARY KEY (key))"
        ),
        (
            "CREATE TABLE operations (seq BIGSERIAL NOT NULL, id VARCHAR(36) NOT NULL, "
            "operator_id INTEGER NOT NULL, kind VARCHAR(16) NOT NULL, state VARCHAR(16) NOT NULL, "
            "end_reason VARCHAR(16), t0 BIGINT NOT NULL, t_end BIGINT NOT NULL, "
            "vertices JSON NOT NULL, ground JSON NOT NULL, visits JSON NOT NULL, "
            "delivery_case INTEGER, request JSON NOT NULL, "
            "created_at TIMESTAMP WITH TIME ZONE NOT NULL, "
            "updated_at TIMESTAMP WITH TIME ZONE NOT NULL, PRIMARY KEY (seq), UNIQUE (id), "
            "FOREIGN KEY(operator_id) REFERENCES operators (id))"
        ),
    ],
}


def _version_1_database(url: str, unit: Any) -> dict[str, Any]:
    """The tables of the previous schema, with an operator and two operations."""
    engine = create_engine(url)
    route = unit_path(unit, 0, 3)
    ops = {"live": "11111111-1111-4111-8111-111111111111"}
    ops["ended"] = "22222222-2222-4222-8222-222222222222"
    with engine.begin() as conn:
        for statement in _V1[engine.dialect.name]:
            conn.execute(text(statement))
        conn.execute(
            text(
                "INSERT INTO operators (name, role, key_id, key_hash, disabled, created_at) "
                "VALUES ('alice', 'operator', 'k1', :h, false, :at)"
            ),
            {"h": "0" * 64, "at": "2026-12-01 12:00:00+00:00"},
        )
        for oid, state, reason in (
            (ops["live"], "accepted", None),
            (ops["ended"], "ended", "cancelled"),
        ):
            conn.execute(
                text(
                    "INSERT INTO operations (id, operator_id, kind, state, end_reason, t0, t_end, "
                    "vertices, ground, visits, delivery_case, request, created_at, updated_at) "
                    "VALUES (:id, 1, 'path', :state, :reason, 20, :t_end, :v, :g, '[]', NULL, "
                    "'{}', :at, :at)"
                ),
                {
                    "id": oid,
                    "state": state,
                    "reason": reason,
                    "t_end": 20 + len(route) - 1,
                    "v": str(route),
                    "g": str([0] * (len(route) - 1)),
                    "at": "2026-12-01 12:00:00+00:00",
                },
            )
    engine.dispose()
    return ops


def test_a_database_of_the_previous_schema_is_upgraded(db_url: str, grid_unit: Any):
    ops = _version_1_database(db_url, grid_unit)
    keys = add_operators(db_url, {"root": "admin"})  # (opening it upgrades it)
    with start_uss(db_url, grid_unit, FakeClock()) as client:
        h = {"Authorization": f"Bearer {keys['root']}"}
        live = client.get(f"/v1/operations/{ops['live']}", headers=h).json()
        assert (live["state"], live["trajectory_version"], live["end"]) == ("accepted", 1, None)
        ended = client.get(f"/v1/operations/{ops['ended']}", headers=h).json()
        assert (ended["end_reason"], ended["end"], ended["held_until"]) == (
            "cancelled",
            None,
            None,
        )
        events = client.get(f"/v1/operations/{ops['live']}/events", headers=h).json()["events"]
        assert [(e["to_state"], e["reason"]) for e in events] == [
            ("accepted", "recorded_at_upgrade")
        ]
        # the live one was rebuilt into the airspace: its space is taken
        window = {"from": 20, "to": 20, "view": "resources"}  # (an admin sees resources)
        occupancy = client.get("/v1/airspace/occupancy", params=window, headers=h)
        assert occupancy.json()["steps"][0]["resources"]
    # opened again: nothing more to upgrade, nothing logged twice
    with start_uss(db_url, grid_unit, FakeClock()) as client:
        events = client.get(f"/v1/operations/{ops['live']}/events", headers=h).json()["events"]
        assert len(events) == 1


def test_a_database_of_a_later_schema_is_refused(tmp_path):
    from skylanes.errors import StorageError

    url = f"sqlite:///{tmp_path / 'uss.db'}"
    make_engine(url).dispose()
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE skylanes_meta SET value = '99' WHERE key = 'schema'"))
    engine.dispose()
    with pytest.raises(StorageError, match="schema version 99"):
        make_engine(url)
