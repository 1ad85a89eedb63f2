"""``/v1/zones``: airspace constraints, posted and lifted by authorities (and admins)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Body, Path, Response, status
from pydantic import BaseModel, Field

from skylanes.service.deps import AuthorityDep, CallerDep, UssDep

__all__ = ["router"]

router = APIRouter(prefix="/v1/zones", tags=["zones"])


class Stamp(BaseModel):
    """A step and the instant it starts."""

    step: int
    time: str


class ZonePublic(BaseModel):
    """A zone in force: what it is, what it blocks, and the approved operations crossing it."""

    id: str
    reason: str
    start: Stamp | None = Field(None, description="its first step (none: from the beginning)")
    end: Stamp | None = Field(None, description="the first step after it (none: permanent)")
    lower_m: float | None = None
    upper_m: float | None = None
    blocked_edges: int = Field(description="directed unit edges it blocks")
    blocked_hover_points: int = Field(description="hover points it blocks")
    crossing_operations: int = Field(
        description="operations approved before it that cross it (they keep their plans)"
    )
    feature: dict[str, Any] = Field(description="the zone as a GeoJSON Feature (times in steps)")


class ZoneList(BaseModel):
    """Zones in force."""

    zones: list[ZonePublic]


class Outcomes(BaseModel):
    """What became of the approved operations new zones cross (replanned at once)."""

    affected: int = Field(description="operations that crossed them when they were posted")
    rerouted: int = Field(description="through their remaining waypoint groups")
    diverted: int = Field(description="to the nearest reachable landing site")
    holding: int = Field(description="at a reserved hover point (contingent)")
    landed: int = 0
    cancelled: int = Field(0, description="not departed, and no way found")
    unchanged: int = Field(
        description="crossing them only within the next replan_lead_steps (kept as planned)"
    )


class ZonesPosted(ZoneList):
    """Zones put in force, and what became of the operations they crossed."""

    outcomes: Outcomes


_ZONE_DOC = Body(
    description="a GeoJSON Feature or FeatureCollection of Polygons, MultiPolygons or Points "
    "with radius_m; properties id, lower_m, upper_m, start, end, margin_m, reason "
    "(times as steps or ISO 8601 instants)",
)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=ZonesPosted,
    responses={
        403: {"description": "not an authority or an admin"},
        422: {"description": "a bad zone (nothing changes)"},
    },
    summary="Put zones in force (authority or admin); reroute what crosses them",
)
def post_zones(uss: UssDep, actor: AuthorityDep, doc: Annotated[dict[str, Any], _ZONE_DOC]) -> Any:  # noqa: ANN401
    """Block what the zones cover over their windows, from now on; all or none.

    Every approved operation that crosses them after the next ``replan_lead_steps``
    steps is replanned before the answer is sent, in one batch stored with the zones;
    each operator hears of its own in ``GET /v1/events``. With a DSS, their references
    are updated (and the subscribers told) before the answer too.
    """
    zones, outcomes = uss.zones.add(actor.id, doc)
    uss.announce()  # (with a DSS: the rerouted ones' references updated before the 201)
    return {"zones": zones, "outcomes": outcomes}


@router.get("", response_model=ZoneList, summary="The zones in force")
def list_zones(uss: UssDep, _actor: CallerDep) -> Any:  # noqa: ANN401
    """Every zone in force, in the order posted."""
    return {"zones": uss.zones.all()}


@router.get(
    "/{zone_id}",
    response_model=ZonePublic,
    responses={404: {"description": "no such zone in force"}},
    summary="One zone",
)
def get_zone(uss: UssDep, _actor: CallerDep, zone_id: Annotated[str, Path(max_length=128)]) -> Any:  # noqa: ANN401
    """The zone ``zone_id``."""
    return uss.zones.get(zone_id)


@router.delete(
    "/{zone_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses={
        403: {"description": "not an authority or an admin"},
        404: {"description": "no such zone in force"},
    },
    summary="Lift a zone (authority or admin)",
)
def delete_zone(
    uss: UssDep, _actor: AuthorityDep, zone_id: Annotated[str, Path(max_length=128)]
) -> Response:
    """Lift the zone: its resources are free again."""
    uss.zones.remove(zone_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
