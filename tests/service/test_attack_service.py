"""Attacks on the service's limits: work budget, planner slots, quotas, lazy landing.

Many concurrent requests (waypoint groups over overlapping routes, paths, some past the
work budget, the planner queue or the quota), then every pair of stored live operations
is checked with the independent separation check and the brute-force oracle of
:mod:`.attack_oracle`, and the airspace the service holds (its occupancy, read by an
authority) must be exactly what storage says: nothing refused left behind, nothing
approved missing. The limits' own counters (planner slots, quota reservations) must be
back to rest.
"""

from __future__ import annotations

import contextlib
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from skylanes.service import crud
from skylanes.service.db import OperationRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory

from .attack_oracle import Model, build_model, pairwise_conflicts, uses
from .conftest import FakeClock, add_operators, start_uss
from .helpers import separation_violations, unit_path

if TYPE_CHECKING:
    from pathlib import Path


@pytest.fixture(scope="module")
def model(grid_unit: Any) -> Model:
    return build_model(grid_unit)


def _stored_held(url: str, now: int) -> dict[str, tuple[Trajectory, int]]:
    """Each stored operation still holding steps at ``now``: its trajectory, held before."""
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = s.query(OperationRow).order_by(OperationRow.seq).all()
            out = {}
            for r in rows:
                until = r.t_end if r.state in crud.ACTIVE_STATES else r.held_until
                if until is not None and until > now:
                    out[r.id] = (Trajectory(r.t0, r.vertices, r.ground), int(until))
            return out
    finally:
        engine.dispose()


def _stored_live(url: str, now: int) -> dict[str, Trajectory]:
    """The stored operations accepted or activated, not landed by ``now``."""
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = s.query(OperationRow).order_by(OperationRow.seq).all()
            return {
                r.id: Trajectory(r.t0, r.vertices, r.ground)
                for r in rows
                if r.state in crud.ACTIVE_STATES and r.t_end > now
            }
    finally:
        engine.dispose()


def _held_by_service(
    client: Any, auth: dict[str, str], first: int, last: int
) -> set[tuple[int, int]]:
    """``(step, resource)`` pairs the service's occupancy says are in use."""
    out: set[tuple[int, int]] = set()
    start = first
    while start <= last:
        stop = min(last, start + 3000)
        answer = client.get(
            "/v1/airspace/occupancy",
            params={"from": start, "to": stop, "view": "resources"},
            headers=auth,
        )
        assert answer.status_code == 200, answer.text
        body = answer.json()
        for entry in body["steps"]:
            out.update((entry["step"], int(r)) for r in entry["resources"])
        start = stop + 1 if body["next"] is None else body["next"]
    return out


def _check_promise(
    m: Model,
    unit: Any,
    url: str,
    client: Any,
    auth: dict[str, str],
    now: int,
) -> int:
    """Stored operations never conflict, and the service holds exactly what they hold.

    What an operation holds: its steps from ``now`` on, before its arrival (live) or
    before ``held_until`` (ended).
    """
    held = _stored_held(url, now)
    pairs = {
        op: [
            (t, r)
            for t, r in uses(m, tr.t0, tr.vertices.tolist(), tr.ground_flags.tolist())
            if now <= t < until
        ]
        for op, (tr, until) in held.items()
    }
    assert pairwise_conflicts(m, pairs) == []
    assert separation_violations(unit, _stored_live(url, now)) == 0
    expected = {p for ps in pairs.values() for p in ps}
    last = max([now, *(t for t, _ in expected)])
    assert _held_by_service(client, auth, now, last) == expected
    return len(held)


def test_a_storm_of_requests_past_every_limit_keeps_the_promise_and_gives_slots_back(
    tmp_path: Path, grid_unit: Any, model: Model
):
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    names = {f"op{i}": "operator" for i in range(4)} | {"auth": "authority"}
    keys = add_operators(url, names)
    auth = {who: {"Authorization": f"Bearer {key}"} for who, key in keys.items()}
    clock = FakeClock()
    rng = np.random.default_rng(3)
    corners = [0, 3, 12, 15, 5, 6, 9, 10]
    bodies: list[tuple[str, dict[str, Any]]] = []
    for i in range(60):
        who = f"op{i % 4}"
        kind = rng.random()
        if kind < 0.35:
            a, b = (int(x) for x in rng.choice(corners, 2, replace=False))
            t0 = 12 + int(rng.integers(0, 6))
            bodies.append(
                (who, {"path": {"departure": t0, "vertices": unit_path(grid_unit, a, b)}})
            )
        else:
            groups = [
                [int(x) for x in rng.choice(corners, int(rng.integers(1, 3)), replace=False)]
                for _ in range(int(rng.integers(2, 4)))
            ]
            body: dict[str, Any] = {
                "waypoint_groups": groups,
                "earliest_departure": 11 + int(rng.integers(0, 5)),
            }
            if rng.random() < 0.3:  # a wide one: past the work budget
                body["horizon_steps"] = 3000
                body["waypoint_groups"] = [[0, 3, 12], [15]]  # (15 held by a hover)
            bodies.append((who, body))
    settings = {
        "planning_threads": 2,
        "planning_queue": 3,
        "max_search_labels": 400,
        "max_live_operations_per_operator": 8,
    }
    statuses: dict[int, int] = {}
    with start_uss(url, grid_unit, clock, **settings) as client:
        uss = client.app.state.uss  # type: ignore[attr-defined]
        hover = {"path": {"departure": 11, "vertices": [15] * 400}}
        assert client.post("/v1/operations", json=hover, headers=auth["auth"]).status_code == 201
        gate = threading.Barrier(12)

        def send(item: tuple[str, dict[str, Any]]) -> int:
            who, body = item
            with contextlib.suppress(threading.BrokenBarrierError):
                gate.wait(timeout=2)
            answer = client.post("/v1/operations", json=body, headers=auth[who])
            if answer.status_code == 422:
                assert "budget" in answer.text or "work" in answer.text, answer.text
            return answer.status_code

        done = threading.Event()
        snapshots = []

        def read() -> None:  # occupancy read from snapshots while all this goes on
            while not done.is_set():
                seen = _held_by_service(client, auth["auth"], 10, 450)
                by_step: dict[int, list[int]] = {}
                for t, r in seen:
                    by_step.setdefault(t, []).append(r)
                for t, rs in by_step.items():  # never two conflicting resources at a step
                    for i, r1 in enumerate(rs):
                        assert not any(model.conflict(r1, r2) for r2 in rs[i + 1 :]), t
                snapshots.append(len(seen))

        errors: list[AssertionError] = []

        def read_or_keep_the_error() -> None:
            try:
                read()
            except AssertionError as exc:  # (raised again in the test's thread)
                errors.append(exc)

        reader = threading.Thread(target=read_or_keep_the_error)
        reader.start()
        try:
            with ThreadPoolExecutor(12) as pool:
                for code in pool.map(send, bodies):
                    statuses[code] = statuses.get(code, 0) + 1
        finally:
            done.set()
            reader.join()
        assert not errors, errors
        assert len(snapshots) > 1 and snapshots == sorted(snapshots)  # (approvals only add)
        assert set(statuses) <= {201, 409, 422, 429, 503}, statuses
        assert statuses.get(201, 0) >= 5, statuses
        # every limit back at rest
        assert uss.planners.free == 2 and uss.planners.waiting == 0
        assert all(v == 0 for v in uss.quotas._reserved.values())
        for i in range(4):  # nobody past its quota of live operations
            assert uss.quotas.held(_operator_id(url, f"op{i}"), 10) <= 8
        n = _check_promise(model, grid_unit, url, client, auth["auth"], 10)
        assert n == statuses[201] + 1  # (and the hover)
        # landing by itself: at each arrival and the step before it, the service holds
        # exactly the steps still to come of what storage still says is live
        arrivals = sorted({tr.t_end for tr in _stored_live(url, 10).values()})
        for step in sorted({s for t in arrivals[:8] for s in (t - 1, t) if s > 10}):
            clock.step = step
            client.get("/v1/operations", headers=auth["op0"])  # (records landings)
            _check_promise(model, grid_unit, url, client, auth["auth"], step)
    del statuses


def _operator_id(url: str, name: str) -> int:
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as s:
            return next(o.id for o in crud.list_operators(s) if o.name == name)
    finally:
        engine.dispose()


# -- quotas ---------------------------------------------------------------------------------
def _quota_uss(tmp_path: Path, grid_unit: Any, **overrides: Any) -> tuple[Any, dict[str, Any]]:
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    keys = add_operators(url, {"alice": "operator", "auth": "authority"})
    auth = {who: {"Authorization": f"Bearer {key}"} for who, key in keys.items()}
    return start_uss(url, grid_unit, FakeClock(), **overrides), auth


def test_concurrent_requests_at_the_quota_never_pass_it_together(
    tmp_path: Path, grid_unit: Any, model: Model
):
    client, auth = _quota_uss(tmp_path, grid_unit, max_live_operations_per_operator=3)
    # 24 flights that never meet (a path each, far apart in time): only the quota refuses
    bodies = [
        {"path": {"departure": 20 + 30 * i, "vertices": unit_path(grid_unit, 0, 15)}}
        for i in range(24)
    ]
    with client:
        with ThreadPoolExecutor(12) as pool:
            codes = list(
                pool.map(
                    lambda b: (
                        client.post("/v1/operations", json=b, headers=auth["alice"]).status_code
                    ),
                    bodies,
                )
            )
        assert codes.count(201) == 3, codes
        assert set(codes) == {201, 429}
        uss = client.app.state.uss  # type: ignore[attr-defined]
        assert all(v == 0 for v in uss.quotas._reserved.values())


def test_an_operation_whose_commit_outcome_is_unknown_counts_against_the_quota(
    tmp_path: Path, grid_unit: Any, monkeypatch: pytest.MonkeyPatch
):
    """Stored, held in the airspace, but the quota forgot it: one more gets through.

    A commit that raised after it landed, and a lookup that cannot tell: the request
    fails (503) and its live-operation slot is given back, though the operation stays
    held (and is found stored at the next commit). The operator then holds one operation
    more than its limit.
    """
    client, auth = _quota_uss(tmp_path, grid_unit, max_live_operations_per_operator=1)
    real_insert, real_get = crud.insert_operations, crud.get_operation

    def stored_then_lost(*args: Any, **kwargs: Any) -> Any:
        real_insert(*args, **kwargs)
        msg = "connection lost during COMMIT"
        raise ConnectionError(msg)

    def cannot_tell(*_args: Any, **_kwargs: Any) -> Any:
        msg = "connection refused"
        raise ConnectionError(msg)

    with client:
        quiet = type(client)(client.app, raise_server_exceptions=False)
        first = {"path": {"departure": 20, "vertices": unit_path(grid_unit, 0, 3)}}
        monkeypatch.setattr(crud, "insert_operations", stored_then_lost)
        monkeypatch.setattr(crud, "get_operation", cannot_tell)
        assert quiet.post("/v1/operations", json=first, headers=auth["alice"]).status_code == 503
        monkeypatch.setattr(crud, "insert_operations", real_insert)
        monkeypatch.setattr(crud, "get_operation", real_get)
        uss = client.app.state.uss  # type: ignore[attr-defined]
        url = str(uss.engine.url)
        assert len(_stored_live(url, 10)) == 1  # stored, live, held
        second = {"path": {"departure": 60, "vertices": unit_path(grid_unit, 12, 15)}}
        answer = client.post("/v1/operations", json=second, headers=auth["alice"])
        assert answer.status_code == 429, (answer.status_code, len(_stored_live(url, 10)))


# -- planner slots: waiters cancelled at any moment -----------------------------------------
def test_planner_slots_survive_waiters_cancelled_at_any_moment():
    import asyncio

    from skylanes.errors import BusyError
    from skylanes.service._slots import PlannerSlots

    slots = PlannerSlots(2, queue=6)
    rng = np.random.default_rng(5)
    served = busy = cancelled = 0

    async def one(hold: float) -> None:
        nonlocal served
        ticket = await slots.wait()
        try:
            # freed from a worker thread, as the routes do, sometimes twice
            await asyncio.to_thread(lambda: (threading.Event().wait(hold), ticket.free()))
            served += 1
        finally:
            ticket.free()

    async def storm() -> None:
        nonlocal busy, cancelled
        for _ in range(40):
            tasks = [asyncio.ensure_future(one(float(rng.random()) * 0.003)) for _ in range(12)]
            await asyncio.sleep(float(rng.random()) * 0.004)
            for task in tasks:
                if rng.random() < 0.4:
                    task.cancel()
            for task in tasks:
                try:
                    await task
                except asyncio.CancelledError:
                    cancelled += 1
                except BusyError:
                    busy += 1
            assert slots.free == 2 and slots.waiting == 0

    asyncio.run(storm())
    assert served and busy and cancelled


# -- the work budget and lazy landing -------------------------------------------------------
def test_a_work_budget_refusal_leaves_nothing_held(tmp_path: Path, grid_unit: Any, model: Model):
    """A goal whose hover point is held: the Pareto clocks' labels pile up until spent."""
    client, auth = _quota_uss(tmp_path, grid_unit, max_search_labels=2000, clocks="pareto")
    with client:
        hover = {"path": {"departure": 11, "vertices": [15] * 400}}
        assert client.post("/v1/operations", json=hover, headers=auth["alice"]).status_code == 201
        uss = client.app.state.uss  # type: ignore[attr-defined]
        url = str(uss.engine.url)
        before = _held_by_service(client, auth["auth"], 10, 500)
        starts = [v for v in range(grid_unit.n_vertices) if v != 15]
        battery = {"type": "max_flight", "start": 0, "end": 1, "steps": 60}
        wide = {"waypoint_groups": [starts, [15]], "horizon_steps": 500, "constraints": [battery]}
        refused = client.post("/v1/operations", json=wide, headers=auth["alice"])
        assert refused.status_code == 422 and "budget" in refused.text, refused.text
        assert _held_by_service(client, auth["auth"], 10, 500) == before
        assert uss.planners.free == uss.settings.planning_threads
        assert all(v == 0 for v in uss.quotas._reserved.values())
        assert _check_promise(model, grid_unit, url, client, auth["auth"], 10) == 1


def test_nothing_is_released_before_its_step_has_passed(
    tmp_path: Path, grid_unit: Any, model: Model
):
    """Boundary steps: the last step flown, the arrival, an end in the step being flown."""
    client, auth = _quota_uss(tmp_path, grid_unit)
    route = unit_path(grid_unit, 0, 15)  # 12 steps
    with client:
        uss = client.app.state.uss  # type: ignore[attr-defined]
        clock = uss.clock
        url = str(uss.engine.url)
        a = client.post(
            "/v1/operations",
            json={"path": {"departure": 20, "vertices": route}},
            headers=auth["alice"],
        ).json()
        arrival = a["trajectory"]["arrival"]["step"]
        # the step before its last: its last step is still its own
        clock.step = arrival - 2
        last = {"path": {"departure": arrival - 1, "vertices": route[-2:]}}
        assert client.post("/v1/operations", json=last, headers=auth["alice"]).status_code == 409
        _check_promise(model, grid_unit, url, client, auth["auth"], arrival - 2)
        clock.step = arrival - 1  # flying its last step: nothing can be planned in it
        assert client.post("/v1/operations", json=last, headers=auth["alice"]).status_code == 422
        assert (arrival - 1, next(iter(uses(model, arrival - 1, route[-2:], None)))[1]) in (
            _held_by_service(client, auth["auth"], arrival - 1, arrival - 1)
        )
        clock.step = arrival  # landed: recorded as ended completed, nothing held
        got = client.get(f"/v1/operations/{a['id']}", headers=auth["alice"]).json()
        assert (got["state"], got["end_reason"]) == ("ended", "completed")
        assert _held_by_service(client, auth["auth"], arrival, arrival + 5) == set()
        # an end in the step being flown keeps that step, frees the next ones
        b = client.post(
            "/v1/operations",
            json={"path": {"departure": arrival + 5, "vertices": route}},
            headers=auth["alice"],
        ).json()
        flying = arrival + 8
        clock.step = flying
        ended = client.patch(
            f"/v1/operations/{b['id']}", json={"state": "ended"}, headers=auth["alice"]
        ).json()
        assert ended["held_until"]["step"] == flying + 1
        k = flying - (arrival + 5)
        mine = uses(model, arrival + 5, route, None)
        assert _held_by_service(client, auth["auth"], flying, flying + 20) == {mine[k]}
        after = {"path": {"departure": flying + 1, "vertices": route[k + 1 :]}}
        assert client.post("/v1/operations", json=after, headers=auth["alice"]).status_code == 201
        _check_promise(model, grid_unit, url, client, auth["auth"], flying)


def test_an_unknown_outcome_found_never_stored_gives_its_quota_back(
    tmp_path: Path, grid_unit: Any, monkeypatch: pytest.MonkeyPatch
):
    url = f"sqlite:///{tmp_path / 'uss.db'}"
    keys = add_operators(url, {"alice": "operator", "bob": "operator"})
    auth = {who: {"Authorization": f"Bearer {key}"} for who, key in keys.items()}
    real_insert, real_get = crud.insert_operations, crud.get_operation

    def lost(*_args: Any, **_kwargs: Any) -> Any:
        msg = "connection lost"
        raise ConnectionError(msg)

    with start_uss(url, grid_unit, FakeClock(), max_live_operations_per_operator=1) as client:
        quiet = type(client)(client.app, raise_server_exceptions=False)
        first = {"path": {"departure": 20, "vertices": unit_path(grid_unit, 0, 3)}}
        monkeypatch.setattr(crud, "insert_operations", lost)
        monkeypatch.setattr(crud, "get_operation", lost)
        assert quiet.post("/v1/operations", json=first, headers=auth["alice"]).status_code == 503
        monkeypatch.setattr(crud, "insert_operations", real_insert)
        monkeypatch.setattr(crud, "get_operation", real_get)
        elsewhere = {"path": {"departure": 20, "vertices": unit_path(grid_unit, 12, 15)}}
        again = {"path": {"departure": 60, "vertices": unit_path(grid_unit, 3, 15)}}
        # held while nobody can tell: alice is at her limit
        assert client.post("/v1/operations", json=again, headers=auth["alice"]).status_code == 429
        # bob's commit settles it: never stored, so its airspace and alice's slot come back
        assert (
            client.post("/v1/operations", json=elsewhere, headers=auth["bob"]).status_code == 201
        )
        assert client.post("/v1/operations", json=again, headers=auth["alice"]).status_code == 201
        assert client.post("/v1/operations", json=first, headers=auth["bob"]).status_code == 429
