"""The tokens skylanes asks for (or makes) to call a DSS and its peers."""

from __future__ import annotations

import time
from typing import Any

import httpx
import jwt
import pytest

from skylanes.errors import DssUnavailableError, ParameterError
from skylanes.service import ServiceSettings
from skylanes.service._oauth import TokenSource

SC = "utm.strategic_coordination"


def _settings(**values: Any) -> ServiceSettings:
    return ServiceSettings(uss_manager="uss1", dss_base_url="https://dss.example", **values)


def _source(settings: ServiceSettings, answer: Any, seen: list[httpx.Request]) -> TokenSource:
    def handle(request: httpx.Request) -> httpx.Response:
        seen.append(request)
        return answer(request)

    return TokenSource(settings, httpx.Client(transport=httpx.MockTransport(handle)))


def test_dummy_oauth_asks_as_interuss_dummy_server_expects_and_keeps_the_token():
    seen: list[httpx.Request] = []
    granted = jwt.encode({"exp": int(time.time()) + 3600}, "k" * 32, algorithm="HS256")
    source = _source(
        _settings(dss_auth="dummy_oauth", dss_token_url="http://oauth.local:8085/token"),
        lambda _r: httpx.Response(200, json={"access_token": granted}),
        seen,
    )
    header = source.header("https://dss.example/dss/v1/operational_intent_references/q", SC)
    assert header == {"Authorization": f"Bearer {granted}"}
    (request,) = seen
    assert request.method == "GET"
    assert dict(request.url.params) == {
        "grant_type": "client_credentials",
        "scope": SC,
        "intended_audience": "dss.example",
        "issuer": "oauth.local",
        "sub": "uss1",
    }
    source.header("https://dss.example/other", SC)  # (kept: same audience and scope)
    assert len(seen) == 1
    source.header("https://uss2.example/uss/v1/operational_intents/x", SC)
    assert len(seen) == 2 and seen[1].url.params["intended_audience"] == "uss2.example"


def test_oauth_posts_client_credentials_with_basic_authentication():
    seen: list[httpx.Request] = []
    source = _source(
        _settings(
            dss_token_url="https://auth.example/token",
            dss_client_id="uss1",
            dss_client_secret="s3cret",
        ),
        lambda _r: httpx.Response(200, json={"access_token": "abc", "expires_in": 600}),
        seen,
    )
    assert source.token("dss.example", SC) == "abc"
    (request,) = seen
    assert request.method == "POST"
    assert request.headers["authorization"].startswith("Basic ")
    body = dict(x.split("=") for x in request.content.decode().split("&"))
    assert body == {
        "grant_type": "client_credentials",
        "scope": SC,
        "audience": "dss.example",
    }


def test_a_token_endpoint_that_fails_is_dss_unavailable():
    seen: list[httpx.Request] = []
    source = _source(
        _settings(dss_token_url="https://auth.example/token"),
        lambda _r: httpx.Response(500, text="down"),
        seen,
    )
    with pytest.raises(DssUnavailableError, match="no access token"):
        source.token("dss.example", SC)


def test_settings_without_what_the_mode_needs_are_refused():
    with pytest.raises(ParameterError, match="dss_token_url"):
        TokenSource(_settings(), httpx.Client())
    with pytest.raises(ParameterError, match="dss_private_key"):
        TokenSource(_settings(dss_auth="private_key"), httpx.Client())
    static = TokenSource(_settings(dss_auth="static", dss_token="t0k"), httpx.Client())
    assert static.header("https://dss.example/x", SC) == {"Authorization": "Bearer t0k"}
