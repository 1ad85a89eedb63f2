"""``/v1/graph``: the flight graph as GeoJSON (WGS84)."""

from __future__ import annotations

import json
from functools import cache
from typing import TYPE_CHECKING

from fastapi import APIRouter, Response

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
    responses={200: {"content": {"application/geo+json": {}}, "description": "GeoJSON"}},
    summary="The unit graph: vertices and directed unit edges with their ids",
)
def graph(uss: UssDep) -> Response:
    """The flight graph (no key needed: it is public)."""
    return Response(_geojson(uss.unit), media_type="application/geo+json")
