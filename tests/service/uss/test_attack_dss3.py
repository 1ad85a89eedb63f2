"""Third attack on the DSS coordination: what a peer reads between our DSS call and our
commit, notifications sent again, a DSS that keeps answering 409 while a peer keeps
changing, two USSs preempting each other, and faults at a decision's edge.

The oracle is the first attack's (:class:`~.test_attack_dss.Oracle`: references hold the
live flights with ``d / 2``, no orphan, no flight near a peer volume it must respect,
:mod:`skylanes.verify` over both USSs), with a brute force over the stored rows
(:func:`_brute`) beside it.
"""

from __future__ import annotations

import json
import threading
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

from skylanes.conformance import graph_position
from skylanes.intents import entity_id
from skylanes.service import crud
from skylanes.service._f3548 import _tag
from skylanes.trajectory import Trajectory
from tests.zones.helpers import lonlat, square

from . import test_attack_dss as _attack
from .conftest import ACROSS, ROUTE, UNIT
from .conftest import node as vertex
from .fake_dss import FakeDss
from .test_attack_dss import Fault, FaultyNet, Node, Oracle, _street, uss_node
from .test_dss_updates import NOW, _crosses, _one, _through_new_only
from .test_peer_priority import _allow

if TYPE_CHECKING:
    from collections.abc import Callable

    import httpx

pair = _attack.pair
private_pem = _attack.private_pem
urls = _attack.urls


@pytest.fixture
def dss(keys: Any) -> FakeDss:
    return FakeDss(keys[0].public_key())


@pytest.fixture
def net(dss: FakeDss) -> FaultyNet:
    return FaultyNet(dss)


def _trajectories(nodes: list[Node]) -> dict[str, Trajectory]:
    out = {}
    for n in nodes:
        for op, o in n.live().items():
            tr = o["trajectory"]
            out[f"{n.name}:{op}"] = Trajectory(
                tr["departure"]["step"], tr["vertices"], tr["ground"]
            )
    return out


def _brute(nodes: list[Node]) -> list[tuple[str, str, float]]:
    """Every pair of stored flights closer than ``d`` at some of 8 instants per step."""
    sub = 8
    tracks = {}
    for name, tr in _trajectories(nodes).items():
        xyz = UNIT.xyz[np.asarray(tr.vertices)]
        t = tr.t0 + np.arange(len(xyz) - 1)[:, None] + np.arange(sub)[None, :] / sub
        f = (np.arange(sub) / sub)[None, :, None]
        pts = xyz[:-1, None, :] + f * (xyz[1:, None, :] - xyz[:-1, None, :])
        times = np.append(t.ravel(), tr.t0 + len(xyz) - 1)
        tracks[name] = (
            np.round(times * sub).astype(int),
            np.vstack([pts.reshape(-1, 3), xyz[-1:]]),
        )
    bad = []
    names = sorted(tracks)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            ta, pa = tracks[a]
            tb, pb = tracks[b]
            common, ia, ib = np.intersect1d(ta, tb, return_indices=True)
            if len(common):
                gap = np.linalg.norm(pa[ia] - pb[ib], axis=1).min()
                if gap < UNIT.d - 1e-6:
                    bad.append((a, b, float(gap)))
    return bad


def _check(dss: FakeDss, nodes: list[Node]) -> None:
    Oracle(dss, nodes).check()
    assert _brute(nodes) == []


def _replan_far_off(n: Node, op: str) -> Any:
    ((lon, lat),) = lonlat([0.0], [80.0])  # (the drone is far off its plan)
    body = {"position": {"lon": float(lon), "lat": float(lat), "altitude_m": 0.0}}
    return n.client.post(f"/v1/operations/{op}/replan", json=body, headers=n.auth("alice"))


def _details(n: Node, eid: str, caller: Node) -> Any:
    """GET our intent's details as the peer ``caller`` would."""
    coordinator = caller.client.app.state.uss.dss
    url = f"https://{n.name}.example/skylanes/uss/v1/operational_intents/{eid}"
    return coordinator._call("GET", url)


# -- 4. the details between our DSS update and our commit ---------------------------------
def test_the_details_between_a_replans_put_and_its_commit_match_the_new_ovn(pair, dss, net):
    """A peer that fetches our details after the DSS took a replan's new extents and OVN,
    and before it is stored, must not read the old trajectory under the new OVN: it would
    hold the new OVN in its key with the old volumes in force, and the DSS would let it
    plan through the new route."""
    a, b = pair
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    eid = entity_id(op, "uss1")
    assert b.submit(60, ACROSS).status_code == 201  # (uss2 knows uss1's intent)
    uss = a.client.app.state.uss
    ((lon, lat),) = lonlat([0.0], [80.0])
    position = tuple(graph_position(uss.unit, lon, lat, 0.0)[0].tolist())
    with uss.sessions() as s:
        row = crud.get_operation(s, operation_id=op)
    flight = uss.inflight.flight(row)
    new = uss.inflight._replan(uss.airspace.copy(), flight, NOW, position).trajectory
    dep, line = _through_new_only(new, old)
    seen: list[Any] = []
    put = uss.dss._put

    def put_then_the_peer(row: Any, **how: Any) -> Any:
        answer = put(row, **how)
        if row.id == op and row.trajectory_version == 2 and not seen:
            seen.append(_details(a, eid, b))  # (what a peer reads now)
            seen.append(json.loads(json.dumps(dss.refs[eid].body)))  # (what the DSS shows)
            # (uss2's notification to uss1 is lost: uss1 stores what it decided)
            net.faults.append(Fault("POST", "uss1.example/skylanes/uss/v1/operational", "503"))
            seen.append(b.submit(dep, line))  # (and a peer's flight through the new route)
        return answer

    uss.dss._put = put_then_the_peer
    try:
        r = _replan_far_off(a, op)
    finally:
        del uss.dss._put
    assert seen, "the replan was never shown to the DSS"
    assert r.status_code == 200, r.text
    assert _brute([a, b]) == []
    details = json.loads(seen[0].content)["operational_intent"]
    # (under the OVN the DSS holds now, the volumes it shows: the new route's)
    assert details["details"]["volumes"] == seen[1]["extents"]
    _check(dss, [a, b])
    assert seen[2].status_code == 409, "the peer was approved through the new route"


# -- 5. the details between our DSS create and our commit ---------------------------------
def test_a_peer_that_fetches_a_new_intent_before_it_is_stored_is_not_refused(pair, dss):
    """A peer's request whose learn meets our reference just created, before our commit:
    its GET of the details answered 404, its key lacked our OVN, the DSS answered 409 and
    the peer's request ended in 409 dss_conflict (a refusal while the airspace it asked
    for is free: ours is at another time)."""
    a, b = pair
    uss = a.client.app.state.uss
    put = uss.dss._put
    seen: list[Any] = []

    def put_then_the_peer(row: Any, **how: Any) -> Any:
        answer = put(row, **how)
        if not seen:
            seen.append(_details(a, entity_id(row.id, "uss1"), b))
            seen.append(b.submit(60, ACROSS))  # (far from ours in time)
        return answer

    uss.dss._put = put_then_the_peer
    try:
        first = a.submit(11, ROUTE)
    finally:
        del uss.dss._put
    assert first.status_code == 201, first.text
    assert seen[0].status_code == 200, seen[0].text
    assert seen[1].status_code == 201, seen[1].text
    _check(dss, [a, b])


# -- 3. notifications sent again ------------------------------------------------------------
class HookNet(FaultyNet):
    """The faulty network, running a callable (in a thread, joined) before the first
    call matching ``hook``; faults the callable arms apply to the call it preceded."""

    def __init__(self, dss: FakeDss) -> None:
        super().__init__(dss)
        self.hook: tuple[str, str, Callable[[], None]] | None = None

    def handle(self, request: httpx.Request) -> httpx.Response:
        hook = self.hook
        if hook is not None and request.method == hook[0] and hook[1] in str(request.url):
            self.hook = None
            t = threading.Thread(target=hook[2])
            t.start()
            t.join(60)
            assert not t.is_alive(), "the hook hung"
        return super().handle(request)


@pytest.fixture
def hooknet(dss: FakeDss) -> HookNet:
    return HookNet(dss)


@pytest.fixture
def hooked(urls, hooknet, pem_file, private_pem):
    with (
        uss_node("uss1", urls[0], hooknet, pem_file, private_pem) as a,
        uss_node("uss2", urls[1], hooknet, pem_file, private_pem) as b,
    ):
        yield a, b


TO_USS2 = "uss2.example/skylanes/uss/v1/operational_intents"


def _subscribe_everyone(dss: FakeDss) -> None:
    """Every USS with a reference subscribed to the whole map (explicitly)."""
    everyone = dss._subscribers

    def all_of_them(extents: list[Any], caller: str) -> list[dict[str, Any]]:
        every = [r.extents for r in dss.refs.values()]
        return everyone([v for e in every for v in e] + extents, caller)

    dss._subscribers = all_of_them  # type: ignore[method-assign]


def _subscribed_pair(dss: FakeDss, a: Node, b: Node) -> tuple[str, str]:
    """uss1's flight along the street, uss2's across later; uss2 subscribed to the whole
    map (an explicit subscription: every change is told to it)."""
    _subscribe_everyone(dss)
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    second = b.submit(60, ACROSS)
    assert second.status_code == 201, second.text
    return first.json()["id"], entity_id(first.json()["id"], "uss1")


@pytest.mark.parametrize("meanwhile", ["ended", "replanned"])
def test_a_notification_kept_for_a_retry_is_not_sent_after_a_newer_one(
    hooked, dss, hooknet, meanwhile
):
    """uss1's notification of a reroute to uss2 times out; meanwhile (another request's
    agreement) the flight ends, or is replanned, and that reaches uss2. The reroute's
    notification, kept to be sent again, must not be: sent, it put a deleted intent back
    in force at uss2 (zones of a flight no one flies, until uss2's next look at the DSS),
    or an old version's volumes in place of the current ones (failed before, both)."""
    a, b = hooked
    op, eid = _subscribed_pair(dss, a, b)
    coordinator = a.client.app.state.uss.dss

    def change_meanwhile() -> None:
        if meanwhile == "ended":
            assert a.end(op).status_code == 200  # (its deletion is delivered to uss2)
        else:
            r = _replan_far_off(a, op)
            assert r.status_code == 200, r.text
            assert r.json()["outcome"] != "unchanged"
        hooknet.faults.append(Fault("POST", TO_USS2, "timeout"))  # (the reroute's, lost)

    hooknet.hook = ("POST", TO_USS2, change_meanwhile)
    fire = square("fire", 70, 30, 90, 50, start=14, end=400, reason="fire").to_geojson()
    r = a.client.post("/v1/zones", json=fire, headers=a.auth("fire"))
    assert r.status_code == 201, r.text
    assert hooknet.hook is None, "uss2 was never notified"
    coordinator.flush()  # (the next agreement sends what was kept)
    held = b.client.app.state.f3548.held()
    if meanwhile == "ended":
        assert eid not in dss.refs
        assert eid not in held, "a deleted intent is in force again at uss2"
    else:
        tag = _tag(dss.refs[eid].ovn)
        assert held[eid], held
        assert all(f".{tag}." in z for z in held[eid]), "an old version is in force at uss2"
    assert coordinator.undelivered() == 0
    _check(dss, [a, b])


# -- 1. a DSS that answers 409 while a peer keeps changing --------------------------------
class RepeatNet(FaultyNet):
    """Runs ``hook`` (in a thread, joined) before each of the next ``times`` calls
    matching ``method`` and ``where``; calls the hook makes run no hook."""

    def __init__(self, dss: FakeDss) -> None:
        super().__init__(dss)
        self.hook: tuple[str, str, Callable[[httpx.Request], None]] | None = None
        self.times = 0
        self.ran = 0
        self._busy = threading.Lock()

    def handle(self, request: httpx.Request) -> httpx.Response:
        hook = self.hook
        if (
            hook is not None
            and self.ran < self.times
            and request.method == hook[0]
            and hook[1] in str(request.url)
            and self._busy.acquire(blocking=False)
        ):
            try:
                self.ran += 1
                t = threading.Thread(target=hook[2], args=(request,))
                t.start()
                t.join(60)
                assert not t.is_alive(), "the hook hung"
            finally:
                self._busy.release()
        return super().handle(request)


@pytest.fixture
def repeat(dss: FakeDss) -> RepeatNet:
    return RepeatNet(dss)


@pytest.mark.parametrize("changes", [2, 3])
def test_a_peer_that_changes_before_each_of_our_puts(
    urls, repeat, dss, pem_file, private_pem, changes
):
    """Before each of uss1's PUTs, uss2 approves one more flight on the street: the DSS
    answers 409 naming it each time. Twice: the third PUT goes through, and the 201 is
    what is stored, in its reference. Three times: 409 dss_conflict, nothing stored, no
    reference left, and what uss2 approved stands beside nothing of uss1's."""
    with (
        uss_node("uss1", urls[0], repeat, pem_file, private_pem) as a,
        uss_node("uss2", urls[1], repeat, pem_file, private_pem) as b,
    ):
        approved: list[Any] = []

        def peer_changes(request: httpx.Request) -> None:
            # (uss2 approves a flight along the street one step before the one uss1 is
            # about to put in the DSS: their extents meet)
            extents = json.loads(request.content)["extents"]
            start = min(_attack._seconds(v["time_start"]) for v in extents)
            approved.append(b.submit(round(start) - 1, ROUTE))

        repeat.hook = ("PUT", "dss.example/dss/v1/operational_intent_references/", peer_changes)
        repeat.times = changes
        r = a.request(_street(0))
        assert [x.status_code for x in approved] == [201] * changes, [x.text for x in approved]
        if changes < 3:
            assert r.status_code == 201, r.text
            stored = a.live()[r.json()["id"]]["trajectory"]
            for k in ("departure", "vertices", "ground"):
                assert stored[k] == r.json()["trajectory"][k]
        else:
            assert r.status_code == 409, r.text
            assert r.json()["reason"] == "dss_conflict"
            assert a.live() == {}
            assert not [x for x in dss.refs.values() if x.manager == "uss1"]
        a.client.app.state.uss.dss.sync()
        _check(dss, [a, b])


# -- 6. faults at a decision's edge with the DSS ----------------------------------------------
def test_a_commit_that_raises_after_it_succeeded_is_answered_as_stored(pair, dss, net):
    """The DSS took the reference, the commit stored the row and then raised (a
    connection lost during COMMIT): the answer is the 201 of what is stored, its
    reference in the DSS, and uss2, subscribed, is told of it."""
    from sqlalchemy.exc import OperationalError

    a, b = pair
    _subscribe_everyone(dss)
    assert b.submit(40, ACROSS).status_code == 201  # (uss2's flight: a subscriber)
    uss = a.client.app.state.uss
    store = uss._commit.store

    def store_then_raise(values: Any) -> Any:
        store(values)
        msg = "COMMIT"
        raise OperationalError(msg, None, Exception("connection lost"))

    uss._commit.store = store_then_raise
    try:
        r = a.submit(12, ROUTE)
    finally:
        del uss._commit.store
    assert r.status_code == 201, r.text
    assert r.json()["id"] in a.live()
    eid = entity_id(r.json()["id"], "uss1")
    assert eid in dss.refs
    assert eid in b.client.app.state.f3548.held()  # (told: in force at uss2)
    _check(dss, [a, b])


def test_a_kill_between_the_dss_put_and_the_commit_then_a_restart(
    urls, net, dss, pem_file, private_pem
):
    """uss1 dies after the DSS took the reference and before its commit (nothing after
    the PUT runs: no delete). At its restart, the reference without an operation behind
    it is deleted, and the same flight is approved again."""
    with uss_node("uss2", urls[1], net, pem_file, private_pem) as b:
        assert b.submit(40, ACROSS).status_code == 201
        with uss_node("uss1", urls[0], net, pem_file, private_pem) as a:
            uss = a.client.app.state.uss

            def killed(values: Any) -> Any:
                msg = "killed"  # (the process ends here: nothing more runs)
                raise RuntimeError(msg)

            uss._stored = killed
            uss.dss.unstored = lambda operation: None  # (never run)
            with pytest.raises(RuntimeError, match="killed"):
                a.submit(12, ROUTE)
            assert len([r for r in dss.refs.values() if r.manager == "uss1"]) == 1
            keys = a.keys
        with uss_node("uss1", urls[0], net, pem_file, private_pem, fresh=False) as a2:
            a2.keys = keys
            assert a2.live() == {}
            assert not [r for r in dss.refs.values() if r.manager == "uss1"]
            again = a2.submit(12, ROUTE)
            assert again.status_code == 201, again.text
            _check(dss, [a2, b])


def test_a_replans_put_whose_answer_is_lost(pair, dss, net):
    """The DSS took the replan's new extents under an OVN uss1 never heard of: 503, the
    old plan stays. Until uss1's reference agrees again, a peer is never approved
    through the old plan (which is what is flown); the next agreement (the monitor's
    pass) brings the reference back to what is stored: before, it was never put back
    (storage and what uss1 knew agreed, at version 1), and the DSS showed the route not
    flown, missing the one flown (a peer querying only where uss1 flies would not even
    see it)."""
    a, b = pair
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op, old = _one(a)
    net.faults.append(Fault("PUT", "dss.example/dss/v1/operational_intent_references/", "lost"))
    r = _replan_far_off(a, op)
    assert r.status_code == 503, r.text
    now = _one(a)[1]
    assert (now.t0, now.vertices.tolist()) == (old.t0, old.vertices.tolist())
    # a peer asking for the old plan's space, where the drone is still flying
    dep = next(t for t in range(11, 40) if _crosses(Trajectory(t, ACROSS), old))
    peer = b.submit(dep, ACROSS)
    assert peer.status_code == 409, peer.text
    a.client.app.state.uss.dss.sync()  # (the monitor's next pass)
    _check(dss, [a, b])


# -- 2. two USSs preempting each other at once ------------------------------------------------
def _cross(priority: int, departure: int = 30) -> dict[str, Any]:
    return {
        "waypoint_groups": [[vertex(80, 0)], [vertex(80, 120)]],
        "earliest_departure": departure,
        "priority": priority,
    }


def _ask(answers: dict[str, Any], n: Node, body: dict[str, Any]) -> None:
    answers[n.name] = n.request(body)


@pytest.mark.parametrize(("rounds", "lost"), [(1, False), (2, False), (1, True)])
def test_two_usss_preempting_each_other_at_once(pair, dss, net, urls, rounds, lost):
    """Each USS holds a priority-0 flight; at once, each asks for a priority-90 flight
    through the other's (uss1 across, uss2 along the street), each notifying the other
    while the other decides. Neither hangs (every request answers within the join's
    timeout), equal priorities never conflict, and the oracle holds over both (with
    ``lost``, the first notification each way is lost: sent again by the agreements)."""
    a, b = pair
    _allow(urls[0], "alice", 90)
    _allow(urls[1], "alice", 90)
    for k in range(rounds):
        dep = 30 + 20 * k
        assert a.request(_street(0, dep), who="bob").status_code == 201
        low = b.request(_cross(0, dep), who="bob")
        assert low.status_code == 201, low.text
        answers: dict[str, Any] = {}

        threads = [
            threading.Thread(target=_ask, args=(answers, a, _cross(90, dep)), daemon=True),
            threading.Thread(target=_ask, args=(answers, b, _street(90, dep)), daemon=True),
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert not any(t.is_alive() for t in threads), "a USS hangs (deadlock)"
        for name, r in answers.items():
            assert r.status_code in (201, 409, 503), (name, r.text)
        assert all(f.hits == f.times for f in net.faults), net.faults  # (both lost)
        for n in (a, b):
            n.client.app.state.uss.dss.sync()
        assert all(n.client.app.state.uss.dss.undelivered() == 0 for n in (a, b))
        _check(dss, [a, b])


# -- the details fetched again -----------------------------------------------------------------
def test_a_peer_intent_known_at_its_dss_version_is_not_fetched_again(pair, dss, net):
    """uss2's requests, one after another, while uss1's intent does not change: its
    details are fetched once. (The version uss2 kept was that of the details, the
    trajectory's version less one, never the DSS's: every look at the DSS fetched every
    peer's intent again, one GET per peer intent and request.)"""
    a, b = pair
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    eid = entity_id(first.json()["id"], "uss1")
    for dep in (60, 70, 80):
        assert b.submit(dep, ACROSS).status_code == 201
    r = a.client.patch(
        f"/v1/operations/{first.json()['id']}", json={"state": "activated"}, headers=a.auth()
    )  # (a new state: the DSS's version is one more, the trajectory's is not)
    assert r.status_code == 200, r.text
    assert dss.refs[eid].state == "Activated"
    for dep in (90, 100, 110):
        assert b.submit(dep, ACROSS).status_code == 201
    gets = [c for c in net.calls if c[0] == "GET" and c[1].endswith(f"/operational_intents/{eid}")]
    assert len(gets) <= 2, (len(gets), dss.refs[eid].version)
    _check(dss, [a, b])


def test_a_notification_in_flight_is_not_overtaken_by_the_next_one(hooked, dss, hooknet):
    """A reroute's notification to uss2 is in flight when the flight is replanned and
    that is notified (another request's flush): the replan's must be taken after it.
    Before, two flushes sent with no order between them, the reroute's arrived last, and
    uss2 put the older version's volumes in force as current (until its next look at
    the DSS)."""
    a, b = hooked
    op, eid = _subscribed_pair(dss, a, b)

    def replan_meanwhile() -> None:  # (another request's agreement, sent and taken first)
        r = _replan_far_off(a, op)
        assert r.status_code == 200, r.text
        assert r.json()["outcome"] != "unchanged"

    hooknet.hook = ("POST", TO_USS2, replan_meanwhile)
    fire = square("fire", 70, 30, 90, 50, start=14, end=400, reason="fire").to_geojson()
    r = a.client.post("/v1/zones", json=fire, headers=a.auth("fire"))
    assert r.status_code == 201, r.text
    assert hooknet.hook is None, "uss2 was never notified"
    held = b.client.app.state.f3548.held()
    tag = _tag(dss.refs[eid].ovn)
    assert all(f".{tag}." in z for z in held[eid]), "an old version is in force at uss2"
