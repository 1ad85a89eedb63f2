"""The viewer's basemap: building footprints, water and green areas of the map's OSM file.

Read from the same extract the flight graph was built from (OSM XML with osmnx, PBF with
pyrosm), clipped to the graph's box and projected into its CRS, so that the page carries
it and fetches nothing.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from skylanes.errors import MapFormatError
from skylanes.viz._columns import b64

if TYPE_CHECKING:
    from skylanes.graph.unit import UnitGraph

__all__ = ["KINDS", "basemap_payload"]

logger = logging.getLogger(__name__)

KINDS = ("building", "water", "green", "landuse")
"""The kinds of area drawn, by their code in the page's ``kinds`` column."""
_GREEN = {
    "park", "garden", "pitch", "stadium", "recreation_ground", "grass", "wood", "scrub",
    "forest", "meadow", "grassland", "cemetery", "village_green", "golf_course",
}  # fmt: skip
_TAGS: dict[str, bool | str | list[str]] = {
    "building": True,
    "natural": ["water", "wood", "scrub", "grassland", "wetland"],
    "water": True,
    "leisure": ["park", "garden", "pitch", "stadium", "golf_course"],
    "landuse": True,
}
MARGIN_M = 100.0
"""How far past the graph's box the basemap reaches."""


def _osm_path(source: str) -> Path:
    from skylanes.graph._osm import embedded_pbf
    from skylanes.graph.maps import EMBEDDED_MAPS

    if source.lower() in EMBEDDED_MAPS:
        return embedded_pbf(EMBEDDED_MAPS[source.lower()])
    path = Path(source)
    if not path.name.endswith((".osm", ".osm.bz2", ".osm.pbf", ".xml")) or not path.is_file():
        msg = (
            f"a basemap is read from the map's OpenStreetMap file (.osm, .osm.bz2, .osm.pbf "
            f"or a named map); {source!r} is none"
        )
        raise MapFormatError(msg)
    return path


def _features(path: Path) -> Any:  # noqa: ANN401 - a GeoDataFrame
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pyrosm's and osmnx's own deprecation notes
        if path.name.endswith(".pbf"):
            from pyrosm import OSM

            osm = OSM(str(path))
            parts = [osm.get_buildings(), osm.get_natural(), osm.get_landuse()]
            parts = [p for p in parts if p is not None and len(p)]
            if not parts:
                return None
            import pandas as pd

            return pd.concat(parts, ignore_index=True)
        import osmnx as ox
        from osmnx._errors import InsufficientResponseError

        try:
            return ox.features_from_xml(path, tags=_TAGS)
        except InsufficientResponseError:  # no area with these tags in the file
            return None


def _kind(row: Any) -> int:  # noqa: ANN401 - a row of a GeoDataFrame
    def tag(name: str) -> str | None:
        value = row.get(name)
        return value if isinstance(value, str) else None

    if tag("building"):
        return 0
    if (
        tag("natural") in ("water", "wetland")
        or tag("water")
        or tag("landuse")
        in (
            "basin",
            "reservoir",
        )
    ):
        return 1
    if {tag("leisure"), tag("landuse"), tag("natural")} & _GREEN:
        return 2
    return 3


def basemap_payload(unit: UnitGraph, source: str) -> dict[str, Any]:
    """The areas of ``source`` (the map's OSM file) around ``unit``, as page columns.

    Columns: ``kinds`` (one code of :data:`KINDS` per polygon), ``polygon_rings`` (each
    polygon's first ring, and the total at the end), ``ring_points`` (each ring's first
    point, and the total), ``xy`` (Float32 ``x, y`` relative to the graph's origin).

    Raises
    ------
    MapFormatError
        ``source`` is not an OpenStreetMap file, or the graph has no CRS.
    """
    import shapely
    from pyproj import Transformer
    from shapely.geometry import MultiPolygon, Polygon

    if unit.crs is None:
        msg = f"{unit.source} has no geographic reference: no basemap can be placed on it"
        raise MapFormatError(msg)
    gdf = _features(_osm_path(source))
    lo = unit.xyz[:, :2].min(axis=0)
    hi = unit.xyz[:, :2].max(axis=0)
    area = shapely.box(lo[0] - MARGIN_M, lo[1] - MARGIN_M, hi[0] + MARGIN_M, hi[1] + MARGIN_M)
    to_map = Transformer.from_crs("EPSG:4326", unit.crs, always_xy=True)

    def project(c: np.ndarray) -> np.ndarray:
        x, y = to_map.transform(c[:, 0], c[:, 1])
        return np.column_stack([x, y])

    kinds: list[int] = []
    polygon_rings: list[int] = []
    ring_points: list[int] = []
    coords: list[np.ndarray] = []
    points = 0
    rows = [] if gdf is None else [row for _, row in gdf.iterrows()]
    shapes = shapely.transform(np.array([r.geometry for r in rows], dtype=object), project)
    for row, whole in zip(rows, shapes, strict=True):
        if not isinstance(whole, Polygon | MultiPolygon) or not whole.intersects(area):
            continue
        shape = shapely.clip_by_rect(whole, *area.bounds)
        parts = list(shape.geoms) if isinstance(shape, MultiPolygon) else [shape]
        for part in parts:
            if not isinstance(part, Polygon) or part.is_empty:
                continue
            kinds.append(_kind(row))
            polygon_rings.append(len(ring_points))
            for ring in [part.exterior, *part.interiors]:
                xy = np.asarray(ring.coords, dtype=np.float64)[:, :2] - lo
                ring_points.append(points)
                coords.append(xy)
                points += xy.shape[0]
    polygon_rings.append(len(ring_points))
    ring_points.append(points)
    xy = np.concatenate(coords) if coords else np.zeros((0, 2))
    logger.info("basemap: %d areas, %d points from %s", len(kinds), points, source)
    return {
        "kinds": b64(kinds, "u1"),
        "kind_names": list(KINDS),
        "polygon_rings": b64(polygon_rings, "<i4"),
        "ring_points": b64(ring_points, "<i4"),
        "xy": b64(xy.ravel(), "<f4"),
        "count": len(kinds),
    }
