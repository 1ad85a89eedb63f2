"""Small graphs placed on the globe, and zones drawn in their local metres."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from pyproj import Transformer

from skylanes.graph import build_unit_graph, load_map, spatial_graph_from_segments
from skylanes.zones import Zone

LON0, LAT0 = -80.19, 25.77
LOCAL = f"+proj=tmerc +lon_0={LON0} +lat_0={LAT0} +k=1 +x_0=0 +y_0=0 +ellps=WGS84 +units=m"
"""A transverse Mercator CRS whose origin is downtown Miami: grid metres become WGS84."""

_TO_LONLAT = Transformer.from_crs(LOCAL, "EPSG:4326", always_xy=True)


def lonlat(x, y):
    lon, lat = _TO_LONLAT.transform(np.asarray(x, float), np.asarray(y, float))
    return np.column_stack([lon, lat])


def grid(spec: str = "grid:5x5:10", d: float = 10.0):
    """The unit graph of a grid spec, with :data:`LOCAL` as its CRS."""
    return replace(build_unit_graph(load_map(spec), d=d), crs=LOCAL)


def two_layers():
    """A 3x3 grid of 10 m at z = 0 and the same at z = 50, joined by a vertical segment
    at every vertex."""
    pts = [(10.0 * c, 10.0 * r, z) for z in (0.0, 50.0) for r in range(3) for c in range(3)]
    edges = []
    for layer in (0, 9):
        for r in range(3):
            for c in range(3):
                v = layer + 3 * r + c
                if c < 2:
                    edges.append((v, v + 1))
                if r < 2:
                    edges.append((v, v + 3))
    edges += [(v, v + 9) for v in range(9)]
    return build_unit_graph(spatial_graph_from_segments(pts, edges, crs=LOCAL), d=10.0)


def square(zone_id: str, x0: float, y0: float, x1: float, y1: float, **kwargs) -> Zone:
    """A polygon zone over the local box ``[x0, x1] x [y0, y1]``."""
    ring = lonlat([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0])
    return Zone.from_polygon(zone_id, [ring.tolist()], **kwargs)


def disc(zone_id: str, x: float, y: float, radius_m: float, **kwargs) -> Zone:
    """A circle zone around the local point ``(x, y)``."""
    return Zone.circle(zone_id, lonlat([x], [y])[0].tolist(), radius_m, **kwargs)


def edges_of(unit, pairs):
    """Sorted directed edge ids of the pieces ``(u, v)``, both directions."""
    out = []
    for u, v in pairs:
        out += [unit.find_edge(u, v), unit.find_edge(v, u)]
    assert -1 not in out
    return sorted(out)
