"""Benchmark: planning the paper load with 100 static zones against none, side by side.

On the cropped Miami graph (``d = 10``), one request stream of the paper load (5 requests
a second, 5 groups of 4, 200-step legs, seed 0) over ``--duration`` simulated seconds is
planned by ``skylanes.sim.simulate`` (fast planner, hover ``reserved``, paper semantics,
one worker) on a fresh airspace per run, in turn (``--rounds`` times, after one unmeasured
run of each to load the kernels and the hop rows; all in this one process):

* ``none``: no zone;
* ``dormant``: ``--zones`` circles of ``--radius`` metres around seeded unit vertices,
  whose window starts after the stream's last step: each is in the airspace (a run in
  each of its resources' block lists, counted by ``closed_group`` for every request) but
  blocks nothing the stream can use, so the plans must be those of ``none`` and only the
  cost of holding zones differs;
* ``zones``: the same circles, permanent: the load planned around them.

Per run: admitted requests, the mean, median and p99 planning time per request (the
simulator's own ``plan_ms``, the wall time of each ``fast_plan`` call), the loop's wall
time and the process CPU time it took, and a SHA-256 over every approved trajectory. The
zones are added at the start of each run (inside the loop's time). At the end: the
median of each side and the median ratio to ``none`` over the rounds.

Run with ``.venv/bin/python benchmarks/bench_zones_plan.py [--duration 600] [--rounds 3]``;
prints one JSON object (each run on stderr as it ends).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, miami_unit, static_circles


def _digest(trajectories) -> str:
    h = hashlib.sha256()
    for op in sorted(trajectories):
        tr = trajectories[op]
        h.update(f"{op}:{tr.t0}:{list(tr.vertices)}:{list(tr.ground)};".encode())
    return h.hexdigest()[:16]


def _run(unit, stream, zones) -> dict[str, Any]:
    from skylanes.sim import PlannerOptions, simulate

    options = PlannerOptions(planner="fast", hover="reserved", semantics="paper")
    cpu0 = time.process_time()
    result = simulate(unit, stream, options, zones=zones)
    cpu = time.process_time() - cpu0
    rec = result.records
    ms = rec["plan_ms"].to_numpy()
    reasons = rec.loc[~rec["admitted"], "reason"].value_counts().to_dict()
    return {
        "admitted": int(rec["admitted"].sum()),
        "plan_ms_mean": round(float(ms.mean()), 4),
        "plan_ms_median": round(float(statistics.median(ms)), 4),
        "plan_ms_p99": round(float(sorted(ms)[int(0.99 * (len(ms) - 1))]), 3),
        "plan_ms_max": round(float(ms.max()), 1),
        "loop_seconds": round(result.wall_seconds, 3),
        "cpu_seconds": round(cpu, 3),
        "rejected_by_reason": {str(k): int(v) for k, v in reasons.items()},
        "plans_sha256": _digest(result.trajectories),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--zones", type=int, default=100)
    parser.add_argument("--radius", type=float, default=20.0)
    args = parser.parse_args()
    if not MIAMI.is_file():
        print(f"the shared Miami map is not at {MIAMI}; nothing measured", file=sys.stderr)
        return 1
    from skylanes.sim import WorkloadConfig, generate_requests
    from skylanes.zones import blocked_resources

    unit = miami_unit()
    config = WorkloadConfig(rate=5.0, duration=args.duration, groups=5, group_size=4, seed=0)
    stream = generate_requests(unit, config)
    zones = static_circles(unit, args.zones, args.radius)
    later = int(args.duration) + 10_000  # after every step the stream can reach
    dormant = [dataclasses.replace(z, start=later) for z in zones]
    placed = [blocked_resources(unit, z) for z in zones]
    covered = len({int(r) for b in placed for r in b.resources})
    sides = {"none": [], "dormant": dormant, "zones": zones}
    # warm-up, unmeasured: the kernels, the hop rows, the zone trees
    short = [s for s in stream if s.arrival_s < 60.0]
    for zs in sides.values():
        _run(unit, short, zs)
    runs: dict[str, list[dict[str, Any]]] = {side: [] for side in sides}
    for k in range(args.rounds):
        for side, zs in sides.items():
            runs[side].append(_run(unit, stream, zs))
            print(json.dumps({"round": k, "side": side, **runs[side][-1]}), file=sys.stderr)
    digests = {s: sorted({str(r["plans_sha256"]) for r in v}) for s, v in runs.items()}
    summary: dict[str, dict[str, object]] = {}
    keys = ("plan_ms_mean", "plan_ms_median", "plan_ms_p99", "loop_seconds", "cpu_seconds")
    for key in keys:
        base = [float(r[key]) for r in runs["none"]]
        summary[key] = {"none": statistics.median(base)}
        for side in ("dormant", "zones"):
            vals = [float(r[key]) for r in runs[side]]
            ratios = [y / x for x, y in zip(base, vals, strict=True) if x]
            summary[key][side] = statistics.median(vals)
            summary[key][f"{side}_ratio"] = (
                round(statistics.median(ratios), 3),
                round(min(ratios), 3),
                round(max(ratios), 3),
            )
    print(
        json.dumps(
            {
                "map": MIAMI.name,
                "requests": len(stream),
                "duration": args.duration,
                "zones": args.zones,
                "radius_m": args.radius,
                "resources_in_zones": covered,
                "resources": unit.n_resources,
                "admitted": {s: [r["admitted"] for r in v] for s, v in runs.items()},
                "plans_sha256": digests,
                "rejected_by_reason": {s: v[0]["rejected_by_reason"] for s, v in runs.items()},
                "summary": summary,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
