"""Rebuild benchmark: a full database's airspace made at once or one by one, and after.

Plans ``--operations`` requests of the USS load into a new SQLite database
(``benchmarks/_prefill.py``: the Miami map cropped, d = 10, departures over the hour
ahead), then, in this process, rebuilds the airspace from the stored rows twice each way,
alternated:

* ``at_once``: :meth:`CompiledAirspace.allocate_all` (the service's rebuild: one bulk load,
  the holds added after it);
* ``one_by_one``: :meth:`Airspace.allocate_all` on the same compiled airspace (each
  operation allocated in turn, as a server that had planned them would have).

Each airspace then answers ``--requests`` more requests of the same load (planned
without allocating, then allocated, as the service's drafts are), so that the cost of a
request after a restart can be told from the cost of a request in a dense hour. CPU times
(``time.process_time``) of this process, so that other load on the machine counts
little; prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_rebuild.py [--operations 10000] [--requests 800]``.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._prefill import prefill, request_bodies

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.graph import build_unit_graph, load_map, save_graph
from skylanes.planners.fast import fast_plan
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.service import ServiceSettings, crud
from skylanes.service._startup import _trajectories, check_meta
from skylanes.service._time import StepClock, utcnow
from skylanes.service.db import make_engine, make_sessionmaker

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"


def _requests(unit: Any, n: int, now: int) -> list[GroupRequest]:
    out = []
    for i, b in enumerate(request_bodies(unit, n, 3, 0, now, 50)):
        cons = tuple(MaxFlight(c["start"], c["end"], c["steps"]) for c in b["constraints"])
        groups = tuple(tuple(g) for g in b["waypoint_groups"])
        out.append(GroupRequest(groups, b["earliest_departure"], cons, operation_id=f"new{i}"))
    return out


def _after(air: CompiledAirspace, requests: list[GroupRequest], settings: Any) -> dict[str, float]:
    """CPU ms per request: planning (no allocation), then allocating the plan."""
    search, allocate = [], []
    for r in requests:
        t0 = time.process_time()
        plan = fast_plan(
            air,
            r,
            semantics=settings.semantics,
            clocks=settings.clocks,
            default_horizon=settings.default_horizon_steps,
            allocate=False,
        )
        t1 = time.process_time()
        if plan.approved:
            air.allocate(r.operation_id, plan.trajectory)  # type: ignore[union-attr]
        allocate.append(time.process_time() - t1)
        search.append(t1 - t0)
    return {
        "search_cpu_ms_mean": round(1000 * statistics.mean(search), 3),
        "allocate_cpu_ms_mean": round(1000 * statistics.mean(allocate), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--operations", type=int, default=10_000, help="requests to prefill")
    ap.add_argument("--requests", type=int, default=800, help="requests after the rebuild")
    args = ap.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"bench_rebuild: {MIAMI} not found (../shared is absent)")
    tmp = Path(tempfile.mkdtemp(prefix="skylanes-rebuild-"))
    unit = build_unit_graph(load_map(str(MIAMI), crop_to_bounds=True), d=10.0)
    graph = save_graph(unit, tmp / "miami.npz")
    db = f"sqlite:///{tmp / 'full.db'}"
    filled = prefill(db, unit, graph, args.operations)
    settings = ServiceSettings(map=str(graph), db_url=db)
    engine = make_engine(db)
    sessions = make_sessionmaker(engine)
    now = StepClock(check_meta(sessions, unit, settings, utcnow), 1.0, utcnow).now_step()
    with sessions() as s:
        rows = crud.live_routes(s, now=now)
    engine.dispose()
    held = _trajectories(rows)
    start = min([now, *(tr.t0 for _, tr in held)])
    requests = _requests(unit, args.requests, now)
    CompiledAirspace(unit, hover=settings.hover).allocate_all(held[:50])  # (loads the kernels)
    runs: dict[str, list[dict[str, float]]] = {"at_once": [], "one_by_one": []}
    for _ in range(2):
        for name, done in runs.items():
            air = CompiledAirspace(unit, hover=settings.hover, now=start)
            t0 = time.process_time()
            if name == "at_once":
                air.allocate_all(held)
            else:
                Airspace.allocate_all(air, held)
            took = time.process_time() - t0
            air.advance(max(now, start))
            air.bitmap()
            res = {"rebuild_cpu_s": round(took, 3), **_after(air, requests, settings)}
            done.append(res)
            print(f"{name}: {res}", file=sys.stderr)
    out: dict[str, Any] = {
        "map": f"Miami cropped: {unit.n_vertices} vertices, {unit.n_edges} unit edges",
        "prefill": filled,
        "held": len(held),
        "load_average": os.getloadavg(),
    }
    for name, rs in runs.items():
        out[name] = {k: [r[k] for r in rs] for k in rs[0]}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
