"""Benchmark: what a 1 km² zone blocks on the downtown Miami flight graph.

Measures, on the shared Miami extract (cropped to its bounds, d = 10):

* building the STRtrees of the unit graph (once per graph);
* ``blocked_resources`` of a 1 km² square zone (1,000 m x 1,000 m, in the map's middle),
  after the trees are built: the median over ``--repeat`` calls, each on a zone shifted a
  little so that nothing is reused between calls but the trees;
* the same for a circle of 1 km² (radius 564 m), and for the square with a 50 m margin;
* the independent check ``zone_incursions`` of a schedule of random walks against it;
* 100 static zones (permanent circles of ``--static-radius`` metres around seeded unit
  vertices, ``benchmarks/_zonesets.py``) added one by one with
  ``CompiledAirspace.add_zone``, each placed on the graph by it (``blocked_resources``):
  on a fresh airspace, and on one that holds the random walks with the planners' bitmap
  made; the median of ``--static-repeat`` fresh airspaces each, in this process (the
  kernels compiled or loaded from the cache before).

Run with ``.venv/bin/python benchmarks/bench_zones.py [--repeat N] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from pyproj import Transformer

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, static_circles


def _square(unit, cx, cy, side, **kwargs):
    from skylanes.zones import Zone

    tr = Transformer.from_crs(unit.crs, "EPSG:4326", always_xy=True)
    h = side / 2
    xs = [cx - h, cx + h, cx + h, cx - h, cx - h]
    ys = [cy - h, cy - h, cy + h, cy + h, cy - h]
    lon, lat = tr.transform(xs, ys)
    return Zone.from_polygon("square", [list(zip(lon, lat, strict=True))], **kwargs)


def _circle(unit, cx, cy, radius):
    from skylanes.zones import Zone

    tr = Transformer.from_crs(unit.crs, "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(cx, cy)
    return Zone.circle("circle", (lon, lat), radius)


def _median_ms(unit, make, repeat):
    from skylanes.zones import blocked_resources

    times, sizes = [], []
    for k in range(repeat):
        zone = make(k)
        t0 = time.perf_counter()
        b = blocked_resources(unit, zone)
        times.append(time.perf_counter() - t0)
        sizes.append((int(b.edges.shape[0]), int(b.vertices.shape[0])))
    return 1e3 * statistics.median(times), 1e3 * max(times), sizes[0]


def _add_static(unit, trajectories, args) -> dict[str, object]:
    """100 permanent circles added to a fresh airspace, then to one holding traffic."""
    from skylanes.airspace import CompiledAirspace

    zones = static_circles(unit, 100, args.static_radius)

    def fresh() -> CompiledAirspace:
        return CompiledAirspace(unit)

    def busy() -> CompiledAirspace:
        air = CompiledAirspace(unit)
        for op, tr in trajectories.items():
            air.try_allocate(f"walk{op}", tr)
        air.bitmap()  # as a planner leaves it
        return air

    warm = fresh()  # the kernels: compiled, or loaded from the cache
    warm.add_zone(zones[0])
    result: dict[str, object] = {"radius_m": args.static_radius}
    for name, make in (("fresh_airspace", fresh), ("with_traffic_and_bitmap", busy)):
        times = []
        for _ in range(args.static_repeat):
            air = make()
            t0 = time.perf_counter()
            for zone in zones:
                air.add_zone(zone)
            times.append(time.perf_counter() - t0)
        resources = {int(r) for z in air.zones for r in z.resources}
        result[name] = {
            "median_ms": round(1e3 * statistics.median(times), 1),
            "max_ms": round(1e3 * max(times), 1),
            "operations_held": len(air.operations),
            "resources_blocked": len(resources),
        }
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=50)
    parser.add_argument("--static-radius", type=float, default=20.0)
    parser.add_argument("--static-repeat", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if not MIAMI.is_file():
        print(f"the shared Miami map is not at {MIAMI}; nothing measured", file=sys.stderr)
        return 1
    from skylanes.graph import build_unit_graph, load_map
    from skylanes.schedule import schedule_table
    from skylanes.trajectory import Trajectory
    from skylanes.verify import zone_incursions
    from skylanes.zones._blocking import _index

    unit = build_unit_graph(load_map(MIAMI, crop_to_bounds=True), 10.0)
    lo, hi = unit.xyz[:, :2].min(axis=0), unit.xyz[:, :2].max(axis=0)
    cx, cy = (lo + hi) / 2
    t0 = time.perf_counter()
    _index(unit)
    tree_s = time.perf_counter() - t0
    out: dict[str, object] = {
        "map": str(MIAMI.name),
        "unit_edges": unit.n_edges,
        "unit_vertices": unit.n_vertices,
        "tree_build_ms": round(1e3 * tree_s, 2),
    }
    cases = {
        "square_1km2": lambda k: _square(unit, cx + k, cy, 1000.0),
        "circle_1km2": lambda k: _circle(unit, cx + k, cy, math.sqrt(1e6 / math.pi)),
        "square_1km2_margin_50m": lambda k: _square(unit, cx + k, cy, 1000.0, margin_m=50.0),
    }
    for name, make in cases.items():
        median, worst, (edges, verts) = _median_ms(unit, make, args.repeat)
        out[name] = {
            "median_ms": round(median, 3),
            "max_ms": round(worst, 3),
            "blocked_edges": edges,
            "blocked_hover_points": verts,
        }
    # the independent check: 2,000 random walks of 100 steps
    rng = np.random.default_rng(0)
    trajectories = {}
    for k in range(2000):
        path = [int(rng.integers(unit.n_vertices))]
        for _ in range(100):
            out_edges = unit.neighbors(path[-1])
            path.append(int(out_edges[rng.integers(len(out_edges))]))
        trajectories[k] = Trajectory(int(rng.integers(0, 500)), path)
    table = schedule_table(unit, trajectories)
    zone = _square(unit, cx, cy, 1000.0)
    t0 = time.perf_counter()
    report = zone_incursions(table, [zone], crs=unit.crs)
    out["zone_incursions"] = {
        "airborne_steps": report.airborne_steps,
        "incursions": report.zone_incursions,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    out["add_100_static_zones"] = _add_static(unit, trajectories, args)
    if args.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            print(f"{key:>24}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
