"""The operations API: approve, reject with the first conflict, plan groups, life cycle."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import pytest

from skylanes.service.db import make_engine, make_sessionmaker
from skylanes.service.security import parse_key

from .helpers import separation_violations, trajectories_of, unit_path

if TYPE_CHECKING:
    from .conftest import Harness


def _path_body(departure: int | str, vertices: list[int]) -> dict:
    return {"path": {"departure": departure, "vertices": vertices}}


def test_path_is_approved_then_a_crossing_path_is_rejected_with_its_conflict(uss: Harness):
    route = unit_path(uss.unit, 0, 3)
    r = uss.post("alice", "/v1/operations", _path_body(20, route))
    assert r.status_code == 201, r.text
    op = r.json()
    assert op["state"] == "accepted"
    assert op["kind"] == "path"
    assert op["operator"] == "alice"
    assert op["trajectory"]["departure"] == {"step": 20, "time": "2026-12-01T12:00:20Z"}
    assert op["trajectory"]["arrival"]["step"] == 20 + len(route) - 1
    assert op["trajectory"]["vertices"] == route

    # bob flies the same street head-on: rejected, the conflict names step and resource
    back = route[::-1]
    r = uss.post("bob", "/v1/operations", _path_body(20, back))
    assert r.status_code == 409, r.text
    rej = r.json()
    assert rej["reason"] == "conflict"
    c = rej["conflict"]
    assert 20 <= c["step"] <= op["trajectory"]["arrival"]["step"]
    assert c["held_by_same_operator"] is False
    assert c["holder_operation"] is None  # another operator's id is not disclosed
    assert op["id"] not in r.text
    assert 0 <= c["resource"] < uss.unit.n_edges + uss.unit.n_vertices

    # alice herself conflicting with her own flight learns which one
    r = uss.post("alice", "/v1/operations", _path_body(20, back))
    assert r.status_code == 409
    assert r.json()["conflict"]["held_by_same_operator"] is True
    assert r.json()["conflict"]["holder_operation"] == op["id"]


def test_iso_times_round_departures_up(uss: Harness):
    route = unit_path(uss.unit, 0, 1)
    r = uss.post("alice", "/v1/operations", _path_body("2026-12-01T12:00:30.2Z", route))
    assert r.status_code == 201, r.text
    assert r.json()["trajectory"]["departure"]["step"] == 31


def test_waypoint_groups_are_planned_in_order_and_avoid_traffic(uss: Harness):
    # background traffic on the bottom street
    for t in range(11, 30, 2):
        uss.post("bob", "/v1/operations", _path_body(t, unit_path(uss.unit, 3, 0)))
    body = {
        "waypoint_groups": [[0, 4], [5, 6], [15]],
        "earliest_departure": 12,
        "constraints": [{"type": "max_flight", "start": 0, "end": 2, "steps": 200}],
    }
    r = uss.post("alice", "/v1/operations", body)
    assert r.status_code == 201, r.text
    op = r.json()
    assert op["kind"] == "groups"
    visits = op["visits"]
    assert [v["group"] for v in visits] == [0, 1, 2]
    assert visits[0]["vertex"] in (0, 4)
    assert visits[1]["vertex"] in (5, 6)
    assert visits[2]["vertex"] == 15
    assert op["trajectory"]["departure"]["step"] >= 12
    verts = op["trajectory"]["vertices"]
    t0 = op["trajectory"]["departure"]["step"]
    for v in visits:
        assert verts[v["arrival"]["step"] - t0] == v["vertex"]
    everyone = uss.get("bob", "/v1/operations", trajectory="full").json()["operations"] + [op]
    assert separation_violations(uss.unit, trajectories_of(everyone)) == 0


def test_unreachable_groups_are_rejected_with_a_reason(uss: Harness):
    body = {
        "waypoint_groups": [[0], [15]],
        "earliest_departure": 12,
        "constraints": [{"type": "max_flight", "start": 0, "end": 1, "steps": 3}],
    }
    r = uss.post("alice", "/v1/operations", body)
    assert r.status_code == 409
    assert r.json()["reason"] in ("constraint", "no_path", "horizon")
    assert r.json()["conflict"] is None


def test_life_cycle_and_cancel_releases_resources(uss: Harness):
    route = unit_path(uss.unit, 0, 3)
    op = uss.post("alice", "/v1/operations", _path_body(20, route)).json()
    oid = op["id"]
    h = uss.as_("alice")
    r = uss.client.patch(f"/v1/operations/{oid}", json={"state": "activated"}, headers=h)
    assert r.status_code == 200
    assert r.json()["state"] == "activated"
    # the reverse is not a life-cycle step
    r = uss.client.patch(f"/v1/operations/{oid}", json={"state": "accepted"}, headers=h)
    assert r.status_code == 422  # not a state one can ask for
    r = uss.client.patch(f"/v1/operations/{oid}", json={"state": "activated"}, headers=h)
    assert r.status_code == 409  # activated already
    assert r.json()["reason"] == "invalid_transition"
    assert uss.post("bob", "/v1/operations", _path_body(20, route[::-1])).status_code == 409
    r = uss.client.delete(f"/v1/operations/{oid}", headers=h)
    assert r.status_code == 200
    assert (r.json()["state"], r.json()["end_reason"]) == ("ended", "cancelled")
    # now the space is free, and an ended operation cannot be cancelled again
    assert uss.post("bob", "/v1/operations", _path_body(20, route[::-1])).status_code == 201
    r = uss.client.delete(f"/v1/operations/{oid}", headers=h)
    assert r.status_code == 409
    assert r.json()["reason"] == "invalid_transition"


def test_listing_filters_by_state_and_time(uss: Harness):
    a = uss.post("alice", "/v1/operations", _path_body(20, unit_path(uss.unit, 0, 1))).json()
    b = uss.post("alice", "/v1/operations", _path_body(200, unit_path(uss.unit, 0, 1))).json()
    uss.post("bob", "/v1/operations", _path_body(20, unit_path(uss.unit, 12, 13)))
    uss.client.delete(f"/v1/operations/{a['id']}", headers=uss.as_("alice"))
    ids = lambda r: [o["id"] for o in r.json()["operations"]]  # noqa: E731
    assert ids(uss.get("alice", "/v1/operations")) == [a["id"], b["id"]]
    assert ids(uss.get("alice", "/v1/operations", state="ended")) == [a["id"]]
    assert ids(uss.get("alice", "/v1/operations", **{"from": 100})) == [b["id"]]
    assert ids(uss.get("alice", "/v1/operations", to="2026-12-01T12:01:00Z")) == [a["id"]]
    assert ids(uss.get("alice", "/v1/operations", limit=1, offset=1)) == [b["id"]]


def test_past_steps_are_refused_and_the_clock_moves(uss: Harness):
    route = unit_path(uss.unit, 0, 1)
    r = uss.post("alice", "/v1/operations", _path_body(5, route))
    assert r.status_code == 422
    assert "not in the future" in r.json()["detail"]
    # the present step (10) has begun: it is not free to plan any more
    assert uss.post("alice", "/v1/operations", _path_body(10, route)).status_code == 422
    assert uss.post("alice", "/v1/operations", _path_body(11, route)).status_code == 201
    uss.clock.step = 100
    r = uss.post("alice", "/v1/operations", {"waypoint_groups": [[0], [1]]})
    assert r.status_code == 201, r.text
    assert r.json()["trajectory"]["departure"]["step"] >= 101  # default: the next step


def test_only_the_hash_of_a_key_is_stored(uss: Harness):
    engine = make_engine(uss.db_url)
    try:
        with make_sessionmaker(engine)() as s:
            from skylanes.service.db import OperatorRow

            rows = s.query(OperatorRow).all()
    finally:
        engine.dispose()
    secrets = {parse_key(k)[1] for k in uss.keys.values()}  # type: ignore[index]
    stored = {getattr(r, c.name) for r in rows for c in OperatorRow.__table__.columns}
    assert not secrets & {str(v) for v in stored}
    assert all(len(r.key_hash) == 64 for r in rows)


def test_ending_a_flight_in_the_air_keeps_the_present_step(uss: Harness):
    route = unit_path(uss.unit, 0, 3)  # 12 steps from step 20
    op = uss.post("alice", "/v1/operations", _path_body(20, route)).json()
    h = uss.as_("alice")
    uss.client.patch(f"/v1/operations/{op['id']}", json={"state": "activated"}, headers=h)
    uss.clock.step = 25  # airborne, flying step 25
    r = uss.client.patch(f"/v1/operations/{op['id']}", json={"state": "ended"}, headers=h)
    assert (r.status_code, r.json()["end_reason"]) == (200, "ended_early")
    assert r.json()["end"]["step"] == 25
    assert r.json()["held_until"]["step"] == 26  # it held steps 20 .. 25
    window = {"from": 25, "to": 27, "view": "resources"}
    occ = uss.get("admin", "/v1/airspace/occupancy", **window).json()
    steps = {s["step"]: s["resources"] for s in occ["steps"]}
    assert steps[25] == [uss.unit.find_edge(route[5], route[6])]  # still flying it
    assert steps[26] == []
    assert steps[27] == []


def test_a_landed_operation_cannot_be_activated(uss: Harness):
    op = uss.post("alice", "/v1/operations", _path_body(20, unit_path(uss.unit, 0, 1))).json()
    uss.clock.step = 100
    h = uss.as_("alice")
    r = uss.client.patch(f"/v1/operations/{op['id']}", json={"state": "activated"}, headers=h)
    assert r.status_code == 409
    assert "ended" in r.json()["detail"]  # it landed: completed by itself
    r = uss.client.patch(f"/v1/operations/{op['id']}", json={"state": "ended"}, headers=h)
    assert r.status_code == 409


def test_created_at_is_utc_on_every_read(uss: Harness):
    op = uss.post("alice", "/v1/operations", _path_body(20, unit_path(uss.unit, 0, 1))).json()
    again = uss.get("alice", f"/v1/operations/{op['id']}").json()
    for stamp in (op["created_at"], again["created_at"]):
        assert stamp.endswith(("Z", "+00:00")), stamp


def test_a_commit_that_raises_is_looked_up_before_anything_is_released(uss: Harness, monkeypatch):
    from fastapi.testclient import TestClient

    from skylanes.service import crud

    real_insert = crud.insert_operations
    client = TestClient(uss.client.app, raise_server_exceptions=False)
    route = unit_path(uss.unit, 0, 3)

    def stored_then_lost(*args, **kwargs):  # the COMMIT went through, its answer did not
        real_insert(*args, **kwargs)
        msg = "connection lost during COMMIT"
        raise ConnectionError(msg)

    monkeypatch.setattr(crud, "insert_operations", stored_then_lost)
    r = client.post("/v1/operations", json=_path_body(20, route), headers=uss.as_("alice"))
    assert r.status_code == 201  # stored: kept and answered
    kept = r.json()["id"]
    assert uss.get("alice", f"/v1/operations/{kept}").status_code == 200

    def not_stored(*_args, **_kwargs):
        msg = "disk full"
        raise OSError(msg)

    monkeypatch.setattr(crud, "insert_operations", not_stored)
    r = client.post("/v1/operations", json=_path_body(40, route), headers=uss.as_("alice"))
    assert r.status_code == 500  # nothing acknowledged ...
    monkeypatch.setattr(crud, "insert_operations", real_insert)
    # ... and nothing held: the same space-time is free again, the first one still taken
    assert uss.post("bob", "/v1/operations", _path_body(40, route[::-1])).status_code == 201
    assert uss.post("bob", "/v1/operations", _path_body(20, route[::-1])).status_code == 409


def test_a_draft_that_meets_an_allocation_made_meanwhile_is_planned_again(
    uss: Harness, monkeypatch
):
    from skylanes.service import core

    real_plan = core.fast_plan
    state = uss.client.app.state.uss
    stolen = {}

    def draft_then_someone_else_commits(airspace, request, **kwargs):
        answer = real_plan(airspace, request, **kwargs)
        if not kwargs.get("allocate", True) and not stolen:
            # another request wins exactly this trajectory between the draft and its commit
            airspace.allocate("intruder", answer.trajectory)
            stolen["trajectory"] = answer.trajectory
        return answer

    monkeypatch.setattr(core, "fast_plan", draft_then_someone_else_commits)
    body = {"waypoint_groups": [[0], [15]], "earliest_departure": 12}
    r = uss.post("alice", "/v1/operations", body)
    assert r.status_code == 201, r.text
    op = r.json()
    assert stolen, "the draft ran"
    assert state.metrics.replans._value.get() == 1
    # planned again around the intruder: a different trajectory, and the two fit together
    mine = op["trajectory"]["vertices"]
    assert (op["trajectory"]["departure"]["step"], mine) != (
        stolen["trajectory"].t0,
        stolen["trajectory"].vertices.tolist(),
    )
    assert set(state.airspace.operations) == {"intruder", op["id"]}
    assert "skylanes_replans_total 1.0" in uss.get("admin", "/metrics").text


def test_an_approval_does_not_wait_for_a_search_in_progress(uss: Harness):
    """Decided under a long search: kept in the overlay, applied when the search ends."""
    import threading

    from skylanes.airspace import CompiledAirspace

    state = uss.client.app.state.uss
    body = {"waypoint_groups": [[0], [15]], "earliest_departure": 12}
    answers: list[Any] = []
    with state.lock.shared():  # a search in progress: nobody may change the airspace
        first = uss.post("alice", "/v1/operations", body)
        assert first.status_code == 201, first.text  # decided without waiting for it
        a = first.json()["id"]
        assert state._overlay.operations == [a]
        assert a not in state.airspace.operations
        assert uss.get("bob", "/healthz").json()["operations_in_airspace"] == 1
        # the same request drafts the same trajectory on the airspace, which does not show
        # the first one yet; deciding finds the overlay's, so it must be drafted again once
        # the overlay is applied, and that waits for the search
        second = threading.Thread(
            target=lambda: answers.append(uss.post("bob", "/v1/operations", body))
        )
        second.start()
        second.join(0.3)
        assert second.is_alive()
        # it waits for the first to be applied, not for the lock alone, so new searches
        # can still start meanwhile
        assert state.lock._writers_waiting == 0
        with state.lock.shared():
            pass
    second.join(10)
    assert answers, "the second request was answered"
    r = answers[0]
    assert r.status_code == 201, r.text
    b = r.json()["id"]
    assert state.metrics.replans._value.get() == 1
    assert state._overlay.operations == []
    assert set(state.airspace.operations) == {a, b}
    trajectories = state.airspace.trajectories()
    fresh = CompiledAirspace(uss.unit, hover=uss.settings.hover)
    for op in (a, b):
        fresh.allocate(op, trajectories[op])  # raises if the two shared a resource
    assert (trajectories[a].t0, trajectories[a].vertices.tolist()) != (
        trajectories[b].t0,
        trajectories[b].vertices.tolist(),
    )


def test_a_request_plans_while_another_is_decided(db_url: str, grid_unit: Any, monkeypatch):
    """Deciding needs no planner slot: with one slot, a second draft runs meanwhile."""
    import threading

    from skylanes.service import core

    from .conftest import FakeClock, add_operators, start_uss

    real_plan = core.fast_plan
    drafts = []

    def spy(*args, **kwargs):
        answer = real_plan(*args, **kwargs)
        if answer.operation_id != "warm-up":  # (the start-up's plans are no drafts)
            drafts.append(answer.operation_id)
        return answer

    monkeypatch.setattr(core, "fast_plan", spy)
    keys = add_operators(db_url, {"alice": "operator", "bob": "operator"})
    with start_uss(db_url, grid_unit, FakeClock(), planning_threads=1) as client:
        state = client.app.state.uss
        answers: dict[str, Any] = {}

        def post(who: str, route: list[list[int]]) -> None:
            body = {"waypoint_groups": route, "earliest_departure": 12}
            auth = {"Authorization": f"Bearer {keys[who]}"}
            answers[who] = client.post("/v1/operations", json=body, headers=auth)

        threads = [
            threading.Thread(target=post, args=("alice", [[0], [15]])),
            threading.Thread(target=post, args=("bob", [[3], [12]])),
        ]
        with state._decide:  # every decision waits here
            threads[0].start()
            deadline = time.monotonic() + 5
            while len(drafts) < 1 and time.monotonic() < deadline:
                time.sleep(0.01)
            threads[1].start()
            while len(drafts) < 2 and time.monotonic() < deadline:
                time.sleep(0.01)
            planned_meanwhile = len(drafts) == 2
            decided_meanwhile = bool(answers)
        for t in threads:
            t.join(10)
    assert planned_meanwhile, "the second request could not plan while the first waited"
    assert not decided_meanwhile
    assert answers["alice"].status_code == 201, answers["alice"].text
    assert answers["bob"].status_code == 201, answers["bob"].text


@pytest.mark.parametrize("clocks", ["greedy", "certified", "pareto"])
def test_the_clocks_setting_reaches_the_planner(db_url: str, grid_unit: Any, monkeypatch, clocks):
    from skylanes.service import core

    from .conftest import FakeClock, add_operators, start_uss

    real_plan = core.fast_plan
    seen = []

    def spy(*args, **kwargs):
        seen.append(kwargs.get("clocks"))
        return real_plan(*args, **kwargs)

    monkeypatch.setattr(core, "fast_plan", spy)
    keys = add_operators(db_url, {"alice": "operator"})
    with start_uss(db_url, grid_unit, FakeClock(), clocks=clocks) as client:
        body = {
            "waypoint_groups": [[0], [15]],
            "earliest_departure": 12,
            "constraints": [{"type": "max_flight", "start": 0, "end": 1, "steps": 40}],
        }
        r = client.post(
            "/v1/operations", json=body, headers={"Authorization": f"Bearer {keys['alice']}"}
        )
    assert r.status_code == 201, r.text
    assert seen and all(e == clocks for e in seen)


def test_rows_that_wait_for_a_commit_are_committed_together(uss: Harness, monkeypatch):
    """Group commit: one transaction for the rows queued behind a slow one; a failed
    batch fails every request in it, and nothing of it is stored."""
    import threading
    import time

    from skylanes.service import core, crud

    state = uss.client.app.state.uss
    with state.session() as s:
        alice = crud.get_operator_by_key_id(s, key_id=parse_key(uss.keys["alice"])[0]).id  # type: ignore[index, union-attr]
    real = crud.insert_operations
    batches: list[int] = []
    fail = {"on": False}

    def slow(session, *, rows):
        batches.append(len(rows))
        time.sleep(0.2)  # the others queue meanwhile
        if fail["on"]:
            msg = "disk full"
            raise OSError(msg)
        return real(session, rows=rows)

    monkeypatch.setattr(crud, "insert_operations", slow)

    def values(i: int) -> dict[str, Any]:
        return crud.operation_values(
            operation_id=f"op-{i}", operator_id=alice, kind="path",
            route=crud.Route(50 + i, [0, 1], [0]), request={},
        )  # fmt: skip

    def store_all(first: int) -> list[Any]:
        out: list[Any] = [None] * 5

        def one(k: int) -> None:
            try:
                out[k] = state._store(values(first + k))
            except Exception as exc:  # noqa: BLE001 - recorded for the asserts
                out[k] = exc

        threads = [threading.Thread(target=one, args=(k,)) for k in range(5)]
        threads[0].start()
        time.sleep(0.05)  # the first one commits alone, slowly ...
        for t in threads[1:]:
            t.start()  # ... and the four others queue behind it
        for t in threads:
            t.join(10)
        return out

    rows = store_all(0)
    assert [r.id for r in rows] == [f"op-{i}" for i in range(5)]
    assert batches == [1, 4]
    with state.session() as s:
        assert all(crud.get_operation(s, operation_id=f"op-{i}") for i in range(5))
    batches.clear()
    fail["on"] = True
    errors = store_all(10)
    assert batches == [1, 4]
    assert all(isinstance(e, OSError | core.StorageError) for e in errors)
    assert sum(isinstance(e, OSError) for e in errors) == 2  # the two committers' own
    with state.session() as s:
        assert not any(crud.get_operation(s, operation_id=f"op-{i}") for i in range(10, 15))
