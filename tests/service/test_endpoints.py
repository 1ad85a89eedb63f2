"""Deliveries, occupancy, graph, health, metrics, and the limits on bad input."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

from skylanes.graph import build_unit_graph, load_map

from .helpers import unit_path

if TYPE_CHECKING:
    from .conftest import Harness


def test_delivery_reports_the_case_used(uss: Harness):
    body = {
        "client": 15,
        "start_warehouses": [0],
        "final_warehouses": [0, 3],
        "earliest_departure": 12,
        "max_time_client": 300,
        "max_time_wf": 600,
        "battery": 1000,
    }
    r = uss.post("alice", "/v1/deliveries", body)
    assert r.status_code == 201, r.text
    op = r.json()
    assert op["kind"] == "delivery"
    assert op["delivery_case"] == 1  # the battery allows the direct round trip
    assert [v["vertex"] for v in op["visits"]][1] == 15
    # a battery too small and no chargers: rejected with a reason
    r = uss.post("alice", "/v1/deliveries", {**body, "battery": 5})
    assert r.status_code == 409
    assert r.json()["kind"] == "delivery"
    # start warehouses must be final warehouses too
    r = uss.post("alice", "/v1/deliveries", {**body, "final_warehouses": [3]})
    assert r.status_code == 422


def test_occupancy_shows_what_an_operation_holds(uss: Harness):
    route = unit_path(uss.unit, 0, 1)
    uss.post("alice", "/v1/operations", {"path": {"departure": 20, "vertices": route}})
    r = uss.get("admin", "/v1/airspace/occupancy", **{"from": 19, "to": 25, "view": "resources"})
    assert r.status_code == 200
    occ = r.json()
    assert occ["now"]["step"] == 10
    steps = {s["step"]: s["resources"] for s in occ["steps"]}
    assert steps[19] == []
    for i in range(len(route) - 1):
        assert steps[20 + i] == [uss.unit.find_edge(route[i], route[i + 1])]
    assert uss.get("bob", "/v1/airspace/occupancy", **{"from": 0, "to": 10**6}).status_code == 422
    assert uss.get("bob", "/v1/airspace/occupancy", **{"from": 30, "to": 20}).status_code == 422
    # far beyond the planning window there is nothing (found by schemathesis: was a 500)
    far = uss.get("bob", "/v1/airspace/occupancy", **{"from": 2**39, "to": 2**39 + 5})
    assert far.status_code == 200
    assert far.json()["intervals"] == []
    assert uss.get("bob", "/v1/operations", **{"from": 2**62}).status_code == 422
    # flights may run past the planning window by a path's length: still shown
    lead = uss.settings.max_lead_steps
    window = {"from": lead, "to": lead + 5, "view": "resources"}
    assert uss.get("admin", "/v1/airspace/occupancy", **window).json()["steps"]


def test_graph_is_geojson_in_wgs84(tmp_path):
    from fastapi.testclient import TestClient

    from skylanes.service import ServiceSettings, create_app
    from tests.conftest import small_osm_xml

    osm = tmp_path / "small.osm"
    osm.write_text(small_osm_xml())
    settings = ServiceSettings(map=str(osm), db_url=f"sqlite:///{tmp_path / 'g.db'}")
    with TestClient(create_app(settings)) as client:
        g = client.get("/v1/graph")
    assert g.status_code == 200
    assert g.headers["content-type"].startswith("application/geo+json")
    features = json.loads(g.content)["features"]
    assert len(features) > 0
    lon, lat = features[0]["geometry"]["coordinates"][0][:2]
    assert 24.9 < lon < 25.0
    assert 60.1 < lat < 60.2


def test_graph_health_and_metrics(uss: Harness):
    g = uss.client.get("/v1/graph")
    assert g.status_code == 409  # a synthetic grid has no CRS
    assert "CRS" in g.json()["detail"]
    h = uss.get("bob", "/healthz").json()
    assert (h["status"], h["now"]["step"], h["hover"]) == ("ok", 10, "reserved")
    route = unit_path(uss.unit, 0, 1)
    uss.post("alice", "/v1/operations", {"path": {"departure": 20, "vertices": route}})
    uss.post("bob", "/v1/operations", {"path": {"departure": 20, "vertices": route[::-1]}})
    text = uss.get("admin", "/metrics").text
    assert 'skylanes_approvals_total{kind="path"} 1.0' in text
    assert 'skylanes_rejections_total{kind="path",reason="conflict"} 1.0' in text
    assert 'skylanes_planning_seconds_count{kind="path"} 2.0' in text
    assert 'route="/v1/operations",status="201"' in text


def test_bad_input_gets_4xx_with_a_reason(uss: Harness):
    post = lambda body: uss.post("alice", "/v1/operations", body)  # noqa: E731
    assert post({"waypoint_groups": [[0]] * 40}).status_code == 422  # too many groups
    assert post({"waypoint_groups": [[0]]}).status_code == 422  # one group
    assert post({"waypoint_groups": [[0], []]}).status_code == 422  # an empty group
    assert post({"waypoint_groups": [[0], [10**6]]}).status_code == 422  # unknown vertex
    assert post({"path": {"departure": 20, "vertices": [0, 15]}}).status_code == 422  # no edge
    assert post({"path": {"departure": 10**9, "vertices": [0]}}).status_code == 422  # too far
    assert post({"path": {"departure": 20}, "waypoint_groups": [[0], [1]]}).status_code == 422
    r = post({"waypoint_groups": [[0], [1]], "constraints": [{"type": "warp"}]})
    assert r.status_code == 422
    r = uss.client.post(
        "/v1/operations",
        content=b"{not json",
        headers={**uss.as_("alice"), "content-type": "application/json"},
    )
    assert r.status_code == 422
    big = {"path": {"departure": 20, "vertices": [0] * 600_000}}
    r = uss.post("alice", "/v1/operations", big)
    assert r.status_code == 413
    assert "bytes" in r.json()["detail"]
    # the same without a Content-Length: a chunked body is cut off at the limit
    chunk = b"[" + b"0," * 100_000

    def chunks():
        yield b'{"path": {"departure": 20, "vertices": '
        for _ in range(10):
            yield chunk

    r = uss.client.post(
        "/v1/operations",
        content=chunks(),
        headers={**uss.as_("alice"), "content-type": "application/json"},
    )
    assert r.status_code == 413
    # numbers are steps, never Unix timestamps, and a path must fly
    assert post({"path": {"departure": 1.5, "vertices": [0, 16]}}).status_code == 422
    assert post({"path": {"departure": 20, "vertices": [0]}}).status_code == 422
    r = post({"path": {"departure": 20, "vertices": [0, 0], "ground": [True]}})
    assert r.status_code == 422
    assert "holds no airspace" in r.json()["detail"]
    assert uss.get("alice", "/v1/operations", **{"from": 2**41}).status_code == 422
    assert uss.get("alice", "/v1/operations/not-a-uuid").status_code == 422
    h = uss.as_("admin")
    assert (
        uss.client.patch(
            "/v1/operators/99999999999999999999", json={"disabled": True}, headers=h
        ).status_code
        == 422
    )


def test_a_database_made_for_other_settings_is_refused(uss: Harness):
    import pytest

    from skylanes.service import ServiceSettings, create_app
    from skylanes.service.core import ServiceStateError

    uss.client.__exit__(None, None, None)  # one server per database: stop this one first
    other = build_unit_graph(load_map("grid:2x2:40"), d=10.0)
    with pytest.raises(ServiceStateError, match="graph"):
        create_app(ServiceSettings(db_url=uss.db_url), unit=other, clock=uss.clock)
    with pytest.raises(ServiceStateError, match="hover"):
        create_app(
            ServiceSettings(db_url=uss.db_url, hover="free"), unit=uss.unit, clock=uss.clock
        )


def test_a_restart_rebuilds_exactly_the_stored_airspace_and_refuses_a_conflicting_one(
    uss: Harness,
):
    """The rebuild at once gives the airspace of allocating in order; a conflict is named."""
    import pytest

    from skylanes.airspace import CompiledAirspace
    from skylanes.service import ServiceSettings, create_app, crud
    from skylanes.service.core import ServiceStateError
    from skylanes.service.db import make_engine, make_sessionmaker
    from skylanes.trajectory import Trajectory

    routes = [[0, 1, 2, 3], [15, 14, 13, 12], [0, 4, 8, 12], [3, 7, 11, 15], [5, 6, 10]]
    for i, (a, *_, b) in enumerate(routes):
        r = uss.post("alice", "/v1/operations", {"waypoint_groups": [[a], [b]]})
        assert r.status_code in (201, 409), r.text
        if i == 2:  # one of them hovering and standing on the ground too
            line = unit_path(uss.unit, 5, 6)
            verts = [line[0], line[0], *line]
            ground = [True, False] + [False] * (len(line) - 1)
            path = {"departure": 30, "vertices": verts, "ground": ground}
            assert uss.post("bob", "/v1/operations", {"path": path}).status_code == 201
    uss.client.__exit__(None, None, None)
    engine = make_engine(uss.db_url)
    sessions = make_sessionmaker(engine)
    with sessions() as s:
        rows = list(crud.live_operations(s, now=0))
    assert len(rows) >= 4
    in_turn = CompiledAirspace(uss.unit, hover=uss.settings.hover, now=11)
    for row in rows:
        in_turn.allocate(row.id, Trajectory(row.t0, row.vertices, row.ground))
    settings = ServiceSettings(map="grid:4x4:40", db_url=uss.db_url)
    app = create_app(settings, unit=uss.unit, clock=uss.clock)
    rebuilt = app.state.uss.airspace
    assert rebuilt.operations == in_turn.operations  # in approval order
    for t in range(11, max(r.t_end for r in rows) + 2):
        for res in range(uss.unit.n_resources):
            assert rebuilt.block_count(res, t) == in_turn.block_count(res, t), (res, t)
    app.state.uss.writer.release()
    app.state.uss.engine.dispose()
    # storage that holds two operations in conflict: the server refuses it, naming one
    first = rows[0]
    with sessions() as s:
        crud.insert_operation(
            s,
            operation_id="00000000-0000-4000-8000-000000000001",
            operator_id=first.operator_id,
            kind="path",
            route=crud.Route(first.t0, list(first.vertices), list(first.ground)),
            request={},
        )
    engine.dispose()
    with pytest.raises(ServiceStateError, match="00000000-0000-4000-8000-000000000001"):
        create_app(settings, unit=uss.unit, clock=uss.clock)


def test_a_second_server_on_the_same_database_is_refused(uss: Harness):
    import pytest
    from fastapi.testclient import TestClient

    from skylanes.service import ServiceSettings, create_app
    from skylanes.service._writer import DatabaseInUseError

    settings = ServiceSettings(map="grid:4x4:40", db_url=uss.db_url)
    if uss.db_url.startswith("postgresql"):  # several servers share a PostgreSQL database
        with TestClient(create_app(settings, unit=uss.unit, clock=uss.clock)) as client:
            assert client.get("/healthz").status_code == 200
        return
    with pytest.raises(DatabaseInUseError, match="another skylanes server"):
        create_app(settings, unit=uss.unit, clock=uss.clock)
    # once the first one stops, the database is free again
    uss.client.__exit__(None, None, None)
    with TestClient(create_app(settings, unit=uss.unit, clock=uss.clock)) as client:
        assert client.get("/healthz").status_code == 200


def test_the_uss_caps_the_horizon(db_url: str, grid_unit):
    from .conftest import FakeClock, add_operators, start_uss

    keys = add_operators(db_url, {"alice": "operator"})
    with start_uss(db_url, grid_unit, FakeClock(), max_horizon_steps=100) as client:
        h = {"Authorization": f"Bearer {keys['alice']}"}
        body = {"waypoint_groups": [[0], [15]], "horizon_steps": 101}
        r = client.post("/v1/operations", json=body, headers=h)
        assert r.status_code == 422
        assert "limit of 100" in r.json()["detail"]
        body["horizon_steps"] = 100
        assert client.post("/v1/operations", json=body, headers=h).status_code == 201


def test_the_start_up_warm_up_is_no_planning_time(db_url, grid_unit, monkeypatch):
    from fastapi.testclient import TestClient

    import skylanes.service._startup
    from skylanes.service import create_app
    from skylanes.service.settings import ServiceSettings

    real, made = skylanes.service._startup.fast_plan, []

    def plan(*args: Any, **kwargs: Any) -> Any:
        made.append(kwargs)
        return real(*args, **kwargs)

    monkeypatch.setattr(skylanes.service._startup, "fast_plan", plan)
    settings = ServiceSettings(map="grid:4x4:40", db_url=db_url, semantics="skylanes")
    with TestClient(create_app(settings, unit=grid_unit)) as client:
        # the kernels were called at start-up, with the settings the service plans with,
        # and nothing of it was counted as planning
        assert made and all(k["semantics"] == "skylanes" for k in made)
        metrics = client.app.state.uss.metrics.render().decode()  # type: ignore[attr-defined]
        assert "skylanes_planning_seconds_count" not in metrics
