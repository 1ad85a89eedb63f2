"""An independent containment check of operational intents, from their JSON bodies alone.

It knows nothing of how the volumes were made: it parses the body with the uas-standards
types, places each polygon in the trajectory's projected CRS (each edge followed as the
geodesic F3548 says it is, for edges long enough for that to matter), samples the
drone's position at sub-step resolution (linear between the steps, docs/model.md
section 6), and asks, for every sample, whether some volume whose time window holds the
instant holds the position with the margin ``d / 2`` on every side: horizontally inside
the polygon and at least ``d / 2`` from its boundary, vertically ``d / 2`` inside the
altitude bounds.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass

import numpy as np
import shapely
from implicitdict import ImplicitDict
from pyproj import Geod, Transformer
from uas_standards.astm.f3548.v21.api import OperationalIntent

_GEOD = Geod(ellps="WGS84")
_LONG_EDGE_M = 5.0  # edges longer than this are followed as geodesics


def parse(body: object) -> OperationalIntent:
    """The body, through JSON, as the uas-standards type (raises when it does not parse)."""
    return ImplicitDict.parse(json.loads(json.dumps(body)), OperationalIntent)


@dataclass(frozen=True)
class Volume:
    polygon: shapely.Polygon
    lower: float
    upper: float
    start_s: float
    end_s: float
    vertices: int


def _ring(vertices: list, to_crs: Transformer) -> np.ndarray:
    lon = np.array([v.lng for v in vertices], dtype=np.float64)
    lat = np.array([v.lat for v in vertices], dtype=np.float64)
    pts_lon, pts_lat = [], []
    for i in range(lon.shape[0]):
        j = (i + 1) % lon.shape[0]
        pts_lon.append(lon[i])
        pts_lat.append(lat[i])
        _, _, dist = _GEOD.inv(lon[i], lat[i], lon[j], lat[j])
        if dist > _LONG_EDGE_M:
            n = int(dist // 1.0)
            for x, y in _GEOD.npts(lon[i], lat[i], lon[j], lat[j], n):
                pts_lon.append(x)
                pts_lat.append(y)
    x, y = to_crs.transform(np.array(pts_lon), np.array(pts_lat))
    return np.column_stack([x, y])


def volumes(intent: OperationalIntent, crs: str, epoch: dt.datetime, *, which: str) -> list:
    to_crs = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    out = []
    for v in intent.details[which]:
        assert v.volume.altitude_lower.reference.value == "W84"
        assert v.volume.altitude_lower.units.value == "M"
        assert v.volume.get("outline_circle") is None
        verts = v.volume.outline_polygon.vertices
        # F3548: no duplicated vertex, the last one not the first again
        keys = {(p.lng, p.lat) for p in verts}
        assert len(keys) == len(verts) >= 3
        poly = shapely.Polygon(_ring(verts, to_crs))
        assert poly.is_valid
        start = dt.datetime.fromisoformat(v.time_start.value)
        end = dt.datetime.fromisoformat(v.time_end.value)
        assert start.utcoffset() == dt.timedelta(0)
        assert v.time_start.value.endswith("Z")
        assert start < end
        out.append(
            Volume(
                poly,
                float(v.volume.altitude_lower.value),
                float(v.volume.altitude_upper.value),
                (start - epoch).total_seconds(),
                (end - epoch).total_seconds(),
                len(verts),
            )
        )
    return out


def samples(xyz: np.ndarray, t0: int, per_step: int, rng: np.random.Generator | None = None):
    """Steps ``tau`` (fractional) and the interpolated positions at them."""
    n = xyz.shape[0] - 1
    tau = np.arange(n * per_step + 1, dtype=np.float64) / per_step
    if rng is not None and n > 0:
        tau = np.concatenate([tau, rng.uniform(0, n, size=4 * n)])
    i = np.minimum(np.floor(tau).astype(np.int64), max(n - 1, 0))
    f = (tau - i)[:, None]
    if n == 0:
        return t0 + tau, np.repeat(xyz, tau.shape[0], axis=0)
    pos = xyz[i] + f * (xyz[i + 1] - xyz[i])
    return t0 + tau, pos


def uncovered(
    vols: list[Volume],
    tau: np.ndarray,
    pos: np.ndarray,
    *,
    margin: float,
    step_s: float,
    offset: float,
) -> np.ndarray:
    """Indices of the samples that no volume holds with the margin."""
    when = tau * step_s
    covered = np.zeros(tau.shape[0], dtype=bool)
    z = pos[:, 2] + offset
    for v in vols:
        cand = (
            ~covered
            & (when >= v.start_s)
            & (when <= v.end_s)
            & (z - margin >= v.lower)
            & (z + margin <= v.upper)
        )
        idx = np.flatnonzero(cand)
        if idx.size == 0:
            continue
        x, y = pos[idx, 0], pos[idx, 1]
        inside = shapely.contains_xy(v.polygon, x, y)
        far = shapely.distance(v.polygon.exterior, shapely.points(x, y)) >= margin
        covered[idx[inside & far]] = True
    return np.flatnonzero(~covered)
