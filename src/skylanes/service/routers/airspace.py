"""``/v1/airspace``: situational awareness (traffic per street, or resources per step)."""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Annotated, Any, Literal

import anyio.to_thread
import numpy as np
from fastapi import APIRouter, HTTPException, Query, status

from skylanes.service._occupancy import (
    resources_per_step,
    street_of_resource,
    streets_per_interval,
)
from skylanes.service.deps import CallerDep, UssDep
from skylanes.service.schemas import MAX_PATH_VERTICES, Instant, OccupancyPublic, Step

if TYPE_CHECKING:
    from skylanes.graph import UnitGraph
    from skylanes.service.core import Uss

__all__ = ["router"]

router = APIRouter(prefix="/v1/airspace", tags=["airspace"])
_NONE = np.empty(0, dtype=np.int64)


@cache
def _streets(unit: UnitGraph) -> np.ndarray:
    return street_of_resource(unit)


@router.get("/occupancy", response_model=OccupancyPublic, summary="Traffic in a window")
async def occupancy(
    uss: UssDep,
    actor: CallerDep,
    *,
    from_: Annotated[
        Step | Instant | None, Query(alias="from", description="default: now")
    ] = None,
    to: Annotated[
        Step | Instant | None, Query(description="default: 60 steps after 'from'")
    ] = None,
    view: Annotated[
        Literal["streets", "resources"],
        Query(description="streets: counts per street (anyone); resources: authorities"),
    ] = "streets",
    interval: Annotated[
        int, Query(ge=1, le=3600, description="steps per interval of the streets view")
    ] = 60,
) -> Any:  # noqa: ANN401
    """Traffic in ``[from, to]`` (the past is not kept), a page at a time.

    ``view=streets``: per interval of ``interval`` steps (for an operator at least
    ``occupancy_min_interval``), how many operations use each street (a segment of the
    map; ``/v1/graph`` gives each unit edge's street). A hovering drone counts on the
    street of its vertex's first edge. ``view=resources`` (an authority or an admin): the
    resources in use at each step, edge ids ``0 .. n_edges - 1`` and hover points
    ``n_edges + v``.
    """
    if view == "resources" and not actor.sees_traffic:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN, "view=resources needs the authority or admin role"
        )
    least = uss.settings.occupancy_min_interval
    if interval < least and not actor.sees_traffic:
        msg = f"an operator's intervals are at least {least} steps long ({interval} asked)"
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, msg)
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
    return await anyio.to_thread.run_sync(_page, uss, (start, stop), view, interval)


def _page(uss: Uss, window: tuple[int, int], view: str, interval: int) -> dict[str, Any]:
    start, stop = window
    now, uses = uss.occupancy(start, stop)
    start = max(start, now)
    budget = uss.settings.occupancy_page_entries
    out: dict[str, Any] = {"now": uss.stamp(now), "view": view, "n_edges": uss.unit.n_edges}
    entries, nxt = 0, None
    if view == "streets":
        # intervals are aligned on 'from', so a page's next 'from' starts an interval
        intervals: list[dict[str, Any]] = []
        for t, streets, counts in streets_per_interval(uses, _streets(uss.unit), start, interval):
            if intervals and entries + 2 * streets.size > budget:
                nxt = t
                break
            entries += 2 * streets.size
            intervals.append(
                {"start": uss.stamp(t), "streets": streets.tolist(), "operations": counts.tolist()}
            )
        out.update(interval_steps=interval, intervals=intervals)
    else:
        steps: list[dict[str, Any]] = []
        found = dict(resources_per_step(uses))
        for t in range(start, stop + 1):
            resources = found.get(t, _NONE)
            if steps and entries + resources.size + 1 > budget:
                nxt = t
                break
            entries += resources.size + 1
            steps.append({"step": t, "time": uss.step_time(t), "resources": resources.tolist()})
        out["steps"] = steps
    out["next"] = nxt
    return out
