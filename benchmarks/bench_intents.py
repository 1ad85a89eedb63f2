"""Benchmark: how tight the F3548 operational intents of a Miami schedule are.

A seeded stream of waypoint-group requests (``--rate`` per second over ``--duration``
simulated seconds, 3 groups of 2, 200-step legs, seed 0) is planned on the cropped
downtown Miami graph (d = 10) by ``skylanes.sim.simulate`` (fast planner, hover
``reserved``, the paper's semantics). Every approved trajectory then gets its envelope
(``skylanes.intents.envelope``, margin d / 2) at each finest cut of ``--substeps``
(pieces per step), within F3548's 10,000 vertices, and for each cut the table reports:

* the envelope's size (sum of area x duration) over the trajectory's swept volume (the
  d / 2 disk's area x duration): the mean, the median and the largest over operations,
  and the ratio of the sums;
* the volumes and vertices per intent (mean and largest), the operations that needed
  several steps per volume (their trajectory is too long for one volume per step), and
  the JSON size of an intent (mean);
* the time to compute all envelopes and intents.

Run with ``.venv/bin/python benchmarks/bench_intents.py [--duration S] [--json]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, miami_unit


def _row(unit, trajectories, substeps):
    from skylanes.intents import IntentConfig, intent_from_envelope, operation_envelope
    from skylanes.plans import Plan

    config = IntentConfig(dt.datetime(2026, 3, 1, 12, tzinfo=dt.UTC), max_substeps=substeps)
    t0 = time.perf_counter()
    envs, sizes = [], []
    for op, tr in sorted(trajectories.items()):
        env = operation_envelope(Plan(op, tr), unit, config)
        intent = intent_from_envelope(op, env, crs=unit.crs, config=config)
        envs.append(env)
        sizes.append(len(json.dumps(intent)))
    seconds = time.perf_counter() - t0
    ratios = np.array([e.ratio for e in envs])
    return {
        "substeps": substeps,
        "ratio_mean": round(float(ratios.mean()), 3),
        "ratio_median": round(float(np.median(ratios)), 3),
        "ratio_max": round(float(ratios.max()), 3),
        "ratio_of_sums": round(
            sum(e.volume_m2_steps for e in envs) / sum(e.swept_m2_steps for e in envs), 3
        ),
        "volumes_mean": round(statistics.fmean(len(e.volumes) for e in envs), 1),
        "vertices_mean": round(statistics.fmean(e.n_vertices for e in envs)),
        "vertices_max": max(e.n_vertices for e in envs),
        "coarse_operations": sum(e.pieces_per_step < 1 for e in envs),
        "json_kb_mean": round(statistics.fmean(sizes) / 1024, 1),
        "seconds": round(seconds, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=0.5)
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--substeps", default="1,2,4,8", help="finest cuts, comma separated")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"the Miami extract is not at {MIAMI}")
    from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate

    unit = miami_unit()
    stream = generate_requests(
        unit, WorkloadConfig(rate=args.rate, duration=args.duration, groups=3, group_size=2)
    )
    res = simulate(unit, stream, PlannerOptions(planner="fast", hover="reserved"))
    steps = [tr.n_steps for tr in res.trajectories.values()]
    rows = [_row(unit, res.trajectories, int(k)) for k in args.substeps.split(",")]
    if args.json:
        print(json.dumps({"operations": len(steps), "rows": rows}))
        return
    print(
        f"{len(steps)} operations on Miami (d = 10 m), {statistics.fmean(steps):.0f} steps "
        f"each on average (longest {max(steps)})"
    )
    keys = list(rows[0])
    print(" | ".join(keys))
    for row in rows:
        print(" | ".join(str(row[k]) for k in keys))


if __name__ == "__main__":
    main()
