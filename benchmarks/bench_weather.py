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
import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, draw_circle_over_graph, miami_unit

if TYPE_CHECKING:
    from collections.abc import Iterator


@contextlib.contextmanager
def _timed_batches(into: list[dict[str, float]]) -> Iterator[None]:
    """Time each rerouting batch the simulator makes, wall and CPU, into ``into``."""
    from unittest import mock

    from skylanes.planners.reroute import Rerouted, reroute
    from skylanes.sim import _inflight

    def timed(*args: Any, **kwargs: Any) -> Rerouted:
        wall, cpu, load = time.perf_counter(), time.process_time(), os.getloadavg()[0]
        out = reroute(*args, **kwargs)
        into.append(
            {
                "affected": len(out.order),
                "wall_s": round(time.perf_counter() - wall, 4),
                "cpu_s": round(time.process_time() - cpu, 4),
                "replan_ms_max": round(max(out.replan_ms.values(), default=0.0), 2),
                "load_average_1min": round(load, 2),
            }
        )
        return out

    with mock.patch.object(_inflight, "reroute", timed):
        yield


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
) -> list[Path]:
    """Two route maps of ``sample`` moved flights: before (approved) and after (flown)."""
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
    colors = plt.get_cmap("tab10")
    out = []
    limits = None
    for which in ("before", "after"):
        fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
        x0, y0 = draw_circle_over_graph(
            ax,
            unit,
            centre_xy,
            radius,
            label="weather cell",
            color="#1f77b4",
            text_color="#104070",
        )
        for i, op in enumerate(chosen):
            c = colors(i % 10)
            h = result.histories[op]
            tr = h.versions[0].trajectory if which == "before" else h.current.trajectory
            xy = xyz[tr.vertices, :2] - (x0, y0)
            outcome = "approved" if which == "before" else h.current.outcome
            ax.plot(
                xy[:, 0],
                xy[:, 1],
                "-",
                color=c,
                linewidth=1.8,
                zorder=3,
                label=f"{op} ({outcome})",
            )
            ax.scatter([xy[0, 0]], [xy[0, 1]], marker="^", s=30, color=c, zorder=4)
            ax.scatter([xy[-1, 0]], [xy[-1, 1]], marker="s", s=30, color=c, zorder=4)
            if which == "after":
                at = h.versions[1].since - tr.t0
                if 0 <= at < len(xy):
                    ax.scatter([xy[at, 0]], [xy[at, 1]], marker="o", s=40, color=c, zorder=4)
        ax.set_aspect("equal")
        if limits is None:
            ax.autoscale()
            limits = (ax.get_xlim(), ax.get_ylim())
        else:
            ax.set_xlim(limits[0])
            ax.set_ylim(limits[1])
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        title = (
            f"Before: the approved routes of {len(chosen)} flights the cell crosses"
            if which == "before"
            else "After: the routes flown, replanned at the announcement (dot: since)"
        )
        ax.set_title(title + "\ntriangle: take-off, square: landing", fontsize="medium")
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
        target = path.with_name(f"{path.stem}-{which}{path.suffix}")
        target.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(target, bbox_inches="tight")
        plt.close(fig)
        out.append(target)
    return out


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
    batches: list[dict[str, float]] = []
    with _timed_batches(batches):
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
        "batches": batches,
        "checks": {
            "violations": checks["violations"],
            "kinematics_ok": checks["kinematics_ok"],
            "zone_incursions": checks["zone_incursions"],
        },
        "admitted": [int(base.records["admitted"].sum()), int(zoned.records["admitted"].sum())],
    }
    if args.figure is not None:
        drawn = _figure(unit, zoned, centre_xy, args.radius, args.figure, args.sample)
        out["figures"] = [str(p) for p in drawn]
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["cpu_seconds"] = round(time.process_time(), 1)
    out["load_average"] = [round(x, 2) for x in os.getloadavg()]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
