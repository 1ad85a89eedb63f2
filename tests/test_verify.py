"""The independent separation and kinematics checks, and the schedule table files."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes import verify as verify_module
from skylanes.errors import ScheduleError
from skylanes.graph import build_unit_graph, load_map
from skylanes.schedule import read_schedule, schedule_table, write_schedule
from skylanes.trajectory import Trajectory
from skylanes.verify import check_kinematics, check_separation

D = 10.0


def table(*ops: tuple[str, int, list[tuple[float, float]], list[bool] | None]) -> pd.DataFrame:
    """Rows from (op, t0, positions, airborne flags or None = airborne until landing)."""
    rows = []
    for op, t0, pos, air in ops:
        flags = air if air is not None else [True] * (len(pos) - 1) + [False]
        for i, (x, y) in enumerate(pos):
            rows.append((op, t0 + i, i, float(x), float(y), 0.0, flags[i]))
    return pd.DataFrame(rows, columns=["operation_id", "t", "vertex", "x", "y", "z", "airborne"])


def test_follow_at_exactly_d_is_separated():
    df = table(
        ("a", 0, [(10, 0), (20, 0), (30, 0)], None), ("b", 0, [(0, 0), (10, 0), (20, 0)], None)
    )
    r = check_separation(df, d=D)
    assert r.violations == 0
    assert r.min_separation_m == pytest.approx(10.0)


@pytest.mark.parametrize("offset", [0, 5_000_000_000])
def test_row_order_and_step_range_do_not_change_the_report(offset):
    ops = [
        ("b", 3, [(0, -5), (0, 5), (0, 15)], None),  # crosses a at step 3
        ("a", 2, [(-15, 0), (-5, 0), (5, 0)], None),
        ("c", 0, [(50, 0), (50, 10), (60, 10), (60, 20)], None),
    ]
    df = table(*ops)
    base = check_separation(df, d=D)
    assert base.violations == 1
    # c flies `offset` steps later (the steps then span more than 2**31), rows shuffled
    moved = df.assign(t=df["t"] + offset * (df["operation_id"] == "c"))
    moved = moved.sample(frac=1.0, random_state=1)
    r = check_separation(moved, d=D)
    assert (r.violations, r.min_separation_m, r.airborne_steps) == (
        base.violations,
        base.min_separation_m,
        base.airborne_steps,
    )
    assert r.examples == base.examples
    assert {r.examples[0]["operation_a"], r.examples[0]["operation_b"]} == {"a", "b"}


def test_crossing_is_a_violation_and_reported():
    df = table(("a", 0, [(-5, 0), (5, 0)], None), ("b", 0, [(0, -5), (0, 5)], None))
    r = check_separation(df, d=D)
    assert r.violations == 1
    assert r.violations_with_hover == 0
    assert r.min_separation_m == pytest.approx(0.0)
    assert r.examples[0]["t"] == 0
    assert {r.examples[0]["operation_a"], r.examples[0]["operation_b"]} == {"a", "b"}


def test_swap_on_one_segment_is_exempt_but_not_a_near_parallel_pass():
    swap = table(("a", 0, [(0, 0), (10, 0)], None), ("b", 0, [(10, 0), (0, 0)], None))
    assert check_separation(swap, d=D).violations == 0
    near = table(("a", 0, [(0, 0), (10, 0)], None), ("b", 0, [(10, 3), (0, 3)], None))
    assert check_separation(near, d=D).violations == 1


def test_hovering_drone_counts_as_hover_violation():
    df = table(("a", 0, [(0, 0), (10, 0)], None), ("h", 0, [(5, 4), (5, 4)], None))
    r = check_separation(df, d=D)
    assert (r.violations, r.violations_with_hover) == (1, 1)


def test_ground_and_other_steps_are_not_checked():
    # b stands on the ground at (5, 1) during step 0: not airborne, no violation
    df = table(
        ("a", 0, [(0, 0), (10, 0)], None),
        ("b", 0, [(5, 1), (5, 1), (5, 11)], [False, True, False]),
    )
    assert check_separation(df, d=D).violations == 0
    # different steps never interact
    df = table(("a", 0, [(0, 0), (10, 0)], None), ("b", 1, [(0, 0), (10, 0)], None))
    assert check_separation(df, d=D).violations == 0


def test_malformed_schedules():
    gap = table(("a", 0, [(0, 0), (10, 0)], None))
    gap.loc[1, "t"] = 3
    with pytest.raises(ScheduleError, match="jumps"):
        check_separation(gap)
    dup = pd.concat([table(("a", 0, [(0, 0), (10, 0)], None))] * 2)
    with pytest.raises(ScheduleError, match="two rows"):
        check_separation(dup)
    no_landing = table(("a", 0, [(0, 0), (10, 0)], [True, True]))
    with pytest.raises(ScheduleError, match="last row"):
        check_separation(no_landing)
    with pytest.raises(ScheduleError, match="lacks columns"):
        check_separation(pd.DataFrame({"t": [0]}))


def test_kinematics_with_and_without_map():
    unit = build_unit_graph(load_map("grid:1x3:20"), D)
    good = schedule_table(unit, {"a": Trajectory(0, [0, 3, 1, 1, 4])})
    k = check_kinematics(good, d=D, unit=unit)
    assert k.ok
    assert k.max_step_m == pytest.approx(10.0)
    jump = schedule_table(unit, {"a": Trajectory(0, [0, 1])})  # 20 m: not a unit edge
    k = check_kinematics(jump, d=D, unit=unit)
    assert k.too_long == 1
    assert k.off_graph == 1
    assert not k.ok
    moved = good.copy()
    moved.loc[1, "x"] += 3.0
    assert check_kinematics(moved, d=D, unit=unit).wrong_position == 1


@pytest.mark.parametrize("suffix", [".parquet", ".csv"])
def test_schedule_files_roundtrip(tmp_path, suffix):
    unit = build_unit_graph(load_map("grid:2x2:20"), D)
    df = schedule_table(
        unit,
        {
            "op-1": Trajectory(5, [0, 4, 1, 1, 1], ground=[False, False, True, False]),
            "op-2": Trajectory(7, [2, 2]),
        },
    )
    path = write_schedule(df, tmp_path / f"schedule{suffix}", crs="EPSG:32617", d=D)
    back, meta = read_schedule(path)
    assert meta["crs"] == "EPSG:32617"
    assert list(back.columns) == list(df.columns)
    assert back["airborne"].tolist() == df["airborne"].tolist()
    assert np.allclose(back[["x", "y", "z"]].to_numpy(), df[["x", "y", "z"]].to_numpy())
    assert df["airborne"].tolist()[:5] == [True, True, False, True, False]


def test_schedule_file_errors(tmp_path):
    with pytest.raises(ScheduleError, match="not found"):
        read_schedule(tmp_path / "none.parquet")
    bad = tmp_path / "bad.parquet"
    bad.write_bytes(b"nope")
    with pytest.raises(ScheduleError, match="cannot read"):
        read_schedule(bad)
    wrong = tmp_path / "s.txt"
    wrong.write_text("x")
    with pytest.raises(ScheduleError, match=r"\.parquet or \.csv"):
        read_schedule(wrong)
    cols = tmp_path / "c.csv"
    cols.write_text("a,b\n1,2\n")
    with pytest.raises(ScheduleError, match="lacks columns"):
        read_schedule(cols)


def _brute_min_distance(p0a, p1a, p0b, p1b, samples=20001) -> float:
    tau = np.linspace(0, 1, samples)[:, None]
    return float(
        np.linalg.norm((p0a + tau * (p1a - p0a)) - (p0b + tau * (p1b - p0b)), axis=1).min()
    )


coord = st.floats(min_value=-15, max_value=15, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(coord, coord),
    st.tuples(coord, coord),
    st.tuples(coord, coord),
    st.tuples(coord, coord),
)
def test_min_separation_matches_sampling(a0, a1, b0, b1):
    df = table(("a", 0, [a0, a1], None), ("b", 0, [b0, b1], None))
    r = check_separation(df, d=D)
    brute = _brute_min_distance(*(np.array([*p, 0.0]) for p in (a0, a1, b0, b1)))
    moving = float(np.hypot(a1[0] - a0[0], a1[1] - a0[1])) > 1e-6
    swapped = math.dist(a0, b1) <= 1e-6 and math.dist(a1, b0) <= 1e-6
    if swapped and moving:  # a swap on one segment (within eps): exempt (exception 3)
        assert r.violations == 0
        return
    assert r.violations == int(brute < D - 1e-6) or abs(brute - D) < 1e-3
    if r.min_separation_m is None:
        assert brute >= 2 * D - 1e-9
    else:
        assert r.min_separation_m <= brute + 1e-9
        rel_speed = float(np.linalg.norm(np.subtract(a1, a0) - np.subtract(b1, b0)))
        assert r.min_separation_m >= brute - rel_speed / 20000 - 1e-9  # sampling resolution


def test_export_airspace_then_verify_cli(tmp_path):
    from skylanes.airspace import Airspace
    from skylanes.cli import main
    from skylanes.planners import utm_compute_path
    from skylanes.requests import GroupRequest
    from skylanes.schedule import export_airspace

    unit = build_unit_graph(load_map("grid:3x3:20"), D)
    air = Airspace(unit, hover="reserved")
    rng = np.random.default_rng(0)
    for k in range(40):
        groups = tuple(
            tuple(rng.choice(unit.n_vertices, 2, replace=False).tolist()) for _ in range(2)
        )
        utm_compute_path(
            air,
            GroupRequest(groups, int(rng.integers(0, 10)), operation_id=f"o{k}"),
            allocate=True,
        )
    assert len(air.operations) > 5
    for suffix in (".parquet", ".csv"):
        path = export_airspace(air, tmp_path / f"s{suffix}")
        back, meta = read_schedule(path)
        assert meta["d"] == D
        assert set(back["operation_id"]) == set(air.operations)
        assert check_separation(back, d=D).violations == 0
        assert main(["verify", str(path), "--map", "grid:3x3:20"]) == 0


def _exact_min_distance(p0a, p1a, p0b, p1b) -> float:
    """Closest approach of two linear motions over one step, by calculus."""
    w0 = np.subtract(p0a, p0b)
    dv = np.subtract(p1a, p0a) - np.subtract(p1b, p0b)
    vv = float(dv @ dv)
    tau = 0.0 if vv == 0 else min(1.0, max(0.0, -float(w0 @ dv) / vv))
    return float(np.linalg.norm(w0 + tau * dv))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 7))
def test_many_drones_match_all_pairs_at_every_step(seed, drones):
    """Violations counted over every pair of airborne drones at every step, by hand."""
    rng = np.random.default_rng(seed)
    ops = []
    for k in range(drones):
        t0, n = int(rng.integers(0, 4)), int(rng.integers(2, 7))
        steps = rng.uniform(-7, 7, (n - 1, 2))  # at most ~9.9 m per step
        pos = np.vstack([rng.uniform(0, 40, (1, 2)), steps]).cumsum(axis=0)
        ops.append((f"o{k}", t0, [tuple(p) for p in pos.tolist()], None))
    df = table(*ops)
    expected, near, closest = 0, False, math.inf
    for (_, ta, pa, _), (_, tb, pb, _) in itertools.combinations(ops, 2):
        for t in range(max(ta, tb), min(ta + len(pa), tb + len(pb)) - 1):
            a0, a1 = (np.array(pa[t - ta + i]) for i in (0, 1))
            b0, b1 = (np.array(pb[t - tb + i]) for i in (0, 1))
            dist = _exact_min_distance(a0, a1, b0, b1)
            near |= abs(dist - D) < 1e-4 or abs(dist - 2 * D) < 1e-4
            swap = np.linalg.norm(a0 - b1) <= 1e-6 and np.linalg.norm(a1 - b0) <= 1e-6
            expected += int(dist < D and not swap)
            if not swap and dist < 2 * D:
                closest = min(closest, dist)
    report = check_separation(df, d=D)
    # the steps' k-d trees shared among two threads: the very same report
    threshold = verify_module._THREADED_STEPS
    verify_module._THREADED_STEPS = 1
    try:
        assert check_separation(df, d=D) == report
    finally:
        verify_module._THREADED_STEPS = threshold
    if near:
        return  # too close to d (or 2d) to call either way
    assert report.violations == expected
    if closest == math.inf:  # the closest approach among the pairs that come within 2d
        assert report.min_separation_m is None
    else:
        assert report.min_separation_m == pytest.approx(closest, abs=1e-6)
