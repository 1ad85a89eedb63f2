"""Keys and roles: 401 without a good key, operators confined to their own operations."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import pytest

from .helpers import unit_path

if TYPE_CHECKING:
    from .conftest import Harness


@pytest.mark.parametrize(
    "header",
    [None, "Bearer", "Bearer nonsense", "Basic abc", "Bearer sky.0000000000000000.wrong"],
)
def test_no_or_bad_key_is_401(uss: Harness, header: str | None):
    headers = {} if header is None else {"Authorization": header}
    r = uss.client.get("/v1/operations", headers=headers)
    assert r.status_code == 401
    assert r.headers["www-authenticate"] == "Bearer"
    assert r.json()["detail"]


def test_right_key_id_with_a_wrong_secret_is_401(uss: Harness):
    _, key_id, _ = uss.keys["alice"].split(".")
    r = uss.client.get(
        "/v1/operations", headers={"Authorization": f"Bearer sky.{key_id}.not-the-secret"}
    )
    assert r.status_code == 401


def test_operators_cannot_read_or_change_each_others_operations(uss: Harness):
    body = {"path": {"departure": 20, "vertices": unit_path(uss.unit, 0, 1)}}
    oid = uss.post("alice", "/v1/operations", body).json()["id"]
    assert uss.get("alice", f"/v1/operations/{oid}").status_code == 200
    assert uss.get("bob", f"/v1/operations/{oid}").status_code == 404
    assert uss.get("bob", "/v1/operations").json()["operations"] == []
    h = uss.as_("bob")
    assert uss.client.delete(f"/v1/operations/{oid}", headers=h).status_code == 404
    r = uss.client.patch(f"/v1/operations/{oid}", json={"state": "ended"}, headers=h)
    assert r.status_code == 404
    # still there, still accepted
    assert uss.get("alice", f"/v1/operations/{oid}").json()["state"] == "accepted"
    # an admin may read it (oversight) but not change it
    assert uss.get("admin", f"/v1/operations/{oid}").json()["operator"] == "alice"
    h = uss.as_("admin")
    assert uss.client.delete(f"/v1/operations/{oid}", headers=h).status_code == 403


def test_only_admins_manage_operators(uss: Harness):
    assert uss.post("alice", "/v1/operators", {"name": "carol"}).status_code == 403
    assert uss.get("alice", "/v1/operators").status_code == 403
    r = uss.post("admin", "/v1/operators", {"name": "carol"})
    assert r.status_code == 201
    carol = r.json()
    assert carol["role"] == "operator"
    key = carol["api_key"]
    me = uss.client.get("/v1/operators/me", headers={"Authorization": f"Bearer {key}"})
    assert me.json()["name"] == "carol"
    assert "api_key" not in me.json()
    assert uss.post("admin", "/v1/operators", {"name": "carol"}).status_code == 409
    names = [o["name"] for o in uss.get("admin", "/v1/operators").json()]
    assert names == ["admin", "alice", "bob", "carol"]
    # disabling refuses the key; enabling restores it
    h = uss.as_("admin")
    r = uss.client.patch(f"/v1/operators/{carol['id']}", json={"disabled": True}, headers=h)
    assert r.json()["disabled"] is True
    me = uss.client.get("/v1/operators/me", headers={"Authorization": f"Bearer {key}"})
    assert me.status_code == 401
    uss.client.patch(f"/v1/operators/{carol['id']}", json={"disabled": False}, headers=h)
    me = uss.client.get("/v1/operators/me", headers={"Authorization": f"Bearer {key}"})
    assert me.status_code == 200
    assert (
        uss.client.patch("/v1/operators/999", json={"disabled": True}, headers=h).status_code
        == 404
    )


@pytest.mark.parametrize("method", ["GET", "POST"])
def test_a_key_looked_up_while_storage_fails_is_503(uss: Harness, method: str):
    # a key not in the cache is read from storage, before the body (POST) or in the route
    # (GET): a storage failure then is a 503 with a reason, not an internal error
    from sqlalchemy.exc import OperationalError

    server = uss.client.app.state.uss  # type: ignore[attr-defined]
    sessions = server.sessions

    def failing() -> Any:
        statement = "SELECT"
        raise OperationalError(statement, {}, Exception("connection lost"))

    server.sessions = failing
    try:
        body = {"path": {"departure": 20, "vertices": unit_path(uss.unit, 0, 1)}}
        r = uss.client.request(
            method,
            "/v1/operations",
            json=body if method == "POST" else None,
            headers=uss.as_("alice"),
        )
    finally:
        server.sessions = sessions
    assert r.status_code == 503
    assert r.json()["reason"]
    assert uss.get("alice", "/v1/operations").status_code == 200  # (and once it is back)
