"""Zone sets shared by the zone benchmarks and the stadium study (seeded, on the Miami graph)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from pyproj import Transformer

if TYPE_CHECKING:
    from skylanes.graph.unit import UnitGraph
    from skylanes.zones import Zone

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"


def miami_unit() -> UnitGraph:
    """The cropped Miami flight graph, ``d = 10`` m (as every Miami benchmark)."""
    from skylanes.graph import build_unit_graph, load_map

    return build_unit_graph(load_map(MIAMI, crop_to_bounds=True), 10.0)


def static_circles(unit: UnitGraph, n: int, radius_m: float, seed: int = 0) -> list[Zone]:
    """``n`` permanent circles of ``radius_m`` around distinct unit vertices drawn with ``seed``.

    All heights (``lower_m`` and ``upper_m`` left out), no announcement: each blocks from
    the start, as a stored no-fly zone does.
    """
    from skylanes.zones import Zone

    to_wgs84 = Transformer.from_crs(unit.crs, "EPSG:4326", always_xy=True)
    rng = np.random.default_rng(seed)
    centres = rng.choice(unit.n_vertices, n, replace=False)
    lon, lat = to_wgs84.transform(unit.xyz[centres, 0], unit.xyz[centres, 1])
    return [
        Zone.circle(f"static-{k}", (float(x), float(y)), radius_m, reason="benchmark")
        for k, (x, y) in enumerate(zip(lon, lat, strict=True))
    ]


def draw_circle_over_graph(
    ax: Any,
    unit: UnitGraph,
    centre_xy: Any,
    radius: float,
    *,
    label: str,
    color: str,
    text_color: str,
) -> tuple[float, float]:
    """Draw the unit graph in grey and a labelled circle over it; return the origin used.

    Coordinates on ``ax`` are the graph's minus its lowest ``x`` and ``y`` (the origin).
    """
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle

    xyz = unit.xyz
    x0, y0 = float(xyz[:, 0].min()), float(xyz[:, 1].min())
    pieces = np.stack(
        [xyz[unit.edge_src[0::2], :2] - (x0, y0), xyz[unit.edge_dst[0::2], :2] - (x0, y0)],
        axis=1,
    )
    ax.add_collection(LineCollection(list(pieces), colors="#c8c8c8", linewidths=0.5, zorder=1))
    cx, cy = centre_xy[0] - x0, centre_xy[1] - y0
    ax.add_patch(Circle((cx, cy), radius, facecolor=color, alpha=0.15, edgecolor=color, zorder=2))
    ax.text(cx, cy + radius + 40, label, ha="center", color=text_color, fontsize=8)
    return x0, y0
