"""Fixtures of the ``/uss/v1`` tests: a key pair, peers' tokens and intents, a USS."""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import jwt
import numpy as np
import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import rsa
from fastapi.testclient import TestClient
from implicitdict import ImplicitDict
from uas_standards.astm.f3548.v21 import api

from skylanes.graph import build_unit_graph, load_map
from skylanes.intents import IntentConfig, entity_id, intent_status, operational_intent
from skylanes.plans import Plan
from skylanes.service import ServiceSettings, create_app
from skylanes.trajectory import Trajectory
from tests.service.conftest import EPOCH, FakeClock, add_operators
from tests.service.helpers import unit_path
from tests.zones.helpers import LOCAL

if TYPE_CHECKING:
    from collections.abc import Iterator
    from pathlib import Path

UNIT = replace(build_unit_graph(load_map("grid:4x4:40"), d=10.0), crs=LOCAL)
AUDIENCE = "uss1.example"
SC = "utm.strategic_coordination"
CMSA = "utm.conformance_monitoring_sa"
OFFSET = 30.0  # (the map's z = 0 is 30 m above the ellipsoid)


def node(x: float, y: float) -> int:
    return int(np.argmin(np.linalg.norm(UNIT.xyz[:, :2] - np.array([x, y]), axis=1)))


ROUTE = unit_path(UNIT, node(0, 40), node(120, 40))  # along y = 40
ACROSS = unit_path(UNIT, node(80, 0), node(80, 120))  # along x = 80, crossing it at (80, 40)


@pytest.fixture(scope="module")
def keys() -> tuple[rsa.RSAPrivateKey, rsa.RSAPrivateKey]:
    """This USS's authorization server's key, and another one."""
    return (
        rsa.generate_private_key(public_exponent=65537, key_size=2048),
        rsa.generate_private_key(public_exponent=65537, key_size=2048),
    )


def _pem(key: rsa.RSAPrivateKey) -> bytes:
    return key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )


def token(key: Any, *, scope: str = SC, sub: str = "uss2", **claims: Any) -> str:
    body = {"sub": sub, "aud": AUDIENCE, "exp": int(time.time()) + 300, "scope": scope}
    body.update(claims)
    body = {k: v for k, v in body.items() if v is not None}
    return jwt.encode(body, key, algorithm="RS256", headers=claims.pop("headers", None))


@dataclass
class Uss:
    client: TestClient
    clock: FakeClock
    keys: dict[str, str]
    signer: rsa.RSAPrivateKey

    def as_(self, who: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.keys[who]}"}

    def peer(self, scope: str = SC, sub: str = "uss2") -> dict[str, str]:
        return {"Authorization": f"Bearer {token(self.signer, scope=scope, sub=sub)}"}


def settings_for(url: str, **overrides: Any) -> ServiceSettings:
    values = {
        "map": "grid:4x4:40",
        "db_url": url,
        "uss_base_url": f"https://{AUDIENCE}/skylanes",
        "altitude_offset_m": OFFSET,
        "monitor_seconds": 0,
    }
    values.update(overrides)
    return ServiceSettings(**values)


@pytest.fixture
def pem_file(tmp_path: Path, keys: Any) -> str:
    path = tmp_path / "authority.pem"
    path.write_bytes(_pem(keys[0]))
    return str(path)


@pytest.fixture
def uss(db_url: str, pem_file: str, keys: Any) -> Iterator[Uss]:
    names = add_operators(db_url, {"alice": "operator", "bob": "operator", "fire": "authority"})
    clock = FakeClock()
    app = create_app(settings_for(db_url, uss_public_key=pem_file), unit=UNIT, clock=clock)
    with TestClient(app) as client:
        yield Uss(client, clock, names, keys[0])


def submit_path(c: TestClient, who: dict[str, str], departure: int, route: list[int]) -> Any:
    return c.post(
        "/v1/operations", json={"path": {"departure": departure, "vertices": route}}, headers=who
    )


def parse(response: Any, kind: type) -> Any:
    return ImplicitDict.parse(response.json(), kind)


def seconds(seconds: float) -> Any:
    import datetime as dt

    return dt.timedelta(seconds=seconds)


def lonlat(x: float, y: float) -> tuple[float, float]:
    from pyproj import Transformer

    lon, lat = Transformer.from_crs(LOCAL, "EPSG:4326", always_xy=True).transform(x, y)
    return float(lon), float(lat)


def peer_intent(
    operation: str,
    t0: int,
    route: list[int],
    *,
    version: int = 0,
    manager: str = "uss2",
    priority: int = 0,
    state: str = "accepted",
) -> tuple[str, dict[str, Any]]:
    """A peer's intent for a flight on our graph, and its notification."""
    config = IntentConfig(
        EPOCH, altitude_offset_m=OFFSET, manager=manager, uss_base_url="https://uss2.example"
    )
    eid = entity_id(operation, manager)
    intent = operational_intent(
        Plan(operation, Trajectory(t0, route)),
        UNIT,
        replace(config, crs=LOCAL),
        status=intent_status(eid, version, state),
        priority=priority,
    )
    body = {
        "operational_intent_id": eid,
        "operational_intent": json.loads(json.dumps(intent)),
        "subscriptions": [{"subscription_id": str(uuid.uuid4()), "notification_index": 3}],
    }
    ImplicitDict.parse(body, api.PutOperationalIntentDetailsParameters)
    return eid, body


def notify(uss: Uss, body: dict[str, Any], sub: str = "uss2") -> Any:
    return uss.client.post("/uss/v1/operational_intents", json=body, headers=uss.peer(sub=sub))
