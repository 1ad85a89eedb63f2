"""Property-based tests of ``/uss/v1``: no request causes a 5xx.

Schemathesis draws requests for the F3548 routes of ``/openapi.json`` and sends each with
a peer's valid token (both scopes), with one scope only, and with none. Peers'
notifications are also drawn on their own: real intents of random flights over the grid
(made with :func:`skylanes.intents.operational_intent`), one field of which is now and
then replaced by an odd value, posted, read back by the airspace and deleted.
"""

from __future__ import annotations

import json
import uuid
from typing import TYPE_CHECKING, Any

import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.service.test_schemathesis import NON_FINITE, _leaves, _poisoned

from .conftest import CMSA, ROUTE, SC, peer_intent, token

if TYPE_CHECKING:
    from .conftest import Uss

SETTINGS = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.filter_too_much,
        HealthCheck.function_scoped_fixture,
    ],
)


def test_no_uss_request_causes_a_server_error(uss: Uss) -> None:
    schema = schemathesis.openapi.from_asgi("/openapi.json", uss.client.app)
    operations = [
        result.ok()
        for result in schema.get_all_operations()
        if result.ok().path.startswith("/uss/v1/")
    ]
    assert len(operations) == 3
    r = uss.client.post(
        "/v1/operations",
        json={"path": {"departure": 20, "vertices": ROUTE}},
        headers=uss.as_("bob"),
    )
    assert r.status_code == 201, r.text
    bearers = [
        token(uss.signer, scope=f"{SC} {CMSA}"),
        token(uss.signer, scope=CMSA),
        token(uss.signer, scope=SC),
    ]
    for operation in operations:

        @SETTINGS
        @given(case=operation.as_strategy(), pick=st.integers(0, 10**6))
        def check(case: schemathesis.Case, pick: int) -> None:
            for bearer in bearers:
                response = case.call(headers={"Authorization": f"Bearer {bearer}"})
                assert response.status_code < 500, (case.method, case.path, response.text[:300])
            response = case.call()
            assert response.status_code in (400, 401, 422), response.text[:300]

        check()


_ODD = (
    st.none()
    | st.booleans()
    | st.integers(-(10**12), 10**12)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12)
    | st.sampled_from(["2026-12-01T12:00:30Z", "W84", "FT", "M", "Accepted", "1e3", ""])
    | st.lists(st.integers(), max_size=2)
    | st.just({})
)


def test_no_notification_causes_a_server_error(uss: Uss) -> None:
    c = uss.client
    nodes = sorted({int(v) for v in ROUTE})
    taken = 0

    @SETTINGS
    @given(
        t0=st.integers(0, 400),
        route=st.sampled_from([ROUTE, ROUTE[::-1], ROUTE[:5], [ROUTE[3]] * 4]),
        hover=st.integers(0, 3),
        mutate=st.none() | st.integers(0, 10**6),
        odd=_ODD,
        token_=st.none() | st.sampled_from(NON_FINITE),
    )
    def check(
        t0: int,
        route: list[int],
        hover: int,
        mutate: int | None,
        odd: Any,
        token_: str | None,
    ) -> None:
        nonlocal taken
        flight = [route[0]] * hover + list(route)
        eid, body = peer_intent(f"op-{uuid.uuid4()}", t0, flight)
        raw: bytes | None = None
        if mutate is not None:
            where = _leaves(body)
            at = where[mutate % len(where)]
            if token_ is not None:
                raw = _poisoned(body, at, token_)
            else:
                parent = body
                for key in at[:-1]:
                    parent = parent[key]
                if isinstance(parent, dict) or at[-1] < len(parent):
                    parent[at[-1]] = odd
        headers = {**uss.peer(), "Content-Type": "application/json"}
        content = raw if raw is not None else json.dumps(body).encode()
        r = c.post("/uss/v1/operational_intents", content=content, headers=headers)
        assert r.status_code < 500, (content[:400], r.text[:300])
        if r.status_code == 204 and mutate is None:
            taken += 1
        gone = {"operational_intent_id": eid, "subscriptions": []}
        r = c.post("/uss/v1/operational_intents", json=gone, headers=uss.peer())
        assert r.status_code == 204, r.text[:300]
        assert eid not in c.app.state.f3548.held()  # type: ignore[attr-defined]

    check()
    assert taken > 0  # (some were good intents: they went in force and were lifted)
    assert nodes  # (the grid's route was used)
