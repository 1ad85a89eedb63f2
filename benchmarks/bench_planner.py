"""Benchmark: the fast planner at scale, and the paper's planner beside it.

* Miami (cropped, d = 10), rate 5/s, groups of 4: ``skylanes bench`` for 2 and 5 groups
  (the paper's planner and fast on the same stream, each on its own airspace).
* A synthetic grid of at least 1,000,000 directed unit edges with 10,000 flights in the
  air: median planning time per request and peak resident memory.
* The first-run compile time of the kernels (empty numba cache) against a cached run.

Run: ``.venv/bin/python benchmarks/bench_planner.py [--duration 60] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"


def miami(duration: float) -> dict[str, object]:
    out: dict[str, object] = {}
    if not MIAMI.is_file():
        print(f"(skipping Miami: {MIAMI} not found)", file=sys.stderr)
        return out
    exe = Path(sys.executable).with_name("skylanes")
    for k in (2, 5):
        cmd = [
            str(exe),
            "bench",
            str(MIAMI),
            "--crop",
            "--rate",
            "5",
            "--duration",
            str(duration),
            "--groups",
            str(k),
            "--group-size",
            "4",
            "--json",
        ]
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        out[f"groups_{k}"] = json.loads(res.stdout)
    return out


def synthetic(flights: int = 10_000, measure: int = 200) -> dict[str, float]:
    import numpy as np

    from skylanes.airspace import CompiledAirspace
    from skylanes.graph import build_unit_graph, load_map
    from skylanes.planners.fast import fast_plan
    from skylanes.sim import WorkloadConfig, generate_requests

    unit = build_unit_graph(load_map("grid:160x160:100"), 10.0)
    air = CompiledAirspace(unit, hover="reserved")
    # enough requests arriving at once to put `flights` drones in the air, then measure
    cfg = WorkloadConfig(
        rate=200.0,
        duration=(flights + measure) / 200.0 * 1.05,
        groups=3,
        group_size=4,
        leg_limit=200,
        seed=1,
    )
    stream = generate_requests(unit, cfg)
    times = []
    planned = 0
    for item in stream:
        planned += 1
        now = int(item.arrival_s)
        if now > air.now:
            air.advance(now)
        t0 = time.perf_counter()
        fast_plan(air, item.request, semantics="skylanes", allocate=True)
        ms = (time.perf_counter() - t0) * 1000
        if len(air.operations) >= flights:
            times.append(ms)
            if len(times) >= measure:
                break
    return {
        "unit_edges": unit.n_edges,
        "flights_held": len(air.operations),
        "requests_planned": planned,
        "plan_ms_median": float(np.median(times)) if times else float("nan"),
        "plan_ms_p99": float(np.percentile(times, 99)) if times else float("nan"),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def compile_times() -> dict[str, float]:
    code = (
        "import time; t=time.perf_counter();"
        "from skylanes.graph import build_unit_graph, load_map;"
        "from skylanes.airspace import CompiledAirspace;"
        "from skylanes.planners.fast import fast_plan;"
        "from skylanes.requests import GroupRequest;"
        "u=build_unit_graph(load_map('grid:3x3:20'),10);"
        "fast_plan(CompiledAirspace(u), GroupRequest(((0,),(8,)),0));"
        "print(time.perf_counter()-t)"
    )
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}

        def timed() -> float:
            out = subprocess.run(
                [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
            )
            return float(out.stdout)

        cold = timed()  # compiles into the empty cache
        warm = timed()  # loads from it
    return {"first_run_s": cold, "cached_run_s": warm}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0, help="Miami stream seconds")
    parser.add_argument("--skip-synthetic", action="store_true")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    result = {"miami": miami(args.duration), "compile": compile_times()}
    if not args.skip_synthetic:
        result["synthetic"] = synthetic()
    if args.json:
        print(json.dumps(result))
        return
    for key, bench in result["miami"].items():
        p, f = bench["planners"]["paper"], bench["planners"]["fast"]
        print(f"Miami {key}: {bench['requests']} requests at 5/s")
        for name, s in (("paper", p), ("fast", f)):
            print(
                f"  {name:>5}: admitted {s['admitted']}, median {s['plan_ms_median']} ms, "
                f"p99 {s['plan_ms_p99']} ms, per leg {s['plan_ms_per_leg_median']} ms"
            )
        print(f"  speedup median: {bench['speedup_median']}")
    c = result["compile"]
    print(
        f"numba: first run {c['first_run_s']:.1f} s (compiling), cached {c['cached_run_s']:.1f} s"
    )
    if "synthetic" in result:
        s = result["synthetic"]
        print(
            f"grid:160x160:100 ({s['unit_edges']:,} directed unit edges), "
            f"{s['flights_held']:,} flights held: median {s['plan_ms_median']:.1f} ms, "
            f"p99 {s['plan_ms_p99']:.1f} ms, peak RSS {s['peak_rss_mb']:.0f} MB"
        )


if __name__ == "__main__":
    main()
