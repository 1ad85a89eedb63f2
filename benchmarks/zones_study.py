"""Study: the paper load on Miami with a 300 m stadium zone over its busiest blocks.

On the cropped Miami graph (``d = 10``), one stream of the paper load (5 requests a
second, 5 groups of 4, 200-step legs, seed 0) over ``--duration`` simulated seconds is
planned twice by ``skylanes.sim.simulate`` (fast planner, hover ``reserved``, ``skylanes``
semantics, one worker): without zones, then with one permanent circle of ``--radius``
metres (all heights) around the unit vertex whose surroundings the first run's traffic
uses most (the most route steps within the radius: the busiest blocks, which the
extract's geometric centre, in Biscayne Bay, is not). Both schedules are checked
independently (separation, kinematics, and zone incursions for the second).

It prints one JSON object (admission, rejections by reason, tour delay over every
admitted request and over the requests both runs admit, planning time per request, the
checks) and draws ``--figure``: the street graph, the zone, and a few requests admitted
by both runs whose route without the zone crosses it, each drawn as planned without the
zone (dashed) and with it (solid).

Run with ``.venv/bin/python benchmarks/zones_study.py [--duration 4000]
[--figure docs/figures/zones-stadium.png]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, draw_circle_over_graph, miami_unit


def _busiest(unit, trajectories, radius: float) -> tuple[int, int]:
    """The unit vertex with the most route steps within ``radius``, and that count."""
    from scipy.spatial import cKDTree

    visits = np.zeros(unit.n_vertices, dtype=np.int64)
    for tr in trajectories.values():
        np.add.at(visits, np.asarray(tr.vertices, dtype=np.int64), 1)
    xy = unit.xyz[:, :2]
    tree = cKDTree(xy)
    near = tree.query_ball_point(xy, radius)
    counts = np.array([visits[idx].sum() for idx in near])
    best = int(np.argmax(counts))
    return best, int(counts[best])


def _summary(unit, result) -> dict[str, Any]:
    from skylanes.sim.outputs import verify_result

    rec = result.records
    ok = rec[rec["admitted"]]
    ms = rec["plan_ms"].to_numpy()
    checks = verify_result(unit, result)
    out = {
        "requests": len(rec),
        "admitted": len(ok),
        "admitted_share": round(len(ok) / len(rec), 4),
        "rejected_by_reason": {
            str(k): int(v) for k, v in rec.loc[~rec["admitted"], "reason"].value_counts().items()
        },
        "tour_delay_s_mean": round(float(ok["tour_delay_s"].mean()), 1),
        "tour_delay_s_median": round(float(ok["tour_delay_s"].median()), 1),
        "plan_ms_mean": round(float(ms.mean()), 3),
        "plan_ms_median": round(float(statistics.median(ms)), 3),
        "plan_ms_p99": round(float(np.quantile(ms, 0.99)), 2),
        "loop_seconds": round(result.wall_seconds, 2),
        "violations": checks["violations"],
        "min_separation_m": checks["min_separation_m"],
        "kinematics_ok": checks["kinematics_ok"],
    }
    if "zone_incursions" in checks:
        out["zone_incursions"] = checks["zone_incursions"]
    return out


def _crossing(unit, trajectories, centre_xy, radius: float) -> set[str]:
    xy = unit.xyz[:, :2]
    out = set()
    for op, tr in trajectories.items():
        d = np.linalg.norm(xy[np.asarray(tr.vertices)] - centre_xy, axis=1)
        if (d < radius).any():
            out.add(op)
    return out


def _figure(unit, base, zoned, centre_xy, radius, path: Path, caption: str, sample: int) -> int:
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt

    xyz = unit.xyz
    both = sorted(set(base.trajectories) & set(zoned.trajectories))
    crossed = _crossing(unit, {op: base.trajectories[op] for op in both}, centre_xy, radius)
    moved = [op for op in both if op in crossed]
    rng = np.random.default_rng(0)
    chosen = sorted(rng.choice(moved, min(sample, len(moved)), replace=False).tolist())
    fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
    x0, y0 = draw_circle_over_graph(
        ax, unit, centre_xy, radius, label="zone (stadium)", color="#d62728", text_color="#a01010"
    )
    colors = plt.get_cmap("tab10")
    for i, op in enumerate(chosen):
        c = colors(i % 10)
        for run, style, width in ((base, "--", 1.2), (zoned, "-", 1.8)):
            pts = xyz[run.trajectories[op].vertices, :2] - (x0, y0)
            label = op if run is zoned else None
            ax.plot(pts[:, 0], pts[:, 1], style, color=c, linewidth=width, zorder=3, label=label)
        start = xyz[zoned.trajectories[op].vertices[0], :2] - (x0, y0)
        end = xyz[zoned.trajectories[op].vertices[-1], :2] - (x0, y0)
        ax.scatter([start[0]], [start[1]], marker="o", s=50, color="#2ca02c", zorder=4)
        ax.scatter([end[0]], [end[1]], marker="X", s=60, color="#d62728", zorder=4)
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"{Path(unit.source).name}: {len(chosen)} routes that crossed the zone, "
        f"without it (dashed) and with it (solid)\n{caption}",
        fontsize="medium",
    )
    if chosen:
        ax.legend(loc="upper right", fontsize=7, title="operation")
    ax.text(
        0.01,
        0.01,
        "start: green circle, end: red cross\nMap data (c) OpenStreetMap contributors, ODbL",
        transform=ax.transAxes,
        fontsize=7,
        color="#444444",
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return len(moved)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4000.0)
    parser.add_argument("--radius", type=float, default=300.0)
    parser.add_argument("--sample", type=int, default=4)
    parser.add_argument("--figure", type=Path, default=Path("docs/figures/zones-stadium.png"))
    args = parser.parse_args()
    if not MIAMI.is_file():
        print(f"the shared Miami map is not at {MIAMI}; nothing measured", file=sys.stderr)
        return 1
    from pyproj import Transformer

    from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate
    from skylanes.zones import Zone, blocked_resources

    t0 = time.perf_counter()
    unit = miami_unit()
    config = WorkloadConfig(rate=5.0, duration=args.duration, groups=5, group_size=4, seed=0)
    stream = generate_requests(unit, config)
    options = PlannerOptions(planner="fast", hover="reserved", semantics="skylanes")
    base = simulate(unit, stream, options)
    centre, steps_near = _busiest(unit, base.trajectories, args.radius)
    centre_xy = unit.xyz[centre, :2]
    lon, lat = Transformer.from_crs(unit.crs, "EPSG:4326", always_xy=True).transform(*centre_xy)
    stadium = Zone.circle("stadium", (float(lon), float(lat)), args.radius, reason="stadium")
    blocked = blocked_resources(unit, stadium)
    zoned = simulate(unit, stream, options, zones=[stadium])
    out: dict[str, Any] = {
        "map": MIAMI.name,
        "duration": args.duration,
        "semantics": "skylanes",
        "hover": "reserved",
        "zone": {
            "centre_lon_lat": [round(float(lon), 6), round(float(lat), 6)],
            "centre_vertex": centre,
            "radius_m": args.radius,
            "route_steps_within_without_zone": steps_near,
            "blocked_edges": int(blocked.edges.size),
            "blocked_hover_points": int(blocked.vertices.size),
        },
        "without_zone": _summary(unit, base),
        "with_zone": _summary(unit, zoned),
    }
    both = sorted(set(base.trajectories) & set(zoned.trajectories))
    a = base.records.set_index("operation_id").loc[both, "tour_delay_s"]
    b = zoned.records.set_index("operation_id").loc[both, "tour_delay_s"]
    crossed = _crossing(unit, {op: base.trajectories[op] for op in both}, centre_xy, args.radius)
    cross = sorted(crossed)
    out["admitted_by_both"] = {
        "requests": len(both),
        "tour_delay_s_mean": [round(float(a.mean()), 1), round(float(b.mean()), 1)],
        "crossing_the_zone_without_it": len(cross),
        "their_tour_delay_s_mean": [
            round(float(a.loc[cross].mean()), 1) if cross else None,
            round(float(b.loc[cross].mean()), 1) if cross else None,
        ],
    }
    caption = (
        f"planner fast, {args.duration:g} s simulated, hover reserved, skylanes semantics, "
        f"zone of {args.radius:g} m"
    )
    _figure(unit, base, zoned, centre_xy, args.radius, args.figure, caption, args.sample)
    out["figure"] = str(args.figure)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
