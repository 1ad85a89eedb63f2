"""Flights after approval in the service: replans, versions, telemetry, their events."""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from skylanes.graph import build_unit_graph, load_map
from skylanes.service import ServiceSettings, create_app, crud
from skylanes.service.db import OperationRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory
from tests.zones.helpers import LOCAL, square

from .conftest import EPOCH, FakeClock, add_operators
from .helpers import separation_violations, unit_path

UNIT = replace(build_unit_graph(load_map("grid:4x4:40"), d=10.0), crs=LOCAL)


def node(x: float, y: float) -> int:
    d = np.linalg.norm(UNIT.xyz[:, :2] - np.array([x, y]), axis=1)
    return int(np.argmin(d))


ROUTE = unit_path(UNIT, node(0, 40), node(120, 40))  # along y = 40, through (40, 40)
FIRE = square("fire", 30, 30, 50, 50, start=15, end=500, reason="fire").to_geojson()


class Uss:
    """A USS app on a database, with an admin, two operators and an authority."""

    def __init__(self, url: str, clock: FakeClock | None = None, **settings: Any) -> None:
        self.url = url
        self.keys = add_operators(
            url, {"admin": "admin", "alice": "operator", "bob": "operator", "fire": "authority"}
        )
        self.clock = clock or FakeClock()
        self.settings = settings

    def client(self) -> TestClient:
        s = ServiceSettings(map="grid:4x4:40", db_url=self.url, **self.settings)
        return TestClient(create_app(s, unit=UNIT, clock=self.clock))

    def as_(self, who: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[who]}"}


@pytest.fixture
def uss(db_url: str) -> Uss:
    return Uss(db_url)


def _rows(url: str) -> dict[str, OperationRow]:
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as s:
            return {r.id: r for r in s.scalars(select(OperationRow))}
    finally:
        engine.dispose()


def _held(client: TestClient) -> dict[str, Trajectory]:
    return client.app.state.uss.airspace.trajectories()  # type: ignore[attr-defined,no-any-return]


def _same(a: Trajectory, b: Trajectory) -> bool:
    return (
        a.t0 == b.t0
        and np.array_equal(a.vertices, b.vertices)
        and np.array_equal(a.ground_flags, b.ground_flags)
    )


def _zone_without_reroute(client: TestClient, doc: dict[str, Any]) -> None:
    """Put a zone in the airspace, crossing operations keeping their plans."""
    from skylanes.zones import blocked_resources, parse_zones

    core = client.app.state.uss  # type: ignore[attr-defined]
    with core._alone():
        for z in parse_zones(doc):
            core.airspace.add_zone(blocked_resources(UNIT, z), start=z.start, end=z.end)


def _in_zone(tr: Trajectory, since: int) -> list[int]:
    """Steps from ``since`` at which ``tr`` stands on a vertex inside the fire square."""
    xy = UNIT.xyz[tr.vertices, :2]
    inside = (xy[:, 0] >= 30) & (xy[:, 0] <= 50) & (xy[:, 1] >= 30) & (xy[:, 1] <= 50)
    steps = tr.t0 + np.flatnonzero(inside)
    return [int(t) for t in steps if t >= since]


def test_replan_without_a_change_is_recorded_and_keeps_version_1(uss: Uss):
    with uss.client() as c:
        r = c.post(
            "/v1/operations",
            json={"path": {"departure": 20, "vertices": ROUTE}},
            headers=uss.as_("bob"),
        )
        assert r.status_code == 201, r.text
        op = r.json()["id"]
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["outcome"] == "unchanged" and body["version"] == 1
        assert body["operation"]["trajectory"]["vertices"] == ROUTE
        versions = c.get(f"/v1/operations/{op}/versions", headers=uss.as_("bob")).json()
        assert [v["version"] for v in versions["versions"]] == [1]
        assert versions["versions"][0]["outcome"] == "approved"
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_("bob")).json()["events"]
        assert [e["reason"] for e in events] == [None, "unchanged"]
        # another operator's operation is not there; an admin reads it but may not replan it
        assert c.post(f"/v1/operations/{op}/replan", headers=uss.as_("alice")).status_code == 404
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("admin"))
        assert r.status_code == 403, r.text
        # an ended operation has no plan to change
        assert c.delete(f"/v1/operations/{op}", headers=uss.as_("bob")).status_code == 200
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 409, r.text


def test_a_replan_around_a_zone_is_a_stored_version_and_survives_a_restart(uss: Uss):
    with uss.client() as c:
        r = c.post(
            "/v1/operations",
            json={"path": {"departure": 20, "vertices": ROUTE}},
            headers=uss.as_("bob"),
        )
        op = r.json()["id"]
        other = c.post(
            "/v1/operations",
            json={"waypoint_groups": [[node(0, 0)], [node(120, 120)]], "earliest_departure": 18},
            headers=uss.as_("alice"),
        )
        assert other.status_code == 201, other.text
        # a zone put in force without rerouting anything (as zones posted before were)
        _zone_without_reroute(c, FIRE)
        uss.clock.step = 12
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["outcome"] == "rerouted" and body["version"] == 2
        new = body["operation"]["trajectory"]
        tr = Trajectory(new["departure"]["step"], new["vertices"], new["ground"])
        assert _in_zone(tr, 15) == []
        assert new["vertices"][0] == ROUTE[0] and new["vertices"][-1] == ROUTE[-1]
        assert body["operation"]["trajectory_version"] == 2
        assert _same(_held(c)[op], tr)
        held = _held(c)
        assert separation_violations(UNIT, held) == 0
        versions = c.get(f"/v1/operations/{op}/versions", headers=uss.as_("bob")).json()
        assert [(v["version"], v["outcome"]) for v in versions["versions"]] == [
            (1, "approved"),
            (2, "rerouted"),
        ]
        assert versions["versions"][0]["trajectory"]["vertices"] == ROUTE
        assert versions["versions"][1]["cause"] == "operator"
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_("bob")).json()["events"]
        assert events[-1]["reason"] == "replanned" and events[-1]["trajectory_version"] == 2
        assert events[-1]["detail"]["outcome"] == "rerouted"
    # the airspace rebuilt on restart equals the stored versions
    rows = _rows(uss.url)
    with uss.client() as c:
        held = _held(c)
        assert set(held) == {r.id for r in rows.values() if r.state != "ended"}
        for r in rows.values():
            assert _same(held[r.id], Trajectory(r.t0, r.vertices, r.ground))
        assert rows[op].trajectory_version == 2


def test_a_rerouted_operation_counts_against_its_operators_quota_until_its_new_landing(
    db_url: str,
):
    uss = Uss(db_url, max_live_operations_per_operator=1)
    with uss.client() as c:
        r = c.post(
            "/v1/operations",
            json={"path": {"departure": 20, "vertices": ROUTE}},
            headers=uss.as_("bob"),
        )
        op, old_end = r.json()["id"], 20 + len(ROUTE) - 1
        _zone_without_reroute(c, FIRE)
        uss.clock.step = 12
        body = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob")).json()
        assert body["outcome"] == "rerouted"
        new_end = body["operation"]["trajectory"]["arrival"]["step"]
        assert new_end > old_end
        later = {"waypoint_groups": [[node(0, 0)], [node(0, 120)]], "earliest_departure": 600}
        uss.clock.step = old_end  # the first plan would have landed: the detour still flies
        r = c.post("/v1/operations", json=later, headers=uss.as_("bob"))
        assert r.status_code == 429, r.text
        uss.clock.step = new_end
        r = c.post("/v1/operations", json=later, headers=uss.as_("bob"))
        assert r.status_code == 201, r.text


def test_telemetry_is_stored_read_back_and_rate_limited(db_url: str):
    uss = Uss(db_url, telemetry_per_second=0.01)  # (5 at once, then hardly any refill)
    with uss.client() as c:
        r = c.post(
            "/v1/operations",
            json={"path": {"departure": 20, "vertices": ROUTE}},
            headers=uss.as_("bob"),
        )
        op = r.json()["id"]
        lon, lat = _lonlat(*UNIT.xyz[ROUTE[0], :2])  # where it waits to take off
        at = (EPOCH + dt.timedelta(seconds=10)).isoformat()
        one = {"positions": [{"time": at, "lon": lon, "lat": lat, "altitude_m": 0.0}]}
        r = c.post(f"/v1/operations/{op}/telemetry", json=one, headers=uss.as_("bob"))
        assert r.status_code == 202, r.text
        assert r.json() == {"stored": 1, "state": "accepted", "trajectory_version": 1}
        two = {
            "positions": [
                {"time": 9, "lon": lon, "lat": lat, "altitude_m": 0.0},
                {"time": 10, "lon": lon, "lat": lat, "altitude_m": 1.0},
            ]
        }
        r = c.post(f"/v1/operations/{op}/telemetry", json=two, headers=uss.as_("bob"))
        assert r.status_code == 202, r.text
        got = c.get(f"/v1/operations/{op}/telemetry", headers=uss.as_("bob")).json()
        assert got["count"] == 3
        assert [p["altitude_m"] for p in got["positions"]] == [0.0, 0.0, 1.0]
        assert got["positions"][1]["time"].startswith("2026-12-01T12:00:09")
        # others: not there; out of order, or in the future: 422
        r = c.post(f"/v1/operations/{op}/telemetry", json=one, headers=uss.as_("alice"))
        assert r.status_code == 404
        assert c.get(f"/v1/operations/{op}/telemetry", headers=uss.as_("alice")).status_code == 404
        backwards = {"positions": list(reversed(two["positions"]))}
        r = c.post(f"/v1/operations/{op}/telemetry", json=backwards, headers=uss.as_("bob"))
        assert r.status_code == 422, r.text
        future = {"positions": [{"time": 500, "lon": lon, "lat": lat, "altitude_m": 0.0}]}
        r = c.post(f"/v1/operations/{op}/telemetry", json=future, headers=uss.as_("bob"))
        assert r.status_code == 422, r.text
        # past the burst, 429 with Retry-After, and nothing stored
        statuses = [
            c.post(f"/v1/operations/{op}/telemetry", json=one, headers=uss.as_("bob")).status_code
            for _ in range(6)
        ]
        assert 429 in statuses
        r = c.post(f"/v1/operations/{op}/telemetry", json=one, headers=uss.as_("bob"))
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        assert "telemetry posts per second per operation" in r.json()["detail"]
        stored = c.get(f"/v1/operations/{op}/telemetry", headers=uss.as_("bob")).json()["count"]
        assert stored == 3 + statuses.count(202)


def _crossing_op(c: TestClient, uss: Uss) -> str:
    """Bob's path through the fire square, the zone then put in force under it."""
    r = c.post(
        "/v1/operations",
        json={"path": {"departure": 20, "vertices": ROUTE}},
        headers=uss.as_("bob"),
    )
    assert r.status_code == 201, r.text
    _zone_without_reroute(c, FIRE)
    uss.clock.step = 12
    return str(r.json()["id"])


def _failing_store(monkeypatch: pytest.MonkeyPatch, *, landed: bool) -> list[int]:
    """Make the next store of replans raise: after its commit landed, or instead of it."""
    from sqlalchemy.exc import OperationalError

    original = crud.store_replans
    calls: list[int] = []

    def store(session: Any, **kwargs: Any) -> None:
        original(session, **kwargs)
        calls.append(1)
        if len(calls) == 1:
            if landed:
                session.commit()
            msg = "connection lost during COMMIT"
            raise OperationalError(msg, None, Exception(msg))

    monkeypatch.setattr(crud, "store_replans", store)
    return calls


def test_a_replan_whose_commit_raises_but_landed_is_kept_and_applied(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
):
    with uss.client() as c:
        op = _crossing_op(c, uss)
        _failing_store(monkeypatch, landed=True)
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 200, r.text
        assert r.json()["outcome"] == "rerouted" and r.json()["version"] == 2
        row = _rows(uss.url)[op]
        assert row.trajectory_version == 2
        assert _same(_held(c)[op], Trajectory(row.t0, row.vertices, row.ground))


def test_a_replan_whose_commit_fails_changes_nothing_and_can_be_made_again(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
):
    with uss.client() as c:
        op = _crossing_op(c, uss)
        before = _held(c)[op]
        _failing_store(monkeypatch, landed=False)
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 503, r.text
        assert "could not be stored" in r.json()["detail"]
        assert _same(_held(c)[op], before)  # the airspace keeps the old plan
        row = _rows(uss.url)[op]
        assert row.trajectory_version == 1 and row.vertices == ROUTE
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_("bob")).json()["events"]
        assert [e["reason"] for e in events] == [None]
        versions = c.get(f"/v1/operations/{op}/versions", headers=uss.as_("bob")).json()
        assert versions["count"] == 1
        # the same replan goes through afterwards
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 200, r.text
        assert r.json()["outcome"] == "rerouted" and r.json()["version"] == 2
        assert _same(_held(c)[op], Trajectory(*_route_of(_rows(uss.url)[op])))


def _route_of(row: OperationRow) -> tuple[int, list[int], list[int]]:
    return row.t0, row.vertices, row.ground


def test_a_replan_storage_cannot_settle_stops_approvals_until_a_restart(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
):
    from sqlalchemy.exc import OperationalError

    import skylanes.service._inflight as inflight

    with uss.client() as c:
        op = _crossing_op(c, uss)
        _failing_store(monkeypatch, landed=True)

        def unreadable(*_args: Any, **_kwargs: Any) -> Any:
            msg = "server gone"
            raise OperationalError(msg, None, Exception(msg))

        monkeypatch.setattr(inflight, "select", unreadable)
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 503, r.text
        assert "cannot tell" in r.json()["detail"]
        # storage holds the new version, the airspace the old: nothing more is approved
        body = {"path": {"departure": 30, "vertices": ROUTE[:3]}}
        r = c.post("/v1/operations", json=body, headers=uss.as_("alice"))
        assert r.status_code == 503, r.text
        assert "restart" in r.json()["detail"]
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 503, r.text
    monkeypatch.undo()
    with uss.client() as c:  # a restart rebuilds the airspace from storage
        row = _rows(uss.url)[op]
        assert row.trajectory_version == 2
        assert _same(_held(c)[op], Trajectory(*_route_of(row)))
        r = c.post(
            "/v1/operations",
            json={"path": {"departure": 30, "vertices": ROUTE[:3]}},
            headers=uss.as_("alice"),
        )
        assert r.status_code in (201, 409), r.text


def test_a_database_of_schema_version_2_is_upgraded(db_url: str):
    from sqlalchemy import create_engine, inspect, text

    uss = Uss(db_url)
    with uss.client() as c:
        r = c.post(
            "/v1/operations",
            json={"path": {"departure": 20, "vertices": ROUTE}},
            headers=uss.as_("bob"),
        )
        op = r.json()["id"]
    engine = create_engine(db_url)
    with engine.begin() as conn:  # back to version 2: no versions, telemetry, or details
        conn.execute(text("DROP TABLE trajectory_versions"))
        conn.execute(text("DROP TABLE telemetry"))
        conn.execute(text("ALTER TABLE operation_events DROP COLUMN detail"))
        conn.execute(text("UPDATE skylanes_meta SET value = '2' WHERE key = 'schema'"))
    engine.dispose()
    with uss.client() as c:
        tables = inspect(c.app.state.uss.engine)  # type: ignore[attr-defined]
        assert "detail" in {col["name"] for col in tables.get_columns("operation_events")}
        _zone_without_reroute(c, FIRE)
        uss.clock.step = 12
        r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_("bob"))
        assert r.status_code == 200, r.text
        assert r.json()["outcome"] == "rerouted"
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_("bob")).json()["events"]
        assert [(e["reason"], e["detail"] is None) for e in events] == [
            (None, True),
            ("replanned", False),
        ]
        versions = c.get(f"/v1/operations/{op}/versions", headers=uss.as_("bob")).json()
        assert versions["count"] == 2
    engine = create_engine(db_url)
    with engine.connect() as conn:
        schema = conn.execute(text("SELECT value FROM skylanes_meta WHERE key = 'schema'"))
        assert schema.scalar() == "4"
    engine.dispose()


COLUMN = unit_path(UNIT, node(40, 0), node(40, 120))  # along x = 40, through (40, 40)


def _crossing_traffic(c: TestClient, uss: Uss) -> list[str]:
    """Three operations of two operators through the fire square, before it is posted."""
    ops = []
    for who, dep, route in (("bob", 20, ROUTE), ("alice", 40, COLUMN), ("bob", 60, ROUTE[::-1])):
        r = c.post(
            "/v1/operations",
            json={"path": {"departure": dep, "vertices": route}},
            headers=uss.as_(who),
        )
        assert r.status_code == 201, r.text
        ops.append(str(r.json()["id"]))
    return ops


def _unchanged(c: TestClient, uss: Uss, ops: list[str], before: dict[str, Trajectory]) -> None:
    """Nothing of the batch is anywhere: airspace, operations, versions, events, zones."""
    held = _held(c)
    assert all(_same(held[op], before[op]) for op in ops)
    rows = _rows(uss.url)
    assert all(rows[op].trajectory_version == 1 for op in ops)
    for op in ops:
        who = "alice" if rows[op].operator_id == rows[ops[1]].operator_id else "bob"
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_(who)).json()["events"]
        assert [e["reason"] for e in events] == [None]
    assert c.get("/v1/zones", headers=uss.as_("fire")).json()["zones"] == []
    # not in force: a path through it is approved (and given back)
    r = c.post(
        "/v1/operations",
        json={"path": {"departure": 200, "vertices": ROUTE}},
        headers=uss.as_("alice"),
    )
    assert r.status_code == 201, r.text
    assert (
        c.delete(f"/v1/operations/{r.json()['id']}", headers=uss.as_("alice")).status_code == 200
    )


def _all_rerouted(c: TestClient, uss: Uss, ops: list[str], answer: Any) -> None:
    assert answer.status_code == 201, answer.text
    outcomes = answer.json()["outcomes"]
    assert outcomes["affected"] == 3 and outcomes["rerouted"] == 3
    rows = _rows(uss.url)
    held = _held(c)
    for op in ops:
        assert rows[op].trajectory_version == 2
        tr = Trajectory(*_route_of(rows[op]))
        assert _same(held[op], tr) and _in_zone(tr, 15) == []
    assert separation_violations(UNIT, held) == 0


def test_an_exception_half_way_through_a_zone_batch_changes_nothing(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
):
    import skylanes.planners.reroute as batch
    from skylanes.errors import AirspaceFullError

    with uss.client() as c:
        ops = _crossing_traffic(c, uss)
        before = dict(_held(c))
        real = batch._replan
        calls: list[int] = []

        def second_fails(*args: Any, **kwargs: Any) -> Any:
            calls.append(1)
            if len(calls) == 2:
                msg = "no memory left to grow"
                raise AirspaceFullError(msg)
            return real(*args, **kwargs)

        monkeypatch.setattr(batch, "_replan", second_fails)
        r = c.post("/v1/zones", json=FIRE, headers=uss.as_("fire"))
        assert r.status_code == 503, r.text
        assert len(calls) == 2  # (the first operation was replanned, on the copy)
        monkeypatch.undo()
        _unchanged(c, uss, ops, before)
        # posted again, the whole batch goes through
        _all_rerouted(c, uss, ops, c.post("/v1/zones", json=FIRE, headers=uss.as_("fire")))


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


def test_a_zone_batch_whose_commit_raises_after_landing_is_kept_and_applied(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
):
    with uss.client() as c:
        ops = _crossing_traffic(c, uss)
        _lossy_sessions(c.app.state.uss, monkeypatch, land=True)  # type: ignore[attr-defined]
        r = c.post("/v1/zones", json=FIRE, headers=uss.as_("fire"))
        monkeypatch.undo()
        _all_rerouted(c, uss, ops, r)
    with uss.client() as c:  # and the restart agrees
        rows = _rows(uss.url)
        held = _held(c)
        assert all(_same(held[op], Trajectory(*_route_of(rows[op]))) for op in ops)


def test_a_zone_batch_whose_commit_fails_changes_nothing(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
):
    with uss.client() as c:
        ops = _crossing_traffic(c, uss)
        before = dict(_held(c))
        core = c.app.state.uss  # type: ignore[attr-defined]
        real = crud.store_replans

        def fails_before_commit(session: Any, **kwargs: Any) -> None:
            from sqlalchemy.exc import OperationalError

            real(session, **kwargs)
            statement, msg = "INSERT", "disk full"
            raise OperationalError(statement, {}, OSError(msg))

        monkeypatch.setattr(crud, "store_replans", fails_before_commit)
        r = c.post("/v1/zones", json=FIRE, headers=uss.as_("fire"))
        monkeypatch.undo()
        assert r.status_code == 503, r.text
        assert core.inflight.stuck is None
        _unchanged(c, uss, ops, before)
        _all_rerouted(c, uss, ops, c.post("/v1/zones", json=FIRE, headers=uss.as_("fire")))


def _lonlat(x: float, y: float) -> tuple[float, float]:
    from pyproj import Transformer

    lon, lat = Transformer.from_crs(LOCAL, "EPSG:4326", always_xy=True).transform(x, y)
    return float(lon), float(lat)


def _report(c: TestClient, uss: Uss, op: str, x: float, y: float) -> Any:
    lon, lat = _lonlat(x, y)
    at = uss.clock().isoformat()
    body = {"positions": [{"time": at, "lon": lon, "lat": lat, "altitude_m": 0.0}]}
    return c.post(f"/v1/operations/{op}/telemetry", json=body, headers=uss.as_("bob"))


def _flying(c: TestClient, uss: Uss) -> str:
    """Bob's path along y = 40, taken off at step 11; the clock at step 14."""
    r = c.post(
        "/v1/operations",
        json={"path": {"departure": 11, "vertices": ROUTE}},
        headers=uss.as_("bob"),
    )
    assert r.status_code == 201, r.text
    op = str(r.json()["id"])
    r = c.patch(f"/v1/operations/{op}", json={"state": "activated"}, headers=uss.as_("bob"))
    assert r.status_code == 200, r.text
    uss.clock.step = 14
    return op


def _uses(c: TestClient, after: int | None = None) -> list[tuple[int, int]]:
    """Every (step, resource) the airspace holds after step ``after`` (the airspace's now)."""
    air = c.app.state.uss.airspace  # type: ignore[attr-defined]
    first = air.now if after is None else after
    return sorted(
        (int(t), int(r))
        for _, times, res in air.held_arrays()
        for t, r in zip(times.tolist(), res.tolist(), strict=True)
        if t > first
    )


def _planned_xy(row_or_traj: Trajectory, step: float) -> tuple[float, float]:
    from skylanes.conformance import planned_positions

    x, y, _ = planned_positions(UNIT, row_or_traj, [step])[0]
    return float(x), float(y)


def test_a_drone_off_its_plan_is_nonconforming_and_replanned_from_where_it_is(db_url: str):
    uss = Uss(db_url, monitor_seconds=0)
    with uss.client() as c:
        op = _flying(c, uss)
        plan = Trajectory(11, ROUTE)
        x, y = _planned_xy(plan, 14.5)
        # within conformance_m (d / 4 = 2.5 m): nothing happens
        r = _report(c, uss, op, x + 1.0, y)
        assert r.status_code == 202, r.text
        assert r.json() == {"stored": 1, "state": "activated", "trajectory_version": 1}
        # 8 m off: nonconforming, then replanned from there (it rejoins the graph)
        uss.clock.step = 14.2
        x, y = _planned_xy(plan, 14.7)
        r = _report(c, uss, op, x, y + 8.0)
        assert r.status_code == 202, r.text
        assert r.json()["trajectory_version"] == 2
        assert r.json()["state"] == "activated"
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_("bob")).json()["events"]
        assert [e["reason"] for e in events][-2:] == ["nonconforming", "replanned"]
        assert events[-2]["to_state"] == "nonconforming"
        assert events[-2]["detail"]["reason"] == "deviation"
        assert events[-2]["detail"]["deviation_m"] > 2.5
        assert events[-1]["detail"]["cause"] == "telemetry"
        versions = c.get(f"/v1/operations/{op}/versions", headers=uss.as_("bob")).json()
        assert [v["cause"] for v in versions["versions"]] == [None, "telemetry"]
        held = dict(_held(c))
        assert separation_violations(UNIT, held) == 0
        before = _uses(c)
        assert {t for t, _ in before if t < 17} == {15, 16}  # (the steps kept before since)
    # the restart rebuilds what it held: the new version, and the steps kept before it
    with uss.client() as c:
        assert _uses(c) == before
        assert sorted(_held(c)) == sorted([op, f"{op}@0"])


def test_a_silent_drone_holds_after_comm_loss_s_and_is_replanned_once_heard(db_url: str):
    uss = Uss(db_url, monitor_seconds=0)
    with uss.client() as c:
        op = _flying(c, uss)
        core = c.app.state.uss  # type: ignore[attr-defined]
        # (the fake clock is half a step into its step) unheard for 3.5 s since the
        # take-off, 4.5 s a step ahead: within comm_loss_s
        assert core.inflight.tick() == {"silent": 0, "retried": 0}
        uss.clock.step = 14.6  # 5.1 s a step ahead: it hovers from step 16 = 11 + 5 s
        assert _rows(uss.url)[op].state == "activated"
        assert core.inflight.tick()["silent"] == 1
        row = _rows(uss.url)[op]
        assert (row.state, row.trajectory_version) == ("contingent", 2)
        tr = Trajectory(*_route_of(row))
        plan = Trajectory(11, ROUTE)
        k = 16 - 11  # it hovers where its plan is once comm_loss_s has passed
        assert tr.vertices[: k + 1].tolist() == plan.vertices[: k + 1].tolist()
        assert tr.vertices[k:].tolist() == [plan.vertices[k]] * (tr.t_end - 16 + 1)
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_("bob")).json()["events"]
        assert [(e["reason"], e["to_state"]) for e in events][-2:] == [
            ("nonconforming", "nonconforming"),
            ("contingent", "contingent"),
        ]
        assert events[-2]["detail"]["reason"] == "comm_loss"
        assert separation_violations(UNIT, _held(c)) == 0
        # heard again, where it hovers: replanned from there to its destination
        uss.clock.step = 19
        x, y = UNIT.xyz[plan.vertices[k], :2]
        r = _report(c, uss, op, float(x), float(y))
        assert r.status_code == 202, r.text
        assert (r.json()["state"], r.json()["trajectory_version"]) == ("activated", 3)
        row = _rows(uss.url)[op]
        assert row.vertices[-1] == ROUTE[-1]
        assert separation_violations(UNIT, _held(c)) == 0


def test_a_replan_from_the_drones_reported_position(db_url: str):
    uss = Uss(db_url, monitor_seconds=0)
    with uss.client() as c:
        op = _flying(c, uss)
        x, y = _planned_xy(Trajectory(11, ROUTE), 14.5)
        lon, lat = _lonlat(x, y + 12.0)
        body = {"position": {"lon": lon, "lat": lat, "altitude_m": 0.0}}
        r = c.post(f"/v1/operations/{op}/replan", json=body, headers=uss.as_("bob"))
        assert r.status_code == 200, r.text
        answer = r.json()
        assert answer["outcome"] == "rerouted" and answer["version"] == 2
        tr = answer["operation"]["trajectory"]
        assert tr["departure"]["step"] == answer["since"]["step"] == 17  # it rejoins there
        assert tr["vertices"][-1] == ROUTE[-1]
        versions = c.get(f"/v1/operations/{op}/versions", headers=uss.as_("bob")).json()
        assert [v["rejoined"] for v in versions["versions"]] == [False, True]
        assert separation_violations(UNIT, _held(c)) == 0
        # a position no vertex is within reach of (a kilometre away): 422, nothing changes
        lon, lat = _lonlat(x + 1000.0, y)
        body = {"position": {"lon": lon, "lat": lat, "altitude_m": 0.0}}
        r = c.post(f"/v1/operations/{op}/replan", json=body, headers=uss.as_("bob"))
        assert r.status_code == 422, r.text
        assert _rows(uss.url)[op].trajectory_version == 2


def test_each_operator_hears_its_own_outcomes_of_a_zone(uss: Uss):
    import re

    with uss.client() as c:
        ops = _crossing_traffic(c, uss)  # bob, alice, bob
        r = c.post("/v1/zones", json=FIRE, headers=uss.as_("fire"))
        assert r.status_code == 201, r.text
        heard = {}
        for who in ("alice", "bob", "fire"):
            stream = c.get("/v1/events", params={"wait": 0}, headers=uss.as_(who))
            assert stream.status_code == 200
            kinds = re.findall(r"^event: (\w+)$", stream.text, re.M)
            data = [
                json.loads(line[len("data: ") :])
                for line in stream.text.splitlines()
                if line.startswith("data: ")
            ]
            heard[who] = [(k, d["operation"]) for k, d in zip(kinds, data, strict=True)]
        in_flight = ("affected_by_zone", "replanned")
        assert [x for x in heard["alice"] if x[0] in in_flight] == [
            ("affected_by_zone", ops[1]),
            ("replanned", ops[1]),
        ]
        assert sorted(x for x in heard["bob"] if x[0] in in_flight) == sorted(
            [(k, op) for op in (ops[0], ops[2]) for k in in_flight]
        )
        assert heard["fire"] == []  # (an authority has no operations of its own)


def test_a_drone_nowhere_near_the_graph_stays_nonconforming_until_near_it_again(db_url: str):
    uss = Uss(db_url, monitor_seconds=0)
    with uss.client() as c:
        op = _flying(c, uss)
        plan = Trajectory(11, ROUTE)
        x, y = _planned_xy(plan, 14.5)
        r = _report(c, uss, op, x + 1000.0, y)  # no vertex within reach: no replan
        assert r.status_code == 202, r.text
        assert (r.json()["state"], r.json()["trajectory_version"]) == ("nonconforming", 1)
        assert _rows(uss.url)[op].vertices == ROUTE
        uss.clock.step = 14.3
        x, y = _planned_xy(plan, 14.8)
        r = _report(c, uss, op, x, y)  # near its plan again: replanned from there
        assert r.status_code == 202, r.text
        assert (r.json()["state"], r.json()["trajectory_version"]) == ("activated", 2)
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_("bob")).json()["events"]
        assert [(e["reason"], e["to_state"]) for e in events][-2:] == [
            ("nonconforming", "nonconforming"),
            ("replanned", "activated"),
        ]
        assert separation_violations(UNIT, _held(c)) == 0


def test_a_drone_ahead_of_its_plan_at_its_vertex_to_come_is_conforming_again(db_url: str):
    uss = Uss(db_url, monitor_seconds=0)
    with uss.client() as c:
        op = _flying(c, uss)  # now step 14: a replan keeps its plan up to step 17
        ahead = ROUTE[17 - 11]  # where its plan is at step 17
        x, y = UNIT.xyz[ahead, :2]
        r = _report(c, uss, op, float(x), float(y))  # 30 m ahead: nonconforming
        assert r.status_code == 202, r.text
        # it rejoins its own plan there: nothing changes, and it conforms again
        assert (r.json()["state"], r.json()["trajectory_version"]) == ("activated", 1)
        events = c.get(f"/v1/operations/{op}/events", headers=uss.as_("bob")).json()["events"]
        assert [(e["reason"], e["to_state"]) for e in events][-2:] == [
            ("nonconforming", "nonconforming"),
            ("unchanged", "activated"),
        ]


def test_a_zone_over_an_approval_still_being_stored_waits_then_is_refused(uss: Uss):
    pending = "00000000-0000-4000-8000-000000000001"
    with uss.client() as c:
        core = c.app.state.uss  # type: ignore[attr-defined]
        with core._alone():  # allocated, its row not written yet (as during its commit)
            core.airspace.allocate(pending, Trajectory(20, ROUTE))
        r = c.post("/v1/zones", json=FIRE, headers=uss.as_("fire"))
        assert r.status_code == 503, r.text
        assert "still being stored" in r.json()["detail"] and "retry-after" in r.headers
        assert c.get("/v1/zones", headers=uss.as_("fire")).json()["zones"] == []
        assert _same(_held(c)[pending], Trajectory(20, ROUTE))
        with core._alone():  # (its commit failed: released)
            core.airspace.release(pending)
        r = c.post("/v1/zones", json=FIRE, headers=uss.as_("fire"))
        assert r.status_code == 201, r.text


def test_a_closed_destination_diverts_a_flight_and_cancels_one_not_departed(db_url: str):
    uss = Uss(db_url, monitor_seconds=0)
    closed = square("pad", 100, 20, 140, 60, start=17, reason="closed").to_geojson()  # (for good)
    with uss.client() as c:
        flying = _flying(c, uss)  # took off at step 11, now step 14
        r = c.post(
            "/v1/operations",
            json={"path": {"departure": 40, "vertices": ROUTE}},
            headers=uss.as_("alice"),
        )
        later = r.json()["id"]
        r = c.post("/v1/zones", json=closed, headers=uss.as_("fire"))
        assert r.status_code == 201, r.text
        outcomes = r.json()["outcomes"]
        assert (outcomes["diverted"], outcomes["cancelled"]) == (1, 1), outcomes
        rows = _rows(uss.url)
        assert rows[flying].vertices[-1] == ROUTE[0]  # back where it came from
        versions = c.get(f"/v1/operations/{flying}/versions", headers=uss.as_("bob")).json()
        assert versions["versions"][-1]["landing"] == ROUTE[0]
        assert (rows[later].state, rows[later].end_reason) == ("ended", "cancelled")
        assert later not in _held(c)  # it held nothing
        events = c.get(f"/v1/operations/{later}/events", headers=uss.as_("alice")).json()
        assert [(e["reason"], e["to_state"]) for e in events["events"]][-1] == (
            "cancelled",
            "ended",
        )
        uss.clock.step = rows[flying].t_end + 1
        done = c.get(f"/v1/operations/{flying}", headers=uss.as_("bob")).json()
        assert (done["state"], done["end_reason"]) == ("ended", "diverted")
        assert separation_violations(UNIT, _held(c)) == 0
