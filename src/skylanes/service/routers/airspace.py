"""``/v1/airspace``: situational awareness (which resources are in use, per step)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, status

from skylanes.service.deps import CallerDep, UssDep
from skylanes.service.schemas import MAX_PATH_VERTICES, Instant, OccupancyPublic, Step

__all__ = ["router"]

router = APIRouter(prefix="/v1/airspace", tags=["airspace"])


@router.get("/occupancy", response_model=OccupancyPublic, summary="Resources in use per step")
def occupancy(
    uss: UssDep,
    _actor: CallerDep,
    from_: Annotated[
        Step | Instant | None, Query(alias="from", description="default: now")
    ] = None,
    to: Annotated[
        Step | Instant | None, Query(description="default: 60 steps after 'from'")
    ] = None,
) -> Any:  # noqa: ANN401
    """Every resource in use at each step of ``[from, to]`` (the past is not kept).

    Resources are unit-edge ids ``0 .. n_edges - 1`` and hover points ``n_edges + v``.
    """
    now = uss.now_step()
    start = now if from_ is None else uss.to_step(from_, round_up=False)
    stop = start + 60 if to is None else uss.to_step(to, round_up=False)
    if stop < start:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "'to' is before 'from'")
    # the past is not kept, and no flight departs beyond the planning window nor lasts
    # longer than the longest path or horizon
    last = (
        now + uss.settings.max_lead_steps + max(MAX_PATH_VERTICES, uss.settings.max_horizon_steps)
    )
    start, stop = max(start, now), min(stop, last)
    limit = uss.settings.max_occupancy_steps
    if stop - start + 1 > limit:
        msg = f"at most {limit} steps per query ({stop - start + 1} asked)"
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, msg)
    now, steps = uss.occupancy(start, stop)
    return {
        "now": uss.stamp(now),
        "n_edges": uss.unit.n_edges,
        "steps": [{"step": t, "time": uss.step_time(t), "resources": r} for t, r in steps],
    }
