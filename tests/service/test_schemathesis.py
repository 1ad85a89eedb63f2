"""Property-based API tests from the OpenAPI schema: no input may cause a 5xx.

Schemathesis generates requests for every operation of ``/openapi.json`` (valid and
invalid bodies, odd query values, path ids) and sends them, authenticated as an
operator, to the app on a fresh SQLite database.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings

from skylanes.graph import build_unit_graph, load_map
from skylanes.service import ServiceSettings, create_app

from .conftest import FakeClock, add_operators

_DIR = Path(tempfile.mkdtemp(prefix="skylanes-st-"))
_URL = f"sqlite:///{_DIR / 'uss.db'}"
_KEYS = add_operators(_URL, {"alice": "operator"})
_UNIT = build_unit_graph(load_map("grid:4x4:40"), d=10.0)
_APP = create_app(ServiceSettings(db_url=_URL), unit=_UNIT, clock=FakeClock())

schema = schemathesis.openapi.from_asgi("/openapi.json", _APP)


@schema.parametrize()
@settings(
    max_examples=30,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
def test_no_request_causes_a_server_error(case: schemathesis.Case) -> None:
    response = case.call(headers={"Authorization": f"Bearer {_KEYS['alice']}"})
    assert response.status_code < 500, (case.method, case.path, response.text[:300])
