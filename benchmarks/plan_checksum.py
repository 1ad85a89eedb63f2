"""Checksum every plan of the paper and USS loads, to compare two versions of the planner.

Plans the streams of ``benchmarks/bench_exactness.py`` (the paper load, ``paper``
semantics; the USS load, ``skylanes`` semantics; hover ``reserved``, cropped Miami), one
request after another, allocating each approved plan, with the greedy clocks and the
default mode (``certified``). Prints per stream and mode the admitted count, a SHA-256 over every
answer (the trajectory's ``(vertex, step)`` path, or the rejection's reason) and the CPU
and wall seconds spent planning (the kernels are compiled or loaded before: not counted).
CPU seconds are steadier than wall time on a shared machine. Run it from each worktree
(its own ``.venv``) and compare the lines.

Run: ``.venv/bin/python benchmarks/plan_checksum.py [--paper-duration 300] [--uss 2000]``.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_exactness import MIAMI, _paper_stream, _uss_stream
from skylanes.airspace import CompiledAirspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners.fast import fast_plan, hop_table_of

MODES: dict[str, dict[str, Any]] = {"greedy": {"clocks": "greedy"}, "certified": {}}


def main() -> None:
    """Plan both streams in both modes and print one line each."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paper-duration", type=float, default=300.0, help="paper-load seconds")
    ap.add_argument("--uss", type=int, default=2000, help="USS-load requests")
    args = ap.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"plan_checksum: {MIAMI} not found (../shared is absent)")
    unit = build_unit_graph(load_map(str(MIAMI), crop_to_bounds=True), d=10.0)
    hop_table_of(unit)
    streams = {
        "paper": (_paper_stream(unit, args.paper_duration), "paper"),
        "uss": (_uss_stream(unit, args.uss), "skylanes"),
    }
    for stream, semantics in streams.values():  # compile (or load) the kernels first
        for mode in MODES.values():
            scratch = CompiledAirspace(unit, hover="reserved")
            fast_plan(scratch, stream[0][1], semantics=semantics, allocate=True, **mode)  # type: ignore[arg-type]
    for name, (stream, semantics) in streams.items():
        for mode_name, mode in MODES.items():
            air = CompiledAirspace(unit, hover="reserved")
            air.bitmap()
            digest = hashlib.sha256()
            admitted, cpu, wall = 0, 0.0, 0.0
            for arrival, request in stream:
                if arrival > air.now:
                    air.advance(arrival)
                c0, w0 = time.process_time(), time.perf_counter()
                answer = fast_plan(air, request, semantics=semantics, allocate=True, **mode)  # type: ignore[arg-type]
                cpu += time.process_time() - c0
                wall += time.perf_counter() - w0
                admitted += answer.approved
                shown = answer.trajectory.path() if answer.approved else answer.reason
                digest.update(repr(shown).encode())
            print(
                f"{name:>5} {mode_name:>6}: {len(stream)} requests, {admitted} admitted, "
                f"sha256 {digest.hexdigest()[:16]}, cpu {cpu:.2f} s, wall {wall:.2f} s",
                flush=True,
            )


if __name__ == "__main__":
    main()
