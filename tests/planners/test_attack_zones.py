"""Planners and zones, attacked with oracles written from docs/model.md.

The oracle: a trajectory uses, at each airborne step, the unit edge it flies or the
hover point of the vertex it stays at (``reserved``); a zone blocks its resources
themselves at every step of ``[start, end)``; two plans conflict when at one step one
uses a resource in the other's conflict set. Cross-checked by :mod:`skylanes.verify`
from positions (separation, zone incursions).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.planners import (
    baseline_plan,
    brute_force_plan,
    fast_plan,
    utm_compute_path,
    validate_path,
)
from skylanes.plans import RejectionReason
from skylanes.requests import Deadline, GroupRequest
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_separation, zone_incursions
from skylanes.zones import Blocked
from tests.nojit import examples
from tests.zones.helpers import LOCAL, grid, square, two_layers

GRID = grid("grid:5x5:10")
PLANNERS = {"fast": fast_plan, "reference": utm_compute_path, "baseline": baseline_plan}


def pairs(unit, tr: Trajectory, hover: str = "reserved") -> list[tuple[int, int]]:
    """``(step, resource)`` a trajectory uses, from the model (not the airspace)."""
    v = tr.vertices.tolist()
    ground = tr.ground_flags.tolist()
    out = []
    for i in range(len(v) - 1):
        if ground[i]:
            continue
        if v[i] == v[i + 1]:
            if hover == "reserved":
                out.append((tr.t0 + i, unit.n_edges + v[i]))
            continue
        e = next(
            int(e)
            for e in unit.out_edge[unit.out_ptr[v[i]] : unit.out_ptr[v[i] + 1]]
            if unit.edge_dst[e] == v[i + 1]
        )
        out.append((tr.t0 + i, e))
    return out


def blocked_at(zones: list[tuple[set[int], int | None, int | None]], r: int, t: int) -> bool:
    return any(r in res and (a is None or a <= t) and (b is None or t < b) for res, a, b in zones)


def conflicting(unit, plans: dict[str, list[tuple[int, int]]]) -> list[tuple[str, str, int]]:
    """Pairs of plans that use conflicting resources at one step."""
    at: dict[int, list[tuple[str, int]]] = {}
    for op, ps in plans.items():
        for t, r in ps:
            at.setdefault(t, []).append((op, r))
    bad = []
    for t, uses in at.items():
        for i, (o1, r1) in enumerate(uses):
            conf = set(
                unit.conflict_idx[unit.conflict_ptr[r1] : unit.conflict_ptr[r1 + 1]].tolist()
            )
            bad += [(o1, o2, t) for o2, r2 in uses[i + 1 :] if o2 != o1 and r2 in conf]
    return bad


def plan(name: str, air: Airspace, request: GroupRequest):
    return PLANNERS[name](air, request, allocate=True)


@settings(max_examples=examples(30, 3), deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.sampled_from(["fast", "reference", "baseline"]),
    st.sampled_from(["reserved", "free"]),
)
def test_no_plan_uses_a_blocked_resource_and_no_two_plans_conflict(seed, planner, hover):
    """Zones of random shapes and windows (permanent, in the past, short) added before
    and among requests, some lifted, ``now`` moving on: each plan avoids every zone in
    force when it is made, no two plans conflict, and the independent checks agree."""
    rng = np.random.default_rng(seed)
    cls = CompiledAirspace if planner == "fast" else Airspace
    air = cls(GRID, hover=hover)
    kept, lifted = [], []  # zones never lifted (for the check from positions)
    model: dict[str, tuple[set[int], int | None, int | None]] = {}
    plans: dict[str, list[tuple[int, int]]] = {}
    trajectories: dict[str, Trajectory] = {}
    now = 0
    for i in range(14):
        action = rng.random()
        if action < 0.3 or not model:
            x, y = rng.uniform(-5, 45, 2)
            w, h = rng.uniform(1, 14, 2)
            start = None if rng.random() < 0.2 else now + int(rng.integers(-15, 20))
            end = None if rng.random() < 0.3 else (start or now) + int(rng.integers(1, 30))
            zone = square(f"z{i}", x, y, x + w, y + h, start=start, end=end)
            held = air.add_zone(zone)
            model[zone.id] = (set(held.resources.tolist()), zone.start, zone.end)
            kept.append(zone)
        elif action < 0.4:
            zid = sorted(model)[int(rng.integers(len(model)))]
            air.remove_zone(zid)
            del model[zid]
            lifted += [z for z in kept if z.id == zid]
            kept = [z for z in kept if z.id != zid]
        elif action < 0.5:
            now += int(rng.integers(1, 6))
            air.advance(now)
        else:
            a, b = rng.choice(GRID.n_vertices, 2, replace=False)
            request = GroupRequest(
                ((int(a),), (int(b),)),
                now + int(rng.integers(0, 15)),
                operation_id=f"o{i}",
                horizon=60,
            )
            answer = plan(planner, air, request)
            if not answer.approved:
                continue
            ps = pairs(GRID, answer.trajectory, hover)
            hit = [(t, r) for t, r in ps if blocked_at(list(model.values()), r, t)]
            assert not hit, (i, hit)
            plans[answer.operation_id] = ps
            trajectories[answer.operation_id] = answer.trajectory
    assert not conflicting(GRID, plans)
    if trajectories:
        table = schedule_table(GRID, trajectories)
        report = check_separation(table, d=10.0)
        assert report.violations - report.violations_with_hover == 0
        if hover == "reserved":
            assert report.violations == 0, report
        # only zones in force from before every plan to the end are sure to be kept out of
        first = [z for z in kept if int(z.id[1:]) < min(int(op[1:]) for op in trajectories)]
        if first and hover == "reserved":
            assert zone_incursions(table, first, crs=LOCAL).zone_incursions == 0


# -- window boundaries -------------------------------------------------------------------
E0 = GRID.find_edge(0, int(GRID.neighbors(0)[0]))
B0 = int(GRID.edge_dst[E0])


def _edge_zone(start: int | None, end: int | None, edges=(E0,)) -> Blocked:
    return Blocked("edge", np.array(edges, dtype=np.int64), np.array([], np.int64), GRID.n_edges)


@pytest.mark.parametrize("cls", [Airspace, CompiledAirspace])
@pytest.mark.parametrize(("t0", "ok"), [(4, True), (5, False), (8, False), (9, True)])
def test_validate_path_at_the_window_boundaries(cls, t0, ok):
    """[start, end) = [5, 9): the edge is free at 4 and at 9, blocked at 5 and 8."""
    air = cls(GRID)
    air.add_zone(_edge_zone(5, 9), start=5, end=9)
    answer = validate_path(air, f"p{t0}", Trajectory(t0, [0, B0]), allocate=True)
    assert answer.approved == ok
    if not ok:
        assert answer.reason is RejectionReason.ZONE
        assert answer.zone == "edge"


@pytest.mark.parametrize("cls", [Airspace, CompiledAirspace])
def test_a_zone_that_started_before_now_blocks_from_now_and_one_that_ended_does_not(cls):
    air = cls(GRID, now=10)
    air.add_zone(_edge_zone(0, 15), start=0, end=15)
    assert not validate_path(air, "a", Trajectory(12, [0, B0])).approved
    assert validate_path(air, "b", Trajectory(15, [0, B0])).approved
    air.remove_zone("edge")
    air.add_zone(_edge_zone(0, 10), start=0, end=10)  # over before now
    assert validate_path(air, "c", Trajectory(10, [0, B0]), allocate=True).approved


@pytest.mark.parametrize("name", ["fast", "reference", "baseline"])
def test_each_planner_waits_out_a_zone_over_its_first_edge_only(name):
    """Every way out of the departure vertex closed over [0, 6): the plan leaves it at
    6 or later (it may wait hovering above it: its hover point is open)."""
    cls = CompiledAirspace if name == "fast" else Airspace
    air = cls(GRID)
    out = GRID.out_edge[GRID.out_ptr[0] : GRID.out_ptr[1]].tolist()
    air.add_zone(_edge_zone(0, 6, out), start=0, end=6)
    request = GroupRequest(((0,), (B0,)), 0, operation_id="w", horizon=40)
    answer = plan(name, air, request)
    assert answer.approved, answer
    first_out = min(t for t, r in pairs(GRID, answer.trajectory) if r < GRID.n_edges)
    assert first_out >= 6


# -- the closed-group shortcut -----------------------------------------------------------
CENTRE = 12  # (20, 20) on the 5x5 grid


def _around_centre(**window) -> object:
    x, y = GRID.xyz[CENTRE, :2]
    return square("c", x - 2, y - 2, x + 2, y + 2, **window)


@pytest.mark.parametrize("name", ["fast", "reference", "baseline"])
def test_a_zone_over_the_goal_for_part_of_the_window_is_not_a_closed_group(name):
    """The goal is in a zone over [0, 20) only; the horizon is 60: a plan exists (it
    arrives at 20 or later), so the request must not be refused at once."""
    cls = CompiledAirspace if name == "fast" else Airspace
    air = cls(GRID)
    air.add_zone(_around_centre(start=0, end=20))
    request = GroupRequest(((0,), (CENTRE,)), 0, operation_id="g", horizon=60)
    oracle = brute_force_plan(air, request, max_steps=60)
    assert oracle.arrival is not None
    assert oracle.arrival >= 20
    answer = plan(name, air, request)
    assert answer.approved, answer
    assert answer.trajectory.t_end >= 20
    # the same goal in a zone over the whole horizon is refused at once, reason zone
    air2 = cls(GRID)
    air2.add_zone(_around_centre(start=0, end=61))
    assert brute_force_plan(air2, request, max_steps=60).arrival is None
    refused = plan(name, air2, request)
    assert not refused.approved
    assert refused.reason is RejectionReason.ZONE


@pytest.mark.parametrize("name", ["fast", "reference", "baseline"])
def test_a_zone_that_ends_at_the_deadline_closes_the_group(name):
    """Deadline 15 at the goal and a zone over it on [0, 16): closed, refused with
    reason zone, and the oracle finds no way either."""
    cls = CompiledAirspace if name == "fast" else Airspace
    air = cls(GRID)
    air.add_zone(_around_centre(start=0, end=16))
    request = GroupRequest(((0,), (CENTRE,)), 0, operation_id="d", constraints=(Deadline(1, 15),))
    assert brute_force_plan(air, request, max_steps=30).arrival is None
    answer = plan(name, air, request)
    assert not answer.approved
    assert answer.reason is RejectionReason.ZONE


def _hover_only(v: int) -> Blocked:
    """A Blocked of one hover point only, its vertex's edges left open."""
    return Blocked("h", np.array([], np.int64), np.array([v]), GRID.n_edges)


@pytest.mark.parametrize("name", ["fast", "reference", "baseline"])
def test_a_hover_point_alone_in_a_zone_does_not_close_the_group(name):
    cls = CompiledAirspace if name == "fast" else Airspace
    air = cls(GRID)
    air.add_zone(_hover_only(B0), start=None, end=None)
    request = GroupRequest(((0,), (B0,)), 0, operation_id="h", horizon=20)
    assert brute_force_plan(air, request, max_steps=20).arrival == 1
    answer = plan(name, air, request)
    assert answer.approved, answer
    assert not any(air.zones_at(r, t) for t, r in pairs(GRID, answer.trajectory))


# -- hover policies ----------------------------------------------------------------------
@pytest.mark.parametrize("name", ["fast", "reference"])
def test_hovering_at_a_zoned_vertex_reserved_versus_free(name):
    """A zone on h(0) only over [2, 30): under reserved no plan hovers at 0 during it;
    under free hover points are never checked (model section 9)."""
    cls = CompiledAirspace if name == "fast" else Airspace
    for hover in ("reserved", "free"):
        air = cls(GRID, hover=hover)
        air.add_zone(_hover_only(0), start=2, end=30)
        tr = Trajectory(0, [0, 0, 0, 0, B0])  # in the air at 0, hovering through 2..3
        answer = validate_path(air, f"v{hover}", tr)
        assert answer.approved == (hover == "free")
        request = GroupRequest(((0,), (B0,)), 0, operation_id=f"p{hover}", horizon=40)
        answer = plan(name, air, request)
        assert answer.approved
        if hover == "reserved":
            assert not any(air.zones_at(r, t) for t, r in pairs(GRID, answer.trajectory))


# -- a two-layer graph -------------------------------------------------------------------
@pytest.mark.parametrize("name", ["fast", "reference"])
def test_a_zone_over_the_lower_layer_sends_plans_up(name):
    unit = two_layers()
    cls = CompiledAirspace if name == "fast" else Airspace
    air = cls(unit)
    low = [v for v in range(unit.n_vertices) if unit.xyz[v, 2] == 0.0]
    a, b = (
        min(low, key=lambda v: unit.xyz[v, 0] + unit.xyz[v, 1]),
        max(low, key=lambda v: unit.xyz[v, 0] + unit.xyz[v, 1]),
    )
    zone = square("low", 3, -5, 17, 25, upper_m=10.0)  # the middle column, low layer only
    held = air.add_zone(zone)
    request = GroupRequest(((a,), (b,)), 0, operation_id="up", horizon=80)
    answer = plan(name, air, request)
    assert answer.approved, answer
    res = set(held.resources.tolist())
    assert not [p for p in pairs(unit, answer.trajectory) if p[1] in res]
    table = schedule_table(unit, {"up": answer.trajectory})
    assert zone_incursions(table, [zone], crs=LOCAL).zone_incursions == 0


# -- JIT against the plain Python kernels ------------------------------------------------
_SCRIPT = """
import json, sys
import numpy as np
from skylanes.airspace import CompiledAirspace
from skylanes.planners import fast_plan
from skylanes.requests import GroupRequest
from tests.zones.helpers import grid, square

unit = grid("grid:5x5:10")
rng = np.random.default_rng(int(sys.argv[1]))
air = CompiledAirspace(unit)
for k in range(3):
    x, y = rng.uniform(0, 40, 2)
    start = int(rng.integers(0, 10))
    air.add_zone(square(f"z{k}", x, y, x + 8, y + 8, start=start, end=start + 25))
out = []
for i in range(8):
    a, b = rng.choice(unit.n_vertices, 2, replace=False)
    req = GroupRequest(((int(a),), (int(b),)), int(rng.integers(0, 10)), operation_id=f"o{i}",
                       horizon=60)
    ans = fast_plan(air, req, allocate=True)
    out.append([ans.approved, ans.trajectory.t0 if ans.approved else None,
                ans.trajectory.vertices.tolist() if ans.approved else str(ans.reason)])
print(json.dumps(out))
"""


@pytest.mark.parametrize("seed", [1, 2])
def test_the_fast_planner_plans_the_same_with_and_without_the_jit(seed):
    root = Path(__file__).resolve().parents[2]
    runs = []
    for jit in ("0", "1"):
        env = {**os.environ, "NUMBA_DISABLE_JIT": jit, "PYTHONPATH": str(root)}
        done = subprocess.run(
            [sys.executable, "-c", _SCRIPT, str(seed)],
            capture_output=True,
            text=True,
            env=env,
            cwd=root,
            check=True,
            timeout=300,
        )
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    assert runs[0] == runs[1]
    assert any(ok for ok, *_ in runs[0])
