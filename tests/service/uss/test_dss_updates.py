"""Our references follow every change of our operations, before the change is answered.

A peer plans against the extents our reference shows in the DSS: after a reroute (a
zone), a replan (the drone off its plan) or an end on one USS, the other USS, sharing
the DSS, must plan against the new extents at once, not at the next approval of the
first USS.
"""

from __future__ import annotations

import copy
import json
from typing import TYPE_CHECKING, Any

import pytest

from skylanes.conformance import graph_position
from skylanes.intents import entity_id
from skylanes.service import crud
from skylanes.trajectory import Trajectory
from tests.service.conftest import add_operators
from tests.service.helpers import separation_violations, unit_path
from tests.zones.helpers import lonlat, square

from .conftest import ACROSS, ROUTE, UNIT, node
from .fake_dss import FakeDss
from .test_dss import Net, Node, _trajectories
from .test_dss import node as uss_node
from .test_dss import private_pem as private_pem_fixture

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path


LEAD = 3  # the service's default replan_lead_steps
NOW = 10  # (the fake clock's step)

# candidate fixed paths for the second USS: every straight line of the grid, both ways
_LINES = [
    unit_path(UNIT, node(a, b), node(c, e))
    for a, b, c, e in [
        *((x, 0, x, 120) for x in (0, 40, 80, 120)),
        *((0, y, 120, y) for y in (0, 40, 80, 120)),
    ]
]
_LINES += [line[::-1] for line in _LINES]


private_pem = private_pem_fixture


@pytest.fixture
def dss(keys: Any) -> FakeDss:
    return FakeDss(keys[0].public_key())


@pytest.fixture
def net(dss: FakeDss) -> Net:
    return Net(dss)


@pytest.fixture
def two(
    db_url: str, tmp_path: Path, net: Net, pem_file: str, private_pem: str
) -> Iterator[tuple[Node, Node]]:
    if not db_url.startswith("sqlite"):
        pytest.skip("two USSs of their own: each on a SQLite file")
    second = f"sqlite:///{tmp_path / 'uss2.db'}"
    fire = add_operators(db_url, {"fire": "authority"})
    with (
        uss_node("uss1", db_url, net, pem_file, private_pem) as a,
        uss_node("uss2", second, net, pem_file, private_pem) as b,
    ):
        a.keys.update(fire)
        yield a, b


def _crosses(a: Trajectory, b: Trajectory) -> bool:
    return separation_violations(UNIT, {"a": a, "b": b}) > 0


def _through_new_only(new: Trajectory, old: Trajectory) -> tuple[int, list[int]]:
    """A fixed path and departure that meet ``new`` and not ``old``."""
    for t in range(NOW + 1, 80):
        for line in _LINES:
            tr = Trajectory(t, line)
            if _crosses(tr, new) and not _crosses(tr, old):
                return t, line
    msg = "no path meets the new trajectory only"
    raise AssertionError(msg)


def _one(n: Node) -> tuple[str, Trajectory]:
    (key, tr), *rest = _trajectories(n).items()
    assert not rest
    return key.split(":", 1)[1], tr


def _as(n: Node, who: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {n.keys[who]}"}


def test_a_zone_reroute_reaches_the_dss_before_the_zone_is_answered(two, dss: FakeDss):
    a, b = two
    first = a.submit(20, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    eid = entity_id(op, "uss1")
    assert b.submit(60, ACROSS).status_code == 201  # (uss2 learns uss1's intent at v1)
    version = dss.refs[eid].version
    zone = square("z", 30, 30, 50, 50, start=NOW + LEAD + 2).to_geojson()
    r = a.client.post("/v1/zones", json=zone, headers=_as(a, "fire"))
    assert r.status_code == 201, r.text
    assert r.json()["outcomes"]["rerouted"] == 1
    _, new = _one(a)
    assert dss.refs[eid].version > version  # (updated before the 201)
    dep, line = _through_new_only(new, old)
    second = b.submit(dep, line)  # (a fixed path through uss1's new route: refused)
    assert second.status_code == 409, second.text
    assert separation_violations(UNIT, _trajectories(a, b)) == 0


def test_a_replan_reaches_the_dss_before_it_is_answered(two, dss: FakeDss):
    a, b = two
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    eid = entity_id(op, "uss1")
    assert b.submit(60, ACROSS).status_code == 201  # (uss2 learns uss1's intent at v1)
    version = dss.refs[eid].version
    ((lon, lat),) = lonlat([0.0], [80.0])  # (the drone is far off its plan)
    body = {"position": {"lon": float(lon), "lat": float(lat), "altitude_m": 0.0}}
    r = a.client.post(f"/v1/operations/{op}/replan", json=body, headers=_as(a, "alice"))
    assert r.status_code == 200, r.text
    assert r.json()["outcome"] != "unchanged"
    _, new = _one(a)
    assert dss.refs[eid].version > version
    dep, line = _through_new_only(new, old)
    second = b.submit(dep, line)
    assert second.status_code == 409, second.text
    assert separation_violations(UNIT, _trajectories(a, b)) == 0


def test_after_an_end_the_peer_may_use_the_space(two, dss: FakeDss):
    a, b = two
    first = a.submit(20, ROUTE)
    assert first.status_code == 201, first.text
    op, held = _one(a)
    dep = next(t for t in range(10, 40) if _crosses(Trajectory(t, ACROSS), held))
    assert b.submit(dep, ACROSS).status_code == 409  # (blocked by uss1's intent)
    r = a.client.patch(f"/v1/operations/{op}", json={"state": "ended"}, headers=_as(a, "alice"))
    assert r.status_code == 200, r.text
    assert entity_id(op, "uss1") not in dss.refs
    assert b.submit(dep, ACROSS).status_code == 201  # (uss2 may use the space now)
    assert separation_violations(UNIT, _trajectories(a, b)) == 0


def test_a_reroute_whose_update_fails_keeps_its_new_version_until_the_dss_takes_it(
    two, dss: FakeDss
):
    a, b = two
    first = a.submit(20, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    eid = entity_id(op, "uss1")
    version = dss.refs[eid].version
    dss.up = False
    zone = square("z", 30, 30, 50, 50, start=NOW + LEAD + 2).to_geojson()
    r = a.client.post("/v1/zones", json=zone, headers=_as(a, "fire"))
    assert r.status_code == 201, r.text  # (the zone and the reroute stand)
    _, new = _one(a)
    assert new.vertices.tolist() != old.vertices.tolist()
    assert dss.refs[eid].version == version  # (the DSS still shows the old one)
    dss.up = True
    a.client.app.state.uss.inflight.tick()  # (the monitor's pass tries it again)
    assert dss.refs[eid].version > version
    dep, line = _through_new_only(new, old)
    assert b.submit(dep, line).status_code == 409
    assert separation_violations(UNIT, _trajectories(a, b)) == 0


def test_a_drone_off_its_plan_that_cannot_be_replanned_is_nonconforming_in_the_dss(
    two, dss: FakeDss
):
    a, _ = two
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    op = first.json()["id"]
    eid = entity_id(op, "uss1")
    a.client.app.state.uss.clock.step = 13
    r = a.client.patch(
        f"/v1/operations/{op}", json={"state": "activated"}, headers=_as(a, "alice")
    )
    assert r.status_code == 200, r.text
    assert dss.refs[eid].state == "Activated"
    ((lon, lat),) = lonlat([50_000.0], [50_000.0])  # (50 km away: no way back to the map)
    at = a.client.app.state.uss.clock().isoformat()
    body = {"positions": [{"time": at, "lon": float(lon), "lat": float(lat), "altitude_m": 0.0}]}
    r = a.client.post(f"/v1/operations/{op}/telemetry", json=body, headers=_as(a, "alice"))
    assert r.status_code < 300, r.text
    assert r.json()["state"] == "nonconforming", r.text
    assert dss.refs[eid].state == "Nonconforming"


def _replan_far_off(n: Node, op: str) -> Any:
    ((lon, lat),) = lonlat([0.0], [80.0])  # (the drone is far off its plan)
    body = {"position": {"lon": float(lon), "lat": float(lat), "altitude_m": 0.0}}
    return n.client.post(f"/v1/operations/{op}/replan", json=body, headers=_as(n, "alice"))


def test_a_replan_is_in_the_dss_before_it_is_stored(two, dss: FakeDss, monkeypatch):
    a, _ = two
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    eid = entity_id(op, "uss1")
    version = dss.refs[eid].version
    shown: list[tuple[int, Any]] = []  # (what the DSS holds as the new version is stored)
    store = crud.store_replans

    def spy(session: Any, *, replans: Any, notes: Any, commit: bool = True) -> None:
        if any(r.operation_id == op for r in replans):
            ref = dss.refs[eid]
            shown.append((ref.version, copy.deepcopy(ref.body["extents"])))
        store(session, replans=replans, notes=notes, commit=commit)

    monkeypatch.setattr(crud, "store_replans", spy)
    r = _replan_far_off(a, op)
    assert r.status_code == 200, r.text
    assert r.json()["outcome"] != "unchanged"
    _, new = _one(a)
    assert new.vertices.tolist() != old.vertices.tolist()
    ((held, extents),) = shown
    assert held > version  # (before: the DSS held the old extents while they were stored)
    assert extents == dss.refs[eid].body["extents"]  # (the new ones, as published after)


def test_a_replan_the_dss_does_not_take_leaves_the_old_plan(two, dss: FakeDss):
    a, b = two
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    eid = entity_id(op, "uss1")
    version = dss.refs[eid].version
    dss.up = False
    r = _replan_far_off(a, op)
    assert r.status_code == 503, r.text  # (before: 200, the new version stored, not shown)
    assert r.json()["reason"] == "dss_unavailable"
    _, held = _one(a)
    assert (held.t0, held.vertices.tolist()) == (old.t0, old.vertices.tolist())
    dss.up = True
    assert dss.refs[eid].version == version
    dep = next(t for t in range(NOW + 1, 60) if _crosses(Trajectory(t, ACROSS), old))
    assert b.submit(dep, ACROSS).status_code == 409  # (the old plan still blocks it)
    assert separation_violations(UNIT, _trajectories(a, b)) == 0
    r = _replan_far_off(a, op)  # (once the DSS answers, the replan goes through)
    assert r.status_code == 200, r.text
    assert dss.refs[eid].version > version


def test_a_replan_through_a_peer_intent_it_missed_is_decided_again_around_it(
    two, dss: FakeDss, monkeypatch
):
    a, b = two
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    assert b.submit(60, ACROSS).status_code == 201  # (uss2 learns uss1's intent at v1)
    uss = a.client.app.state.uss
    ((lon, lat),) = lonlat([0.0], [80.0])
    position = tuple(graph_position(uss.unit, lon, lat, 0.0)[0].tolist())
    with uss.sessions() as s:
        row = crud.get_operation(s, operation_id=op)
    flight = uss.inflight.flight(row)  # (the replan it will make: the same airspace and step)
    new = uss.inflight._replan(uss.airspace.copy(), flight, NOW, position).trajectory
    dep, line = _through_new_only(new, old)
    peer: list[Any] = []
    put = uss.dss._put

    def put_after_the_peer(row: Any, **how: Any) -> Any:
        if row.id == op and row.trajectory_version == 2 and not peer:
            peer.append(b.submit(dep, line))  # (the peer plans through it meanwhile)
            # what both hold once the peer's flight is approved (before: uss1 had stored
            # the new route already, through the peer's flight)
            peer.append(separation_violations(UNIT, _trajectories(a, b)))
        return put(row, **how)

    monkeypatch.setattr(uss.dss, "_put", put_after_the_peer)
    r = _replan_far_off(a, op)
    assert peer, "the replan was never shown to the DSS"
    assert peer[0].status_code == 201, peer[0].text  # (the DSS still showed the old plan)
    assert peer[1] == 0
    assert r.status_code == 200, r.text
    answered = r.json()["operation"]
    # the answer is what is stored and registered, around the peer's flight
    assert r.json()["version"] == answered["trajectory_version"] == 2
    tr = answered["trajectory"]
    flown = Trajectory(tr["departure"]["step"], tr["vertices"], tr["ground"])
    assert not _crosses(flown, Trajectory(dep, line))
    assert separation_violations(UNIT, _trajectories(a, b)) == 0
    ref = dss.refs[entity_id(op, "uss1")]
    assert ref.version >= 2


def _shown(n: Node, op: str, dss: FakeDss) -> list[Any]:
    """The extents the DSS holds for ``op``, as JSON."""
    return list(json.loads(json.dumps(dss.refs[entity_id(op, n.name)].body["extents"])))


def _stored_extents(n: Node, op: str) -> list[Any]:
    """The extents of ``op``'s stored version, as its intent's details give them."""
    uss = n.client.app.state.uss
    with uss.sessions() as s:
        row = crud.get_operation(s, operation_id=op)
    details = json.loads(n.client.app.state.f3548.details_of(row))["operational_intent"]
    return [*details["details"]["volumes"], *(details["details"].get("off_nominal_volumes") or [])]


def test_a_replan_whose_space_is_taken_while_the_dss_is_asked_is_decided_again(
    two, dss: FakeDss, monkeypatch
):
    a, _ = two
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    uss = a.client.app.state.uss
    ((lon, lat),) = lonlat([0.0], [80.0])
    position = tuple(graph_position(uss.unit, lon, lat, 0.0)[0].tolist())
    with uss.sessions() as s:
        row = crud.get_operation(s, operation_id=op)
    flight = uss.inflight.flight(row)  # (the replan it will make: the same airspace and step)
    new = uss.inflight._replan(uss.airspace.copy(), flight, NOW, position).trajectory
    dep, line = _through_new_only(new, old)
    other: list[Any] = []
    put = uss.dss._put

    def put_after_another(row: Any, **how: Any) -> Any:
        if row.id == op and row.trajectory_version == 2 and not other:
            other.append(a.submit(dep, line))  # (approved here meanwhile, in its space)
        return put(row, **how)

    monkeypatch.setattr(uss.dss, "_put", put_after_another)
    r = _replan_far_off(a, op)
    assert other, "the replan was never shown to the DSS"
    assert other[0].status_code == 201, other[0].text  # (the old plan leaves it room)
    assert r.status_code == 200, r.text
    assert r.json()["version"] == r.json()["operation"]["trajectory_version"] == 2
    tr = r.json()["operation"]["trajectory"]
    flown = Trajectory(tr["departure"]["step"], tr["vertices"], tr["ground"])
    assert flown.vertices.tolist() != new.vertices.tolist()  # (decided again, around it)
    assert not _crosses(flown, Trajectory(dep, line))
    assert separation_violations(UNIT, _trajectories(a)) == 0
    assert _shown(a, op, dss) == _stored_extents(a, op)  # (the DSS shows what is stored)
    eid = entity_id(op, "uss1")
    puts = [status for method, path, status in dss.log if method == "PUT" and eid in path]
    assert puts == [201, 200, 200, 200]  # (created; the first replan, put back; the second)
