"""Peers' intents attacked: replacements, restarts, faults and random volumes.

The oracle is written from the model, not from the service's blocking: every stored
trajectory's positions (sampled within steps) are measured against the peer's volumes
with shapely, and verify's independent check runs over every stored trajectory.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pyproj import Transformer
from shapely.geometry import Point, Polygon

from skylanes.conformance import planned_positions
from skylanes.errors import StorageError
from skylanes.service import create_app
from skylanes.trajectory import Trajectory
from tests.service.conftest import EPOCH, FakeClock, add_operators
from tests.service.helpers import separation_violations, trajectories_of, unit_path

from .conftest import ROUTE, UNIT, Uss, notify, peer_intent, settings_for, submit_path


def _gone(eid: str) -> dict[str, Any]:
    return {"operational_intent_id": eid, "subscriptions": []}


def _fail_removals(monkeypatch: pytest.MonkeyPatch, uss: Uss) -> None:
    book = uss.client.app.state.uss.zones  # type: ignore[attr-defined]

    def fails(zone_id: str) -> None:
        msg = f"the zone's deletion could not be stored: {zone_id}"
        raise StorageError(msg)

    monkeypatch.setattr(book, "remove", fails)


def test_a_retried_replacement_lifts_the_old_version(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The peer retries a replacement whose lift failed (503): the old version goes."""
    c = uss.client
    _eid, first = peer_intent("theirs", 40, ROUTE)
    assert notify(uss, first).status_code == 204
    _fail_removals(monkeypatch, uss)
    _, second = peer_intent("theirs", 200, ROUTE, version=1)
    assert notify(uss, second).status_code == 503
    monkeypatch.undo()
    r = notify(uss, second)  # (the peer tries again: it was told 503)
    assert r.status_code == 204, r.text
    assert submit_path(c, uss.as_("alice"), 202, ROUTE).status_code == 409  # (the new one)
    r = submit_path(c, uss.as_("alice"), 42, ROUTE)  # (the old one is replaced)
    assert r.status_code == 201, r.text


@pytest.mark.parametrize("order", [0, 1])
def test_a_replacement_interrupted_before_its_lift_survives_a_restart(
    db_url: str, pem_file: str, keys: Any, monkeypatch: pytest.MonkeyPatch, order: int
) -> None:
    """Both versions stored (a crash between the new zones and the old's lift), then a
    restart and the peer's retry: 204, the new version blocks and the old is lifted.

    ``order`` picks which version's zone ids sort first (the restore read them in
    storage order), by the operation whose intent it is.
    """
    names = add_operators(db_url, {"alice": "operator"})
    clock = FakeClock()
    settings = settings_for(db_url, uss_public_key=pem_file)
    versions = [(0, 40), (1, 200)]
    with TestClient(create_app(settings, unit=UNIT, clock=clock)) as c:
        uss = Uss(c, clock, names, keys[0])
        bodies = [peer_intent("theirs", t0, ROUTE, version=v)[1] for v, t0 in versions]
        eid = bodies[0]["operational_intent_id"]
        ovns = [b["operational_intent"]["reference"]["ovn"] for b in bodies]
        from skylanes.service._f3548 import _tag

        sorted_first = 0 if _tag(ovns[0]) < _tag(ovns[1]) else 1
        old, new = (0, 1) if sorted_first == order else (1, 0)
        assert notify(uss, bodies[old]).status_code == 204
        _fail_removals(monkeypatch, uss)
        assert notify(uss, bodies[new]).status_code == 503
        monkeypatch.undo()
    with TestClient(create_app(settings, unit=UNIT, clock=clock)) as c:
        uss = Uss(c, clock, names, keys[0])
        r = notify(uss, bodies[new])
        assert r.status_code == 204, r.text
        t_old, t_new = versions[old][1], versions[new][1]
        assert submit_path(c, uss.as_("alice"), t_new + 2, ROUTE).status_code == 409
        r = submit_path(c, uss.as_("alice"), t_old + 2, ROUTE)
        assert r.status_code == 201, r.text
        assert notify(uss, _gone(eid)).status_code == 204
        assert c.get("/v1/zones", headers=uss.as_("alice")).json()["zones"] == []


# -- the oracle: random volumes, replacements and deletions against stored flights ------
_TO_LOCAL = Transformer.from_crs("EPSG:4326", UNIT.crs, always_xy=True)
_TO_LONLAT = Transformer.from_crs(UNIT.crs, "EPSG:4326", always_xy=True)
_LEAD = 3  # (the default replan_lead_steps)
_LIVE = ("accepted", "activated", "nonconforming", "contingent")


def _iso(step: float) -> str:
    import datetime as dt

    return (EPOCH + dt.timedelta(seconds=step)).isoformat().replace("+00:00", "Z")


def _volume(rng: np.random.Generator, now: float) -> tuple[dict[str, Any], Any, float, float]:
    """A random volume (circle or polygon) and its shape in local metres and window."""
    kind = rng.integers(3)
    start = float(now + [0.0, rng.uniform(0, _LEAD + 1), rng.uniform(5, 60)][rng.integers(3)])
    end = start + float(rng.uniform(0.2, 40))
    cx, cy = rng.uniform(-10, 130, size=2)
    if kind == 0:
        r = float(rng.uniform(1, 25))
        lon, lat = _TO_LONLAT.transform(cx, cy)
        outline: dict[str, Any] = {
            "outline_circle": {
                "center": {"lng": lon, "lat": lat},
                "radius": {"value": r, "units": "M"},
            }
        }
        shape = Point(cx, cy).buffer(r, 256)
    else:
        n = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0, 2 * np.pi, n)) if kind == 1 else rng.uniform(0, 7, n)
        radii = rng.uniform(2, 30, n)
        pts = [
            (cx + a * np.cos(b), cy + a * np.sin(b)) for a, b in zip(radii, angles, strict=True)
        ]
        ll = [_TO_LONLAT.transform(x, y) for x, y in pts]
        outline = {"outline_polygon": {"vertices": [{"lng": a, "lat": b} for a, b in ll]}}
        poly = Polygon(pts)
        shape = poly if poly.is_valid else poly.convex_hull  # (a self-crossing one: its hull)
    volume = {
        "volume": {
            **outline,
            "altitude_lower": {"value": 30.0 - 5, "reference": "W84", "units": "M"},
            "altitude_upper": {"value": 30.0 + 5, "reference": "W84", "units": "M"},
        },
        "time_start": {"value": _iso(start), "format": "RFC3339"},
        "time_end": {"value": _iso(end), "format": "RFC3339"},
    }
    return volume, shape, start, end


def _live(uss: Uss) -> list[dict[str, Any]]:
    out = []
    for who in ("alice", "bob"):
        r = uss.client.get("/v1/operations?trajectory=full", headers=uss.as_(who))
        assert r.status_code == 200, r.text
        out += [o for o in r.json()["operations"] if o["state"] in _LIVE]
    return out


def _inside(shape: Any, traj: Any, lo: float, hi: float) -> list[float]:
    """Instants of ``[lo, hi]`` at which the drone comes within ``d / 2`` of ``shape``."""
    lo, hi = max(lo, traj.t0), min(hi, traj.t0 + traj.n_steps)
    if hi < lo:
        return []
    taus = np.linspace(lo, hi, max(2, int((hi - lo) * 20) + 1))
    xyz = planned_positions(UNIT, traj, taus)
    grown = shape.buffer(UNIT.d / 2 - 1e-3, 64)
    return [float(t) for t, p in zip(taus, xyz, strict=True) if grown.contains(Point(p[:2]))]


def _check(uss: Uss, model: dict[str, Any], born: dict[str, float]) -> None:
    """Separation, and no live flight within d / 2 of a volume in force past the lead."""
    ops = _live(uss)
    trajs = trajectories_of(ops)
    assert separation_violations(UNIT, trajs) == 0
    for eid, (volumes, announced, before) in model.items():
        for shape, start, end in volumes:
            for op, traj in trajs.items():
                if op in before:  # (it was approved before: kept up to the lead)
                    lo = max(start, np.floor(announced) + _LEAD + 1)
                    if _inside(shape, traj, announced, np.floor(announced) + _LEAD + 1):
                        continue  # (inside already, or about to be: the way out)
                else:
                    lo = start
                hits = _inside(shape, traj, lo, end)
                assert not hits, (eid, op, traj, start, end, hits[:3], born.get(op))


def _zones_and_held(uss: Uss) -> tuple[Any, Any]:
    r = uss.client.get("/v1/zones", headers=uss.as_("alice"))
    assert r.status_code == 200, r.text
    # (crossing_operations left out: counted when posted, and again at a restart from
    # the operations then held, of which those that crossed may have flown past it)
    zones = sorted(
        json.dumps({k: v for k, v in z.items() if k != "crossing_operations"}, sort_keys=True)
        for z in r.json()["zones"]
    )
    held = uss.client.app.state.f3548.held()  # type: ignore[attr-defined]
    return zones, {e: sorted(z) for e, z in held.items()}


@pytest.mark.parametrize("seed", range(3))
def test_random_peer_volumes_never_meet_a_stored_flight(
    db_url: str, pem_file: str, keys: Any, seed: int
) -> None:
    """Circles and polygons (some self-crossing), starting now, within the lead or later;
    new intents, new versions, deletions (and another peer's, refused), operators'
    requests and restarts, with the clock moving; the oracle after every answer."""
    import contextlib

    rng = np.random.default_rng(seed)
    names = add_operators(db_url, {"alice": "operator", "bob": "operator"})
    clock = FakeClock()
    settings = settings_for(db_url, uss_public_key=pem_file)
    nodes = UNIT.xyz.shape[0]
    model: dict[str, Any] = {}  # entity -> ([(shape, start, end)], announced, ops before)
    versions: dict[str, tuple[str, int]] = {}  # entity -> its name, next version
    born: dict[str, float] = {}
    with contextlib.ExitStack() as stack:

        def start() -> Uss:
            c = stack.enter_context(TestClient(create_app(settings, unit=UNIT, clock=clock)))
            return Uss(c, clock, names, keys[0])

        uss = start()
        for _ in range(20):
            now = uss.clock.step
            c = uss.client
            action = rng.integers(9)
            if action < 3:  # an operator's request
                a, b = (int(x) for x in rng.choice(nodes, 2, replace=False))
                who = uss.as_(["alice", "bob"][int(rng.integers(2))])
                t0 = int(now) + int(rng.integers(1, 40))
                r = submit_path(c, who, t0, unit_path(UNIT, a, b))
                assert r.status_code in (201, 409, 422), r.text
                if r.status_code == 201:
                    born[r.json()["id"]] = now
                elif r.status_code == 409 and r.json().get("reason") == "zone":
                    zone = r.json()["zone"]
                    ours = any(zone.startswith(f"f3548.{e}.") for e in model)
                    assert ours or not zone.startswith("f3548."), zone
            elif action < 7 or not model:  # a new intent, or a new version of one
                if action < 5 or not model:
                    name, version = f"peer-{seed}-{int(rng.integers(1 << 30))}", 0
                else:
                    name, version = versions[list(model)[int(rng.integers(len(model)))]]
                eid2, body = peer_intent(name, 40, ROUTE, version=version)
                versions[eid2] = (name, version + 1)
                drawn = [_volume(rng, now) for _ in range(int(rng.integers(1, 6)))]
                body["operational_intent"]["details"]["volumes"] = [v for v, *_ in drawn]
                body["operational_intent"]["details"]["off_nominal_volumes"] = []
                before = {o["id"] for o in _live(uss)}
                r = notify(uss, json.loads(json.dumps(body)))
                assert r.status_code == 204, r.text
                model[eid2] = ([(s, a, b) for _, s, a, b in drawn], now, before)
            elif action == 7:  # a deletion (another peer's first: refused)
                eid = list(model)[int(rng.integers(len(model)))]
                assert notify(uss, _gone(eid), sub="uss3").status_code == 403
                assert notify(uss, _gone(eid)).status_code == 204
                del model[eid]
            else:  # a restart: the same zones, held by the same peers
                seen = _zones_and_held(uss)
                stack.close()
                uss = start()
                assert _zones_and_held(uss) == seen
            assert set(_zones_and_held(uss)[1]) <= set(model)
            _check(uss, model, born)
            uss.clock.step = now + float(rng.choice([0.0, 0.3, 1.0, 4.0]))
        # every intent deleted: every zone is lifted
        for eid in list(model):
            assert notify(uss, _gone(eid)).status_code == 204
        assert _zones_and_held(uss) == ([], {})


def _circle_at(x: float, y: float, start: float, end: float, r: float) -> dict[str, Any]:
    lon, lat = _TO_LONLAT.transform(x, y)
    return {
        "volume": {
            "outline_circle": {"center": {"lng": lon, "lat": lat}, "radius": {"value": r}},
            "altitude_lower": {"value": 25.0, "reference": "W84", "units": "M"},
            "altitude_upper": {"value": 35.0, "reference": "W84", "units": "M"},
        },
        "time_start": {"value": _iso(start), "format": "RFC3339"},
        "time_end": {"value": _iso(end), "format": "RFC3339"},
    }


def test_a_sliver_of_a_volume_in_time_blocks_the_flight_there(uss: Uss) -> None:
    """A small circle on a flight's path for a few hundredths of a step at an instant
    drawn within a step (or at its ends): a request through it is refused naming the
    peer's zone, accepted once it is deleted, and rerouted by a new version of it."""
    rng = np.random.default_rng(7)
    c = uss.client
    nodes = UNIT.xyz.shape[0]
    for k in range(8):
        a, b = (int(x) for x in rng.choice(nodes, 2, replace=False))
        route = unit_path(UNIT, a, b)
        t0 = 30 + 25 * k
        traj = Trajectory(t0, route)
        at = float(t0 + rng.uniform(0, traj.n_steps))
        if k % 3 == 0:
            at = float(np.round(at))  # (at a vertex: the two steps it joins)
        x, y, _ = planned_positions(UNIT, traj, [at])[0]
        half = float(rng.choice([0.0, 0.01, 0.04]))
        volume = _circle_at(float(x), float(y), at - half, at + half, 0.5)
        eid, body = peer_intent(f"sliver-{k}", t0, route)
        body["operational_intent"]["details"]["volumes"] = [volume]
        assert notify(uss, body).status_code == 204
        r = submit_path(c, uss.as_("alice"), t0, route)
        assert r.status_code == 409, (k, at, r.text)
        assert r.json()["reason"] == "zone" and r.json()["zone"].startswith(f"f3548.{eid}.")
        assert notify(uss, _gone(eid)).status_code == 204
        r = submit_path(c, uss.as_("alice"), t0, route)
        assert r.status_code == 201, r.text
        # a new version of it, over the flight now approved: rerouted off it
        _, again = peer_intent(f"sliver-{k}", t0, route, version=1)
        again["operational_intent"]["details"]["volumes"] = [volume]
        before = {o["id"] for o in _live(uss)}
        assert notify(uss, again).status_code == 204
        shape = Point(float(x), float(y)).buffer(0.5, 64)
        model = {eid: ([(shape, at - half, at + half)], uss.clock.step, before)}
        _check(uss, model, {})


def _crossed(uss: Uss) -> tuple[dict[str, Any], dict[str, Any], Any]:
    """Three approved flights along y = 40 and a peer's circle on it at x = 60, later."""
    c = uss.client
    for who, t0, route in (("alice", 20, ROUTE), ("bob", 21, ROUTE[::-1]), ("bob", 26, ROUTE)):
        assert submit_path(c, uss.as_(who), t0, route).status_code == 201
    before = {o["id"]: o["trajectory"] for o in _live(uss)}
    volume = _circle_at(60.0, 40.0, 18.0, 60.0, 3.0)
    eid, body = peer_intent("faulty", 20, ROUTE)
    body["operational_intent"]["details"]["volumes"] = [volume]
    shape = Point(60.0, 40.0).buffer(3.0, 64)
    model = {eid: ([(shape, 18.0, 60.0)], uss.clock.step, set(before))}
    return before, body, model


def _unchanged(uss: Uss, before: dict[str, Any]) -> None:
    assert {o["id"]: o["trajectory"] for o in _live(uss)} == before
    assert _zones_and_held(uss) == ([], {})


def test_an_exception_half_way_through_a_peers_batch_changes_nothing(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
) -> None:
    import skylanes.planners.reroute as batch
    from skylanes.errors import AirspaceFullError

    before, body, model = _crossed(uss)
    real, calls = batch._replan, []

    def second_fails(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        if len(calls) == 2:
            msg = "no memory left to grow"
            raise AirspaceFullError(msg)
        return real(*args, **kwargs)

    monkeypatch.setattr(batch, "_replan", second_fails)
    r = notify(uss, body)
    assert r.status_code == 503, r.text
    assert len(calls) == 2
    monkeypatch.undo()
    _unchanged(uss, before)
    assert notify(uss, body).status_code == 204  # (the peer's retry: all of it)
    assert len({o["trajectory_version"] for o in _live(uss)} - {1}) > 0
    _check(uss, model, {})


@pytest.mark.parametrize("land", [True, False])
def test_a_peers_batch_whose_commit_raises(
    db_url: str, pem_file: str, keys: Any, monkeypatch: pytest.MonkeyPatch, land: bool
) -> None:
    """Landed: in force, held and rerouted (after a restart too); not: nothing changed."""
    from sqlalchemy.exc import OperationalError

    names = add_operators(db_url, {"alice": "operator", "bob": "operator"})
    clock = FakeClock()
    settings = settings_for(db_url, uss_public_key=pem_file)
    with TestClient(create_app(settings, unit=UNIT, clock=clock)) as c:
        uss = Uss(c, clock, names, keys[0])
        before, body, model = _crossed(uss)
        core = c.app.state.uss  # type: ignore[attr-defined]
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

        eid = body["operational_intent_id"]
        assert notify(uss, _gone(eid)).status_code == 204  # (the peer's operator row)
        monkeypatch.setattr(core, "session", lossy)
        r = notify(uss, body)
        monkeypatch.undo()
        if land:
            assert r.status_code == 204, r.text
            _check(uss, model, {})
            assert _zones_and_held(uss)[1]
        else:
            assert r.status_code == 503, r.text
            _unchanged(uss, before)
        seen = _zones_and_held(uss)
        trajectories = {o["id"]: o["trajectory"] for o in _live(uss)}
    with TestClient(create_app(settings, unit=UNIT, clock=clock)) as c:
        uss = Uss(c, clock, names, keys[0])
        assert _zones_and_held(uss) == seen
        assert {o["id"]: o["trajectory"] for o in _live(uss)} == trajectories
        assert notify(uss, body).status_code == 204
        _check(uss, model, {})
        assert notify(uss, _gone(eid)).status_code == 204
        assert _zones_and_held(uss) == ([], {})


@pytest.mark.parametrize("land", [True, False])
def test_a_peers_first_notification_whose_operator_row_cannot_be_stored(
    uss: Uss, monkeypatch: pytest.MonkeyPatch, land: bool
) -> None:
    """The commit of the peer's operator row raises (landed or not): 503, not a 500, and
    the peer's retry is taken."""
    from sqlalchemy.exc import OperationalError

    from skylanes.service import crud

    real = crud.create_operator

    def lost(session: Any, **kwargs: Any) -> Any:
        if land:
            real(session, **kwargs)
        statement, msg = "COMMIT", "connection lost during COMMIT"
        raise OperationalError(statement, {}, ConnectionError(msg))

    monkeypatch.setattr(crud, "create_operator", lost)
    quiet = TestClient(uss.client.app, raise_server_exceptions=False)
    eid, body = peer_intent("first", 40, ROUTE)
    r = quiet.post("/uss/v1/operational_intents", json=body, headers=uss.peer())
    monkeypatch.undo()
    assert r.status_code == 503, r.text
    assert r.json()["message"]
    assert notify(uss, body).status_code == 204
    assert submit_path(uss.client, uss.as_("alice"), 42, ROUTE).status_code == 409
    assert notify(uss, _gone(eid)).status_code == 204
    assert submit_path(uss.client, uss.as_("alice"), 42, ROUTE).status_code == 201


def test_peers_notifying_while_operators_plan(uss: Uss) -> None:
    """Two peers (one of them trying the other's intents) and two operators at once."""
    import threading

    c = uss.client
    nodes = UNIT.xyz.shape[0]
    lock = threading.Lock()
    statuses: list[tuple[str, int, str]] = []
    model: dict[str, Any] = {}
    entities: list[str] = []

    def record(what: str, r: Any) -> None:
        with lock:
            statuses.append((what, r.status_code, r.text[:300]))

    def operator(who: str, seed: int) -> None:
        rng = np.random.default_rng(seed)
        for _ in range(12):
            a, b = (int(x) for x in rng.choice(nodes, 2, replace=False))
            t0 = 11 + int(rng.integers(1, 40))
            record("request", submit_path(c, uss.as_(who), t0, unit_path(UNIT, a, b)))

    def peer(sub: str, seed: int) -> None:
        rng = np.random.default_rng(seed)
        mine: dict[str, tuple[str, int]] = {}
        for i in range(10):
            with lock:
                theirs = [e for e in entities if e not in mine]
            if theirs and rng.random() < 0.3:  # (another peer's intent: refused)
                e = theirs[int(rng.integers(len(theirs)))]
                r = notify(uss, _gone(e), sub=sub)
                record(f"{sub}-other", r)
                continue
            if mine and rng.random() < 0.3:
                e = list(mine)[int(rng.integers(len(mine)))]
                r = notify(uss, _gone(e), sub=sub)
                record(f"{sub}-delete", r)
                if r.status_code == 204:
                    del mine[e]
                    with lock:
                        model.pop(e, None)
                continue
            if mine and rng.random() < 0.5:
                name, version = mine[list(mine)[int(rng.integers(len(mine)))]]
            else:
                name, version = f"{sub}-{i}", 0
            eid, body = peer_intent(name, 40, ROUTE, version=version)
            drawn = [_volume(rng, 11.0) for _ in range(int(rng.integers(1, 4)))]
            body["operational_intent"]["details"]["volumes"] = [v for v, *_ in drawn]
            r = notify(uss, json.loads(json.dumps(body)), sub=sub)
            record(f"{sub}-notify", r)
            if r.status_code == 204:
                mine[eid] = (name, version + 1)
                after = {o["id"] for o in _live(uss)}  # (approved by its answer)
                with lock:
                    model[eid] = ([(s, a, b) for _, s, a, b in drawn], 11.0, after)
                    if eid not in entities:
                        entities.append(eid)

    uss.clock.step = 11.0
    threads = [
        threading.Thread(target=operator, args=("alice", 1)),
        threading.Thread(target=operator, args=("bob", 2)),
        threading.Thread(target=peer, args=("uss2", 3)),
        threading.Thread(target=peer, args=("uss3", 4)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert all(code < 500 for _, code, _ in statuses), [s for s in statuses if s[1] >= 500]
    assert {code for what, code, _ in statuses if what.endswith("-other")} <= {403, 204}
    assert all(code == 204 for what, code, _ in statuses if what.endswith(("notify", "delete")))
    assert set(_zones_and_held(uss)[1]) == set(model)
    _check(uss, model, {})
