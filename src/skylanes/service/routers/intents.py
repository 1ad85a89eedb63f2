"""``/v1/operations/{id}/intent``: an operation of yours as its ASTM F3548 intent."""

from __future__ import annotations

import uuid

from fastapi import APIRouter, HTTPException, Request, Response, status

from skylanes.service.deps import CallerDep, UssDep

__all__ = ["router"]

router = APIRouter(prefix="/v1/operations", tags=["operations"])


@router.get(
    "/{operation_id}/intent",
    responses={
        200: {"description": "GetOperationalIntentDetailsResponse (uas-standards)"},
        404: {"description": "no such operation of yours, or it has ended"},
    },
    summary="The operation's F3548 operational intent (reference and details)",
)
def get_intent(
    operation_id: uuid.UUID, request: Request, uss: UssDep, actor: CallerDep
) -> Response:
    """What a peer USS reads at ``GET /uss/v1/operational_intents/{entityid}``.

    Its reference names the entity id, the version, the OVN and the state (an admin
    reads any operation's).
    """
    row = uss.get(actor, str(operation_id))
    if row is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no operation {operation_id} of yours")
    body = request.app.state.f3548.details_of(row)
    return Response(body, media_type="application/json")
