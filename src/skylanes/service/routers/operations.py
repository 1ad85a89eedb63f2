"""``/v1/operations``: plan or validate, read, list, change state, cancel."""

from __future__ import annotations

import uuid
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, HTTPException, Query, status
from fastapi.responses import JSONResponse

from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.service import crud
from skylanes.service.core import Actor, Uss, UssRejection
from skylanes.service.db import OperatorRow
from skylanes.service.deps import CallerDep, UssDep, public_operation
from skylanes.service.schemas import (
    MAX_STEP,
    DeadlineIn,
    DwellIn,
    GroupOperationIn,
    Instant,
    MaxFlightIn,
    OperationList,
    OperationPublic,
    PathOperationIn,
    RejectionPublic,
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
    )
    return JSONResponse(status_code=status.HTTP_409_CONFLICT, content=body.model_dump())


def _constraints(uss: Uss, body: GroupOperationIn) -> list[MaxFlight | Deadline | Dwell]:
    out: list[MaxFlight | Deadline | Dwell] = []
    for c in body.constraints:
        if isinstance(c, MaxFlightIn):
            out.append(MaxFlight(c.start, c.end, c.steps))
        elif isinstance(c, DeadlineIn):
            out.append(Deadline(c.group, uss.to_step(c.at, round_up=False)))
        elif isinstance(c, DwellIn):
            out.append(Dwell(c.group, c.steps, c.ground))
    return out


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
def create_operation(
    body: PathOperationIn | GroupOperationIn, uss: UssDep, actor: CallerDep
) -> Any:  # noqa: ANN401
    """Validate an operator's path (VALIDATE_PATH) or plan waypoint groups (fast planner).

    The operation is stored durably before the 201 is sent.
    """
    request = body.model_dump(mode="json")
    if isinstance(body, PathOperationIn):
        p = body.path
        departure = uss.to_step(p.departure, round_up=True)
        answer = uss.submit_path(
            actor, departure=departure, vertices=p.vertices, ground=p.ground, request=request
        )
    else:
        groups = tuple(tuple(g) for g in body.waypoint_groups)
        constraints = _constraints(uss, body)
        when = body.earliest_departure

        def build(op: str, now: int) -> GroupRequest:
            t_s = now + 1 if when is None else uss.to_step(when, round_up=True)
            return GroupRequest(
                groups, t_s, tuple(constraints), operation_id=op, horizon=body.horizon_steps
            )

        answer = uss.submit_groups(actor, build=build, request=request)
    if isinstance(answer, UssRejection):
        return rejection_response(answer)
    return public_operation(uss, answer, actor.name)


def _listing(
    state: Literal["accepted", "activated", "ended"] | None = None,
    from_: Annotated[
        Step | Instant | None,
        Query(alias="from", description="flying at or after this step or instant"),
    ] = None,
    to: Annotated[
        Step | Instant | None, Query(description="flying at or before this step or instant")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_STEP)] = 0,
) -> dict[str, Any]:
    """The listing's query parameters, as given."""
    return {"state": state, "from": from_, "to": to, "limit": limit, "offset": offset}


@router.get("", response_model=OperationList, summary="Your operations")
def list_operations(
    uss: UssDep, actor: CallerDep, query: Annotated[dict[str, Any], Depends(_listing)]
) -> Any:  # noqa: ANN401
    """Your operations in approval order, filtered by state and by the time they fly."""
    from_, to = query["from"], query["to"]
    where = crud.OperationFilter(
        state=query["state"],
        from_step=None if from_ is None else uss.to_step(from_, round_up=False),
        to_step=None if to is None else uss.to_step(to, round_up=False),
        limit=query["limit"],
        offset=query["offset"],
    )
    ops = [public_operation(uss, r, actor.name) for r in uss.list_operations(actor, where)]
    return {"operations": ops, "count": len(ops)}


def _own_or_404(uss: Uss, actor: Actor, operation_id: str) -> Any:  # noqa: ANN401
    row = uss.get(actor, operation_id)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no operation {operation_id} of yours")
    return row


@router.get(
    "/{operation_id}", response_model=OperationPublic, responses=NOT_FOUND, summary="One operation"
)
def get_operation(operation_id: uuid.UUID, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """An operation of yours (an admin may read any)."""
    row = _own_or_404(uss, actor, str(operation_id))
    return public_operation(uss, row, _name(uss, actor, row.operator_id))


def _change(uss: Uss, actor: Actor, operation_id: str, state: str, reason: str | None) -> Any:  # noqa: ANN401
    row = uss.transition(actor, operation_id, state, reason=reason)
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no operation {operation_id} of yours")
    return public_operation(uss, row, actor.name)


@router.patch(
    "/{operation_id}",
    response_model=OperationPublic,
    responses={**NOT_FOUND, status.HTTP_409_CONFLICT: {"description": "not allowed now"}},
    summary="Change state: accepted -> activated -> ended",
)
def change_state(operation_id: uuid.UUID, body: StateIn, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """Activate (take-off) or end an operation of yours; ending frees what it still holds."""
    reason = "completed" if body.state == "ended" else None
    return _change(uss, actor, str(operation_id), body.state, reason)


@router.delete(
    "/{operation_id}",
    response_model=OperationPublic,
    responses={**NOT_FOUND, status.HTTP_409_CONFLICT: {"description": "already ended"}},
    summary="Cancel: end the operation and release its resources",
)
def cancel_operation(operation_id: uuid.UUID, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """Cancel an operation of yours that has not ended."""
    return _change(uss, actor, str(operation_id), "ended", "cancelled")
