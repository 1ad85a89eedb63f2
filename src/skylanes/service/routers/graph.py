"""``/v1/graph``: the flight graph as GeoJSON (WGS84)."""

from __future__ import annotations

import json
from functools import cache
from typing import TYPE_CHECKING

from fastapi import APIRouter, HTTPException, Response, status

from skylanes.errors import SkylanesError
from skylanes.graph import unit_graph_geojson
from skylanes.service.deps import UssDep

if TYPE_CHECKING:
    from skylanes.graph import UnitGraph

__all__ = ["router"]

router = APIRouter(prefix="/v1", tags=["graph"])


@cache
def _geojson(unit: UnitGraph) -> bytes:
    return json.dumps(unit_graph_geojson(unit)).encode()


@router.get(
    "/graph",
    response_class=Response,
    responses={
        200: {"content": {"application/geo+json": {}}, "description": "GeoJSON"},
        409: {"description": "the map has no geographic reference (a synthetic grid)"},
    },
    summary="The unit graph: vertices and directed unit edges with their ids",
)
def graph(uss: UssDep) -> Response:
    """The flight graph (no key needed: it is public)."""
    try:
        body = _geojson(uss.unit)
    except SkylanesError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    return Response(body, media_type="application/geo+json")
