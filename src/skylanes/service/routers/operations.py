"""``/v1/operations``: plan or validate, read, list, change state, cancel."""

from __future__ import annotations

import functools
import json
import uuid
from typing import Annotated, Any, Literal

import anyio.to_thread
from fastapi import APIRouter, Depends, HTTPException, Query, status
from fastapi.responses import JSONResponse

from skylanes.errors import InvalidRequestError
from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.service import crud
from skylanes.service._inflight import constraints_of
from skylanes.service._slots import Ticket
from skylanes.service.core import Actor, Uss, UssRejection
from skylanes.service.db import OperatorRow
from skylanes.service.deps import CallerDep, UssDep, public_event, public_operation
from skylanes.service.schemas import (
    MAX_STEP,
    EventList,
    GroupOperationIn,
    Instant,
    OperationIn,
    OperationList,
    OperationPublic,
    PathOperationIn,
    RejectionPublic,
    State,
    StateIn,
    Step,
)

__all__ = ["rejection_response", "router"]

router = APIRouter(prefix="/v1/operations", tags=["operations"])

REJECTED: dict[int | str, dict[str, Any]] = {
    status.HTTP_409_CONFLICT: {"model": RejectionPublic, "description": "rejected: no plan"}
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    status.HTTP_404_NOT_FOUND: {"description": "no such operation of yours"}
}


def rejection_response(rejection: UssRejection) -> JSONResponse:
    """The 409 answer to a rejected request."""
    body = RejectionPublic(
        detail=rejection.message,
        reason=rejection.reason,
        kind=rejection.kind,
        conflict=rejection.conflict,
        zone=rejection.zone,
        zones=list(rejection.zones),
    )
    return JSONResponse(status_code=status.HTTP_409_CONFLICT, content=body.model_dump())


def _constraints(uss: Uss, body: GroupOperationIn) -> list[MaxFlight | Deadline | Dwell]:
    return constraints_of(body, uss.to_step)


def _name(uss: Uss, actor: Actor, operator_id: int) -> str:
    if operator_id == actor.id:
        return actor.name
    with uss.session() as s:
        row = s.get(OperatorRow, operator_id)
        return "?" if row is None else row.name


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=OperationPublic,
    responses=REJECTED,
    summary="Request(path) or Request(WG): approved (201) or rejected (409)",
)
async def create_operation(body: OperationIn, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """Validate an operator's path (VALIDATE_PATH) or plan waypoint groups (fast planner).

    The operation is stored durably before the 201 is sent. A waypoint-group request
    waits for a planner slot first, holding no thread (503 with ``Retry-After`` when the
    queue is full).
    """
    if isinstance(body, PathOperationIn):
        return await anyio.to_thread.run_sync(functools.partial(_path, body, uss, actor))
    ticket = await uss.planners.wait()
    try:
        return await anyio.to_thread.run_sync(functools.partial(_groups, body, uss, actor, ticket))
    finally:
        ticket.free()


def _path(body: PathOperationIn, uss: Uss, actor: Actor) -> Any:  # noqa: ANN401
    request = body.model_dump(mode="json")
    p = body.path
    departure = uss.to_step(p.departure, round_up=True)
    answer = uss.submit_path(
        actor, departure=departure, vertices=p.vertices, ground=p.ground, request=request
    )
    if isinstance(answer, UssRejection):
        return rejection_response(answer)
    return public_operation(uss, answer, actor.name)


def _groups(body: GroupOperationIn, uss: Uss, actor: Actor, ticket: Ticket) -> Any:  # noqa: ANN401
    request = body.model_dump(mode="json")
    groups = tuple(tuple(g) for g in body.waypoint_groups)
    constraints = _constraints(uss, body)
    when = body.earliest_departure

    def build(op: str, now: int) -> GroupRequest:
        t_s = now + 1 if when is None else uss.to_step(when, round_up=True)
        return GroupRequest(
            groups, t_s, tuple(constraints), operation_id=op, horizon=body.horizon_steps
        )

    answer = uss.submit_groups(actor, build=build, request=request, ticket=ticket)
    if isinstance(answer, UssRejection):
        return rejection_response(answer)
    return public_operation(uss, answer, actor.name)


def _listing(
    state: State | None = None,
    *,
    from_: Annotated[
        Step | Instant | None,
        Query(alias="from", description="flying at or after this step or instant"),
    ] = None,
    to: Annotated[
        Step | Instant | None, Query(description="flying at or before this step or instant")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_STEP)] = 0,
    trajectory: Annotated[
        Literal["none", "compact", "full"],
        Query(description="the steps of each trajectory: none, runs (compact), or all"),
    ] = "none",
) -> dict[str, Any]:
    """The listing's query parameters, as given."""
    return {
        "state": state,
        "from": from_,
        "to": to,
        "limit": limit,
        "offset": offset,
        "trajectory": trajectory,
    }


@router.get("", response_model=OperationList, summary="Your operations (an admin: all)")
def list_operations(
    uss: UssDep, actor: CallerDep, query: Annotated[dict[str, Any], Depends(_listing)]
) -> Any:  # noqa: ANN401
    """Your operations in approval order, filtered by state and by the time they fly.

    An admin lists every operator's operations. Summaries by default
    (``trajectory=none``); a page holds at most ``limit`` operations and stops before
    ``max_list_bytes`` of them (at least one): ``next_offset`` then says where the rest
    begins.
    """
    from_, to = query["from"], query["to"]
    from_step = None if from_ is None else uss.to_step(from_, round_up=False)
    to_step = None if to is None else uss.to_step(to, round_up=False)
    if from_step is not None and to_step is not None and to_step < from_step:
        msg = f"'to' (step {to_step}) is before 'from' (step {from_step})"
        raise InvalidRequestError(msg)
    where = crud.OperationFilter(
        state=query["state"],
        from_step=from_step,
        to_step=to_step,
        limit=query["limit"],
        offset=query["offset"],
    )
    rows = uss.list_operations(actor, where)
    names = uss.operator_names() if any(r.operator_id != actor.id for r in rows) else {}
    budget, size = uss.settings.max_list_bytes, 0
    ops: list[dict[str, Any]] = []
    for row in rows:
        name = names.get(row.operator_id, actor.name)
        op = public_operation(uss, row, name, trajectory=query["trajectory"])
        size += len(json.dumps(op, default=str))
        if ops and size > budget:
            break
        ops.append(op)
    more = len(ops) < len(rows) or len(rows) == where.limit
    return {
        "operations": ops,
        "count": len(ops),
        "next_offset": where.offset + len(ops) if more else None,
    }


def _readable_or_404(uss: Uss, actor: Actor, operation_id: str) -> Any:  # noqa: ANN401
    row = uss.get(actor, operation_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no operation {operation_id} of yours")
    return row


@router.get(
    "/{operation_id}", response_model=OperationPublic, responses=NOT_FOUND, summary="One operation"
)
def get_operation(operation_id: uuid.UUID, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """An operation of yours (an admin reads any)."""
    row = _readable_or_404(uss, actor, str(operation_id))
    return public_operation(uss, row, _name(uss, actor, row.operator_id))


@router.get(
    "/{operation_id}/events",
    response_model=EventList,
    responses=NOT_FOUND,
    summary="The audit log of one operation",
)
def operation_events(
    operation_id: uuid.UUID,
    uss: UssDep,
    actor: CallerDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_STEP)] = 0,
) -> Any:  # noqa: ANN401
    """Every state change of an operation of yours (an admin reads any), oldest first."""
    events = uss.events(actor, operation_id=str(operation_id), limit=limit, offset=offset)
    if events is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no operation {operation_id} of yours")
    names = uss.operator_names()
    out = [public_event(uss, e, names) for e in events]
    return {"events": out, "count": len(out)}


def _change(uss: Uss, actor: Actor, operation_id: str, state: str) -> Any:  # noqa: ANN401
    row = uss.transition(actor, operation_id, state)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no operation {operation_id} of yours")
    return public_operation(uss, row, actor.name)


@router.patch(
    "/{operation_id}",
    response_model=OperationPublic,
    responses={
        **NOT_FOUND,
        status.HTTP_403_FORBIDDEN: {"description": "another operator's (an admin reads it)"},
        status.HTTP_409_CONFLICT: {"description": "not allowed now"},
    },
    summary="Change state: accepted -> activated -> ended",
)
def change_state(operation_id: uuid.UUID, body: StateIn, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """Activate (take-off) or end an operation of yours; ending frees what it still holds.

    Ending records why: ``cancelled`` before the departure, ``ended_early`` in flight.
    """
    return _change(uss, actor, str(operation_id), body.state)


@router.delete(
    "/{operation_id}",
    response_model=OperationPublic,
    responses={
        **NOT_FOUND,
        status.HTTP_403_FORBIDDEN: {"description": "another operator's (an admin reads it)"},
        status.HTTP_409_CONFLICT: {"description": "already ended"},
    },
    summary="Cancel: end the operation and release its resources",
)
def cancel_operation(operation_id: uuid.UUID, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """End an operation of yours that has not ended: the same as PATCH ``ended``."""
    return _change(uss, actor, str(operation_id), "ended")
