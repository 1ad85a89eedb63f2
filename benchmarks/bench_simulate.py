"""Benchmark: the full paper load on the shared Miami map, the whole command timed.

Runs ``skylanes simulate`` (map read from the OSM file, stream drawn, simulated, every
schedule verified, files written) in a child process, as a user would, and prints its
wall time, CPU time and peak resident memory with the run's own summary. Defaults are the
paper's full load: 4,000 s at 5 requests/s, 5 groups of 4, hover ``reserved``, paper
semantics, seed 0 (19,905 requests), the fast planner. Figures: ``docs/performance.md``.

Run: ``.venv/bin/python benchmarks/bench_simulate.py [--workers 2] [--repeat 3]``; prints
one JSON object (each run and the median wall time).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"
SKYLANES = Path(sys.executable).with_name("skylanes")


def run_once(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """One ``skylanes simulate`` run under ``/usr/bin/time``-like accounting."""
    cmd = [
        str(SKYLANES),
        "simulate",
        str(args.map),
        "--crop",
        "--rate",
        str(args.rate),
        "--duration",
        str(args.duration),
        "--groups",
        "5",
        "--group-size",
        "4",
        "--hover",
        "reserved",
        "--semantics",
        "paper",
        "--seed",
        str(args.seed),
        "--workers",
        str(args.workers),
        "--out",
        str(out),
        "--json",
    ]
    t0 = time.perf_counter()
    pid = os.fork()
    if pid == 0:  # the child: exec the command, its output into a file
        with (out.parent / f"{out.name}.json").open("wb") as f:
            os.dup2(f.fileno(), 1)
            os.execv(cmd[0], cmd)
    _, status, usage = os.wait4(pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        sys.exit(f"bench_simulate: {' '.join(cmd)} failed ({status})")
    summary = json.loads((out.parent / f"{out.name}.json").read_text())
    return {
        "wall_seconds": round(wall, 2),
        "cpu_seconds": round(usage.ru_utime + usage.ru_stime, 2),
        "peak_rss_mb": round(usage.ru_maxrss / 1024),  # Linux: kilobytes
        "simulation_loop_seconds": summary["wall_seconds"],
        "requests": summary["requests"],
        "admitted": summary["admitted"],
        "plan_ms_median": summary["plan_ms_median"],
        "plan_ms_p99": summary["plan_ms_p99"],
        "peak_in_flight": summary["peak_in_flight"],
        "violations": summary["violations"],
        "min_separation_m": summary["min_separation_m"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", type=Path, default=MIAMI)
    ap.add_argument("--rate", type=float, default=5.0)
    ap.add_argument("--duration", type=float, default=4000.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    if not args.map.is_file():
        sys.exit(f"bench_simulate: {args.map} not found (../shared is absent)")
    runs = []
    with tempfile.TemporaryDirectory(prefix="skylanes-bench-sim-") as tmp:
        for i in range(args.repeat):
            runs.append(run_once(args, Path(tmp) / f"run{i}"))
            print(json.dumps(runs[-1]), file=sys.stderr)
    walls = [r["wall_seconds"] for r in runs]
    print(
        json.dumps(
            {
                "map": str(args.map),
                "rate": args.rate,
                "duration": args.duration,
                "workers": args.workers,
                "runs": runs,
                "wall_seconds_median": statistics.median(walls),
            }
        )
    )


if __name__ == "__main__":
    main()
