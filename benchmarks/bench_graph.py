"""Benchmark: flight-graph construction speed and size.

Measures:

* the shared downtown Miami extract (cropped to its bounds, d = 10): OSM reading and the
  osmnx pipeline, then the unit graph plus conflict sets;
* a synthetic grid of at least 1,000,000 directed unit edges, built in a fresh process
  (time and peak memory);
* numba's first-run compile time (empty cache) against a cached run.

Run with ``make bench`` or ``.venv/bin/python benchmarks/bench_graph.py [--json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"
BIG_GRID = "grid:160x160:100"

_CHILD = """
import json, resource, sys, time
t0 = time.perf_counter()
from skylanes.graph import build_unit_graph, load_map
t1 = time.perf_counter()
spatial = load_map(sys.argv[1])
t2 = time.perf_counter()
unit = build_unit_graph(spatial, 10.0)
t3 = time.perf_counter()
print(json.dumps({
    "import_s": t1 - t0, "load_s": t2 - t1, "build_s": t3 - t2,
    "unit_vertices": unit.n_vertices, "unit_edges": unit.n_edges,
    "conflict_entries": int(unit.conflict_idx.shape[0]),
    "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
}))
"""


def _child(source: str, env: dict[str, str] | None = None) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, source],
        capture_output=True,
        text=True,
        check=True,
        env=env,
    )
    return json.loads(out.stdout)


def bench_miami(repeat: int = 5) -> dict[str, float] | None:
    if not MIAMI.is_file():
        print(f"(skipping Miami: {MIAMI} not found)", file=sys.stderr)
        return None
    from skylanes.graph import build_unit_graph, load_map

    loads, builds = [], []
    unit = None
    build_unit_graph(load_map("grid:3x3:25"), 10.0)  # warm numba
    for _ in range(repeat):
        t0 = time.perf_counter()
        spatial = load_map(MIAMI, crop_to_bounds=True)
        t1 = time.perf_counter()
        unit = build_unit_graph(spatial, 10.0)
        t2 = time.perf_counter()
        loads.append(t1 - t0)
        builds.append(t2 - t1)
    assert unit is not None
    return {
        "osm_load_s_median": statistics.median(loads),
        "unit_plus_conflicts_s_median": statistics.median(builds),
        "unit_vertices": unit.n_vertices,
        "unit_edges": unit.n_edges,
    }


def bench_compile() -> dict[str, float]:
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        cold = _child("grid:3x3:25", env)
        warm = _child("grid:3x3:25", env)
    return {"first_run_build_s": cold["build_s"], "cached_run_build_s": warm["build_s"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    result = {
        "miami": bench_miami(),
        "synthetic": {"source": BIG_GRID, **_child(BIG_GRID)},
        "numba_compile": bench_compile(),
    }
    if args.json:
        print(json.dumps(result))
        return
    m, s, c = result["miami"], result["synthetic"], result["numba_compile"]
    if m:
        print(
            f"Miami (cropped, d=10): {m['unit_vertices']:,} unit vertices, "
            f"{m['unit_edges']:,} directed unit edges"
        )
        print(f"  OSM read + osmnx pipeline   {m['osm_load_s_median']:.3f} s (median of 5)")
        print(f"  unit graph + conflict sets  {m['unit_plus_conflicts_s_median']:.3f} s")
    print(
        f"{s['source']}: {s['unit_edges']:,} directed unit edges, "
        f"{s['conflict_entries']:,} conflict entries"
    )
    print(f"  build {s['load_s'] + s['build_s']:.2f} s, peak RSS {s['peak_rss_mb']:.0f} MB")
    print(
        f"numba: first run {c['first_run_build_s']:.2f} s (compiling), "
        f"cached run {c['cached_run_build_s']:.3f} s"
    )


if __name__ == "__main__":
    main()
