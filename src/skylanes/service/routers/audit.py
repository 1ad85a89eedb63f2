"""``/v1/audit``: the audit log of every operation, for admins."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query

from skylanes.service.deps import AdminDep, UssDep, public_event
from skylanes.service.schemas import MAX_STEP, EventList

__all__ = ["router"]

router = APIRouter(prefix="/v1/audit", tags=["audit"])


@router.get("", response_model=EventList, summary="Every state change of every operation (admin)")
def audit_log(
    uss: UssDep,
    admin: AdminDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=MAX_STEP)] = 0,
) -> Any:  # noqa: ANN401
    """The audit log, in the order it was recorded.

    Who changed which operation, when, from which state to which, and which trajectory
    version it held.
    """
    events = uss.events(admin, limit=limit, offset=offset) or []
    names = uss.operator_names()
    out = [public_event(uss, e, names) for e in events]
    return {"events": out, "count": len(out)}
