"""The F3548 USS-to-USS API (``/uss/v1``): our intents for peers, peers' intents for us.

Every body is read back with InterUSS's ``uas-standards`` types; peers authenticate with
RS256 JWTs signed by a key pair made here (conftest.py).
"""

from __future__ import annotations

import json
import time
import uuid
from typing import TYPE_CHECKING, Any

import jwt
import pytest
from fastapi.testclient import TestClient
from uas_standards.astm.f3548.v21 import api

from skylanes.intents import entity_id, intent_status
from skylanes.service import create_app
from skylanes.service._f3548 import ZONE_PREFIX
from skylanes.trajectory import Trajectory
from tests.service.conftest import EPOCH, FakeClock, add_operators
from tests.service.helpers import separation_violations, trajectories_of

from .conftest import (
    ACROSS,
    AUDIENCE,
    CMSA,
    OFFSET,
    ROUTE,
    SC,
    UNIT,
    Uss,
    lonlat,
    notify,
    parse,
    peer_intent,
    seconds,
    settings_for,
    submit_path,
    token,
)

if TYPE_CHECKING:
    from pathlib import Path


# -- our intents ----------------------------------------------------------------------------
def test_details_carry_the_version_ovn_and_state_of_each_trajectory(uss: Uss) -> None:
    c = uss.client
    r = submit_path(c, uss.as_("bob"), 20, ROUTE)
    assert r.status_code == 201, r.text
    op = r.json()["id"]
    eid = entity_id(op, "skylanes")
    r = c.get(f"/uss/v1/operational_intents/{eid}", headers=uss.peer())
    assert r.status_code == 200, r.text
    first = parse(r, api.GetOperationalIntentDetailsResponse).operational_intent
    ref = first.reference
    assert (ref.id, ref.manager, ref.version, ref.state) == (eid, "skylanes", 1, "Accepted")
    assert ref.uss_base_url == f"https://{AUDIENCE}/skylanes"
    assert ref.time_start.value.datetime == EPOCH + seconds(20)
    volumes = first.details.volumes
    assert volumes and not first.details.off_nominal_volumes
    # altitudes: the graph's z = 0 (the route's height) is OFFSET above the ellipsoid
    lows = [v.volume.altitude_lower.value for v in volumes]
    highs = [v.volume.altitude_upper.value for v in volumes]
    assert min(lows) == pytest.approx(OFFSET - UNIT.d / 2, abs=0.01)
    assert max(highs) == pytest.approx(OFFSET + UNIT.d / 2, abs=0.01)
    # the same version again: the same body
    again = c.get(f"/uss/v1/operational_intents/{eid}", headers=uss.peer(scope=CMSA))
    assert again.status_code == 200 and again.content == r.content
    # activated: the same trajectory (version), another state and OVN
    r = c.patch(f"/v1/operations/{op}", json={"state": "activated"}, headers=uss.as_("bob"))
    assert r.status_code == 200, r.text
    r = c.get(f"/uss/v1/operational_intents/{eid}", headers=uss.peer())
    active = parse(r, api.GetOperationalIntentDetailsResponse).operational_intent.reference
    assert (active.version, active.state) == (1, "Activated") and active.ovn != ref.ovn
    # a zone across it: a new trajectory, the next version and another OVN
    square = {
        "type": "Feature",
        "properties": {"id": "fire", "start": 15, "end": 500},
        "geometry": {"type": "Point", "coordinates": list(lonlat(60, 40))},
    }
    square["properties"]["radius_m"] = 12
    uss.clock.step = 12
    r = c.post("/v1/zones", json=square, headers=uss.as_("fire"))
    assert r.status_code == 201 and r.json()["outcomes"]["rerouted"] == 1, r.text
    r = c.get(f"/uss/v1/operational_intents/{eid}", headers=uss.peer())
    second = parse(r, api.GetOperationalIntentDetailsResponse).operational_intent.reference
    assert second.version == 2 and second.ovn not in (ref.ovn, active.ovn)
    assert second.ovn == intent_status(eid, 1, "activated").ovn
    # ended: no intent any more
    r = c.patch(f"/v1/operations/{op}", json={"state": "ended"}, headers=uss.as_("bob"))
    assert r.status_code == 200, r.text
    r = c.get(f"/uss/v1/operational_intents/{eid}", headers=uss.peer())
    assert r.status_code == 404
    assert "ended" in parse(r, api.ErrorResponse).message


def test_unknown_and_malformed_intents(uss: Uss) -> None:
    c = uss.client
    r = c.get(f"/uss/v1/operational_intents/{uuid.uuid4()}", headers=uss.peer())
    assert r.status_code == 404
    assert parse(r, api.ErrorResponse).message
    r = c.get("/uss/v1/operational_intents/not-a-uuid", headers=uss.peer())
    assert r.status_code == 400 and "UUID" in parse(r, api.ErrorResponse).message
    r = c.get(f"/uss/v1/operational_intents/{uuid.uuid4()}/telemetry", headers=uss.peer(CMSA))
    assert r.status_code == 404


def test_telemetry_is_shared_only_off_nominal(uss: Uss) -> None:
    c = uss.client
    r = submit_path(c, uss.as_("bob"), 11, ROUTE)
    op = r.json()["id"]
    eid = entity_id(op, "skylanes")
    r = c.patch(f"/v1/operations/{op}", json={"state": "activated"}, headers=uss.as_("bob"))
    assert r.status_code == 200, r.text
    url = f"/uss/v1/operational_intents/{eid}/telemetry"
    r = c.get(url, headers=uss.peer(CMSA))
    assert r.status_code == 409 and "Activated" not in r.text  # (it says activated)
    assert "not Nonconforming or Contingent" in parse(r, api.ErrorResponse).message
    assert c.get(url, headers=uss.peer(SC)).status_code == 403  # (the scope it needs)
    # 8 m off its plan: nonconforming (then replanned from there)
    uss.clock.step = 14.2
    from skylanes.conformance import planned_positions

    x, y, _ = planned_positions(UNIT, Trajectory(11, ROUTE), [14.7])[0]
    lon, lat = lonlat(float(x), float(y) + 8.0)
    at = uss.clock().isoformat()
    report = {"positions": [{"time": at, "lon": lon, "lat": lat, "altitude_m": 2.0}]}
    core = c.app.state.uss  # type: ignore[attr-defined]
    states = []
    real = core.inflight.replan_one

    def seen(*args: Any, **kwargs: Any) -> Any:
        # while it is nonconforming (before its replan lands), a peer may ask
        states.append(c.get(url, headers=uss.peer(CMSA)))
        return real(*args, **kwargs)

    core.inflight.replan_one = seen
    try:
        r = c.post(f"/v1/operations/{op}/telemetry", json=report, headers=uss.as_("bob"))
    finally:
        core.inflight.replan_one = real
    assert r.status_code == 202, r.text
    assert states, "no replan was asked for"
    got = states[0]
    assert got.status_code == 200, got.text
    answer = parse(got, api.GetOperationalIntentTelemetryResponse)
    assert answer.operational_intent_id == eid
    position = answer.telemetry.position
    assert (position.longitude, position.latitude) == pytest.approx((lon, lat))
    assert position.altitude.value == pytest.approx(2.0 + OFFSET)
    assert answer.telemetry.time_measured.value.datetime == uss.clock()


# -- authentication -------------------------------------------------------------------------
def test_tokens_are_checked_for_signature_audience_scope_and_expiry(uss: Uss, keys: Any) -> None:
    c = uss.client
    r = submit_path(c, uss.as_("bob"), 20, ROUTE)
    url = f"/uss/v1/operational_intents/{entity_id(r.json()['id'], 'skylanes')}"
    own, other = keys

    def status(bearer: str | None) -> int:
        headers = {} if bearer is None else {"Authorization": bearer}
        r = c.get(url, headers=headers)
        if r.status_code != 200:
            parse(r, api.ErrorResponse)
        return r.status_code

    assert status(f"Bearer {token(own)}") == 200
    assert status(None) == 401
    assert status("Bearer not.a.jwt") == 401
    assert status(f"Basic {token(own)}") == 401
    assert status(f"Bearer {token(other)}") == 401  # signed by another key
    assert status(f"Bearer {token(own, aud='uss3.example')}") == 401
    assert status(f"Bearer {token(own, exp=int(time.time()) - 60)}") == 401  # expired
    assert status(f"Bearer {token(own, exp=None)}") == 401  # no expiry
    assert status(f"Bearer {token(own, sub=None)}") == 401  # no subject
    assert status(f"Bearer {token(own, nbf=int(time.time()) + 600)}") == 401  # not yet
    assert status(f"Bearer {token(own, scope='utm.constraint_management')}") == 403
    assert status(f"Bearer {token(own, scope='')}") == 403
    hs = jwt.encode(
        {"sub": "x", "aud": AUDIENCE, "exp": int(time.time()) + 60, "scope": SC}, "k" * 32
    )
    assert status(f"Bearer {hs}") == 401  # (HS256: not F3548's)
    assert (
        c.get(url, headers={"Authorization": f"Bearer {token(own)}"}).headers.get(
            "www-authenticate"
        )
        is None
    )
    r = c.get(url, headers={"Authorization": f"Bearer {token(other)}"})
    assert r.headers["www-authenticate"] == "Bearer"
    # the notification needs utm.strategic_coordination
    body = {"operational_intent_id": str(uuid.uuid4()), "subscriptions": []}
    assert (
        c.post("/uss/v1/operational_intents", json=body, headers=uss.peer(CMSA)).status_code == 403
    )
    assert c.post("/uss/v1/operational_intents", json=body).status_code == 401
    # an operator's API key is no token
    assert c.get(url, headers=uss.as_("bob")).status_code == 401


def test_a_jwks_file_names_keys_by_id(db_url: str, tmp_path: Path, keys: Any) -> None:
    own, other = keys
    jwks = {
        "keys": [
            {**json.loads(jwt.algorithms.RSAAlgorithm.to_jwk(k.public_key())), "kid": kid}
            for k, kid in ((own, "a"), (other, "b"))
        ]
    }
    path = tmp_path / "jwks.json"
    path.write_text(json.dumps(jwks))
    add_operators(db_url, {"alice": "operator"})
    app = create_app(settings_for(db_url, uss_jwks=str(path)), unit=UNIT, clock=FakeClock())
    url = f"/uss/v1/operational_intents/{uuid.uuid4()}"
    with TestClient(app) as c:

        def status(key: Any, kid: str | None) -> int:
            t = jwt.encode(
                {"sub": "p", "aud": AUDIENCE, "exp": int(time.time()) + 60, "scope": SC},
                key,
                algorithm="RS256",
                headers=None if kid is None else {"kid": kid},
            )
            return c.get(url, headers={"Authorization": f"Bearer {t}"}).status_code

        assert status(own, "a") == 404 and status(other, "b") == 404  # (accepted: no intent)
        assert status(own, "b") == 401 and status(own, "c") == 401 and status(own, None) == 401


def test_unconfigured_keys_refuse_every_token(db_url: str, keys: Any) -> None:
    app = create_app(settings_for(db_url), unit=UNIT, clock=FakeClock())
    with TestClient(app) as c:
        headers = {"Authorization": f"Bearer {token(keys[0])}"}
        r = c.get(f"/uss/v1/operational_intents/{uuid.uuid4()}", headers=headers)
        assert r.status_code == 401 and "uss_public_key" in r.json()["message"]


def test_a_bad_key_file_stops_the_start(db_url: str, tmp_path: Path) -> None:
    from skylanes.errors import ParameterError

    path = tmp_path / "bad.pem"
    path.write_text("not a key")
    with pytest.raises(ParameterError, match="no PEM public key"):
        create_app(settings_for(db_url, uss_public_key=str(path)), unit=UNIT, clock=FakeClock())
    with pytest.raises(ParameterError, match="cannot read"):
        create_app(
            settings_for(db_url, uss_jwks=str(tmp_path / "none")), unit=UNIT, clock=FakeClock()
        )


# -- peers' intents -------------------------------------------------------------------------
def test_a_peer_intent_blocks_its_volumes_until_deleted_or_replaced(uss: Uss) -> None:
    c = uss.client
    eid, body = peer_intent("theirs", 40, ROUTE)
    r = notify(uss, body)
    assert r.status_code == 204, r.text
    desk = c.app.state.f3548  # type: ignore[attr-defined]
    held = desk.held()[eid]
    assert held and all(z.startswith(f"{ZONE_PREFIX}{eid}.") for z in held)
    # a path through it, in its window, is rejected for the peer's zone
    r = submit_path(c, uss.as_("alice"), 42, ROUTE)
    assert r.status_code == 409, r.text
    assert r.json()["reason"] == "zone" and r.json()["zone"].startswith(f"{ZONE_PREFIX}{eid}.")
    assert submit_path(c, uss.as_("alice"), 100, ROUTE).status_code == 201  # (after its window)
    # the same version again changes nothing; another peer may not touch it
    assert notify(uss, body).status_code == 204
    assert desk.held()[eid] == held
    gone = {"operational_intent_id": eid, "subscriptions": []}
    r = notify(uss, gone, sub="uss3")
    assert r.status_code == 403 and parse(r, api.ErrorResponse).message
    # replaced by a version elsewhere in time: the old window is free, the new one blocked
    _, later = peer_intent("theirs", 200, ROUTE, version=1)
    assert notify(uss, later).status_code == 204
    assert not set(desk.held()[eid]) & set(held)
    assert submit_path(c, uss.as_("alice"), 202, ROUTE).status_code == 409
    assert submit_path(c, uss.as_("alice"), 42, ROUTE).status_code == 201
    # deleted: free again
    assert notify(uss, gone).status_code == 204
    assert eid not in desk.held()
    assert submit_path(c, uss.as_("alice"), 203, ROUTE).status_code == 201
    assert notify(uss, gone).status_code == 204  # (deleting it again: nothing to do)


def test_peer_intents_are_back_after_a_restart(db_url: str, pem_file: str, keys: Any) -> None:
    names = add_operators(db_url, {"alice": "operator"})
    clock = FakeClock()
    settings = settings_for(db_url, uss_public_key=pem_file)
    with TestClient(create_app(settings, unit=UNIT, clock=clock)) as c:
        uss = Uss(c, clock, names, keys[0])
        eid, body = peer_intent("theirs", 40, ROUTE)
        assert notify(uss, body).status_code == 204
    with TestClient(create_app(settings, unit=UNIT, clock=clock)) as c:
        uss = Uss(c, clock, names, keys[0])
        assert submit_path(c, uss.as_("alice"), 42, ROUTE).status_code == 409
        assert (
            notify(
                uss, {"operational_intent_id": eid, "subscriptions": []}, sub="uss3"
            ).status_code
            == 403
        )
        assert notify(uss, {"operational_intent_id": eid, "subscriptions": []}).status_code == 204
        assert submit_path(c, uss.as_("alice"), 42, ROUTE).status_code == 201


def test_a_peer_intent_across_an_approved_flight_reroutes_it(uss: Uss) -> None:
    c = uss.client
    ours = [
        submit_path(c, uss.as_("bob"), 20, ROUTE),
        submit_path(c, uss.as_("alice"), 21, ROUTE[::-1]),
    ]
    assert all(r.status_code == 201 for r in ours), [r.text for r in ours]
    # the peer's drone crosses y = 40 at x = 80 in step 28, when bob is there
    peer = Trajectory(24, ACROSS)
    everyone = {**trajectories_of(_ops(uss)), "peer": peer}
    assert separation_violations(UNIT, everyone) > 0
    _, body = peer_intent("crossing", peer.t0, ACROSS)
    r = notify(uss, body)
    assert r.status_code == 204, r.text
    ops = _ops(uss)
    assert {o["trajectory_version"] for o in ops if o["operator"] == "bob"} == {2}
    everyone = {**trajectories_of(ops), "peer": peer}
    assert separation_violations(UNIT, everyone) == 0
    events = c.get(f"/v1/operations/{ops[0]['id']}/events", headers=uss.as_("bob")).json()
    assert events["events"][-1]["reason"] == "replanned"


def _ops(uss: Uss) -> list[dict[str, Any]]:
    out = []
    for who in ("alice", "bob"):
        r = uss.client.get("/v1/operations?trajectory=full", headers=uss.as_(who))
        out += r.json()["operations"]
    return sorted(out, key=lambda o: o["operator"] != "bob")


def test_bad_notifications_are_refused_with_400(uss: Uss) -> None:
    eid, good = peer_intent("theirs", 40, ROUTE)
    cases: list[Any] = [
        {},
        {"operational_intent_id": "x", "subscriptions": []},
        {"operational_intent_id": eid},
        {**good, "operational_intent_id": str(uuid.uuid4())},  # another intent's body
    ]
    no_ovn = json.loads(json.dumps(good))
    del no_ovn["operational_intent"]["reference"]["ovn"]
    cases.append(no_ovn)
    feet = json.loads(json.dumps(good))
    feet["operational_intent"]["details"]["volumes"][0]["volume"]["altitude_lower"]["units"] = "FT"
    cases.append(feet)
    shapeless = json.loads(json.dumps(good))
    vol = shapeless["operational_intent"]["details"]["volumes"][0]["volume"]
    del vol["outline_polygon"]
    cases.append(shapeless)
    for body in cases:
        r = notify(uss, body)
        assert r.status_code == 400, (body, r.text)
        assert parse(r, api.ErrorResponse).message
    assert uss.client.app.state.f3548.held() == {}  # type: ignore[attr-defined]


def test_windows_beyond_reach_block_until_lifted(uss: Uss) -> None:
    """A volume of the year 9999 (beyond any step a request may reach) is permanent."""
    eid, body = peer_intent("far", 40, ROUTE)
    for v in body["operational_intent"]["details"]["volumes"]:
        v["time_start"]["value"] = "1970-01-01T00:00:00Z"
        v["time_end"]["value"] = "9999-12-31T23:59:59Z"
    r = notify(uss, body)
    assert r.status_code == 204, r.text
    zones = uss.client.get("/v1/zones", headers=uss.as_("alice"))
    assert zones.status_code == 200, zones.text
    assert {z["end"] for z in zones.json()["zones"]} == {None}
    assert submit_path(uss.client, uss.as_("alice"), 5000, ROUTE).status_code == 409
    assert notify(uss, {"operational_intent_id": eid, "subscriptions": []}).status_code == 204
    assert uss.client.get("/v1/zones", headers=uss.as_("alice")).json()["zones"] == []
    assert submit_path(uss.client, uss.as_("alice"), 5000, ROUTE).status_code == 201


def test_zones_in_force_after_a_failed_notification_stay_held(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Zones that went in force although their post raised are lifted with the intent."""
    from skylanes.errors import StorageError

    book = uss.client.app.state.uss.zones  # type: ignore[attr-defined]
    real = book.add

    def in_force_but_unknown(*args: Any, **kwargs: Any) -> Any:
        real(*args, **kwargs)
        msg = "whether they are stored is unknown"
        raise StorageError(msg)

    monkeypatch.setattr(book, "add", in_force_but_unknown)
    eid, body = peer_intent("theirs", 40, ROUTE)
    r = notify(uss, body)
    assert r.status_code == 503, r.text
    monkeypatch.undo()
    assert submit_path(uss.client, uss.as_("alice"), 42, ROUTE).status_code == 409
    assert notify(uss, body).status_code == 204  # (this version: held already)
    assert notify(uss, {"operational_intent_id": eid, "subscriptions": []}).status_code == 204
    assert uss.client.get("/v1/zones", headers=uss.as_("alice")).json()["zones"] == []
    assert submit_path(uss.client, uss.as_("alice"), 42, ROUTE).status_code == 201


def test_details_are_built_once_per_version_and_state(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
) -> None:
    from skylanes.service import _f3548

    built: list[str] = []
    real = _f3548.operational_intent

    def counted(operation: Any, *args: Any, **kwargs: Any) -> Any:
        built.append(operation.operation_id)
        return real(operation, *args, **kwargs)

    monkeypatch.setattr(_f3548, "operational_intent", counted)
    c = uss.client
    op = submit_path(c, uss.as_("bob"), 20, ROUTE).json()["id"]
    url = f"/uss/v1/operational_intents/{entity_id(op, 'skylanes')}"
    bodies = [c.get(url, headers=uss.peer()).content for _ in range(3)]
    assert built == [op] and len(set(bodies)) == 1
    c.patch(f"/v1/operations/{op}", json={"state": "activated"}, headers=uss.as_("bob"))
    assert c.get(url, headers=uss.peer()).content != bodies[0]
    assert c.get(url, headers=uss.peer()).status_code == 200
    assert built == [op, op]


def test_an_operator_reads_its_own_intent(uss: Uss) -> None:
    c = uss.client
    op = submit_path(c, uss.as_("bob"), 20, ROUTE).json()["id"]
    r = c.get(f"/v1/operations/{op}/intent", headers=uss.as_("bob"))
    assert r.status_code == 200, r.text
    intent = parse(r, api.GetOperationalIntentDetailsResponse).operational_intent
    assert intent.reference.id == entity_id(op, "skylanes")
    peer = c.get(f"/uss/v1/operational_intents/{intent.reference.id}", headers=uss.peer())
    assert peer.content == r.content
    assert c.get(f"/v1/operations/{op}/intent", headers=uss.as_("alice")).status_code == 404
    assert c.get(f"/v1/operations/{op}/intent").status_code == 401
    c.patch(f"/v1/operations/{op}", json={"state": "ended"}, headers=uss.as_("bob"))
    r = c.get(f"/v1/operations/{op}/intent", headers=uss.as_("bob"))
    assert r.status_code == 404 and "ended" in r.json()["detail"]


def test_a_map_without_a_crs_publishes_no_intent(db_url: str, pem_file: str, keys: Any) -> None:
    from dataclasses import replace

    names = add_operators(db_url, {"bob": "operator"})
    flat = replace(UNIT, crs=None)
    app = create_app(settings_for(db_url, uss_public_key=pem_file), unit=flat, clock=FakeClock())
    with TestClient(app) as c:
        uss = Uss(c, FakeClock(), names, keys[0])
        op = submit_path(c, uss.as_("bob"), 20, ROUTE).json()["id"]
        r = c.get(f"/uss/v1/operational_intents/{entity_id(op, 'skylanes')}", headers=uss.peer())
        assert r.status_code == 404 and "no CRS" in parse(r, api.ErrorResponse).message
        assert c.get(f"/v1/operations/{op}/intent", headers=uss.as_("bob")).status_code == 404


def test_a_replacement_whose_lift_fails_keeps_both_versions_held(
    uss: Uss, monkeypatch: pytest.MonkeyPatch
) -> None:
    from skylanes.errors import StorageError

    c = uss.client
    eid, first = peer_intent("theirs", 40, ROUTE)
    assert notify(uss, first).status_code == 204
    book = c.app.state.uss.zones  # type: ignore[attr-defined]

    def fails(zone_id: str) -> None:
        msg = f"the zone's deletion could not be stored: {zone_id}"
        raise StorageError(msg)

    monkeypatch.setattr(book, "remove", fails)
    _, second = peer_intent("theirs", 200, ROUTE, version=1)
    second["operational_intent"]["reference"]["id"] = eid.upper()  # (any case of the UUID)
    assert notify(uss, second).status_code == 503
    monkeypatch.undo()
    assert submit_path(c, uss.as_("alice"), 42, ROUTE).status_code == 409  # (the old one)
    assert submit_path(c, uss.as_("alice"), 202, ROUTE).status_code == 409  # (the new one)
    assert notify(uss, {"operational_intent_id": eid, "subscriptions": []}).status_code == 204
    assert c.get("/v1/zones", headers=uss.as_("alice")).json()["zones"] == []


def test_a_peer_intent_notified_to_one_server_is_replaced_and_lifted_through_another(
    postgres_url: str, pem_file: str, keys: Any
) -> None:
    from tests.service.conftest import new_postgres_database

    url = new_postgres_database(postgres_url)
    names = add_operators(url, {"alice": "operator"})
    clock = FakeClock()
    settings = settings_for(url, uss_public_key=pem_file)
    with (
        TestClient(create_app(settings, unit=UNIT, clock=clock)) as a,
        TestClient(create_app(settings, unit=UNIT, clock=clock)) as b,
    ):
        first, second = Uss(a, clock, names, keys[0]), Uss(b, clock, names, keys[0])
        eid, body = peer_intent("theirs", 40, ROUTE)
        assert notify(first, body).status_code == 204
        assert submit_path(b, second.as_("alice"), 42, ROUTE).status_code == 409
        gone = {"operational_intent_id": eid, "subscriptions": []}
        assert notify(second, gone, sub="uss3").status_code == 403  # (held by uss2 there too)
        _, later = peer_intent("theirs", 200, ROUTE, version=1)
        assert notify(second, later).status_code == 204  # (replaced through the other)
        assert submit_path(a, first.as_("alice"), 42, ROUTE).status_code == 201
        assert submit_path(a, first.as_("alice"), 202, ROUTE).status_code == 409
        assert notify(second, gone).status_code == 204
        assert submit_path(a, first.as_("alice"), 203, ROUTE).status_code == 201
        assert eid not in a.app.state.f3548.held() and eid not in b.app.state.f3548.held()  # type: ignore[attr-defined]
