"""What a zone blocks in a unit graph: shapely 2's STRtree over the unit pieces.

The tree over the 2D chords of the unit pieces (and one over the unit vertices) is built
once per graph and kept while the graph lives; each zone is projected into the graph's
CRS and asked of the trees with the vectorized ``dwithin`` predicate (docs/model.md
section 9).
"""

from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import Point, Polygon

from skylanes.errors import MapFormatError

if TYPE_CHECKING:
    from collections.abc import Iterable

    from pyproj import Transformer
    from shapely.geometry.base import BaseGeometry

    from skylanes.graph.unit import UnitGraph
    from skylanes.zones._model import Zone

__all__ = [
    "DENSIFY_DEG",
    "TOLERANCE_M",
    "Blocked",
    "blocked_resources",
    "blocked_resources_many",
    "project_zone",
]

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

DENSIFY_DEG = 1e-3
"""A polygon's edges are straight in longitude/latitude (as in GeoJSON): each edge is cut
into equal parts no longer than this many degrees before the vertices are projected."""
TOLERANCE_M = 1e-6
"""A resource this much farther than the margin is still blocked: rounding never lets a
resource through that the incursion check would count."""


@dataclass(frozen=True)
class Blocked:
    """What one zone blocks in one unit graph (at every step of the zone's window).

    Attributes
    ----------
    zone_id
        The zone's id.
    edges
        Directed unit edge ids (both directions of every blocked piece), sorted.
    vertices
        Unit vertices whose hover points are blocked, sorted.
    n_edges
        The graph's number of directed unit edges (hover point ``h(v)`` is resource
        ``n_edges + v``).
    """

    zone_id: str
    edges: IntArray
    vertices: IntArray
    n_edges: int

    @property
    def hover_points(self) -> IntArray:
        """Resource ids of the blocked hover points, ``n_edges + v``."""
        return self.vertices + self.n_edges

    @property
    def resources(self) -> IntArray:
        """Every blocked resource id: the edges, then the hover points."""
        return np.concatenate([self.edges, self.hover_points])


@dataclass(frozen=True, eq=False)
class _GraphIndex:
    """The STRtrees of one unit graph and the height ranges of its pieces."""

    pieces: shapely.STRtree
    points: shapely.STRtree
    z_low: FloatArray
    z_high: FloatArray
    vertex_z: FloatArray


_INDEXES: weakref.WeakKeyDictionary[UnitGraph, _GraphIndex] = weakref.WeakKeyDictionary()
_LOCK = threading.Lock()


def _index(unit: UnitGraph) -> _GraphIndex:
    """The trees of ``unit``, built on first use and kept as long as the graph lives."""
    with _LOCK:
        found = _INDEXES.get(unit)
        if found is None:
            a = unit.edge_src[0::2]
            b = unit.edge_dst[0::2]
            xy = unit.xyz[:, :2]
            # a vertical piece has a point for its 2D chord (the tree misses a zero-length
            # line in its dwithin queries)
            flat = (xy[a] == xy[b]).all(axis=1)
            chords = np.empty(a.shape[0], dtype=object)
            chords[flat] = shapely.points(xy[a[flat]])
            chords[~flat] = shapely.linestrings(np.stack([xy[a[~flat]], xy[b[~flat]]], axis=1))
            points = shapely.points(xy)
            z = unit.xyz[:, 2]
            found = _GraphIndex(
                pieces=shapely.STRtree(chords),
                points=shapely.STRtree(points),
                z_low=np.minimum(z[a], z[b]),
                z_high=np.maximum(z[a], z[b]),
                vertex_z=np.ascontiguousarray(z),
            )
            _INDEXES[unit] = found
        return found


@lru_cache(maxsize=32)
def _to_crs(crs: str) -> Transformer:
    from pyproj import Transformer

    return Transformer.from_crs("EPSG:4326", crs, always_xy=True)


@lru_cache(maxsize=32)
def _scale(crs: str, lon: float, lat: float) -> float:
    """The largest scale of the projection at ``(lon, lat)`` (Tissot's semi-major axis)."""
    from pyproj import Proj

    return float(Proj(crs).get_factors(lon, lat).tissot_semimajor)


def _densify_ring(coords: FloatArray) -> FloatArray:
    """Cut each edge of a closed ring into equal parts of at most :data:`DENSIFY_DEG`."""
    start, stop = coords[:-1], coords[1:]
    parts = np.maximum(np.ceil(np.abs(stop - start).max(axis=1) / DENSIFY_DEG), 1).astype(int)
    frac = [np.arange(n) / n for n in parts.tolist()]
    rows = np.repeat(np.arange(start.shape[0]), parts)
    tau = np.concatenate(frac)[:, None]
    out = start[rows] + tau * (stop - start)[rows]
    return np.vstack([out, coords[-1:]])


def project_zone(zone: Zone, crs: str) -> tuple[BaseGeometry | None, float]:
    """The zone's shape in ``crs`` and the distance that a resource must come within.

    A polygon is densified (:data:`DENSIFY_DEG`) and projected; a circle becomes its
    projected centre, with its radius (in ground metres, times the projection's scale
    there) added to the margin, which makes the distance exact. ``None`` when the zone
    cannot be projected into ``crs`` at all (it lies far outside the map).
    """
    tr = _to_crs(crs)
    if zone.polygon is not None:
        rings = []
        for ring in [zone.polygon.exterior, *zone.polygon.interiors]:
            dense = _densify_ring(np.asarray(ring.coords, dtype=np.float64)[:, :2])
            x, y = tr.transform(dense[:, 0], dense[:, 1])
            xy = np.column_stack([np.asarray(x), np.asarray(y)])
            if not np.isfinite(xy).all():
                return None, math.nan
            rings.append(xy)
        return Polygon(rings[0], holes=rings[1:] or None), zone.margin_m + TOLERANCE_M
    assert zone.center is not None
    assert zone.radius_m is not None
    lon, lat = zone.center
    x, y = tr.transform(lon, lat)
    scale = _scale(crs, lon, lat)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(scale)):
        return None, math.nan
    return Point(x, y), zone.radius_m * scale + zone.margin_m + TOLERANCE_M


def _graph_crs(unit: UnitGraph, crs: str | None) -> str:
    found = crs if crs is not None else unit.crs
    if found is None:
        msg = (
            f"{unit.source} has no geographic reference (CRS), and zones are in WGS84; "
            "give the CRS of its coordinates"
        )
        raise MapFormatError(msg)
    return found


def blocked_resources(unit: UnitGraph, zone: Zone, *, crs: str | None = None) -> Blocked:
    """The unit edges and hover points that ``zone`` blocks in ``unit``.

    A directed unit edge is blocked when its chord comes within the zone's margin of its
    shape (horizontally, in the graph's projected CRS) while its height range ``[min z,
    max z]`` meets the zone's band ``[lower_m, upper_m]``; a hover point when its vertex
    does (docs/model.md section 9). Both directions of a piece are blocked together. The
    zone's window is not looked at: the result holds at every step of it.

    Parameters
    ----------
    unit
        The unit graph; its STRtrees are built on the first call and kept.
    zone
        The zone.
    crs
        The CRS of the graph's coordinates, for a graph that records none (synthetic
        grids); by default the graph's own.

    Returns
    -------
    Blocked

    Raises
    ------
    MapFormatError
        The graph has no CRS and none is given.

    Examples
    --------
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> from skylanes.zones import Zone
    >>> unit = build_unit_graph(load_map("grid:3x3:10"), d=10)
    >>> local = "+proj=tmerc +lon_0=10 +lat_0=50 +units=m +ellps=WGS84"   # (0, 0) at 10E 50N
    >>> zone = Zone.circle("c", (10.0, 50.0), radius_m=1.0)             # around vertex 0
    >>> blocked = blocked_resources(unit, zone, crs=local)
    >>> blocked.vertices.tolist(), unit.edge_src[blocked.edges].tolist()
    ([0], [0, 1, 0, 3])
    """
    target = _graph_crs(unit, crs)
    index = _index(unit)
    empty = np.empty(0, dtype=np.int64)
    shape, distance = project_zone(zone, target)
    if shape is None:
        return Blocked(zone.id, empty, empty, unit.n_edges)
    pieces = index.pieces.query(shape, predicate="dwithin", distance=distance)
    pieces = pieces[(index.z_high[pieces] >= zone.lower_m) & (index.z_low[pieces] <= zone.upper_m)]
    pieces = np.sort(pieces.astype(np.int64))
    edges = np.column_stack([2 * pieces, 2 * pieces + 1]).ravel()
    verts = index.points.query(shape, predicate="dwithin", distance=distance)
    z = index.vertex_z[verts]
    verts = np.sort(verts[(z >= zone.lower_m) & (z <= zone.upper_m)].astype(np.int64))
    return Blocked(zone.id, edges, verts, unit.n_edges)


def blocked_resources_many(
    unit: UnitGraph, zones: Iterable[Zone], *, crs: str | None = None
) -> list[Blocked]:
    """:func:`blocked_resources` of every zone, in order (the trees built once)."""
    return [blocked_resources(unit, z, crs=crs) for z in zones]
