"""Benchmark: what exactness with ``max_flight`` costs the fast planner.

Plans two workloads one request after another, allocating each approved plan, once per
value of the ``clocks`` of :func:`skylanes.planners.fast.fast_plan`: ``greedy`` (one
search), ``certified`` (its default: greedy, searched again with Pareto labels when a clock
cut a label that might have led to an earlier arrival) and ``pareto`` (Pareto labels from
the start):

* **USS load**: the requests of ``benchmarks/bench_service.py`` (3 groups of 4, 200-step
  legs, ``skylanes`` semantics, departures spread over the hour after step 90);
* **paper load**: the simulator's stream at 5 requests/s (5 groups of 4, ``paper``
  semantics), the airspace advanced to each request's arrival, as ``skylanes simulate``.

Both on the cropped Miami map, hover ``reserved``. Prints one line per workload and mode
(planning seconds, admitted, share searched again, slowest request), then one JSON object.

Run: ``.venv/bin/python benchmarks/bench_exactness.py [--uss 12000] [--paper-duration 600]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_service import MIAMI, request_bodies
from skylanes.airspace import CompiledAirspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import fast as fast_module
from skylanes.planners.fast import CLOCKS, Clocks, fast_plan, hop_table_of
from skylanes.requests import GroupRequest, MaxFlight, Semantics
from skylanes.sim.workload import WorkloadConfig, generate_requests


def _uss_stream(unit: Any, n: int) -> list[tuple[int, GroupRequest]]:
    out = []
    for i, b in enumerate(request_bodies(unit, n, 3, 0, 0, 90)):
        groups = tuple(tuple(g) for g in b["waypoint_groups"])
        cons = tuple(MaxFlight(c["start"], c["end"], c["steps"]) for c in b["constraints"])
        out.append((0, GroupRequest(groups, b["earliest_departure"], cons, f"u{i}")))
    return out


def _paper_stream(unit: Any, duration: float) -> list[tuple[int, GroupRequest]]:
    cfg = WorkloadConfig(rate=5.0, duration=duration, groups=5, group_size=4, seed=0)
    return [(math.floor(s.arrival_s), s.request) for s in generate_requests(unit, cfg)]


def _run(
    unit: Any,
    stream: list[tuple[int, GroupRequest]],
    semantics: Semantics,
    clocks: Clocks,
) -> dict[str, Any]:
    air = CompiledAirspace(unit, hover="reserved")
    air.bitmap()  # (made before the clock starts, as the service does)
    searches = [0]
    search = fast_module.fk.search

    def counted(*args: Any) -> Any:
        searches[0] += 1
        return search(*args)

    fast_module.fk.search = counted
    admitted, total, slowest = 0, 0.0, 0.0
    try:
        for arrival, request in stream:
            if arrival > air.now:
                air.advance(arrival)
            t0 = time.perf_counter()
            answer = fast_plan(air, request, semantics=semantics, clocks=clocks, allocate=True)
            spent = time.perf_counter() - t0
            total += spent
            slowest = max(slowest, spent)
            admitted += answer.approved
    finally:
        fast_module.fk.search = search
    return {
        "requests": len(stream),
        "admitted": admitted,
        "planning_s": round(total, 2),
        "searched_again_pct": round(100 * (searches[0] - len(stream)) / len(stream), 1),
        "slowest_s": round(slowest, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--uss", type=int, default=12_000, help="USS-load requests")
    ap.add_argument("--paper-duration", type=float, default=600.0, help="paper-load seconds")
    args = ap.parse_args()
    if args.uss < 1 or args.paper_duration <= 0:
        sys.exit("bench_exactness: --uss must be at least 1 and --paper-duration positive")
    if not MIAMI.is_file():
        sys.exit(f"bench_exactness: {MIAMI} not found (../shared is absent)")
    unit = build_unit_graph(load_map(str(MIAMI), crop_to_bounds=True), d=10.0)
    hop_table_of(unit)
    workloads: dict[str, tuple[list[tuple[int, GroupRequest]], Semantics]] = {
        "uss": (_uss_stream(unit, args.uss), "skylanes"),
        "paper": (_paper_stream(unit, args.paper_duration), "paper"),
    }
    fast_plan(CompiledAirspace(unit), workloads["uss"][0][0][1])  # load the kernels
    results: dict[str, dict[str, Any]] = {}
    for name, (stream, semantics) in workloads.items():
        results[name] = {}
        for clocks in CLOCKS:
            res = _run(unit, stream, semantics, clocks)
            results[name][clocks] = res
            print(f"{name:>5} {clocks:>9}: {res}", file=sys.stderr)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
