"""The FastAPI application of the USS.

Examples
--------
>>> from fastapi.testclient import TestClient
>>> from skylanes.service import ServiceSettings, create_app
>>> app = create_app(ServiceSettings(map="grid:2x2:20", db_url="sqlite://"))
>>> with TestClient(app) as client:
...     client.get("/healthz").json()["status"]
'ok'
"""

from __future__ import annotations

import contextlib
import gc
import logging
import time
from typing import TYPE_CHECKING

import anyio.to_thread
from fastapi import FastAPI, HTTPException, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from prometheus_client import start_http_server
from sqlalchemy.exc import SQLAlchemyError

from skylanes import __version__
from skylanes.errors import SkylanesError, StorageError
from skylanes.graph import open_flight_graph
from skylanes.service._dss import Coordinator
from skylanes.service._f3548 import F3548Desk
from skylanes.service._http import BodyGate, error_response, json_safe
from skylanes.service.core import Uss
from skylanes.service.db import make_engine, make_sessionmaker
from skylanes.service.deps import authenticate, authenticate_cached
from skylanes.service.routers import (
    airspace,
    audit,
    deliveries,
    graph,
    health,
    inflight,
    intents,
    operations,
    operators,
    view,
    zones,
)
from skylanes.service.routers import uss as uss_api
from skylanes.service.settings import ServiceSettings

if TYPE_CHECKING:
    import datetime as dt
    from collections.abc import AsyncIterator, Callable

    import httpx
    from sqlalchemy.engine import Engine
    from starlette.types import ASGIApp, Message, Receive, Scope, Send

    from skylanes.graph import UnitGraph
    from skylanes.service.metrics import ServiceMetrics

__all__ = ["create_app"]

logger = logging.getLogger(__name__)

DESCRIPTION = """
Pre-flight conflict detection and resolution for drone operators (the paper's Figure 1).

Send `Request(path)` or `Request(WG)` to `POST /v1/operations` (or a delivery to
`POST /v1/deliveries`); the USS answers `201 Approved(path)` or `409 Rejected`, with the
reason and the first conflict. Every call but `/healthz` (which says only `ok` without a
key) and `/v1/graph` needs `Authorization: Bearer KEY` (create keys with
`skylanes operators add NAME`); `/metrics` needs an authority's or an admin's key.
"""


class _Guard:
    """Pure ASGI middleware: refuses bodies over the limit (413) and counts requests."""

    def __init__(self, app: ASGIApp, *, max_body: int, metrics: ServiceMetrics) -> None:
        self.app = app
        self.max_body = max_body
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status_code = [500]

        async def send_counted(message: Message) -> None:
            if message["type"] == "http.response.start":
                status_code[0] = message["status"]
            await send(message)

        too_large = f"request body over {self.max_body} bytes"
        declared = dict(scope.get("headers") or []).get(b"content-length")
        too_big = False
        if declared is not None:
            try:
                too_big = int(declared) > self.max_body
            except ValueError:
                too_big = False
        received = 0

        async def receive_limited() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body:  # a chunked body: no length was declared
                    raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE, too_large)
            return message

        if too_big:
            response = JSONResponse(
                {"detail": too_large}, status_code=status.HTTP_413_CONTENT_TOO_LARGE
            )
            await response(scope, receive, send_counted)
        else:
            await self.app(scope, receive_limited, send_counted)
        route = scope.get("route")
        path = getattr(route, "path", "unmatched")
        method = scope["method"] if scope["method"] in _METHODS else "other"
        self.metrics.requests.labels(method, path, str(status_code[0])).inc()


_METHODS = frozenset({"GET", "POST", "PUT", "PATCH", "DELETE", "HEAD", "OPTIONS"})


def _lifespan(
    uss: Uss, settings: ServiceSettings, engine: Engine
) -> Callable[[FastAPI], contextlib.AbstractAsyncContextManager[None]]:
    """What the server does when it starts serving and when it stops."""

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        # few threads: planning is serialized anyway, and fewer threads contend less
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.worker_threads
        # what exists now (the graph, the modules, the rebuilt airspace) lives as long as
        # the server: keep it out of the collector's full passes, which otherwise stall
        # requests for tens of milliseconds
        gc.collect()
        gc.freeze()
        young, middle, _ = gc.get_threshold()
        gc.set_threshold(young, middle, 1000)  # full passes rarely: they scan the airspace
        listener = None
        if settings.metrics_port is not None:  # the metrics on a listener of their own
            listener, _ = start_http_server(
                settings.metrics_port, addr=settings.metrics_host, registry=uss.metrics.registry
            )
        if uss.dss is not None:  # (references left by a crash deleted, ours brought up)
            try:
                await anyio.to_thread.run_sync(uss.dss.reconcile)
            except SkylanesError as exc:
                logger.warning("the DSS could not be reconciled at start-up: %s", exc)
        uss.inflight.start()  # (silent drones, holding ones retried)
        if uss.replica is not None:  # (the changes of the other servers, applied)
            uss.replica.start(uss.sync)
        try:
            yield
        finally:
            if uss.replica is not None:
                uss.replica.stop()
            uss.inflight.stop()
            if listener is not None:
                listener.shutdown()
                listener.server_close()
            uss.writer.release()
            engine.dispose()

    return lifespan


def create_app(
    settings: ServiceSettings | None = None,
    *,
    unit: UnitGraph | None = None,
    clock: Callable[[], dt.datetime] | None = None,
    dss_http: httpx.Client | None = None,
) -> FastAPI:
    """The USS app for ``settings``: loads the map, opens storage, rebuilds the airspace.

    Parameters
    ----------
    settings
        Defaults to the environment (``SKYLANES_*``).
    unit
        A unit graph already built (else built from ``settings.map``).
    clock
        The present time (aware UTC); tests pass a fake one.
    dss_http
        The HTTP client that reaches the DSS and the peers (with ``dss_base_url``; by
        default one with ``dss_timeout_seconds``).

    Raises
    ------
    SkylanesError
        A bad map, a database that cannot be opened, or one created with other settings.
    """
    settings = settings or ServiceSettings()
    t0 = time.perf_counter()
    if unit is None:
        unit = open_flight_graph(settings.map, d=settings.d, crop=settings.crop)
    loaded = time.perf_counter() - t0
    engine = make_engine(settings.db_url)
    try:
        uss = Uss(settings, unit, engine, make_sessionmaker(engine), clock=clock)
    except BaseException:
        engine.dispose()
        raise
    try:
        desk = F3548Desk(uss)
        uss.passable = desk.passable  # (peers' intents of lower priorities: docs/f3548.md)
        if settings.dss_base_url is not None:
            uss.dss = Coordinator(uss, desk, dss_http)
    except BaseException:
        uss.writer.release()
        engine.dispose()
        raise
    uss.metrics.startup.labels("graph").set(loaded)

    lifespan = _lifespan(uss, settings, engine)

    # Swagger UI at /docs from files shipped with fastapi-offline: it works without
    # access to a CDN, as a USS on a closed network needs
    app = FastAPIOffline(
        lifespan=lifespan,
        title="skylanes USS",
        version=__version__,
        description=DESCRIPTION,
        openapi_url="/openapi.json",
        docs_url="/docs",
        redoc_url=None,
    )
    app.state.uss = uss
    app.state.f3548 = desk  # (the /uss/v1 API: docs/f3548.md)
    app.state.dss = uss.dss
    for r in (
        operations,
        intents,
        inflight,
        deliveries,
        airspace,
        graph,
        operators,
        zones,
        view,
        audit,
        health,
        uss_api,
    ):
        app.include_router(r.router)
    app.add_middleware(
        BodyGate,
        authenticate=lambda header: authenticate(uss, header),
        authenticate_now=lambda header: authenticate_cached(uss, header),
        max_body=settings.max_body_bytes,
        body_timeout=settings.body_timeout_seconds,
    )
    app.add_middleware(_Guard, max_body=settings.max_body_bytes, metrics=uss.metrics)

    @app.exception_handler(RequestValidationError)
    async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's own answer, made JSON-safe: an error may echo a number JSON cannot
        # carry (NaN, inf), which would turn the 422 into a 500
        detail = json_safe(jsonable_encoder(exc.errors()))
        return JSONResponse({"detail": detail}, status_code=422)

    @app.exception_handler(SkylanesError)
    async def _skylanes_error(_request: Request, exc: SkylanesError) -> JSONResponse:
        # the status follows from the error's branch in skylanes.errors
        return error_response(exc)

    @app.exception_handler(SQLAlchemyError)
    async def _storage_error(_request: Request, exc: SQLAlchemyError) -> JSONResponse:
        # the database did not answer (a connection cut, a server restarting): 503, and
        # nothing half-done, each change being one transaction
        logger.warning("storage failed: %s", str(exc).splitlines()[0])
        msg = f"storage failed ({exc.__class__.__name__}); try again"
        return error_response(StorageError(msg))

    logger.info("USS ready: %s, %s", unit.source, engine.url.render_as_string(hide_password=True))
    return app
