"""Attacks on strategic coordination through a DSS, judged by an oracle of the tests' own.

The oracle reads only the DSS's stored references (their extents as the USSs sent them,
parsed here with the ``uas-standards`` types and placed in the map's projection with
pyproj) and the USSs' stored trajectories. It checks that:

* every live operation of a USS has its reference in the DSS, whose extents hold the
  drone's position at every sampled instant with the margin ``d / 2``, and that the DSS
  holds no reference of the USS without a live operation behind it;
* no flight comes within ``d / 2`` of a volume in force of a peer's reference that it must
  respect (every one but those of an Accepted intent of a strictly lower priority);
* ``skylanes.verify`` finds no conflict between the trajectories of both USSs.

Faults are injected into the HTTP calls between the USSs, the DSS and the peers.
"""

from __future__ import annotations

import contextlib
import json
import threading
import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest
from cryptography.hazmat.primitives import serialization
from fastapi import FastAPI, Response
from fastapi.testclient import TestClient
from implicitdict import ImplicitDict, StringBasedDateTime
from pyproj import Transformer
from shapely.geometry import Point, Polygon
from sqlalchemy import select
from uas_standards.astm.f3548.v21 import api

from skylanes.intents import entity_id
from skylanes.service import create_app
from skylanes.service.db import OperationRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory
from tests.service.conftest import EPOCH, FakeClock, add_operators
from tests.service.helpers import separation_violations
from tests.zones.helpers import LOCAL, square

from .conftest import ACROSS, OFFSET, ROUTE, UNIT, peer_intent, settings_for
from .conftest import node as vertex
from .fake_dss import FakeDss, _Ref, _volume
from .test_dss import Net, _meeting
from .test_peer_priority import _allow

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator
    from pathlib import Path

TOL = 0.005  # metres: the oracle's tolerance on a margin of d / 2 = 5 m
SUB = 8  # instants sampled per step
_TO_LOCAL = Transformer.from_crs("EPSG:4326", LOCAL, always_xy=True)


# -- the USSs ----------------------------------------------------------------------------
@dataclass
class Node:
    """One skylanes USS under attack."""

    name: str
    client: TestClient
    keys: dict[str, str]
    url: str

    def auth(self, who: str = "alice") -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[who]}"}

    def submit(self, departure: int, route: list[int], who: str = "alice") -> Any:
        return self.client.post(
            "/v1/operations",
            json={"path": {"departure": departure, "vertices": route}},
            headers=self.auth(who),
        )

    def request(self, body: dict[str, Any], who: str = "alice") -> Any:
        return self.client.post("/v1/operations", json=body, headers=self.auth(who))

    def end(self, op: str) -> Any:
        return self.client.patch(
            f"/v1/operations/{op}", json={"state": "ended"}, headers=self.auth()
        )

    def operations(self) -> list[dict[str, Any]]:
        r = self.client.get(
            "/v1/operations", params={"trajectory": "full"}, headers=self.auth("admin")
        )
        assert r.status_code == 200, r.text
        return list(r.json()["operations"])

    def live(self) -> dict[str, dict[str, Any]]:
        """The live operations, with their priorities (read from storage)."""
        engine = make_engine(self.url)
        try:
            with make_sessionmaker(engine)() as s:
                priority = {r.id: int(r.priority or 0) for r in s.scalars(select(OperationRow))}
        finally:
            engine.dispose()
        return {
            o["id"]: {**o, "priority": priority[o["id"]]}
            for o in self.operations()
            if o["state"] != "ended"
        }


@contextlib.contextmanager
def uss_node(
    name: str, url: str, net: Net, pem: str, private: str, *, fresh: bool = True, **over: Any
) -> Iterator[Node]:
    """A skylanes USS ``name`` on database ``url``, reached at ``https://NAME.example``."""
    keys = {}
    if fresh:
        keys = add_operators(
            url, {"admin": "admin", "alice": "operator", "bob": "operator", "fire": "authority"}
        )
    settings = settings_for(
        url,
        uss_public_key=pem,
        uss_base_url=f"https://{name}.example/skylanes",
        uss_audience=f"{name}.example",
        uss_manager=name,
        dss_base_url="https://dss.example",
        dss_auth="private_key",
        dss_private_key=private,
        **over,
    )
    app = create_app(settings, unit=UNIT, clock=FakeClock(), dss_http=net.http())
    with TestClient(app) as client:
        net.hosts[f"{name}.example"] = (client, "/skylanes")
        try:
            yield Node(name, client, keys, url)
        finally:
            net.hosts.pop(f"{name}.example", None)


# -- faults ------------------------------------------------------------------------------
@dataclass
class Fault:
    """Break the ``times`` next calls matching ``method`` and ``where`` (a URL part).

    ``how``: ``"503"`` (answered 503), ``"timeout"`` (no answer, nothing done), ``"lost"``
    (done, then the answer is lost: a read timeout), ``"409"`` (the DSS's refusal, naming
    the references the callable ``names`` gives).
    """

    method: str
    where: str
    how: str
    times: int = 1
    hits: int = 0
    names: Callable[[], list[dict[str, Any]]] | None = None


class FaultyNet(Net):
    """The tests' network, with faults."""

    def __init__(self, dss: FakeDss) -> None:
        super().__init__(dss)
        self.faults: list[Fault] = []
        self.calls: list[tuple[str, str, int | str]] = []
        self._lock = threading.Lock()

    def handle(self, request: httpx.Request) -> httpx.Response:
        url = str(request.url)
        fault = None
        with self._lock:
            for f in self.faults:
                if f.hits < f.times and request.method == f.method and f.where in url:
                    f.hits += 1
                    fault = f
                    break
        if fault is None:
            answer = super().handle(request)
            self.calls.append((request.method, url, answer.status_code))
            return answer
        self.calls.append((request.method, url, f"fault:{fault.how}"))
        if fault.how == "503":
            return httpx.Response(503, json={"message": "injected"})
        if fault.how == "409":
            assert fault.names is not None
            body = {"message": "injected", "missing_operational_intents": fault.names()}
            return httpx.Response(409, json=body)
        if fault.how == "timeout":
            msg = "injected: no answer"
            raise httpx.ReadTimeout(msg, request=request)
        assert fault.how == "lost"
        super().handle(request)  # (done by the DSS or the peer)
        msg = "injected: answer lost"
        raise httpx.ReadTimeout(msg, request=request)


@pytest.fixture
def private_pem(tmp_path: Path, keys: Any) -> str:
    path = tmp_path / "uss.key"
    path.write_bytes(
        keys[0].private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    return str(path)


@pytest.fixture
def dss(keys: Any) -> FakeDss:
    return FakeDss(keys[0].public_key())


@pytest.fixture
def net(dss: FakeDss) -> FaultyNet:
    return FaultyNet(dss)


@pytest.fixture
def urls(db_url: str, tmp_path: Path) -> tuple[str, str]:
    if not db_url.startswith("sqlite"):
        pytest.skip("two USSs of their own: each on a SQLite file")
    return db_url, f"sqlite:///{tmp_path / 'uss2.db'}"


@pytest.fixture
def pair(
    urls: tuple[str, str], net: FaultyNet, pem_file: str, private_pem: str
) -> Iterator[tuple[Node, Node]]:
    with (
        uss_node("uss1", urls[0], net, pem_file, private_pem) as a,
        uss_node("uss2", urls[1], net, pem_file, private_pem) as b,
    ):
        yield a, b


# -- the oracle --------------------------------------------------------------------------
@dataclass
class _Vol:
    shape: Polygon
    lower: float
    upper: float
    start: float  # seconds after EPOCH
    end: float


def _seconds(t: Any) -> float:
    return (StringBasedDateTime(t["value"]).datetime - EPOCH).total_seconds()


def _vols(extents: list[Any]) -> list[_Vol]:
    """Volume4Ds (as sent) in the map's projection, in seconds after EPOCH."""
    out = []
    for raw in extents:
        v = ImplicitDict.parse(json.loads(json.dumps(raw)), api.Volume4D)
        space = v.volume
        if space.get("outline_polygon") is not None:
            ring = [_TO_LOCAL.transform(p.lng, p.lat) for p in space.outline_polygon.vertices]
            shape = Polygon(ring)
        else:
            c = space.outline_circle
            x, y = _TO_LOCAL.transform(c.center.lng, c.center.lat)
            shape = Point(x, y).buffer(float(c.radius.value), 256)
        lower = float(space.altitude_lower.value) if space.get("altitude_lower") else -1e9
        upper = float(space.altitude_upper.value) if space.get("altitude_upper") else 1e9
        start = _seconds(v.time_start) if v.get("time_start") else -1e18
        end = _seconds(v.time_end) if v.get("time_end") else 1e18
        out.append(_Vol(shape, lower, upper, start, end))
    return out


def _samples(op: dict[str, Any]) -> list[tuple[float, float, float, float]]:
    """(seconds after EPOCH, x, y, WGS84 altitude) of the drone, SUB per step."""
    tr = op["trajectory"]
    t0, vs = tr["departure"]["step"], np.asarray(tr["vertices"])
    xyz = UNIT.xyz[vs]
    out = []
    for i in range(len(vs)):
        a = xyz[i]
        b = xyz[i + 1] if i + 1 < len(vs) else a
        for k in range(SUB if i + 1 < len(vs) else 1):
            f = k / SUB
            p = a + f * (b - a)
            out.append((t0 + i + f, float(p[0]), float(p[1]), float(p[2]) + OFFSET))
    return out


def _inside(s: tuple[float, float, float, float], vols: list[_Vol], margin: float) -> bool:
    t, x, y, z = s
    disk = Point(x, y).buffer(margin - TOL, 64)
    return any(
        v.start <= t <= v.end
        and v.lower <= z - margin + TOL
        and z + margin - TOL <= v.upper
        and v.shape.contains(disk)
        for v in vols
    )


def _near(s: tuple[float, float, float, float], vols: list[_Vol], margin: float) -> bool:
    t, x, y, z = s
    return any(
        v.start <= t <= v.end
        and v.lower < z + margin - TOL
        and z - margin + TOL < v.upper
        and v.shape.distance(Point(x, y)) < margin - TOL
        for v in vols
    )


@dataclass
class Peer:
    """What the oracle knows of a reference's intent: its priority and state."""

    priority: int
    state: str


@dataclass
class Oracle:
    dss: FakeDss
    nodes: list[Node]
    local_only: set[str] = field(default_factory=set)
    peers: dict[str, Peer] = field(default_factory=dict)  # (references of foreign USSs)

    def _peer_of(self, ref: _Ref) -> Peer:
        if ref.id in self.peers:
            return self.peers[ref.id]
        for n in self.nodes:
            if n.name == ref.manager:
                for op_id, o in n.live().items():
                    if entity_id(op_id, n.name) == ref.id:
                        return Peer(int(o.get("priority") or 0), ref.state)
        return Peer(101, ref.state)  # (unknown: respected by everyone)

    def references(self) -> list[str]:
        """Live operations without a reference holding them, and orphan references."""
        bad = []
        for n in self.nodes:
            live = n.live()
            mine = {r.id for r in self.dss.refs.values() if r.manager == n.name}
            eids = {entity_id(op, n.name): op for op in live}
            for eid, op in eids.items():
                ref = self.dss.refs.get(eid)
                if ref is None:
                    if n.name not in self.local_only:
                        bad.append(f"{n.name}:{op} has no reference")
                    continue
                vols = _vols(ref.body.get("extents") or [])
                out = [s for s in _samples(live[op]) if not _inside(s, vols, UNIT.d / 2)]
                if out:
                    span = (min(v.start for v in vols), max(v.end for v in vols)) if vols else ()
                    bad.append(
                        f"{n.name}:{op}: reference (v{ref.version}, {span}) misses it at {out[:3]}"
                    )
            bad += [f"{n.name}: orphan reference {e}" for e in sorted(mine - set(eids))]
        return bad

    def trespasses(self) -> list[str]:
        """Flights within d / 2 of a peer's volume they must respect."""
        bad = []
        for n in self.nodes:
            for op, o in n.live().items():
                ours = int(o.get("priority") or 0)
                samples = _samples(o)
                for ref in list(self.dss.refs.values()):
                    if ref.manager == n.name:
                        continue
                    peer = self._peer_of(ref)
                    if peer.priority < ours and peer.state == "Accepted":
                        continue  # (F3548 lets a higher priority through a lower)
                    vols = _vols(ref.body.get("extents") or [])
                    hits = [s for s in samples if _near(s, vols, UNIT.d / 2)]
                    if hits:
                        bad.append(f"{n.name}:{op} enters {ref.manager}'s {ref.id} at {hits[:2]}")
        return bad

    def conflicts(self) -> int:
        trajectories = {}
        for n in self.nodes:
            for op, o in n.live().items():
                tr = o["trajectory"]
                trajectories[f"{n.name}:{op}"] = Trajectory(
                    tr["departure"]["step"], tr["vertices"], tr["ground"]
                )
        return separation_violations(UNIT, trajectories)

    def check(self) -> None:
        problems = [*self.references(), *self.trespasses()]
        assert problems == [], problems
        assert self.conflicts() == 0


def _held(node: Node) -> Trajectory:
    (o,) = node.live().values()
    tr = o["trajectory"]
    return Trajectory(tr["departure"]["step"], tr["vertices"], tr["ground"])


# -- attacks -----------------------------------------------------------------------------
def test_the_oracle_sees_a_missing_reference_and_a_trespass(pair, dss):
    """The oracle is not blind: it finds a deleted reference and a flight in a volume."""
    a, b = pair
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    oracle = Oracle(dss, [a, b])
    oracle.check()
    eid = entity_id(first.json()["id"], "uss1")
    ref = dss.refs.pop(eid)
    assert oracle.references() == [f"uss1:{first.json()['id']} has no reference"]
    # uss1's reference, as if uss2 held it: uss1's own flight is inside it
    dss.refs[eid] = _Ref(eid, "uss2", 1, "x" * 20, "Accepted", "", ref.extents, ref.body)
    assert oracle.trespasses()
    assert oracle.references()  # (and uss1's operation has no reference of its own)


def test_concurrent_requests_on_two_usss_into_one_crossing(pair, dss):
    a, b = pair
    answers: list[Any] = []
    lock = threading.Lock()

    def go(n: Node, departure: int, route: list[int]) -> None:
        r = n.submit(departure, route)
        with lock:
            answers.append(r)

    jobs = [
        (a, 20, ROUTE),
        (b, 20, ACROSS),
        (a, 21, ACROSS),
        (b, 21, ROUTE),
        (a, 22, ROUTE[::-1]),
        (b, 22, ACROSS[::-1]),
    ]
    threads = [threading.Thread(target=go, args=job) for job in jobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(answers) == len(jobs)
    assert all(r.status_code in (201, 409, 503) for r in answers), [r.text for r in answers]
    assert any(r.status_code == 201 for r in answers)
    Oracle(dss, [a, b]).check()


# Every call a USS makes, and a fault at each: the promise holds whatever fails.
CALLS = {
    "query": ("POST", "/operational_intent_references/query"),
    "put": ("PUT", "/operational_intent_references/"),
    "delete": ("DELETE", "/operational_intent_references/"),
    "details": ("GET", "/uss/v1/operational_intents/"),
    "notify": ("POST", "/uss/v1/operational_intents"),
}


@pytest.mark.parametrize("how", ["503", "timeout", "lost"])
@pytest.mark.parametrize("call", sorted(CALLS))
def test_a_fault_at_each_call_keeps_the_promise_and_restart_agrees(
    call, how, urls, net, dss, pem_file, private_pem
):
    method, where = CALLS[call]
    with (
        uss_node("uss1", urls[0], net, pem_file, private_pem) as a,
        uss_node("uss2", urls[1], net, pem_file, private_pem) as b,
    ):
        first = a.submit(12, ROUTE)
        assert first.status_code == 201, first.text
        dep = _meeting(_held(a))
        net.faults.append(Fault(method, where, how))
        answers = [b.submit(dep, ACROSS), b.submit(dep + 1, ACROSS[::-1])]
        answers.append(a.end(first.json()["id"]))
        answers.append(b.submit(dep, ACROSS))
        for r in answers:
            assert r.status_code in (200, 201, 409, 503), r.text
        oracle = Oracle(dss, [a, b])
        assert oracle.trespasses() == []
        assert oracle.conflicts() == 0
        # every acknowledged approval has its reference (a lost DELETE may leave one
        # behind for the next sync: judged after the restart)
        for r in answers:
            if r.status_code == 201:
                assert entity_id(r.json()["id"], "uss2") in dss.refs, (call, how, r.text)
    # a restart of each in turn (the other one up) on the same database: the DSS agrees
    # with storage
    with uss_node("uss2", urls[1], net, pem_file, private_pem, fresh=False) as b2:
        b2.keys = b.keys
        with uss_node("uss1", urls[0], net, pem_file, private_pem, fresh=False) as a2:
            a2.keys = a.keys
            Oracle(dss, [a2, b2]).check()


def test_a_dss_that_answers_409_again_and_again_approves_nothing(pair, dss, net):
    a, b = pair
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    eid = entity_id(first.json()["id"], "uss1")

    def names() -> list[dict[str, Any]]:
        return [dss._reference(dss.refs[eid], "uss2")]

    net.faults.append(Fault("PUT", "/operational_intent_references/", "409", 50, names=names))
    r = b.submit(40, ACROSS)  # (after uss1's flight: nothing of it in the way)
    assert r.status_code in (409, 503), r.text
    assert b.live() == {}
    assert [x for x in dss.refs.values() if x.manager == "uss2"] == []
    Oracle(dss, [a, b]).check()


def test_two_operations_of_one_uss_whose_intents_meet_are_both_approved(pair, dss):
    """F3548's key holds every intersecting intent's OVN, ours too (InterUSS's DSS names
    ours when missing); two flights of one USS along one street, one step (d) apart, do not
    conflict but their envelopes meet."""
    a, b = pair
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    second = a.submit(13, ROUTE)
    assert second.status_code == 201, second.text
    Oracle(dss, [a, b]).check()
    # and uss1 never holds one of its own intents as a peer's
    zones = a.client.get("/v1/zones", headers=a.auth("fire")).json()["zones"]
    own = {entity_id(r.json()["id"], "uss1") for r in (first, second)}
    assert not [z["id"] for z in zones if any(e in z["id"] for e in own)]


def test_a_lost_answer_to_a_put_does_not_block_the_same_flight_again(pair, dss, net):
    a, b = pair
    net.faults.append(Fault("PUT", "/operational_intent_references/", "lost"))
    r = a.submit(12, ROUTE)
    assert r.status_code == 503, r.text
    assert a.live() == {}
    assert len(dss.refs) == 1  # (the DSS took it; uss1 never heard)
    again = a.submit(12, ROUTE)
    assert again.status_code == 201, again.text
    Oracle(dss, [a, b]).check()  # (and the orphan is gone before any restart)


def test_an_agreement_between_the_put_and_the_commit_keeps_the_reference(pair, dss, monkeypatch):
    """Another request's sync while an approval is between its PUT and its commit: the
    reference of the operation about to be stored is not an orphan to delete."""
    a, b = pair
    uss = a.client.app.state.uss
    real = uss._stored

    def stored(values: Any) -> Any:
        uss.dss.sync()  # (another request's agreement, meanwhile)
        return real(values)

    monkeypatch.setattr(uss, "_stored", stored)
    r = a.submit(12, ROUTE)
    assert r.status_code == 201, r.text
    assert entity_id(r.json()["id"], "uss1") in dss.refs
    Oracle(dss, [a, b]).check()


def test_an_orphan_reference_is_deleted_at_start_up_while_a_peer_is_down(
    urls, net, dss, pem_file, private_pem
):
    with uss_node("uss2", urls[1], net, pem_file, private_pem) as b:
        assert b.submit(40, ACROSS).status_code == 201
        with uss_node("uss1", urls[0], net, pem_file, private_pem) as a:
            net.faults.append(Fault("PUT", "/operational_intent_references/", "lost"))
            r = a.submit(12, ROUTE)
            assert r.status_code == 503, r.text
        keys = a.keys
    assert len(dss.refs) == 2  # (uss1's orphan, uss2's flight)
    # uss1 starts again while uss2 cannot be reached: its orphan must still go
    with uss_node("uss1", urls[0], net, pem_file, private_pem, fresh=False) as a2:
        a2.keys = keys
        assert Oracle(dss, [a2]).references() == []


def test_a_zone_that_reroutes_our_flight_updates_its_reference_before_it_answers(pair, dss):
    a, b = pair
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    # a fire on the street at (80, 40), after take-off: the flight is rerouted
    fire = square("fire", 70, 30, 90, 50, start=14, end=400, reason="fire").to_geojson()
    r = a.client.post("/v1/zones", json=fire, headers=a.auth("fire"))
    assert r.status_code == 201, r.text
    (o,) = a.live().values()
    assert o["trajectory"]["vertices"] != first.json()["trajectory"]["vertices"]
    Oracle(dss, [a, b]).check()  # (the reference holds the new trajectory already)


def test_a_peer_notification_that_reroutes_our_flight_updates_its_reference(pair, dss, db_url):
    a, b = pair
    street = {"waypoint_groups": [[vertex(0, 40)], [vertex(120, 40)]], "earliest_departure": 30}
    low = b.request(street)
    assert low.status_code == 201, low.text
    _allow(db_url, "alice", 90)
    high = a.request({**street, "priority": 90})
    assert high.status_code == 201, high.text
    Oracle(dss, [a, b]).check()


class FakePeer:
    """A third USS of the tests' own (``uss3``): its intents in the DSS, its details served."""

    def __init__(self, dss: FakeDss, net: FaultyNet, oracle: Oracle) -> None:
        self.dss, self.oracle = dss, oracle
        self.details: dict[str, dict[str, Any]] = {}
        app = FastAPI()

        @app.get("/uss/v1/operational_intents/{entityid}")
        def details(entityid: str) -> Response:
            body = self.details.get(entityid)
            if body is None:
                return Response(b'{"message": "none"}', 404, media_type="application/json")
            return Response(json.dumps(body).encode(), media_type="application/json")

        @app.post("/uss/v1/operational_intents")
        def notified() -> Response:
            return Response(status_code=204)

        self.client = TestClient(app)
        net.hosts["uss3.example"] = (self.client, "")

    def publish(
        self, op: str, t0: int, route: list[int], version: int, priority: int, state: str
    ) -> str:
        eid, body = peer_intent(
            op, t0, route, version=version, manager="uss3", priority=priority, state=state
        )
        intent = body["operational_intent"]
        ref = intent["reference"]
        ref["ovn"] = f"{eid}_{uuid.uuid4().hex}"
        ref["uss_base_url"] = "https://uss3.example"
        self.details[eid] = {"operational_intent": intent}
        volumes = intent["details"].get("volumes") or []
        extents = [_volume(ImplicitDict.parse(v, api.Volume4D)) for v in volumes]
        self.dss.refs[eid] = _Ref(
            eid,
            "uss3",
            int(ref["version"]),
            ref["ovn"],
            ref["state"],
            "https://uss3.example",
            extents,
            {"extents": volumes},
        )
        self.oracle.peers[eid] = Peer(priority, ref["state"])
        return eid


@pytest.mark.parametrize(
    ("first", "then"),
    [
        pytest.param((10, "accepted"), (60, "accepted"), id="raised"),
        pytest.param((10, "accepted"), (10, "activated"), id="activated"),
        pytest.param((50, "accepted"), (50, "accepted"), id="equal"),
        pytest.param((60, "accepted"), (10, "accepted"), id="lowered"),
    ],
)
def test_a_peer_that_changes_its_priority_or_state_between_versions(
    first, then, urls, net, dss, pem_file, private_pem
):
    with uss_node("uss1", urls[0], net, pem_file, private_pem) as a:
        _allow(urls[0], "alice", 90)
        oracle = Oracle(dss, [a])
        peer = FakePeer(dss, net, oracle)
        peer.publish("p1", 30, ROUTE, 0, *first)
        street = {
            "waypoint_groups": [[vertex(0, 40)], [vertex(120, 40)]],
            "earliest_departure": 30,
            "priority": 50,
        }
        r = a.request(street)
        assert r.status_code in (201, 409), r.text
        oracle.check()
        peer.publish("p1", 30, ROUTE, 1, *then)
        again = a.request({**street, "earliest_departure": 31})
        assert again.status_code in (201, 409), again.text
        oracle.check()


def _street(priority: int, departure: int = 30) -> dict[str, Any]:
    return {
        "waypoint_groups": [[vertex(0, 40)], [vertex(120, 40)]],
        "earliest_departure": departure,
        "priority": priority,
    }


def test_preemption_across_usss_when_the_notification_is_lost(pair, dss, net, urls):
    """uss1 plans through uss2's lower intent; uss2 never hears of it (its notification
    fails): F3548 lets the subscriber read it later, but until then two approved flights
    conflict, unless uss2 learns before its flight is at stake."""
    a, b = pair
    low = b.request(_street(0))
    assert low.status_code == 201, low.text
    _allow(urls[0], "alice", 90)
    net.faults.append(Fault("POST", "uss2.example/skylanes/uss/v1/operational_intents", "503"))
    high = a.request(_street(90))
    assert high.status_code == 201, high.text
    assert any(c[2] == "fault:503" for c in net.calls)
    interim = Oracle(dss, [a, b])
    assert interim.references() == []
    assert interim.conflicts() == 0, "uss2's flight, not told, conflicts with uss1's"
    # uss2 learns at its next request (the DSS holds uss1's reference)
    assert b.request(_street(0, 80)).status_code in (201, 409)
    Oracle(dss, [a, b]).check()


def test_a_notification_a_peer_misses_for_a_while_is_sent_again_until_it_answers(
    pair, dss, net, urls
):
    """The peer down for several agreements: told by the first one after it is back."""
    a, b = pair
    low = b.request(_street(0))
    assert low.status_code == 201, low.text
    _allow(urls[0], "alice", 90)
    where = "uss2.example/skylanes/uss/v1/operational_intents"
    fault = Fault("POST", where, "timeout", 4)
    net.faults.append(fault)
    high = a.request(_street(90))
    assert high.status_code == 201, high.text
    coordinator = a.client.app.state.uss.dss
    assert coordinator.undelivered() == 1  # (kept, not dropped)
    while fault.hits < fault.times:  # (the monitor's passes while uss2 cannot be reached)
        coordinator.sync()
        assert coordinator.undelivered() == 1
    coordinator.sync()  # (uss2 back: the kept notification lands)
    assert coordinator.undelivered() == 0
    Oracle(dss, [a, b]).check()


def test_preemption_through_a_peer_intent_the_query_missed(pair, dss, urls):
    """uss2's intent, of a higher priority, is hidden from uss1's query (made just after
    it): uss1's preempting request is planned without it, stored, and only the DSS's 409
    tells of it. The flight acknowledged must not be inside uss2's volumes."""
    a, b = pair
    _allow(urls[1], "alice", 90)
    held = b.request(_street(90))
    assert held.status_code == 201, held.text
    dss.hide.add(entity_id(held.json()["id"], "uss2"))
    _allow(urls[0], "alice", 50)
    r = a.request(_street(50))
    assert r.status_code in (201, 409, 503), r.text
    oracle = Oracle(dss, [a, b])
    assert oracle.trespasses() == []
    assert oracle.conflicts() == 0
    if r.status_code == 201:  # (what was acknowledged is what is stored)
        (o,) = a.live().values()
        assert o["trajectory"]["departure"] == r.json()["trajectory"]["departure"]
        assert o["trajectory"]["vertices"] == r.json()["trajectory"]["vertices"]
    assert oracle.references() == []


def test_a_request_planned_again_after_a_409_registers_the_trajectory_it_stores(pair, dss):
    """Priority 0: the 409 names a peer's intent the query missed; the request planned
    again around it keeps its id and version 1, and its reference must show the new
    trajectory, not the first plan's."""
    a, b = pair
    held = b.request(_street(0))
    assert held.status_code == 201, held.text
    dss.hide.add(entity_id(held.json()["id"], "uss2"))
    r = a.request(_street(0))
    assert r.status_code == 201, r.text
    (o,) = a.live().values()
    assert o["trajectory"]["departure"] == r.json()["trajectory"]["departure"]
    Oracle(dss, [a, b]).check()


def test_a_zone_posted_on_one_uss_while_the_other_approves(pair, dss):
    a, b = pair
    assert a.submit(12, ROUTE).status_code == 201
    fire = square("fire", 70, 30, 90, 50, start=14, end=400, reason="fire").to_geojson()
    answers: list[Any] = []

    def post() -> None:
        answers.append(a.client.post("/v1/zones", json=fire, headers=a.auth("fire")))

    def ask(dep: int) -> None:
        answers.append(b.submit(dep, ACROSS))

    threads = [threading.Thread(target=post)] + [
        threading.Thread(target=ask, args=(d,)) for d in (13, 15, 17)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(answers) == 4
    oracle = Oracle(dss, [a, b])
    assert oracle.trespasses() == []
    assert oracle.conflicts() == 0


def test_a_failed_commit_whose_delete_fails_too_is_cleaned_up_by_the_next_sync(
    pair, dss, net, monkeypatch
):
    from sqlalchemy.exc import OperationalError

    a, b = pair
    uss = a.client.app.state.uss

    def fail(values: Any) -> Any:
        msg = "INSERT"
        raise OperationalError(msg, {}, Exception("disk gone"))

    monkeypatch.setattr(uss._commit, "store", fail)
    net.faults.append(Fault("DELETE", "/operational_intent_references/", "timeout"))
    r = a.submit(12, ROUTE)
    assert r.status_code >= 500, r.text
    monkeypatch.undo()
    assert len(dss.refs) == 1  # (registered, and its deletion failed)
    # the next approval over the same street syncs first: the orphan goes, the flight fits
    again = a.submit(12, ROUTE)
    assert again.status_code == 201, again.text
    Oracle(dss, [a, b]).check()


class _Order:
    """Which of two locks each thread holds when it takes the other: their orders seen."""

    def __init__(self) -> None:
        self.held = threading.local()
        self.seen: set[str] = set()

    def _names(self) -> set[str]:
        names: set[str] = getattr(self.held, "names", set())
        self.held.names = names
        return names

    @contextlib.contextmanager
    def taking(self, name: str, inner: Any) -> Iterator[Any]:
        names = self._names()
        self.seen |= {f"{other} -> {name}" for other in names}
        with inner as got:
            names.add(name)
            try:
                yield got
            finally:
                names.discard(name)


class _Lock:
    def __init__(self, order: _Order, name: str, lock: Any) -> None:
        self.order, self.name, self.lock = order, name, lock
        self._cm: list[Any] = []

    def __enter__(self) -> Any:
        cm = self.order.taking(self.name, self.lock)
        self._cm.append(cm)
        return cm.__enter__()

    def __exit__(self, *exc: object) -> None:
        self._cm.pop().__exit__(*exc)


def test_the_airspace_and_the_peers_lock_are_always_taken_in_one_order(pair, dss, urls):
    a, b = pair
    core = a.client.app.state.uss
    desk = a.client.app.state.f3548
    order = _Order()
    real_alone = core._alone

    @contextlib.contextmanager
    def alone() -> Iterator[int]:
        with order.taking("airspace", real_alone()) as now:
            yield now

    core._alone = alone
    desk._peers_lock = _Lock(order, "peers", desk._peers_lock)
    low = b.request(_street(0))  # (uss1 is told of it: a notification)
    assert low.status_code == 201, low.text
    assert b.request(_street(0, 60)).status_code == 201
    _allow(urls[0], "alice", 90)
    high = a.request(_street(90))  # (a preempting request, planned through uss2's)
    assert high.status_code == 201, high.text
    assert order.seen, "the locks were never nested: the attack saw nothing"
    assert not {"airspace -> peers", "peers -> airspace"} <= order.seen, order.seen


def test_a_preempting_request_the_dss_refuses_leaves_what_it_preempted(pair, dss, net, urls):
    a, b = pair
    low = a.request(_street(0))
    assert low.status_code == 201, low.text
    _allow(urls[0], "alice", 90)
    net.faults.append(Fault("PUT", "/operational_intent_references/", "503", 10))
    high = a.request(_street(90))
    assert high.status_code == 503, high.text
    net.faults.clear()
    live = a.live()
    assert list(live) == [low.json()["id"]]  # (the preempting one ended again)
    assert a.request(_street(0, 70)).status_code == 201  # (the DSS back: in agreement)
    Oracle(dss, [a, b]).check()
    kept = live[low.json()["id"]]  # (not moved for a request that was refused)
    assert kept["trajectory"]["departure"] == low.json()["trajectory"]["departure"]
    assert kept["trajectory"]["vertices"] == low.json()["trajectory"]["vertices"]


def test_the_peers_lock_refuses_to_be_taken_inside_the_airspace(pair):
    """The order is checked where the peers' lock is taken: an inversion fails at once."""
    a, _b = pair
    core = a.client.app.state.uss
    desk = a.client.app.state.f3548
    assert desk.passable(90) == ()  # (outside the airspace's lock: taken)
    with core.lock, pytest.raises(AssertionError, match="peers' lock"):
        desk.passable(90)
    with core._alone(), pytest.raises(AssertionError, match="peers' lock"):
        desk.held()


def test_a_subscriber_that_cannot_be_reached_costs_a_flush_one_call(pair, net):
    """Notifications kept for a subscriber that is down: one timeout per flush, not one
    per notification; all of them land once it answers again."""
    a, _b = pair
    coordinator = a.client.app.state.uss.dss
    sub = {"uss_base_url": "https://uss2.example/skylanes", "subscriptions": []}
    for _ in range(3):  # (deletions of intents uss2 never held: it takes them)
        coordinator._post([sub], {"operational_intent_id": str(uuid.uuid4())})
    net.faults.append(
        Fault("POST", "uss2.example/skylanes/uss/v1/operational_intents", "timeout", 9)
    )
    coordinator.flush()
    assert coordinator.undelivered() == 3
    coordinator.flush()
    assert net.faults[0].hits == 2  # (one call per flush)
    net.faults.clear()
    coordinator.flush()
    assert coordinator.undelivered() == 0
