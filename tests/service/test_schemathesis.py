"""Property-based API tests from the OpenAPI schema: no input may cause a 5xx.

Schemathesis generates requests for every operation of ``/openapi.json`` (valid and
invalid bodies, odd query values, path ids) and sends each, once authenticated as an
operator and once as an admin, to the app on a fresh SQLite and a fresh PostgreSQL
database. Schemathesis only generates JSON that RFC 8259 allows; since Python's own
``json.dumps`` writes ``NaN`` and ``Infinity``, real clients send them too, so one value
of most generated bodies is replaced by ``NaN``, ``Infinity``, ``-Infinity`` or a
number that overflows a float (``1e400``), and the body is sent as that raw text.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skylanes.service import ServiceSettings, create_app

from .conftest import FakeClock, add_operators


@dataclass
class Target:
    app: Any
    keys: dict[str, str]


@pytest.fixture
def target(db_url: str, grid_unit: Any) -> Target:
    keys = add_operators(db_url, {"alice": "operator", "root": "admin"})
    app = create_app(ServiceSettings(db_url=db_url), unit=grid_unit, clock=FakeClock())
    yield Target(app, keys)
    app.state.uss.writer.release()
    app.state.uss.engine.dispose()


SETTINGS = settings(
    max_examples=30,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)


NON_FINITE = ["NaN", "Infinity", "-Infinity", "1e400", "-1e400", "1E+999"]
_MARK = "__non_finite__"


def _leaves(value: Any, at: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Where the scalars of a JSON value are (the value itself if it is one)."""
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _leaves(v, (*at, k))] or [(*at, _MARK)]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in _leaves(v, (*at, i))] or [(*at, 0)]
    return [at]


def _poisoned(body: Any, where: tuple[Any, ...], token: str) -> bytes:
    """``body`` as JSON text with the value at ``where`` replaced by ``token``."""
    if not where:
        return token.encode()
    root = json.loads(json.dumps(body))
    parent = root
    for key in where[:-1]:
        parent = parent[key]
    last = where[-1]
    if isinstance(parent, list) and last >= len(parent):
        parent.append(_MARK)
    else:
        parent[last] = _MARK
    return json.dumps(root).replace(f'"{_MARK}"', token).encode()


def test_bodies_are_poisoned_as_intended() -> None:
    body = {"path": {"departure": 20, "vertices": [0, 1]}, "e": {}}
    where = _leaves(body)
    assert ("path", "vertices", 1) in where
    assert ("e", _MARK) in where
    text = _poisoned(body, ("path", "vertices", 1), "NaN")
    assert text == b'{"path": {"departure": 20, "vertices": [0, NaN]}, "e": {}}'
    assert _poisoned([], (0,), "1e400") == b"[1e400]"


def test_no_request_causes_a_server_error(target: Target) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", target.app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 14
    for operation in operations:

        @SETTINGS
        @given(
            case=operation.as_strategy(),
            token=st.none() | st.sampled_from(NON_FINITE),
            pick=st.integers(0, 10**6),
        )
        def check(case: schemathesis.Case, token: str | None, pick: int) -> None:
            if token is not None and isinstance(case.body, dict | list | int | float):
                where = _leaves(case.body)
                case.body = _poisoned(case.body, where[pick % len(where)], token)
            for who, key in target.keys.items():
                response = case.call(headers={"Authorization": f"Bearer {key}"})
                assert response.status_code < 500, (
                    who,
                    case.method,
                    case.path,
                    response.text[:300],
                )

        check()
