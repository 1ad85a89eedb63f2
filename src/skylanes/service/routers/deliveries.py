"""``/v1/deliveries``: the UAS-ECDS delivery request, answered like an operation."""

from __future__ import annotations

import functools
from typing import Any

import anyio.to_thread
from fastapi import APIRouter, status

from skylanes.delivery import DeliveryRequest
from skylanes.service.core import Actor, Uss, UssRejection
from skylanes.service.deps import CallerDep, UssDep, public_operation
from skylanes.service.routers.operations import REJECTED, rejection_response
from skylanes.service.schemas import DeliveryIn, OperationPublic

__all__ = ["router"]

router = APIRouter(prefix="/v1/deliveries", tags=["deliveries"])


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=OperationPublic,
    responses=REJECTED,
    summary="A delivery: the paper's four cases in order; the first that fits is approved",
)
async def create_delivery(body: DeliveryIn, uss: UssDep, actor: CallerDep) -> Any:  # noqa: ANN401
    """Plan warehouse -> client -> warehouse, charging on the way when the battery needs it.

    The response's ``delivery_case`` says which of the paper's cases (1-4) was used. The
    request holds a planner slot throughout, awaited holding no thread (503 with
    ``Retry-After`` when the queue is full).
    """
    ticket = await uss.planners.wait()
    try:
        return await anyio.to_thread.run_sync(functools.partial(_delivery, body, uss, actor))
    finally:
        ticket.free()


def _delivery(body: DeliveryIn, uss: Uss, actor: Actor) -> Any:  # noqa: ANN401
    request = body.model_dump(mode="json")
    when = body.earliest_departure

    def build(op: str, now: int) -> DeliveryRequest:
        t_s = now + 1 if when is None else uss.to_step(when, round_up=True)
        return DeliveryRequest(
            client=body.client,
            start_warehouses=tuple(body.start_warehouses),
            final_warehouses=tuple(body.final_warehouses),
            chargers=tuple(body.chargers),
            earliest_departure=t_s,
            max_time_client=body.max_time_client,
            max_time_wf=body.max_time_wf,
            battery=body.battery,
            charge_time=body.charge_time,
            operation_id=op,
        )

    answer = uss.submit_delivery(actor, build=build, request=request)
    if isinstance(answer, UssRejection):
        return rejection_response(answer)
    return public_operation(uss, answer, actor.name)
