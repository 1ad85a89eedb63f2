"""Flights after approval: replans, trajectory versions, telemetry, and the event stream."""

from __future__ import annotations

import functools
import math
import time
import uuid
from typing import TYPE_CHECKING, Annotated, Any

import anyio
import anyio.to_thread
from fastapi import APIRouter, Header, HTTPException, Query, Request, status
from fastapi.responses import StreamingResponse
from pyproj.exceptions import ProjError

from skylanes.conformance import graph_position
from skylanes.errors import InvalidRequestError
from skylanes.service.deps import CallerDep, UssDep, public_event, public_operation, utc
from skylanes.service.schemas import (
    MAX_STEP,
    EventPublic,
    ReplanIn,
    ReplanPublic,
    TelemetryAnswer,
    TelemetryIn,
    TelemetryList,
    VersionList,
)

if TYPE_CHECKING:
    from collections.abc import AsyncIterator

    from skylanes.service.core import Actor, Uss

__all__ = ["EVENT_KINDS", "router"]

router = APIRouter(tags=["in flight"])

EVENT_KINDS = (
    "affected_by_zone",
    "nonconforming",
    "replanned",
    "diverted",
    "contingent",
    "unchanged",
)
"""Audit-log reasons that name their event in the stream (other events: the new state)."""

_ERRORS: dict[int | str, dict[str, Any]] = {
    status.HTTP_404_NOT_FOUND: {"description": "no such operation of yours"},
    status.HTTP_403_FORBIDDEN: {"description": "another operator's (an admin reads it)"},
    status.HTTP_409_CONFLICT: {"description": "ended or landed: no plan to change"},
}


def _missing(operation_id: object) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no operation {operation_id} of yours")


@router.post(
    "/v1/operations/{operation_id}/replan",
    response_model=ReplanPublic,
    responses=_ERRORS,
    summary="Plan again what an operation of yours flies after the next few steps",
)
def replan_operation(
    operation_id: uuid.UUID, uss: UssDep, actor: CallerDep, body: ReplanIn | None = None
) -> Any:  # noqa: ANN401
    """Replan from the vertex the plan holds ``replan_lead_steps`` steps from now.

    With the drone's ``position`` (off its plan), it rejoins the graph at the nearest
    unit vertex it can reach by then instead (422 if there is none, or the graph has no
    coordinate system); its plan's steps until then stay reserved.

    The steps up to then are kept; the rest is planned again through the remaining
    waypoint groups under the original constraints (``rerouted``), else to the nearest
    reachable landing site (``diverted``), else the drone holds its hover point
    (``holding``; the operation becomes ``contingent``). When nothing it holds from then
    on is blocked, nothing changes (``unchanged``). A changed trajectory is a new
    version, stored before the answer is sent; the outcome is in the audit log and the
    event stream.
    """
    position = None
    if body is not None and body.position is not None:
        p = body.position
        try:
            x, y, z = graph_position(uss.unit, p.lon, p.lat, p.altitude_m)[0].tolist()
        except ProjError as exc:
            msg = f"the position cannot be put in the flight graph's coordinates: {exc}"
            raise InvalidRequestError(msg) from exc
        if not all(math.isfinite(v) for v in (x, y, z)):
            msg = "the position is outside the flight graph's coordinate system"
            raise InvalidRequestError(msg)
        position = (x, y, z)
    done = uss.inflight.replan_one(actor, str(operation_id), position=position)
    if done is None:
        raise _missing(operation_id)
    row, answer = done
    return {
        "outcome": answer.outcome,
        "version": row.trajectory_version,
        "since": uss.stamp(answer.since),
        "landing": answer.landing,
        "reason": answer.reason,
        "operation": public_operation(uss, row, actor.name),
    }


@router.get(
    "/v1/operations/{operation_id}/versions",
    response_model=VersionList,
    responses={status.HTTP_404_NOT_FOUND: _ERRORS[status.HTTP_404_NOT_FOUND]},
    summary="Every trajectory version of an operation",
)
def operation_versions(operation_id: uuid.UUID, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """The trajectories an operation of yours (an admin: any) has had, numbered from 1."""
    found = uss.inflight.versions(actor, str(operation_id))
    if found is None:
        raise _missing(operation_id)
    out = [
        {
            "version": v["version"],
            "outcome": v["outcome"],
            "cause": v["cause"],
            "since": None if v["since"] is None else uss.stamp(v["since"]),
            "planned_at": None if v["step"] is None else uss.stamp(v["step"]),
            "reason": v["reason"],
            "rejoined": v["rejoined"],
            "landing": v["landing"],
            "trajectory": {
                "departure": uss.stamp(v["t0"]),
                "arrival": uss.stamp(v["t_end"]),
                "vertices": v["vertices"],
                "ground": [bool(g) for g in v["ground"]],
            },
            "visits": [
                {
                    "group": x["group"],
                    "vertex": x["vertex"],
                    "arrival": uss.stamp(x["arrival"]),
                    "departure": uss.stamp(x["departure"]),
                }
                for x in v["visits"]
            ],
        }
        for v in found
    ]
    return {"versions": out, "count": len(out)}


@router.post(
    "/v1/operations/{operation_id}/telemetry",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=TelemetryAnswer,
    responses={
        **_ERRORS,
        status.HTTP_429_TOO_MANY_REQUESTS: {
            "description": "more than telemetry_per_second posts for this operation"
        },
    },
    summary="Report where an operation's drone is",
)
def post_telemetry(
    operation_id: uuid.UUID, body: TelemetryIn, uss: UssDep, actor: CallerDep
) -> Any:  # noqa: ANN401
    """Store one or more positions of a drone of yours (stored before the answer).

    At most ``telemetry_per_second`` posts per operation per second (bursts of
    ``telemetry_burst``); past that, 429 with ``Retry-After``.
    """
    positions = []
    for p in body.positions:
        when = p.time
        at = uss.steps.instant(when) if isinstance(when, int) else utc(when)
        positions.append({"time": at, "lon": p.lon, "lat": p.lat, "altitude_m": p.altitude_m})
    row = uss.inflight.report(actor, str(operation_id), positions)
    if row is None:
        raise _missing(operation_id)
    return {
        "stored": len(positions),
        "state": row.state,
        "trajectory_version": row.trajectory_version,
    }


@router.get(
    "/v1/operations/{operation_id}/telemetry",
    response_model=TelemetryList,
    responses={status.HTTP_404_NOT_FOUND: _ERRORS[status.HTTP_404_NOT_FOUND]},
    summary="The positions reported for an operation",
)
def get_telemetry(
    operation_id: uuid.UUID,
    uss: UssDep,
    actor: CallerDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_STEP)] = 0,
) -> Any:  # noqa: ANN401
    """The positions reported for an operation of yours (an admin: any), oldest first."""
    rows = uss.inflight.positions(actor, str(operation_id), limit=limit, offset=offset)
    if rows is None:
        raise _missing(operation_id)
    out = [
        {
            "time": utc(r.time),
            "lon": r.lon,
            "lat": r.lat,
            "altitude_m": r.altitude_m,
            "received_at": utc(r.received_at),
        }
        for r in rows
    ]
    return {"positions": out, "count": len(out)}


def _last_event_id(header: str | None, after: int | None) -> int:
    """Where a stream resumes: ``Last-Event-ID`` (or ``after``), else from the start."""
    if header is None or not header.strip():
        return 0 if after is None else after
    text = header.strip()
    if not text.isdigit() or len(text) > 18:
        msg = f"Last-Event-ID must be an event id (a whole number), got {text[:40]!r}"
        raise InvalidRequestError(msg)
    return int(text)


def _frame(uss: Uss, event: Any, names: dict[int, str]) -> str:  # noqa: ANN401
    """One server-sent event: ``id``, ``event`` (its kind) and ``data`` (JSON)."""
    kind = event.reason if event.reason in EVENT_KINDS else event.to_state
    data = EventPublic.model_validate(public_event(uss, event, names)).model_dump_json()
    return f"id: {event.id}\nevent: {kind}\ndata: {data}\n\n"


POLL_SECONDS = 0.2
"""How often a stream looks whether an event was committed (no thread is held)."""
QUIET_SECONDS = 2.0
"""A stream reads storage at least this often (events that announce no commit)."""
HEARTBEAT_SECONDS = 15.0
"""A comment line is sent after this long without events (keeps proxies from closing)."""


async def _stream(
    request: Request, uss: Uss, actor: Actor, after: int, seconds: float
) -> AsyncIterator[str]:
    yield "retry: 1000\n\n"
    end = time.monotonic() + seconds
    names = await anyio.to_thread.run_sync(uss.operator_names)
    last_read = last_sent = time.monotonic()
    inflight = uss.inflight
    while True:
        generation = inflight.generation
        events = await anyio.to_thread.run_sync(
            functools.partial(inflight.events_after, actor, after)
        )
        last_read = time.monotonic()
        for e in events:
            if e.operator_id not in names or (e.actor_id is not None and e.actor_id not in names):
                names = await anyio.to_thread.run_sync(uss.operator_names)
            yield _frame(uss, e, names)
            after = e.id
            last_sent = last_read
        if len(events) == 100:  # (more are waiting)
            continue
        while inflight.generation == generation and time.monotonic() - last_read < QUIET_SECONDS:
            if time.monotonic() >= end or await request.is_disconnected():
                return
            if time.monotonic() - last_sent > HEARTBEAT_SECONDS:
                yield ": keep-alive\n\n"
                last_sent = time.monotonic()
            await anyio.sleep(POLL_SECONDS)
        if time.monotonic() >= end:
            return


@router.get(
    "/v1/events",
    response_class=StreamingResponse,
    responses={
        status.HTTP_200_OK: {
            "content": {"text/event-stream": {}},
            "description": "Server-Sent Events, oldest first, each with its audit-log id",
        }
    },
    summary="Your operations' events, as a Server-Sent Events stream",
)
async def events(
    request: Request,
    uss: UssDep,
    actor: CallerDep,
    *,
    last_event_id: Annotated[
        str | None,
        Header(alias="Last-Event-ID", description="resume after this event id"),
    ] = None,
    after: Annotated[
        int | None,
        Query(ge=0, le=MAX_STEP, description="resume after this event id (no header)"),
    ] = None,
    wait: Annotated[
        float | None,
        Query(
            ge=0,
            le=86_400,
            description="end the stream after this many seconds (at most "
            "events_stream_seconds; 0: send what is stored and end)",
        ),
    ] = None,
) -> StreamingResponse:
    """Every event of your operations (an admin: everyone's), as they are stored.

    Each event's ``id`` is its audit-log id and its ``event`` its kind: ``replanned``,
    ``diverted``, ``contingent``, ``unchanged`` (with the new version and what the replan
    did), ``nonconforming``, ``affected_by_zone``, or the state it moved to
    (``accepted``, ``activated``, ``ended``). Events are durable before they are sent;
    a client that reconnects with ``Last-Event-ID`` (browsers' ``EventSource`` does)
    gets every event after it, across restarts of the USS. The stream ends after
    ``events_stream_seconds``.
    """
    start = _last_event_id(last_event_id, after)
    seconds = uss.settings.events_stream_seconds
    if wait is not None:
        seconds = min(seconds, wait)
    return StreamingResponse(
        _stream(request, uss, actor, start, seconds),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"},
    )
