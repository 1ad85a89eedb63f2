"""Benchmark: the first replans of the weather batch, from the airspace at its announcement.

``bench_weather.py`` runs the whole weather case; at the scale of the paper load its
batch is long. This one stops the simulation at the announcement (the same load, cell
and options), keeps the airspace and the flights there in a pickle (``--state``, made
once), and times the first ``--replans`` replans of the batch in its order (earliest
incursion first) under cProfile (not with ``--no-profile``): wall and CPU seconds, the
CPU time until the last drone in the air at the announcement is answered, the outcomes,
the slowest and the median replan (CPU), the size of the block store and what one copy
of it costs, and the functions that take the time.

Run with ``.venv/bin/python benchmarks/bench_weather_batch.py --state /tmp/weather.pkl
[--replans 40] [--no-profile] [--figure docs/figures/inflight-weather.png]``; with
``--figure`` it draws the route maps of ``bench_weather.py`` from the batch's answers.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import json
import os
import pickle
import pstats
import sys
import time
import types
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, miami_unit
from benchmarks.bench_weather import _busiest, _figure, _in_air


class _StoppedError(Exception):
    """Raised to stop the simulation at the announcement, its state kept."""


def _capture(path: Path, at: int, radius: float, length: int, lead: int) -> None:
    from pyproj import Transformer

    from skylanes.sim import (
        InFlightOptions,
        PlannerOptions,
        WorkloadConfig,
        _inflight,
        generate_requests,
        simulate,
    )
    from skylanes.zones import Zone

    unit = miami_unit()
    config = WorkloadConfig(rate=5.0, duration=at + 1.0, groups=5, group_size=4, seed=0)
    stream = generate_requests(unit, config)
    options = PlannerOptions(planner="fast", hover="reserved", semantics="skylanes")
    inflight = InFlightOptions(lead=lead)
    base = simulate(unit, stream, options, inflight=inflight)
    flying = _in_air(base.trajectories, at)
    centre = _busiest(unit, flying, at, radius)
    to_wgs84 = Transformer.from_crs(unit.crs, "EPSG:4326", always_xy=True)
    lon, lat = to_wgs84.transform(*unit.xyz[centre, :2])
    cell = Zone.circle(
        "weather",
        (float(lon), float(lat)),
        radius,
        start=at,
        end=at + length,
        announce=at,
        reason="weather",
    )
    kept: dict[str, Any] = {}

    def stop(air: Any, flights: Any, ids: Any, step: int, **kw: Any) -> None:
        kept.update(air=air.copy(), flights=dict(flights), ids=list(ids), step=step, kw=kw)
        raise _StoppedError

    with contextlib.suppress(_StoppedError), mock.patch.object(_inflight, "reroute", stop):
        simulate(unit, stream, options, zones=[cell], inflight=inflight)
    kept["in_air"] = len(flying)
    kept["centre_lon_lat"] = [round(float(lon), 6), round(float(lat), 6)]
    with path.open("wb") as f:
        pickle.dump(kept, f)


def _checks(kept: dict[str, Any], out: Any, args: argparse.Namespace) -> dict[str, Any]:
    """``skylanes.verify`` on every operation held at the announcement, as flown after it.

    The batch's operations fly each version up to the next one's ``since``; the others
    their approved trajectory. Separation, kinematics and the entries into the cell from
    ``T + lead`` on.
    """
    from skylanes.schedule import schedule_table
    from skylanes.verify import check_kinematics, check_separation, zone_incursions
    from skylanes.zones import Zone

    unit = miami_unit()
    flown: dict[str, Any] = {}
    for op, flight in kept["flights"].items():
        history = out.histories.get(op, flight.history)
        flown.update(history.flown_trajectories())
    table = schedule_table(unit, flown)
    cell = Zone.circle(
        "weather",
        tuple(kept["centre_lon_lat"]),
        args.radius,
        start=args.at,
        end=args.at + args.length,
        announce=args.at,
        reason="weather",
    )
    report = zone_incursions(table, [cell], crs=unit.crs, lead=args.lead)
    return {
        "operations": len(flown),
        "violations": check_separation(table).violations,
        "kinematics_ok": check_kinematics(table, unit=unit, d=unit.d).ok,
        "zone_incursions": report.zone_incursions,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--state", type=Path, required=True)
    parser.add_argument("--replans", type=int, default=40)
    parser.add_argument("--at", type=int, default=2000)
    parser.add_argument("--radius", type=float, default=500.0)
    parser.add_argument("--length", type=int, default=1800)
    parser.add_argument("--lead", type=int, default=3)
    parser.add_argument("--figure", type=Path, help="route maps before and after: PATH-*.png")
    parser.add_argument("--sample", type=int, default=5)
    parser.add_argument(
        "--no-profile", action="store_true", help="time the replans without cProfile"
    )
    args = parser.parse_args()
    if not MIAMI.is_file():
        print(f"the shared Miami map is not at {MIAMI}; nothing measured", file=sys.stderr)
        return 1
    if not args.state.is_file():
        _capture(args.state, args.at, args.radius, args.length, args.lead)
    from skylanes.planners import reroute as reroute_module
    from skylanes.planners.reroute import _replan_each, affected_operations

    with args.state.open("rb") as f:
        kept = pickle.load(f)
    air, kw = kept["air"], kept["kw"]
    t = time.process_time()
    first = affected_operations(air, kept["ids"], kept["step"] + kw["lead"])
    find_cpu = time.process_time() - t
    order = sorted(first, key=lambda op: (first[op], op))
    store = air.store
    t = time.process_time()
    store.copy()
    copy_cpu = time.process_time() - t
    profile = cProfile.Profile()
    held = air.trajectories()
    airborne = {op for op in order if held[op].t0 <= kept["step"] < held[op].t_end}
    wall, cpu = time.perf_counter(), time.process_time()
    if not args.no_profile:
        profile.enable()
    # (each replan's time taken as CPU time: the machine is shared)
    cpu_clock = types.SimpleNamespace(perf_counter=time.process_time)
    with mock.patch.object(reroute_module, "time", cpu_clock):
        out = _replan_each(
            air,
            kept["flights"],
            order[: args.replans],
            kept["step"],
            kw["lead"],
            kw["semantics"],
            kw["clocks"],
            kw["hold"],
            first=first,
        )
    profile.disable()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    ms = sorted(out.replan_ms.values())
    # the replans in order until the last drone in the air at the announcement is answered
    last = max((i for i, op in enumerate(out.order) if op in airborne), default=-1)
    airborne_s = sum(out.replan_ms[op] for op in out.order[: last + 1]) / 1000.0
    # the extra delay as the simulator's summary counts it: the later landing, in steps
    delays = [
        h.current.trajectory.t_end - h.versions[0].trajectory.t_end
        for h in out.histories.values()
        if h.current.outcome != "cancelled"
    ]
    text = io.StringIO()
    if not args.no_profile:
        pstats.Stats(profile, stream=text).sort_stats("cumulative").print_stats(30)
    print(
        json.dumps(
            {
                "in_air_at_announce": kept.get("in_air"),
                "centre_lon_lat": kept.get("centre_lon_lat"),
                "operations_held": len(air.trajectories()),
                "affected": len(order),
                "finding_them_cpu_s": round(find_cpu, 3),
                "replanned": len(out.order),
                "inside": len(out.inside),
                "outcomes": out.counts(),
                "extra_delay_s_mean": round(float(np.mean(delays)), 2) if delays else None,
                "affected_in_air": len(airborne),
                "replans_until_the_last_in_the_air": last + 1,
                "cpu_s_until_the_last_in_the_air": round(airborne_s, 2),
                "wall_s": round(wall, 2),
                "cpu_s": round(cpu, 2),
                "replan_cpu_ms_median": round(ms[len(ms) // 2], 1) if ms else None,
                "replan_cpu_ms_max": round(ms[-1], 1) if ms else None,
                "store_live_slots": store.slots(),
                "store_copy_cpu_ms": round(copy_cpu * 1000, 1),
                "load_average": [round(x, 2) for x in os.getloadavg()],
            }
        )
    )
    print(text.getvalue(), file=sys.stderr)
    if args.replans >= len(order):  # the whole batch: its schedule checked independently
        print(json.dumps({"checks": _checks(kept, out, args)}))
    if args.figure is not None and kept.get("centre_lon_lat"):
        from pyproj import Transformer

        unit = miami_unit()
        to_graph = Transformer.from_crs("EPSG:4326", unit.crs, always_xy=True)
        centre_xy = np.array(to_graph.transform(*kept["centre_lon_lat"]))
        drawn = _figure(unit, out, centre_xy, args.radius, args.figure, args.sample)
        print(json.dumps({"figures": [str(p) for p in drawn]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
