"""Two skylanes USSs coordinating through one DSS (a fake one: ``fake_dss``).

Every call between them goes through the F3548 APIs: the DSS's references (with its
OVN-key rule) and the USSs' ``/uss/v1`` routes, with RS256 tokens each USS signs for the
host it calls.
"""

from __future__ import annotations

import contextlib
import uuid
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import httpx
import pytest
from cryptography.hazmat.primitives import serialization
from fastapi.testclient import TestClient

from skylanes.intents import entity_id
from skylanes.service import create_app
from skylanes.trajectory import Trajectory
from tests.service.conftest import FakeClock, add_operators
from tests.service.helpers import separation_violations

from .conftest import ACROSS, ROUTE, UNIT, settings_for
from .fake_dss import FakeDss

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path


@dataclass
class Node:
    """One skylanes USS of the test."""

    name: str
    client: TestClient
    keys: dict[str, str]

    def submit(self, departure: int, route: list[int], who: str = "alice") -> Any:
        return self.client.post(
            "/v1/operations",
            json={"path": {"departure": departure, "vertices": route}},
            headers={"Authorization": f"Bearer {self.keys[who]}"},
        )

    def operations(self) -> list[dict[str, Any]]:
        r = self.client.get(
            "/v1/operations",
            params={"trajectory": "full"},
            headers={"Authorization": f"Bearer {self.keys['alice']}"},
        )
        assert r.status_code == 200, r.text
        return list(r.json()["operations"])


class Net:
    """Routes the USSs' HTTP calls to the fake DSS and to each other, in process."""

    def __init__(self, dss: FakeDss) -> None:
        self.hosts: dict[str, tuple[TestClient, str]] = {}
        self.dss_client = TestClient(dss.app)
        self.hosts["dss.example"] = (self.dss_client, "")

    def handle(self, request: httpx.Request) -> httpx.Response:
        host = request.url.host
        if host not in self.hosts:
            msg = f"no host {host}"
            raise httpx.ConnectError(msg, request=request)
        client, prefix = self.hosts[host]
        path = request.url.raw_path.decode()
        if prefix and path.startswith(prefix):
            path = path[len(prefix) :]
        headers = {k: v for k, v in request.headers.items() if k.lower() != "host"}
        answer = client.request(request.method, path, content=request.content, headers=headers)
        return httpx.Response(answer.status_code, headers=answer.headers, content=answer.content)

    def http(self) -> httpx.Client:
        return httpx.Client(transport=httpx.MockTransport(self.handle))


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
def net(dss: FakeDss) -> Net:
    return Net(dss)


@contextlib.contextmanager
def node(
    name: str, url: str, net: Net, pem_file: str, private_pem: str, **overrides: Any
) -> Iterator[Node]:
    names = add_operators(url, {"alice": "operator"}) if "alice" not in overrides else {}
    overrides.pop("alice", None)
    settings = settings_for(
        url,
        uss_public_key=pem_file,
        uss_base_url=f"https://{name}.example/skylanes",
        uss_audience=f"{name}.example",
        uss_manager=name,
        dss_base_url="https://dss.example",
        dss_auth="private_key",
        dss_private_key=private_pem,
        **overrides,
    )
    app = create_app(settings, unit=UNIT, clock=FakeClock(), dss_http=net.http())
    with TestClient(app) as client:
        net.hosts[f"{name}.example"] = (client, "/skylanes")
        try:
            yield Node(name, client, names)
        finally:
            net.hosts.pop(f"{name}.example", None)


@pytest.fixture
def pair(
    db_url: str, tmp_path: Path, net: Net, pem_file: str, private_pem: str
) -> Iterator[tuple[Node, Node]]:
    if not db_url.startswith("sqlite"):
        pytest.skip("two USSs of their own: each on a SQLite file")
    second = f"sqlite:///{tmp_path / 'uss2.db'}"
    with (
        node("uss1", db_url, net, pem_file, private_pem) as a,
        node("uss2", second, net, pem_file, private_pem) as b,
    ):
        yield a, b


def _trajectories(*nodes: Node) -> dict[str, Trajectory]:
    out = {}
    for n in nodes:
        for o in n.operations():
            if o["state"] == "ended":
                continue
            tr = o["trajectory"]
            out[f"{n.name}:{o['id']}"] = Trajectory(
                tr["departure"]["step"], tr["vertices"], tr["ground"]
            )
    return out


def _crosses(a: Trajectory, b: Trajectory) -> bool:
    return separation_violations(UNIT, {"a": a, "b": b}) > 0


def _meeting(held: Trajectory) -> int:
    """A departure at which ACROSS, flown straight, would meet ``held``."""
    return next(t for t in range(10, 40) if _crosses(Trajectory(t, ACROSS), held))


def test_two_usss_sharing_a_dss_never_approve_conflicting_operations(pair, dss):
    a, b = pair
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    eid = entity_id(first.json()["id"], "uss1")
    assert dss.refs[eid].manager == "uss1"
    # the reference's OVN is the one uss1 serves in its details
    details = a.client.get(
        f"/uss/v1/operational_intents/{eid}",
        headers={"Authorization": f"Bearer {_token('uss2', 'uss1.example')}"},
    )
    assert details.json()["operational_intent"]["reference"]["ovn"] == dss.refs[eid].ovn
    # uss2 asks for a flight across it, when it would meet it: planned around uss1's intent
    held = _trajectories(a)[f"uss1:{first.json()['id']}"]
    dep = _meeting(held)
    second = b.submit(dep, ACROSS)  # (a fixed path: refused, it meets uss1's intent)
    assert second.status_code == 409, second.text
    assert second.json()["reason"] == "zone"
    assert second.json()["zone"].startswith(f"f3548.{eid}.")
    later = b.submit(dep + 30, ACROSS)  # (after it: approved)
    assert later.status_code == 201, later.text
    assert len(dss.refs) == 2
    assert separation_violations(UNIT, _trajectories(a, b)) == 0
    # more in both directions: never a conflict across the USSs
    for i, (n, route) in enumerate([(a, ACROSS), (b, ROUTE), (a, ROUTE[::-1]), (b, ACROSS[::-1])]):
        r = n.submit(14 + i, route)
        assert r.status_code in (201, 409), r.text
    assert separation_violations(UNIT, _trajectories(a, b)) == 0


_KEY: list[Any] = []


def _token(sub: str, aud: str) -> str:
    from .conftest import token

    return token(_KEY[0], sub=sub, aud=aud)


@pytest.fixture(autouse=True)
def _signer(keys: Any) -> Iterator[None]:
    _KEY[:] = [keys[0]]
    yield
    _KEY.clear()


def test_a_409_from_the_dss_fetches_the_peer_and_plans_again(pair, dss):
    a, b = pair
    first = a.submit(12, ROUTE)
    assert first.status_code == 201, first.text
    eid = entity_id(first.json()["id"], "uss1")
    dss.hide.add(eid)  # (uss2's query does not see it: as if made just after the query)
    dep = _meeting(_trajectories(a)[f"uss1:{first.json()['id']}"])
    second = b.submit(dep, ACROSS)
    puts = [s for m, p, s in dss.log if m == "PUT"]
    assert 409 in puts  # uss2's first reference lacked uss1's OVN
    # uss1's intent fetched and in force: the path, planned again, meets it and is refused
    assert second.status_code == 409, second.text
    assert second.json()["reason"] == "zone"
    assert len(dss.refs) == 1
    assert separation_violations(UNIT, _trajectories(a, b)) == 0
    # uss2 holds uss1's intent as zones now
    zones = b.client.get("/v1/zones", headers={"Authorization": f"Bearer {b.keys['alice']}"})
    assert any(z["id"].startswith(f"f3548.{eid}.") for z in _items(zones.json()))


def _items(body: Any) -> list[dict[str, Any]]:
    if isinstance(body, dict):
        for k in ("items", "zones", "features"):
            if k in body:
                return list(body[k])
    return list(body)


def test_dss_down_refuses_with_503_and_stores_nothing(pair, dss):
    a, _ = pair
    dss.up = False
    r = a.submit(12, ROUTE)
    assert r.status_code == 503, r.text
    assert a.operations() == []
    dss.up = True
    assert dss.refs == {}
    assert a.submit(12, ROUTE).status_code == 201


def test_dss_down_with_local_only_approves_and_registers_later(
    db_url, net, dss, pem_file, private_pem
):
    if not db_url.startswith("sqlite"):
        pytest.skip("SQLite file")
    with node("uss1", db_url, net, pem_file, private_pem, dss_local_only=True) as a:
        dss.up = False
        r = a.submit(12, ROUTE)
        assert r.status_code == 201, r.text
        assert dss.refs == {}
        dss.up = True
        assert a.submit(30, ROUTE).status_code == 201  # (the sync before it registers both)
        assert len(dss.refs) == 2


def test_a_failed_commit_after_the_dss_put_removes_the_reference(pair, dss, monkeypatch):
    from sqlalchemy.exc import OperationalError

    a, _ = pair
    uss = a.client.app.state.uss  # type: ignore[attr-defined]

    def fail(values: Any) -> Any:
        msg = "INSERT"
        raise OperationalError(msg, {}, Exception("disk gone"))

    monkeypatch.setattr(uss._commit, "store", fail)
    r = a.submit(12, ROUTE)
    assert r.status_code >= 500, r.text
    assert [m for m, _, s in dss.log if m == "PUT" and s == 201]  # (it was registered)
    assert dss.refs == {}  # and deleted again
    monkeypatch.undo()
    assert a.operations() == []


def test_a_reference_without_an_operation_is_deleted_at_start_up(
    db_url, net, dss, pem_file, private_pem
):
    if not db_url.startswith("sqlite"):
        pytest.skip("SQLite file")
    with node("uss1", db_url, net, pem_file, private_pem) as a:
        r = a.submit(12, ROUTE)
        assert r.status_code == 201
    kept = entity_id(r.json()["id"], "uss1")
    # a crash between the DSS's PUT and the commit: a reference of uss1 with no operation
    orphan = str(uuid.uuid4())
    dss.refs[orphan] = type(dss.refs[kept])(
        orphan,
        "uss1",
        1,
        f"{orphan}_x",
        "Accepted",
        "https://uss1.example/skylanes",
        dss.refs[kept].extents,
        {},
    )
    with node("uss1", db_url, net, pem_file, private_pem, alice=False):
        assert set(dss.refs) == {kept}


def test_ending_an_operation_deletes_its_reference_and_the_peer_lifts_it(pair, dss):
    a, b = pair
    r = a.submit(12, ROUTE)
    assert r.status_code == 201
    eid = entity_id(r.json()["id"], "uss1")
    assert b.submit(40, ACROSS).status_code == 201  # (uss2 learns uss1's intent)
    zones = b.client.get("/v1/zones", headers={"Authorization": f"Bearer {b.keys['alice']}"})
    assert any(z["id"].startswith(f"f3548.{eid}.") for z in _items(zones.json()))
    end = a.client.patch(
        f"/v1/operations/{r.json()['id']}",
        json={"state": "ended"},
        headers={"Authorization": f"Bearer {a.keys['alice']}"},
    )
    assert end.status_code == 200, end.text
    assert eid not in dss.refs
    # uss2 learns of it at its next approval (its subscription does not cover uss1's
    # intent, so the DSS named it no subscriber): the DSS no longer holds it, it is lifted
    assert b.submit(60, ACROSS).status_code == 201
    zones = b.client.get("/v1/zones", headers={"Authorization": f"Bearer {b.keys['alice']}"})
    assert not any(z["id"].startswith(f"f3548.{eid}.") for z in _items(zones.json()))


def test_a_higher_priority_plans_through_a_peer_which_reroutes_its_flight(pair, dss, db_url):
    from .conftest import node as vertex
    from .test_peer_priority import _allow

    a, b = pair
    street = {"waypoint_groups": [[vertex(0, 40)], [vertex(120, 40)]], "earliest_departure": 30}
    low = b.client.post(
        "/v1/operations", json=street, headers={"Authorization": f"Bearer {b.keys['alice']}"}
    )
    assert low.status_code == 201, low.text
    _allow(db_url, "alice", 90)
    high = a.client.post(
        "/v1/operations",
        json={**street, "priority": 90},
        headers={"Authorization": f"Bearer {a.keys['alice']}"},
    )
    assert high.status_code == 201, high.text
    mine = _trajectories(a)[f"uss1:{high.json()['id']}"]
    before = _trajectories(b)  # (uss2 was notified: its flight rerouted around uss1's)
    assert (mine.t0, mine.vertices.tolist()) == (30, low.json()["trajectory"]["vertices"])
    assert separation_violations(UNIT, _trajectories(a, b)) == 0
    assert len(before) == 1
    # and the DSS holds both references, uss2's at its new version
    assert len(dss.refs) == 2
    assert dss.refs[entity_id(low.json()["id"], "uss2")].version == 2
