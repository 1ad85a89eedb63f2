"""Property-based API tests from the OpenAPI schema: no input may cause a 5xx.

Schemathesis generates requests for every operation of ``/openapi.json`` (valid and
invalid bodies, odd query values, path ids) and sends each, once authenticated as an
operator and once as an admin, to the app on a fresh SQLite and a fresh PostgreSQL
database. Schemathesis only generates JSON that RFC 8259 allows; since Python's own
``json.dumps`` writes ``NaN`` and ``Infinity``, real clients send them too, so one value
of most generated bodies is replaced by ``NaN``, ``Infinity``, ``-Infinity`` or a
number that overflows a float (``1e400``), and the body is sent as that raw text.

The operations are called as an operator, an authority and an admin. Zone documents
are also drawn on their own (GeoJSON Features and FeatureCollections of shapes, odd
properties and coordinates, poisoned the same way), posted by an authority on a graph
with a coordinate system, and then read and deleted.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skylanes.service import ServiceSettings, create_app
from tests.zones.helpers import LAT0, LOCAL, LON0

from .conftest import FakeClock, add_operators


@dataclass
class Target:
    app: Any
    keys: dict[str, str]


@pytest.fixture
def target(db_url: str, grid_unit: Any) -> Target:
    keys = add_operators(db_url, {"alice": "operator", "fire": "authority", "root": "admin"})
    unit = replace(grid_unit, crs=LOCAL)  # (zones need one)
    app = create_app(ServiceSettings(db_url=db_url), unit=unit, clock=FakeClock())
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
    assert len(operations) >= 19
    for operation in operations:

        @SETTINGS
        @given(
            case=operation.as_strategy(),
            token=st.none() | st.sampled_from(NON_FINITE),
            pick=st.integers(0, 10**6),
        )
        def check(case: schemathesis.Case, token: str | None, pick: int) -> None:
            if case.path == "/v1/events":  # a stream: only what is stored, then its end
                case.query = {**(case.query or {}), "wait": 0}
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


# -- zone documents ------------------------------------------------------------------------
_ODD = (
    st.none()
    | st.booleans()
    | st.integers(-(10**12), 10**12)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12)
    | st.sampled_from(["2026-12-01T12:00:30Z", "2026-12-01", "12:00", "1e3"])
    | st.lists(st.integers(), max_size=2)
)
_LON = st.floats(LON0 - 0.01, LON0 + 0.01) | st.floats(-1e3, 1e3) | _ODD
_LAT = st.floats(LAT0 - 0.01, LAT0 + 0.01) | st.floats(-1e3, 1e3) | _ODD
_POSITION = st.lists(_LON, min_size=2, max_size=2).map(list) | st.tuples(_LON, _LAT).map(list)
_RING = st.lists(_POSITION, max_size=7) | st.lists(_POSITION, min_size=3, max_size=6).map(
    lambda ring: [*ring, ring[0]]
)
_GEOMETRY = st.fixed_dictionaries(
    {
        "type": st.sampled_from(["Point", "Polygon", "MultiPolygon", "LineString", "Circle"])
        | _ODD,
        "coordinates": _POSITION | st.lists(_RING, max_size=2) | st.lists(st.lists(_RING)) | _ODD,
    }
)
_PROPERTIES = st.dictionaries(
    st.sampled_from(
        ("id", "lower_m", "upper_m", "start", "end", "announce", "margin_m", "reason", "radius_m")
    )
    | st.just("other"),
    _ODD | st.floats(0, 500) | st.integers(0, 2000),
)
_FEATURE = st.fixed_dictionaries(
    {"type": st.just("Feature") | _ODD, "geometry": _GEOMETRY | _ODD, "properties": _PROPERTIES}
)
_GOOD = st.fixed_dictionaries(  # a circle near the grid, with odd extras now and then
    {
        "type": st.just("Feature"),
        "geometry": st.fixed_dictionaries(
            {
                "type": st.just("Point"),
                "coordinates": st.tuples(
                    st.floats(LON0 - 0.002, LON0 + 0.002), st.floats(LAT0 - 0.002, LAT0 + 0.002)
                ).map(list),
            }
        ),
        "properties": st.fixed_dictionaries(
            {"id": st.text("abcxyz-", min_size=1, max_size=6), "radius_m": st.floats(1, 300)},
            optional={
                "upper_m": st.floats(1, 200),
                "margin_m": st.floats(0, 50),
                "start": st.integers(0, 500),
                "end": st.integers(600, 10**6),
                "reason": st.text(max_size=20),
                "other": _ODD,
            },
        ),
    }
)
_FEATURE = _FEATURE | _GOOD
_DOCUMENT = _FEATURE | st.fixed_dictionaries(
    {"type": st.just("FeatureCollection"), "features": st.lists(_FEATURE, max_size=3)}
)


def test_no_zone_document_causes_a_server_error(target: Target) -> None:
    from fastapi.testclient import TestClient

    auth = {"Authorization": f"Bearer {target.keys['fire']}"}
    client = TestClient(target.app, raise_server_exceptions=False)
    accepted = 0

    @settings(SETTINGS, max_examples=150)
    @given(
        doc=_DOCUMENT, token=st.none() | st.sampled_from(NON_FINITE), pick=st.integers(0, 10**6)
    )
    def check(doc: dict[str, Any], token: str | None, pick: int) -> None:
        nonlocal accepted
        where = _leaves(doc)
        body = (
            json.dumps(doc).encode()
            if token is None
            else _poisoned(doc, where[pick % len(where)], token)
        )
        headers = {**auth, "Content-Type": "application/json"}
        r = client.post("/v1/zones", content=body, headers=headers)
        assert r.status_code < 500, (body[:300], r.text[:300])
        listed = client.get("/v1/zones", headers=auth)
        assert listed.status_code == 200, listed.text[:300]
        for zone in r.json()["zones"] if r.status_code == 201 else ():
            accepted += 1
            one = client.get(f"/v1/zones/{zone['id']}", headers=auth)
            assert one.status_code == 200, one.text[:300]
            gone = client.delete(f"/v1/zones/{zone['id']}", headers=auth)
            assert gone.status_code == 204, gone.text[:300]

    check()
    assert accepted > 0  # (some documents were good zones: their reads and deletes ran)
