"""Benchmark: a weather cell announced in flight over the busiest blocks of Miami.

On the cropped Miami graph (``d = 10``), one stream of the paper load (5 requests a
second, 5 groups of 4, 200-step legs, seed 0, ``--duration`` simulated seconds) is
planned by ``skylanes.sim.simulate`` (fast planner, hover ``reserved``, ``skylanes``
semantics, one worker) with in-flight replanning (``--lead`` steps). A first run without
the zone finds the unit vertex whose surroundings the flights in the air at ``--at``
use most from then on (the busiest blocks); the second run announces a circle of
``--radius`` metres there (all heights) at step ``--at``, in force for ``--length``
steps, and every flight it crosses after ``at + lead`` is rerouted in one batch.

It prints one JSON object: the drones in the air at the announcement, the summary's
``disruption`` block (outcome counts, the drones inside at ``at + lead``, the mean extra
delay, the batch's seconds and its slowest replan), and the independent checks of the
second run (separation, kinematics, zone incursions from ``at + lead`` on). With
``--figure`` it draws the street graph, the zone and a few rerouted flights, their
approved route (dashed) and the one flown (solid).

Run with ``nice .venv/bin/python benchmarks/bench_weather.py [--duration 2400]
[--figure docs/figures/inflight-weather.png]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, draw_circle_over_graph, miami_unit


def _in_air(trajectories: dict[str, Any], at: int) -> dict[str, Any]:
    return {op: tr for op, tr in trajectories.items() if tr.t0 <= at < tr.t_end}


def _busiest(unit: Any, flying: dict[str, Any], at: int, radius: float) -> int:
    """The unit vertex with the most steps of ``flying`` from ``at`` on within ``radius``."""
    from scipy.spatial import cKDTree

    visits = np.zeros(unit.n_vertices, dtype=np.int64)
    for tr in flying.values():
        np.add.at(visits, np.asarray(tr.vertices[at - tr.t0 :], dtype=np.int64), 1)
    xy = unit.xyz[:, :2]
    near = cKDTree(xy).query_ball_point(xy, radius)
    return int(np.argmax([visits[idx].sum() for idx in near]))


def _figure(
    unit: Any, result: Any, centre_xy: Any, radius: float, path: Path, sample: int
) -> None:
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    xyz = unit.xyz
    moved = sorted(
        op
        for op, h in result.histories.items()
        if len(h.versions) > 1 and h.current.outcome in ("rerouted", "diverted")
    )
    rng = np.random.default_rng(0)
    chosen = sorted(rng.choice(moved, min(sample, len(moved)), replace=False).tolist())
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    x0, y0 = draw_circle_over_graph(
        ax, unit, centre_xy, radius, label="weather cell", color="#1f77b4", text_color="#104070"
    )
    colors = plt.get_cmap("tab10")
    for i, op in enumerate(chosen):
        c = colors(i % 10)
        h = result.histories[op]
        before = xyz[h.versions[0].trajectory.vertices, :2] - (x0, y0)
        after = xyz[h.current.trajectory.vertices, :2] - (x0, y0)
        ax.plot(before[:, 0], before[:, 1], "--", color=c, linewidth=1.2, zorder=3)
        ax.plot(after[:, 0], after[:, 1], "-", color=c, linewidth=1.8, zorder=3, label=op)
        at = h.versions[1].since - h.current.trajectory.t0
        if 0 <= at < len(after):
            ax.scatter([after[at, 0]], [after[at, 1]], marker="o", s=30, color=c, zorder=4)
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"{len(chosen)} flights rerouted around a cell announced in flight:\n"
        "approved route (dashed), flown route (solid), dot: first replanned step",
        fontsize="medium",
    )
    if chosen:
        ax.legend(loc="upper right", fontsize=7, title="operation")
    ax.text(
        0.01,
        0.01,
        "Map data (c) OpenStreetMap contributors, ODbL",
        transform=ax.transAxes,
        fontsize=7,
        color="#444444",
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2400.0)
    parser.add_argument("--at", type=int, default=2000)
    parser.add_argument("--radius", type=float, default=500.0)
    parser.add_argument("--length", type=int, default=1800)
    parser.add_argument("--lead", type=int, default=3)
    parser.add_argument("--sample", type=int, default=5)
    parser.add_argument("--figure", type=Path, default=None)
    args = parser.parse_args()
    if not MIAMI.is_file():
        print(f"the shared Miami map is not at {MIAMI}; nothing measured", file=sys.stderr)
        return 1
    from pyproj import Transformer

    from skylanes.sim import (
        InFlightOptions,
        PlannerOptions,
        WorkloadConfig,
        generate_requests,
        simulate,
    )
    from skylanes.sim.outputs import verify_result
    from skylanes.zones import Zone, blocked_resources

    t0 = time.perf_counter()
    unit = miami_unit()
    config = WorkloadConfig(rate=5.0, duration=args.duration, groups=5, group_size=4, seed=0)
    stream = generate_requests(unit, config)
    options = PlannerOptions(planner="fast", hover="reserved", semantics="skylanes")
    inflight = InFlightOptions(lead=args.lead)
    base = simulate(unit, stream, options, inflight=inflight)
    flying = _in_air(base.trajectories, args.at)
    centre = _busiest(unit, flying, args.at, args.radius)
    centre_xy = unit.xyz[centre, :2]
    lon, lat = Transformer.from_crs(unit.crs, "EPSG:4326", always_xy=True).transform(*centre_xy)
    cell = Zone.circle(
        "weather",
        (float(lon), float(lat)),
        args.radius,
        start=args.at,
        end=args.at + args.length,
        announce=args.at,
        reason="weather",
    )
    blocked = blocked_resources(unit, cell)
    zoned = simulate(unit, stream, options, zones=[cell], inflight=inflight)
    checks = verify_result(unit, zoned)
    out: dict[str, Any] = {
        "map": MIAMI.name,
        "duration": args.duration,
        "semantics": "skylanes",
        "hover": "reserved",
        "lead": args.lead,
        "zone": {
            "centre_lon_lat": [round(float(lon), 6), round(float(lat), 6)],
            "radius_m": args.radius,
            "announce": args.at,
            "end": args.at + args.length,
            "blocked_edges": int(blocked.edges.size),
            "blocked_hover_points": int(blocked.vertices.size),
        },
        "in_air_at_announce": len(flying),
        "disruption": zoned.inflight["disruption"],
        "checks": {
            "violations": checks["violations"],
            "kinematics_ok": checks["kinematics_ok"],
            "zone_incursions": checks["zone_incursions"],
        },
        "admitted": [int(base.records["admitted"].sum()), int(zoned.records["admitted"].sum())],
    }
    if args.figure is not None:
        _figure(unit, zoned, centre_xy, args.radius, args.figure, args.sample)
        out["figure"] = str(args.figure)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
