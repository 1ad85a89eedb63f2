"""Benchmark: the fast planner at scale, and the paper's planner beside it.

* Miami (cropped, d = 10), rate 5/s, groups of 4: ``skylanes bench`` for 2 and 5 groups
  (the paper's planner and fast on the same stream, each on its own airspace).
* A synthetic grid of at least 1,000,000 directed unit edges with 10,000 flights in the
  air: median planning time per request and peak resident memory.
* The first-run compile time of the kernels (empty numba cache) against a cached run, and
  that of the warm-up, which compiles the search in a second process.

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


_CPU = (
    "import resource;"
    "s=resource.getrusage(resource.RUSAGE_SELF);"
    "c=resource.getrusage(resource.RUSAGE_CHILDREN);"
    "print(time.perf_counter()-t, s.ru_utime+s.ru_stime, c.ru_utime+c.ru_stime)"
)


def compile_times() -> dict[str, float]:
    """First runs with an empty numba cache: wall time, this process's CPU, its children's.

    ``first_run``: import and a first plan (``fast_plan`` compiles everything it calls in
    the process). ``warm_up``: import and :func:`skylanes.planners.warmup.warm_up`, as the
    simulator, ``skylanes demo`` and the service start, which compiles the search in a
    second process meanwhile. ``cached_run``: the first again, the cache filled.
    """
    plan = (
        "import time; t=time.perf_counter();"
        "from skylanes.graph import build_unit_graph, load_map;"
        "from skylanes.airspace import CompiledAirspace;"
        "from skylanes.planners.fast import fast_plan;"
        "from skylanes.requests import GroupRequest;"
        "u=build_unit_graph(load_map('grid:3x3:20'),10);"
        "fast_plan(CompiledAirspace(u), GroupRequest(((0,),(8,)),0));" + _CPU
    )
    warm = (
        "import time; t=time.perf_counter();"
        "from skylanes.graph import build_unit_graph, load_map;"
        "from skylanes.planners.warmup import warm_up;"
        "warm_up(build_unit_graph(load_map('grid:3x3:20'),10));" + _CPU
    )

    def timed(code: str, cache: str) -> tuple[float, float, float]:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
        )
        wall, cpu, children = (float(x) for x in out.stdout.split())
        return wall, cpu, children

    result: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as cache:
        for name, code in (("first_run", plan), ("cached_run", plan)):
            wall, cpu, _ = timed(code, cache)  # (the first compiles into the empty cache)
            result[f"{name}_s"], result[f"{name}_cpu_s"] = wall, cpu
    with tempfile.TemporaryDirectory() as cache:
        wall, cpu, children = timed(warm, cache)
        result["warm_up_s"], result["warm_up_cpu_s"] = wall, cpu
        result["warm_up_children_cpu_s"] = children
    return result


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
        f"numba: first run {c['first_run_s']:.1f} s (compiling; CPU {c['first_run_cpu_s']:.1f} s),"
        f" cached {c['cached_run_s']:.1f} s; first warm-up {c['warm_up_s']:.1f} s (CPU "
        f"{c['warm_up_cpu_s']:.1f} s here, {c['warm_up_children_cpu_s']:.1f} s in the child)"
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
