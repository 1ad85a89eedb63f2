"""Refusals that say what is wrong: bodies that are not JSON, numbers JSON does not have,
a body of the wrong kind, the wrong auth scheme, a listing window backwards."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import pytest

from .helpers import unit_path

if TYPE_CHECKING:
    from .conftest import Harness

JSON = {"content-type": "application/json"}

# every POST and PATCH route, with a valid body in which a number is replaced by TOKEN
BODIES = [
    ("POST", "/v1/operations", '{"path": {"departure": TOKEN, "vertices": [0, 16]}}'),
    ("POST", "/v1/operations", '{"waypoint_groups": [[0], [1]], "horizon_steps": TOKEN}'),
    (
        "POST",
        "/v1/operations",
        (
            '{"waypoint_groups": [[0], [1]], '
            '"constraints": [{"type": "max_flight", "start": 0, "end": 1, "steps": TOKEN}]}'
        ),
    ),
    (
        "POST",
        "/v1/deliveries",
        (
            '{"client": 15, "start_warehouses": [0], "final_warehouses": [0], '
            '"max_time_client": 300, "max_time_wf": 600, "battery": TOKEN}'
        ),
    ),
    ("POST", "/v1/operators", '{"name": "carol", "role": TOKEN}'),
    ("PATCH", "/v1/operators/1", '{"disabled": TOKEN}'),
    ("PATCH", "/v1/operations/OP", '{"state": TOKEN}'),
]


@pytest.mark.parametrize("token", ["NaN", "Infinity", "-Infinity", "1e400", "-1e400"])
@pytest.mark.parametrize(("method", "path", "body"), BODIES)
def test_numbers_json_does_not_have_are_a_422(uss: Harness, token, method, path, body):
    route = unit_path(uss.unit, 0, 1)
    op = uss.post("alice", "/v1/operations", {"path": {"departure": 20, "vertices": route}})
    path = path.replace("OP", op.json()["id"])
    r = uss.client.request(
        method,
        path,
        content=body.replace("TOKEN", token).encode(),
        headers={**uss.as_("admin" if "operators" in path else "alice"), **JSON},
    )
    assert r.status_code == 422, r.text
    assert r.json()["detail"]


def test_python_json_dumps_nan_is_refused_with_a_reason(uss: Harness):
    import json

    body = json.dumps({"path": {"departure": math.nan, "vertices": [0, 16]}})
    assert "NaN" in body  # what a Python client sends by default
    r = uss.client.post("/v1/operations", content=body, headers={**uss.as_("alice"), **JSON})
    assert r.status_code == 422
    assert "NaN" in r.text


def test_a_validation_error_echoing_a_non_finite_number_is_still_json(uss: Harness):
    """The 422 handler itself copes with any input it echoes (for routes to come)."""
    import asyncio

    from fastapi.exceptions import RequestValidationError

    app = uss.client.app
    handler = app.exception_handlers[RequestValidationError]
    error = {"type": "int_type", "loc": ("body", "x"), "msg": "no", "input": math.inf}
    response = asyncio.run(handler(None, RequestValidationError([error])))
    assert response.status_code == 422
    assert b"inf" in response.body.lower()


def test_a_groups_body_with_one_bad_field_reports_only_that_field(uss: Harness):
    r = uss.post("alice", "/v1/operations", {"waypoint_groups": [[0], [1]], "horizon_steps": 0})
    assert r.status_code == 422
    errors = r.json()["detail"]
    assert len(errors) == 1, errors
    assert errors[0]["loc"][-1] == "horizon_steps"
    assert "PathOperationIn" not in r.text
    assert "extra_forbidden" not in r.text
    # and a path body's error is about the path
    r = uss.post("alice", "/v1/operations", {"path": {"departure": 20}})
    assert [e["loc"][-1] for e in r.json()["detail"]] == ["vertices"]
    assert "waypoint_groups" not in r.text


def test_a_body_of_neither_kind_says_which_keys_are_expected(uss: Harness):
    r = uss.post("alice", "/v1/operations", {"groups": [[0], [1]]})
    assert r.status_code == 422
    errors = r.json()["detail"]
    assert len(errors) == 1
    assert "path" in errors[0]["msg"]
    assert "waypoint_groups" in errors[0]["msg"]


@pytest.mark.parametrize(
    "content_type", [None, "text/plain", "application/x-www-form-urlencoded", "multipart/x"]
)
def test_a_body_that_is_not_json_is_a_415(uss: Harness, content_type):
    headers = uss.as_("alice")
    if content_type is not None:
        headers["content-type"] = content_type
    body = b'{"waypoint_groups": [[0], [1]]}'
    r = uss.client.post("/v1/operations", content=body, headers=headers)
    assert r.status_code == 415, r.text
    assert "application/json" in r.json()["detail"]


def test_json_with_a_charset_or_a_json_suffix_is_json(uss: Harness):
    body = b'{"waypoint_groups": [[0], [1]]}'
    for content_type in ("application/json; charset=utf-8", "application/merge-patch+json"):
        h = {**uss.as_("alice"), "content-type": content_type}
        assert uss.client.post("/v1/operations", content=body, headers=h).status_code == 201


@pytest.mark.parametrize("header", ["Basic YWxpY2U6c2VjcmV0", "Token abc", "Digest x=1"])
def test_another_auth_scheme_is_told_to_use_bearer(uss: Harness, header):
    r = uss.client.get("/v1/operations", headers={"Authorization": header})
    assert r.status_code == 401
    detail = r.json()["detail"]
    assert "Bearer" in detail
    assert header.split()[0] in detail
    assert "missing" not in detail


def test_a_listing_window_that_ends_before_it_starts_is_a_422(uss: Harness):
    r = uss.get("alice", "/v1/operations", **{"from": 50, "to": 40})
    assert r.status_code == 422
    assert "before" in r.json()["detail"]
    r = uss.get("alice", "/v1/operations", **{"from": "2026-12-01T12:01:00Z", "to": 40})
    assert r.status_code == 422
    assert uss.get("alice", "/v1/operations", **{"from": 40, "to": 40}).status_code == 200


def test_a_bad_key_is_refused_before_the_body_counts(uss: Harness):
    """Authentication comes first: a bad key gets 401 even with a body that is not JSON."""
    route = unit_path(uss.unit, 0, 1)
    body = b"not json at all"
    r = uss.client.post("/v1/operations", content=body, headers={"content-type": "text/plain"})
    assert r.status_code == 401
    r = uss.post("alice", "/v1/operations", {"path": {"departure": 20, "vertices": route}})
    assert r.status_code == 201
