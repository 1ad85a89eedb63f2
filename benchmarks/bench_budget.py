"""What the largest request the USS allows costs under its work budget.

On the cropped Miami map (d = 10, hover reserved) with ``--flights`` long flights
allocated, one waypoint-group request at the schema's bounds (32 groups of 256 vertices,
64 ``max_flight`` constraints, a horizon of 15,000 steps) whose last group is one vertex
held by a drone hovering there for the whole horizon (so the search looks everywhere
and finds nothing) is planned the way the service plans it (skylanes semantics, greedy
clocks by default) within the default work budget (``max_search_labels`` and
``max_search_mib`` of the service settings). Prints the labels made, the CPU seconds,
the peak resident memory the search added, and how the request ended.

Run: ``.venv/bin/python benchmarks/bench_budget.py [--clocks greedy] [--flights 20]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from skylanes.airspace import CompiledAirspace
from skylanes.errors import WorkBudgetError
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners.fast import WorkBudget, fast_plan
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.service import ServiceSettings
from skylanes.trajectory import Trajectory

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clocks", choices=["greedy", "certified", "pareto"], default="greedy")
    ap.add_argument("--flights", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"bench_budget: {MIAMI} not found (../shared is absent)")
    unit = build_unit_graph(load_map(str(MIAMI), crop_to_bounds=True), d=10.0)
    air = CompiledAirspace(unit, hover="reserved")
    rng = np.random.default_rng(args.seed)
    goal = int(rng.integers(unit.n_vertices))
    air.allocate("hover", Trajectory(1, [goal] * 15_100))
    for i in range(args.flights):  # long flights: 16 waypoints across the map each
        groups = tuple((int(v),) for v in rng.choice(unit.n_vertices, size=16, replace=False))
        fast_plan(
            air,
            GroupRequest(groups, 1 + 5 * i, operation_id=f"long{i}", horizon=20_000),
            semantics="skylanes",
            clocks="greedy",
            allocate=True,
        )
    groups = tuple(
        tuple(int(v) for v in rng.choice(unit.n_vertices, size=256, replace=False))
        for _ in range(32)
    )
    groups = (*groups[:-1], (goal,))
    mfs = tuple(MaxFlight(g % 31, g % 31 + 1, 2000 + g) for g in range(64))
    request = GroupRequest(groups, 10, mfs, operation_id="wide", horizon=15_000)
    settings = ServiceSettings()
    budget = WorkBudget(settings.max_search_labels, settings.max_search_mib << 20)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    cpu0 = time.process_time()
    try:
        answer = fast_plan(air, request, semantics="skylanes", clocks=args.clocks, budget=budget)
        outcome = "approved" if answer.approved else f"rejected: {answer.reason}"
    except WorkBudgetError as exc:
        outcome = f"refused: {exc}"
    cpu = time.process_time() - cpu0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(
        json.dumps(
            {
                "map": f"Miami cropped: {unit.n_vertices} vertices",
                "flights": air.n_operations,
                "clocks": args.clocks,
                "max_search_labels": settings.max_search_labels,
                "max_search_mib": settings.max_search_mib,
                "labels": budget.spent,
                "cpu_s": round(cpu, 2),
                "peak_rss_added_mib": round((rss - rss0) / 1024, 1),
                "outcome": outcome,
            }
        )
    )


if __name__ == "__main__":
    main()
