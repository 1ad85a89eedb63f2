"""Property-based API tests from the OpenAPI schema: no input may cause a 5xx.

Schemathesis generates requests for every operation of ``/openapi.json`` (valid and
invalid bodies, odd query values, path ids) and sends each, once authenticated as an
operator and once as an admin, to the app on a fresh SQLite and a fresh PostgreSQL
database.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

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


def test_no_request_causes_a_server_error(target: Target) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", target.app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 14
    for operation in operations:

        @SETTINGS
        @given(case=operation.as_strategy())
        def check(case: schemathesis.Case) -> None:
            for who, key in target.keys.items():
                response = case.call(headers={"Authorization": f"Bearer {key}"})
                assert response.status_code < 500, (
                    who,
                    case.method,
                    case.path,
                    response.text[:300],
                )

        check()
