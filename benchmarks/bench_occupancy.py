"""How long a full-hour occupancy query holds the USS's airspace, and what it answers.

Fills the airspace of a USS on the cropped Miami map (d = 10, hover reserved) with the
simulator's waypoint-group workload (3 groups of 4, departures spread over the next
hour) until ``--operations`` operations fly, then asks for the occupancy of the hour
(3,600 steps):

* ``lock_ms``: the time the query holds the airspace's lock (shared: planning goes on),
  which is taking the snapshot;
* ``page_ms`` and ``page_bytes``: the whole answer of one page, for the street counts
  that every operator gets and for the resources per step that an authority gets;
* ``exclusive_ms``: for comparison, walking every held pair in Python as one step-by-step
  table, holding the lock alone, as a query did before.

Run: ``.venv/bin/python benchmarks/bench_occupancy.py [--operations 12000]``. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from skylanes.graph import build_unit_graph, load_map
from skylanes.planners.fast import fast_plan
from skylanes.requests import GroupRequest
from skylanes.service import ServiceSettings, create_app
from skylanes.service.routers.airspace import _page
from skylanes.sim.workload import WorkloadConfig, generate_requests

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--operations", type=int, default=12_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"bench_occupancy: {MIAMI} not found (../shared is absent)")
    unit = build_unit_graph(load_map(str(MIAMI), crop_to_bounds=True), d=10.0)
    settings = ServiceSettings(map=str(MIAMI), db_url="sqlite://", max_lead_steps=10**6)
    uss = create_app(settings, unit=unit).state.uss
    now = uss.now_step()
    n = int(args.operations * 1.05)
    cfg = WorkloadConfig(rate=10.0, duration=n / 10.0, groups=3, group_size=4, seed=args.seed)
    rng = np.random.default_rng(args.seed)
    for i, s in enumerate(generate_requests(unit, cfg)):
        if uss.airspace.n_operations >= args.operations:
            break
        r = s.request
        dep = now + 60 + int(rng.integers(0, 3600))
        request = GroupRequest(r.groups, dep, r.constraints, operation_id=f"op{i}")
        fast_plan(uss.airspace, request, semantics="skylanes", clocks="greedy", allocate=True)
    first, last = now + 60, now + 60 + 3599
    locked = []
    for _ in range(args.repeat):
        with uss.lock.shared():
            t0 = time.perf_counter()
            uss._overlay.holdings()
            locked.append(time.perf_counter() - t0)
    pages = {}
    for view in ("streets", "resources"):
        t0 = time.perf_counter()
        body = _page(uss, (first, last), view, 60)
        took = time.perf_counter() - t0
        pages[view] = {
            "page_ms": round(1000 * took, 1),
            "page_bytes": len(json.dumps(body)),
            "more_pages": body["next"] is not None,
        }
    with uss.lock:
        t0 = time.perf_counter()
        uses = uss.airspace.in_use_between(first, last)
        table = [(t, sorted(uses.get(t, {}))) for t in range(first, last + 1)]
        exclusive = time.perf_counter() - t0
    pairs = sum(len(r) for _, r in table)
    print(
        json.dumps(
            {
                "map": f"Miami cropped: {unit.n_vertices} vertices, {unit.n_edges} unit edges",
                "operations": uss.airspace.n_operations,
                "window_steps": last - first + 1,
                "pairs_in_window": pairs,
                "lock_ms_median": round(1000 * statistics.median(locked), 2),
                "lock_ms_max": round(1000 * max(locked), 2),
                **{f"{view}_{k}": v for view, page in pages.items() for k, v in page.items()},
                "exclusive_ms_before": round(1000 * exclusive, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
