"""Compare the planners with two brute forces on many random small instances.

For each seed, ``tests/planners/wide.py`` draws an instance (wide distribution: shared
vertices between consecutive groups, overlapping ``MaxFlight`` constraints, dwells and
deadlines on any group, dense background traffic). The model's brute force
(``tests/planners/model_brute.py``, written from MODEL.md alone) gives the earliest
arrival; the project's oracle (``skylanes.planners.bruteforce``) and ``fast_plan`` in its
three clock modes are compared with it, and, under ``paper`` semantics with hover
``free``, the reference planner must not beat it. Every approved plan is also checked
(``check_plan``, conflicts with the background).

Prints the disagreement counts per planner and one JSON object; ``--show N`` prints the
first ``N`` disagreeing seeds per planner.

Run: ``.venv/bin/python benchmarks/brute_compare.py [--n 3000] [--seed0 0]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.planners.model_brute import model_arrival
from tests.planners.wide import H, seeded

from skylanes.planners import utm_compute_path
from skylanes.planners.bruteforce import brute_force_plan
from skylanes.planners.fast import fast_plan
from skylanes.verify import check_plan

MODES = {
    "fast-default": {},
    "fast-greedy": {"clocks": "greedy"},
    "fast-pareto": {"clocks": "pareto"},
}


def _compare(seed: int) -> dict[str, str]:
    """The planners that disagree with the model on this seed, and how."""
    inst = seeded(seed)
    plain, compiled = inst.airspaces()
    request, semantics = inst.request, inst.semantics
    truth = model_arrival(plain, request, semantics, H)
    out: dict[str, str] = {}
    oracle = brute_force_plan(plain, request, semantics=semantics, max_steps=H)  # type: ignore[arg-type]
    if oracle.arrival != truth:
        out["oracle"] = f"{oracle.arrival} vs {truth}"
    for name, kw in MODES.items():
        answer = fast_plan(compiled, request, semantics=semantics, allocate=False, **kw)  # type: ignore[arg-type]
        got = answer.arrival if answer.approved else None
        if answer.approved:
            bad = check_plan(request, answer, semantics=semantics)  # type: ignore[arg-type]
            if bad or plain.first_conflict(answer.trajectory) is not None:
                out[name] = f"invalid plan {bad}"
                continue
        if name == "fast-greedy":  # sound, not exact: never better than the truth
            if got is not None and (truth is None or got < truth):
                out[name] = f"{got} vs {truth}"
            elif got != truth:
                out["fast-greedy-later"] = f"{got} vs {truth}"
        elif got != truth:
            out[name] = f"{got} vs {truth}"
    if semantics == "paper" and inst.hover == "free":
        paper = utm_compute_path(plain.copy(), request)
        if paper.approved:
            bad = check_plan(request, paper, semantics="paper")
            if bad or truth is None or paper.arrival < truth:
                out["reference"] = f"{paper.arrival} vs {truth} {bad}"
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the comparison."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=3000, help="instances (seeds)")
    parser.add_argument("--seed0", type=int, default=0, help="first seed")
    parser.add_argument("--show", type=int, default=3, help="disagreeing seeds shown")
    args = parser.parse_args(argv)
    counts: Counter[str] = Counter()
    shown: dict[str, list[Any]] = {}
    for seed in range(args.seed0, args.seed0 + args.n):
        for name, how in _compare(seed).items():
            counts[name] += 1
            shown.setdefault(name, [])
            if len(shown[name]) < args.show:
                shown[name].append((seed, how))
    for name in ("oracle", *MODES, "fast-greedy-later", "reference"):
        print(f"{name:18s} {counts[name]:5d} of {args.n}  {shown.get(name, [])}")
    print(json.dumps({"n": args.n, "seed0": args.seed0, **counts}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
