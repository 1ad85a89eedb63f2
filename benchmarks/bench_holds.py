"""Benchmark: what a long hover costs the compiled airspace, and the common case beside it.

Two parts, each in this process after a warm-up (numba's compile time is not counted),
timed in CPU time of this process (``time.process_time``: a busy machine slows the wall
clock, not this):

* ``hover``: one operation that flies one unit edge, hovers ``--hover-steps`` steps at a
  vertex of the map and flies on, allocated and released ``--repeat`` times into an empty
  airspace; the pool slots it takes (each slot is a step and a count, 8 bytes), the
  ``(resource, step)`` pairs it blocks, and the median allocation and release times (a
  release of what was just allocated, at the same ``now``).
* ``flights``: ``--flights`` short random walks (a resource a step, a hover now and then)
  allocated one after the other where they fit, as a planner's verdicts would be, then
  every resource's count read at every step of the horizon, then all released; the
  median time of each over ``--repeat`` runs.

Run from a checkout: ``.venv/bin/python benchmarks/bench_holds.py [--map grid:20x20:100]``;
prints one JSON object. Point ``PYTHONPATH`` at another checkout's ``src`` to measure its
code with the same script. Figures: ``docs/performance.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import TYPE_CHECKING

import numpy as np

from skylanes.airspace import CompiledAirspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from skylanes.graph.unit import UnitGraph


def hover_trajectory(unit: UnitGraph, t0: int, steps: int) -> Trajectory:
    """From a neighbour of vertex ``v`` to ``v``, ``steps`` steps there, and back."""
    v = unit.n_vertices // 2
    u = int(unit.neighbors(v)[0])
    return Trajectory(t0, [u, v] + [v] * steps + [u])


def random_walk(unit: UnitGraph, rng: np.random.Generator, t0: int, steps: int) -> Trajectory:
    """A walk along unit edges with a one-step hover one step in ten."""
    v = int(rng.integers(unit.n_vertices))
    verts = [v]
    for _ in range(steps):
        out = unit.neighbors(v)
        if rng.random() >= 0.1 and out.size:
            v = int(out[rng.integers(out.size)])
        verts.append(v)
    return Trajectory(t0, verts)


def bench_hover(unit: UnitGraph, steps: int, repeat: int) -> dict[str, float]:
    air = CompiledAirspace(unit)
    tr = hover_trajectory(unit, 0, steps)
    alloc, release = [], []
    for k in range(repeat + 1):  # (the first is the warm-up)
        t0 = time.process_time()
        air.allocate("h", tr)
        t1 = time.process_time()
        slots, pairs = air.store.pool_used(), air.store.entries()
        air.release("h")
        t2 = time.process_time()
        if k:
            alloc.append(t1 - t0)
            release.append(t2 - t1)
        air.clear()
    return {
        "hover_steps": steps,
        "blocked_pairs": pairs,
        "pool_slots": slots,
        "pool_mb": round(8 * slots / 1e6, 3),
        "allocate_ms": round(1e3 * statistics.median(alloc), 3),
        "release_ms": round(1e3 * statistics.median(release), 3),
    }


def bench_flights(unit: UnitGraph, n: int, repeat: int, seed: int) -> dict[str, float]:
    rng = np.random.default_rng(seed)
    horizon = 600
    flights = [
        random_walk(unit, rng, int(rng.integers(0, horizon - 60)), int(rng.integers(10, 60)))
        for _ in range(n)
    ]
    alloc, read, release = [], [], []
    admitted = 0
    for k in range(repeat + 1):
        air = CompiledAirspace(unit)
        t0 = time.process_time()
        ops = [f"o{i}" for i, tr in enumerate(flights) if air.try_allocate(f"o{i}", tr)]
        t1 = time.process_time()
        total = 0
        for r in range(0, unit.n_resources, 7):
            for t in range(0, horizon, 3):
                total += air.block_count(r, t)
        t2 = time.process_time()
        for op in ops:
            air.release(op)
        t3 = time.process_time()
        admitted = len(ops)
        if k:
            alloc.append(t1 - t0)
            read.append(t2 - t1)
            release.append(t3 - t2)
    return {
        "flights": n,
        "admitted": admitted,
        "allocate_s": round(statistics.median(alloc), 4),
        "read_s": round(statistics.median(read), 4),
        "release_s": round(statistics.median(release), 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="grid:20x20:100")
    ap.add_argument("--hover-steps", type=int, default=20_000)
    ap.add_argument("--flights", type=int, default=4000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--part", choices=["hover", "flights", "both"], default="both")
    args = ap.parse_args()
    unit = build_unit_graph(load_map(args.map), 10.0)
    out: dict[str, object] = {"map": args.map, "resources": unit.n_resources}
    if args.part in ("hover", "both"):
        out["hover"] = bench_hover(unit, args.hover_steps, args.repeat)
    if args.part in ("flights", "both"):
        out["flights"] = bench_flights(unit, args.flights, args.repeat, args.seed)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
