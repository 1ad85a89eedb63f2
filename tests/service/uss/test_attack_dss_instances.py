"""Two servers of one USS on one PostgreSQL database, both coordinating through one DSS,
with a peer USS beside them.

The oracle is the first DSS attack's (:class:`~.test_attack_dss.Oracle`: every live flight
held by its reference, no orphan reference, no trespass, :mod:`skylanes.verify` over both
USSs) with the third attack's brute force over the stored rows (:func:`_check`); the
stored rows are read from the database, whichever server stored them.
"""

from __future__ import annotations

import contextlib
import json
from typing import TYPE_CHECKING, Any

import pytest

from skylanes.intents import entity_id
from skylanes.trajectory import Trajectory
from tests.service.helpers import separation_violations

from .conftest import ACROSS, ROUTE, UNIT, peer_intent, token
from .conftest import node as vertex
from .fake_dss import FakeDss
from .test_attack_dss import FaultyNet, Node, private_pem, uss_node
from .test_attack_dss3 import _check, _details, _replan_far_off
from .test_dss_updates import _crosses
from .test_peer_priority import _allow

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

__all__ = ["private_pem"]  # (a fixture)


@pytest.fixture
def dss(keys: Any) -> FakeDss:
    return FakeDss(keys[0].public_key())


@pytest.fixture
def net(dss: FakeDss) -> FaultyNet:
    return FaultyNet(dss)


@pytest.fixture
def shared_db(postgres_url: str) -> str:
    from tests.service.conftest import new_postgres_database

    return new_postgres_database(postgres_url)


@contextlib.contextmanager
def _second(name: str, url: str, net: FaultyNet, pem: str, private: str, keys: Any) -> Any:
    """Another server of USS ``name`` on ``url``; the peers keep reaching the first."""
    first = net.hosts[f"{name}.example"]
    with uss_node(name, url, net, pem, private, fresh=False) as n:
        net.hosts[f"{name}.example"] = first
        yield Node(name, n.client, keys, url)
    net.hosts[f"{name}.example"] = first


@pytest.fixture
def trio(
    shared_db: str, tmp_path: Path, net: FaultyNet, pem_file: str, private_pem: str
) -> Iterator[tuple[Node, Node, Node]]:
    """Servers ``a`` and ``b`` of uss1 (one database), and the peer uss2 (its own)."""
    peer_url = f"sqlite:///{tmp_path / 'uss2.db'}"
    with (
        uss_node("uss1", shared_db, net, pem_file, private_pem, sync_poll_s=0.1) as a,
        _second("uss1", shared_db, net, pem_file, private_pem, a.keys) as b,
        uss_node("uss2", peer_url, net, pem_file, private_pem) as p,
    ):
        yield a, b, p


def _reach(net: FaultyNet, n: Node) -> None:
    """Let the peers reach server ``n`` of its USS."""
    net.hosts[f"{n.name}.example"] = (n.client, "/skylanes")


def _uss(n: Node) -> Any:
    return n.client.app.state.uss  # type: ignore[attr-defined]


def _desk(n: Node) -> Any:
    return _uss(n).dss._desk


# -- 1. a peer asks the server that did not approve ---------------------------------------
@pytest.mark.xfail(
    strict=True,
    reason=(
        "a server knows only the OVNs of the references it put itself (Coordinator._mine):"
        " the details of another server's intent carry an OVN made up from the stored row,"
        " not the one the DSS holds"
    ),
)
def test_the_details_read_from_the_other_server_carry_the_ovn_the_dss_holds(trio, dss, net):
    """A peer may reach any server of ours: B, which did not approve A's flight (nor
    caught up), must answer its details with the OVN the DSS gave it, or the peer holds
    an intent it cannot name in its key."""
    a, b, p = trio
    _uss(b).replica.stop()  # (b hears nothing of a)
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    eid = entity_id(first.json()["id"], "uss1")
    _reach(net, b)
    answer = _details(b, eid, p)
    assert answer.status_code == 200, answer.text
    intent = json.loads(answer.content)["operational_intent"]
    assert intent["details"]["volumes"]
    assert intent["reference"].get("ovn") == dss.refs[eid].ovn
    _check(dss, [a, p])


# -- 4. start-up agreement on one server while the other registers ------------------------
@pytest.mark.xfail(
    strict=True,
    reason=(
        "Coordinator.reconcile adopts every reference of our manager in the DSS and its"
        " sync withdraws those with no live stored row; what another server registered"
        " and is storing is in no server's _registering but its own, so B deletes it and"
        " A stores a flight the DSS holds no reference of"
    ),
)
def test_a_reconcile_on_b_keeps_the_reference_a_registered_and_is_storing(trio, dss, monkeypatch):
    """B (re)starting reconciles our references against the DSS and storage while A has
    just registered a flight and not yet stored it: B must not delete that reference as
    an orphan (A's flight would be stored and flown with no reference in the DSS)."""
    a, b, p = trio
    coordinator = _uss(a).dss
    register = coordinator.register
    seen: list[bool] = []

    def register_then_b_starts(values: dict[str, Any]) -> bool:
        out = register(values)
        seen.append(entity_id(values["id"], "uss1") in dss.refs)
        _uss(b).dss.reconcile()  # (what b's start-up runs)
        return bool(out)

    monkeypatch.setattr(coordinator, "register", register_then_b_starts)
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    assert seen == [True]
    _check(dss, [a, p])


@pytest.mark.xfail(
    strict=True,
    reason=(
        "Coordinator._sync puts every live stored row whose version it does not know;"
        " B knows nothing of A's reference, so it puts the stored old version over the"
        " replan A put and is storing (the DSS's v3 holds the old route, A flies the new)"
    ),
)
def test_an_agreement_on_b_during_a_replan_on_a_keeps_the_new_version_in_the_dss(
    trio, dss, monkeypatch
):
    """A replan on A is put in the DSS before it is stored; B agreeing with the DSS then
    (its start-up, its monitor's pass) sees the stored old version, which it never put:
    it must not put it back over A's new one (A then stores a route the DSS does not
    hold)."""
    a, b, p = trio
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op = first.json()["id"]
    coordinator = _uss(a).dss
    update = coordinator.update
    calls: list[int] = []

    def update_then_b_agrees(row: Any) -> None:
        update(row)
        calls.append(int(row.trajectory_version))
        _uss(b).dss.sync()

    monkeypatch.setattr(coordinator, "update", update_then_b_agrees)
    r = _replan_far_off(a, op)
    assert r.status_code == 200, r.text
    assert calls
    _check(dss, [a, p])


# -- 3. peers' intents taken in by one server ---------------------------------------------
def _notify(n: Node, body: dict[str, Any], signer: Any) -> Any:
    headers = {"Authorization": f"Bearer {token(signer)}"}
    return n.client.post("/uss/v1/operational_intents", json=body, headers=headers)


def test_a_peer_intent_taken_in_by_b_is_in_force_on_a_and_its_deletion_frees_both(trio, dss, keys):
    """A peer notifies B of an intent across our route: A, asked next, must plan around
    it; the peer then deletes it through B: A plans through again."""
    a, b, _p = trio
    planned = Trajectory(11, ROUTE)
    dep = next(t for t in range(11, 40) if _crosses(Trajectory(t, ACROSS), planned))
    eid, body = peer_intent("peer-op", dep, ACROSS)
    r = _notify(b, body, keys[0])
    assert r.status_code in (200, 204), r.text
    assert eid in _desk(b).held()
    peer = Trajectory(dep, ACROSS)
    assert separation_violations(UNIT, {"peer": peer, "ours": planned}) > 0
    ours = a.submit(11, ROUTE)  # (a fixed path through the peer's intent, asked of a)
    assert ours.status_code == 409, ours.text
    assert eid in _desk(a).held()
    # deleted through b
    gone = {"operational_intent_id": eid, "subscriptions": body["subscriptions"]}
    r = _notify(b, gone, keys[0])
    assert r.status_code in (200, 204), r.text
    again = a.submit(11, ROUTE)  # (asked before a looks at what it holds)
    assert again.status_code == 201, again.text
    assert eid not in _desk(b).held()
    assert eid not in _desk(a).held()


# -- 1b. a peer's notification that reroutes A's flight reaches B -------------------------
class _ByMethod:
    """The peers' calls to our USS: reads to server ``get``, notifications to ``post``."""

    def __init__(self, get: Node, post: Node) -> None:
        self.get, self.post = get, post

    def request(self, method: str, path: str, **kw: Any) -> Any:
        n = self.get if method == "GET" else self.post
        return n.client.request(method, path, **kw)


@pytest.mark.parametrize(
    "reads",
    [
        pytest.param(
            "b",
            marks=pytest.mark.xfail(
                strict=True,
                reason=(
                    "the peer reads A's details from B, whose made-up OVN it puts in its"
                    " key: the DSS keeps naming A's intent missing and the peer's request"
                    " is refused (409 dss_conflict) however often it is sent"
                ),
            ),
        ),
        "a",
    ],
)
def test_a_peers_preemption_notified_to_b_reroutes_as_flight_once(trio, dss, net, reads):
    """The peer preempts A's flight (a higher priority through it) and its notification
    reaches B, which has not caught up (its details read from B, or from A): A's flight
    is rerouted once, its reference holds the new route, and both servers' airspaces
    hold it after catch-up."""
    a, b, p = trio
    street = {"waypoint_groups": [[vertex(0, 40)], [vertex(120, 40)]], "earliest_departure": 30}
    low = a.request(street)
    assert low.status_code == 201, low.text
    _uss(b).replica.stop()  # (b hears nothing of a until a notification)
    net.hosts["uss1.example"] = (_ByMethod(b if reads == "b" else a, b), "/skylanes")  # type: ignore[assignment]
    _allow(p.url, "alice", 90)
    high = p.request({**street, "priority": 90})
    if high.status_code == 409:  # (as the refusal asks: sent again)
        high = p.request({**street, "priority": 90})
    assert high.status_code == 201, high.text
    _uss(a).sync()
    _uss(b).sync()
    op = low.json()["id"]
    (row,) = [o for o in a.operations() if o["id"] == op]
    held_a = set(_uss(a).airspace.operations)
    held_b = set(_uss(b).airspace.operations)
    assert (op in held_a) == (op in held_b) == (row["state"] != "ended")
    assert row["state"] == "ended" or row["trajectory_version"] == 2, row  # (changed once)
    _check(dss, [a, p])


# -- 2. one operation changed on both servers at once -------------------------------------
def test_a_replan_on_a_while_b_ends_the_same_operation(trio, dss, monkeypatch):
    """B ends the flight while A's replan of it is in the DSS and not stored: the end
    stands (the replan is not stored over it), no reference of it is left in the DSS."""
    a, b, p = trio
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op = first.json()["id"]
    coordinator = _uss(a).dss
    update = coordinator.update
    ended: list[int] = []

    def update_then_b_ends(row: Any) -> None:
        update(row)
        ended.append(b.end(op).status_code)

    monkeypatch.setattr(coordinator, "update", update_then_b_ends)
    r = _replan_far_off(a, op)
    assert ended == [200]
    assert r.status_code != 200 or r.json().get("state") == "ended", r.text
    _uss(a).sync()
    (row,) = [o for o in a.operations() if o["id"] == op]
    assert row["state"] == "ended", row
    assert op not in _uss(a).airspace.operations
    assert op not in _uss(b).airspace.operations
    _check(dss, [a, p])


@pytest.mark.xfail(
    strict=True,
    reason=(
        "B's end runs B's Coordinator.sync, which withdraws only the references in B's"
        " _mine; A's is not there, so it stays in the DSS (an orphan holding the ended"
        " flight's space) until A's own next agreement"
    ),
)
def test_an_operation_approved_on_a_and_ended_on_b_leaves_no_reference(trio, dss):
    """B ends a flight A approved: its reference must leave the DSS (B never put it)."""
    a, b, p = trio
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    op = first.json()["id"]
    assert b.end(op).status_code == 200
    assert entity_id(op, "uss1") not in dss.refs
    _check(dss, [a, p])


def test_a_preemption_on_a_while_b_replans_the_preempted_flight(trio, dss, monkeypatch):
    """A preempts a flight of a lower priority (the preempting flight's reference put in
    the DSS, the decision not yet stored) while B replans the preempted flight: one of
    the two changes is stored, the DSS's reference holds what is stored, the flights
    are apart."""
    a, b, p = trio
    street = {"waypoint_groups": [[vertex(0, 40)], [vertex(120, 40)]], "earliest_departure": 11}
    low = a.request(street)
    assert low.status_code == 201, low.text
    op = low.json()["id"]
    _allow(a.url, "bob", 90)
    coordinator = _uss(a).dss
    register = coordinator.register
    replans: list[int] = []

    def register_then_b_replans(values: dict[str, Any]) -> bool:
        out = register(values)
        if not replans:
            replans.append(_replan_far_off(b, op).status_code)
        return bool(out)

    monkeypatch.setattr(coordinator, "register", register_then_b_replans)
    high = a.request({**street, "priority": 90}, who="bob")
    assert high.status_code in (201, 409, 503), high.text
    _uss(a).sync()
    _uss(b).sync()
    _uss(a).dss.sync()
    _check(dss, [a, p])
    assert set(_uss(a).airspace.operations) == set(_uss(b).airspace.operations)
    assert replans == [200], replans


def test_after_b_restarts_a_still_approves_next_to_its_own_flights(trio, dss):
    """B's start-up agreement puts A's stored flights again (new OVNs A never heard):
    A's next flight whose intent meets one of them is still approved, and the DSS holds
    every flight."""
    a, b, p = trio
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    eid = entity_id(first.json()["id"], "uss1")
    before = dss.refs[eid].ovn
    _uss(b).dss.reconcile()  # (what b's start-up runs)
    assert dss.refs[eid].ovn != before  # (b put it again: a's OVN is stale)
    behind = a.submit(14, ROUTE)  # (the same street, 3 steps behind: its intent meets)
    assert behind.status_code == 201, behind.text
    _check(dss, [a, p])


@pytest.mark.xfail(
    strict=True,
    reason=(
        "the row a server registered and has not stored is known to it alone"
        " (Coordinator._shown): B, asked for the details of an intent the DSS shows,"
        " answers 404 until A's commit"
    ),
)
def test_the_details_read_from_b_between_as_registration_and_its_commit(
    trio, dss, net, monkeypatch
):
    """Between A's registration (the DSS shows the reference) and its commit, a peer
    told of the reference by the DSS reads its details from B: it must get them (A
    serves them from the row it registered), not a 404 for an intent the DSS holds."""
    a, b, p = trio
    coordinator = _uss(a).dss
    register = coordinator.register
    seen: list[int] = []

    def register_then_peer_reads_b(values: dict[str, Any]) -> bool:
        out = register(values)
        _reach(net, b)
        seen.append(_details(b, entity_id(values["id"], "uss1"), p).status_code)
        _reach(net, a)
        return bool(out)

    monkeypatch.setattr(coordinator, "register", register_then_peer_reads_b)
    first = a.submit(11, ROUTE)
    assert first.status_code == 201, first.text
    assert seen == [200]


def test_a_peer_intent_taken_in_by_a_blocks_b_which_has_not_caught_up(trio, dss, keys):
    """B hears nothing of A (its log reader stopped) when the peer's intent goes in force
    through A: a fixed path through it asked of B is still refused, and nothing stored
    comes near it."""
    a, b, _p = trio
    planned = Trajectory(11, ROUTE)
    dep = next(t for t in range(11, 40) if _crosses(Trajectory(t, ACROSS), planned))
    _eid, body = peer_intent("peer-op", dep, ACROSS)
    _uss(b).replica.stop()
    r = _notify(a, body, keys[0])
    assert r.status_code in (200, 204), r.text
    ours = b.submit(11, ROUTE)
    assert ours.status_code in (409, 503), ours.text
    stored = {o["id"]: o for o in a.operations() if o["state"] != "ended"}
    assert stored == {}, stored
