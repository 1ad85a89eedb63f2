"""A DSS for the tests: the operational-intent-reference subset of ASTM F3548's DSS API.

Bodies are parsed and answered with InterUSS's ``uas-standards`` types. It keeps
references in memory, enforces the OVN-key rule (a create or an update whose ``key`` lacks
the OVN of a reference whose extents intersect its own answers 409 with
``AirspaceConflictResponse``, naming those), answers the OVN only to the reference's
manager (the ``sub`` of the caller's token), and names as subscribers the USSs whose
references' extents intersect a change (their implicit subscriptions). ``up = False``
makes it answer 503; ``hide`` hides references from the next query (as if created just after it).
"""

from __future__ import annotations

import datetime as dt
import json
import threading
import uuid
from dataclasses import dataclass, field
from typing import Any

import jwt
from fastapi import FastAPI, Request, Response
from implicitdict import ImplicitDict, StringBasedDateTime
from shapely.geometry import Point, Polygon
from uas_standards.astm.f3548.v21 import api

AUDIENCE = "dss.example"


def _when(t: Any) -> float:
    return StringBasedDateTime(t.value).datetime.timestamp()


@dataclass
class _Volume:
    shape: Any
    lower: float
    upper: float
    start: float
    end: float

    def meets(self, other: _Volume) -> bool:
        return (
            self.start <= other.end
            and other.start <= self.end
            and self.lower <= other.upper
            and other.lower <= self.upper
            and self.shape.intersects(other.shape)
        )


def _volume(v: Any) -> _Volume:
    space = v.volume
    if space.get("outline_polygon") is not None:
        shape = Polygon([(p.lng, p.lat) for p in space.outline_polygon.vertices])
    else:
        c = space.outline_circle
        shape = Point(c.center.lng, c.center.lat).buffer(float(c.radius.value) / 90_000)
    lower = space.altitude_lower.value if space.get("altitude_lower") else -1e9
    upper = space.altitude_upper.value if space.get("altitude_upper") else 1e9
    start = _when(v.time_start) if v.get("time_start") else -1e18
    end = _when(v.time_end) if v.get("time_end") else 1e18
    return _Volume(shape, float(lower), float(upper), start, end)


def _stamp(seconds: float) -> Any:
    return api.Time(value=StringBasedDateTime(dt.datetime.fromtimestamp(seconds, dt.UTC)))


def _meet(a: list[_Volume], b: list[_Volume]) -> bool:
    return any(x.meets(y) for x in a for y in b)


@dataclass
class _Ref:
    id: str
    manager: str
    version: int
    ovn: str
    state: str
    uss_base_url: str
    extents: list[_Volume]
    body: dict[str, Any]


@dataclass
class FakeDss:
    """The DSS's state and its ASGI app (:attr:`app`)."""

    public_key: Any
    up: bool = True
    hide: set[str] = field(default_factory=set)
    refs: dict[str, _Ref] = field(default_factory=dict)
    log: list[tuple[str, str, int]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    """Held through each change of :attr:`refs` and each read of them all (the servers'
    calls come from several threads: a real DSS changes its references atomically)."""

    def __post_init__(self) -> None:
        self.app = self._make()

    def _caller(self, request: Request) -> str | None:
        header = request.headers.get("authorization", "")
        if not header.startswith("Bearer "):
            return None
        try:
            claims = jwt.decode(
                header[7:], self.public_key, algorithms=["RS256"], audience=AUDIENCE
            )
        except jwt.PyJWTError:
            return None
        if "utm.strategic_coordination" not in str(claims.get("scope", "")).split():
            return None
        return str(claims["sub"])

    def _reference(self, ref: _Ref, caller: str) -> dict[str, Any]:
        start = min(v.start for v in ref.extents)
        end = max(v.end for v in ref.extents)
        out = api.OperationalIntentReference(
            id=ref.id,
            manager=ref.manager,
            uss_availability=api.UssAvailabilityState.Unknown,
            version=ref.version,
            state=ref.state,
            time_start=api.Time(
                value=StringBasedDateTime(dt.datetime.fromtimestamp(start, dt.UTC))
            ),
            time_end=api.Time(value=StringBasedDateTime(dt.datetime.fromtimestamp(end, dt.UTC))),
            uss_base_url=ref.uss_base_url,
            subscription_id=str(uuid.uuid5(uuid.NAMESPACE_URL, ref.id)),
        )
        if caller == ref.manager:
            out["ovn"] = ref.ovn
        return json.loads(json.dumps(out))

    def _subscribers(self, extents: list[_Volume], caller: str) -> list[dict[str, Any]]:
        bases: dict[str, int] = {}
        for ref in list(self.refs.values()):
            if _meet(ref.extents, extents):
                bases.setdefault(ref.uss_base_url, 0)
                bases[ref.uss_base_url] += 1
        return [
            json.loads(
                json.dumps(
                    api.SubscriberToNotify(
                        uss_base_url=base,
                        subscriptions=[
                            api.SubscriptionState(
                                subscription_id=str(uuid.uuid5(uuid.NAMESPACE_URL, base)),
                                notification_index=n,
                            )
                        ],
                    )
                )
            )
            for base, n in sorted(bases.items())
        ]

    def _make(self) -> FastAPI:
        app = FastAPI()
        prefix = "/dss/v1/operational_intent_references"

        def answer(request: Request, status: int, body: Any = None) -> Response:
            self.log.append((request.method, request.url.path, status))
            content = b"" if body is None else json.dumps(body).encode()
            return Response(content, status_code=status, media_type="application/json")

        @app.post(f"{prefix}/query")
        async def query(request: Request) -> Response:
            caller = self._caller(request)
            if not self.up:
                return answer(request, 503, {"message": "down"})
            if caller is None:
                return answer(request, 401, {"message": "no token"})
            params = ImplicitDict.parse(
                await request.json(), api.QueryOperationalIntentReferenceParameters
            )
            area = [_volume(params.area_of_interest)]
            with self.lock:
                found = [
                    self._reference(r, caller)
                    for r in self.refs.values()
                    if r.id not in self.hide and _meet(r.extents, area)
                ]
            self.hide.clear()  # (hidden from one query: as if made just after it)
            return answer(request, 200, {"operational_intent_references": found})

        @app.get(prefix + "/{entityid}")
        async def get(request: Request, entityid: str) -> Response:
            caller = self._caller(request)
            if not self.up:
                return answer(request, 503, {"message": "down"})
            if caller is None:
                return answer(request, 401, {"message": "no token"})
            ref = self.refs.get(entityid)
            if ref is None:
                return answer(request, 404, {"message": "none"})
            return answer(
                request, 200, {"operational_intent_reference": self._reference(ref, caller)}
            )

        async def put(request: Request, entityid: str, ovn: str | None) -> Response:
            caller = self._caller(request)
            if not self.up:
                return answer(request, 503, {"message": "down"})
            if caller is None:
                return answer(request, 401, {"message": "no token"})
            params = ImplicitDict.parse(
                await request.json(), api.PutOperationalIntentReferenceParameters
            )
            with self.lock:
                old = self.refs.get(entityid)
                if (old is None) != (ovn is None):
                    return answer(request, 409, {"message": "exists, or no such OVN"})
                if old is not None and (old.ovn != ovn or old.manager != caller):
                    return answer(request, 409, {"message": "stale OVN"})
                extents = [_volume(v) for v in params.extents]
                key = set(params.get("key") or [])
                missing = [
                    r
                    for r in self.refs.values()
                    if r.id != entityid and r.ovn not in key and _meet(r.extents, extents)
                ]
                if missing:
                    body = api.AirspaceConflictResponse(
                        message="missing OVNs",
                        missing_operational_intents=[self._reference(r, caller) for r in missing],
                    )
                    return answer(request, 409, json.loads(json.dumps(body)))
                before = [] if old is None else old.extents
                subscribers = self._subscribers(extents + before, caller)
                ref = _Ref(
                    entityid,
                    caller,
                    1 if old is None else old.version + 1,
                    f"{entityid}_{uuid.uuid4()}",
                    api.OperationalIntentState(params.state).value,
                    str(params.uss_base_url),
                    extents,
                    dict(params),
                )
                self.refs[entityid] = ref
                body = api.ChangeOperationalIntentReferenceResponse(
                    subscribers=subscribers,
                    operational_intent_reference=self._reference(ref, caller),
                )
                return answer(request, 201 if old is None else 200, json.loads(json.dumps(body)))

        @app.put(prefix + "/{entityid}")
        async def create(request: Request, entityid: str) -> Response:
            return await put(request, entityid, None)

        @app.put(prefix + "/{entityid}/{ovn}")
        async def update(request: Request, entityid: str, ovn: str) -> Response:
            return await put(request, entityid, ovn)

        @app.delete(prefix + "/{entityid}/{ovn}")
        async def delete(request: Request, entityid: str, ovn: str) -> Response:
            caller = self._caller(request)
            if not self.up:
                return answer(request, 503, {"message": "down"})
            if caller is None:
                return answer(request, 401, {"message": "no token"})
            with self.lock:
                ref = self.refs.get(entityid)
                if ref is None:
                    return answer(request, 404, {"message": "none"})
                if ref.ovn != ovn or ref.manager != caller:
                    return answer(request, 409, {"message": "stale OVN"})
                del self.refs[entityid]
                body = api.ChangeOperationalIntentReferenceResponse(
                    subscribers=self._subscribers(ref.extents, caller),
                    operational_intent_reference=self._reference(ref, caller),
                )
            return answer(request, 200, json.loads(json.dumps(body)))

        return app
