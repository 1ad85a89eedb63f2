"""``/v1/operators``: operator management, for admins."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, status

from skylanes.service import crud
from skylanes.service.db import OperatorRow
from skylanes.service.deps import AdminDep, CallerDep, UssDep, utc
from skylanes.service.schemas import OperatorCreated, OperatorIn, OperatorPublic, OperatorUpdate

__all__ = ["router"]

router = APIRouter(prefix="/v1/operators", tags=["operators"])


def _public(row: Any) -> dict[str, Any]:  # noqa: ANN401
    return {
        "id": row.id,
        "name": row.name,
        "role": row.role,
        "disabled": row.disabled,
        "max_priority": row.max_priority,
        "created_at": utc(row.created_at),
    }


@router.get("/me", response_model=OperatorPublic, summary="Who am I")
def me(uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """The operator the key belongs to."""
    with uss.session() as s:
        return _public(s.get(OperatorRow, actor.id))


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=OperatorCreated,
    responses={409: {"description": "the name is taken"}},
    summary="Add an operator (admin); its key is shown once",
)
def add_operator(body: OperatorIn, uss: UssDep, _admin: AdminDep) -> Any:  # noqa: ANN401
    """Create an operator and return its API key (only its hash is stored)."""
    with uss.session() as s:
        row, key = crud.create_operator(s, name=body.name, role=body.role)
        if body.max_priority:
            row.max_priority = body.max_priority
            s.commit()
        return {**_public(row), "api_key": key}


@router.get("", response_model=list[OperatorPublic], summary="All operators (admin)")
def list_all(uss: UssDep, _admin: AdminDep) -> Any:  # noqa: ANN401
    """Every operator."""
    with uss.session() as s:
        return [_public(r) for r in crud.list_operators(s)]


@router.patch(
    "/{operator_id}",
    response_model=OperatorPublic,
    responses={404: {"description": "no such operator"}},
    summary="Disable or enable an operator, or set its max_priority (admin)",
)
def update(
    operator_id: Annotated[int, Path(ge=1, le=2**31 - 1)],
    body: OperatorUpdate,
    uss: UssDep,
    admin: AdminDep,
) -> Any:  # noqa: ANN401
    """A disabled operator's key is refused (401); its operations stay.

    ``max_priority`` is the highest ``priority`` its requests may carry (above it: 403).
    """
    if operator_id == admin.id and body.disabled:
        raise HTTPException(status.HTTP_409_CONFLICT, "an admin cannot disable itself")
    with uss.session() as s:
        row = s.get(OperatorRow, operator_id)
        if row is not None and body.disabled is not None:
            row = crud.set_operator_disabled(s, operator_id=operator_id, disabled=body.disabled)
        if row is not None and body.max_priority is not None:
            row = crud.set_operator_max_priority(
                s, operator_id=operator_id, max_priority=body.max_priority
            )
    uss.forget_keys()
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no operator {operator_id}")
    return _public(row)
