"""The independent zone check of skylanes.verify, on hand-made schedules."""

from __future__ import annotations

import pandas as pd
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import zone_incursions
from skylanes.zones import blocked_resources
from tests.nojit import examples
from tests.zones.helpers import LOCAL, disc, grid, square


def table(rows):
    """A schedule from ``(operation, t, x, y, z, airborne)`` rows."""
    df = pd.DataFrame(rows, columns=["operation_id", "t", "x", "y", "z", "airborne"])
    df["vertex"] = -1
    return df


def fly(op, t0, points, z=0.0):
    """Airborne along ``points`` from step ``t0``, landing at the last one."""
    return [
        (op, t0 + k, float(x), float(y), float(z), k < len(points) - 1)
        for k, (x, y) in enumerate(points)
    ]


ROW = [(0, 20), (10, 20), (20, 20), (30, 20), (40, 20)]  # along y = 20, through the middle
MID = square("mid", 15, 15, 25, 25, start=0, end=100)


def test_a_drone_crossing_a_zone():
    report = zone_incursions(table(fly("a", 0, ROW)), [MID], crs=LOCAL)
    # step 1 (10 -> 20) enters at x = 15, step 2 (20 -> 30) leaves at x = 25
    assert report.zone_incursions == 2
    assert report.examples == [
        {"operation": "a", "t": 1, "zone": "mid"},
        {"operation": "a", "t": 2, "zone": "mid"},
    ]


def test_a_drone_passing_by_outside_the_margin():
    by = [(0, 0), (10, 0), (20, 0), (30, 0), (40, 0)]  # 15 m south of the square
    report = zone_incursions(
        table(fly("b", 0, by)), [square("m", 15, 15, 25, 25, margin_m=14.9)], crs=LOCAL
    )
    assert report.zone_incursions == 0
    report = zone_incursions(
        table(fly("b", 0, by)), [square("m", 15, 15, 25, 25, margin_m=15.1)], crs=LOCAL
    )
    assert [e["t"] for e in report.examples] == [1, 2]


def test_a_drone_inside_before_the_window():
    later = square("later", 15, 15, 25, 25, start=10, end=20)
    assert zone_incursions(table(fly("c", 0, ROW)), [later], crs=LOCAL).zone_incursions == 0
    # the same flight during the window: inside; the window is half-open
    assert zone_incursions(table(fly("c", 9, ROW)), [later], crs=LOCAL).zone_incursions == 2
    assert zone_incursions(table(fly("c", 18, ROW)), [later], crs=LOCAL).zone_incursions == 1
    assert zone_incursions(table(fly("c", 19, ROW)), [later], crs=LOCAL).zone_incursions == 0


def test_inside_between_two_positions():
    # a 2 m circle in the middle of the step from x = 10 to x = 20: both ends 5 m away
    report = zone_incursions(table(fly("d", 0, ROW)), [disc("small", 15, 20, 2.0)], crs=LOCAL)
    assert report.examples == [{"operation": "d", "t": 1, "zone": "small"}]
    assert (
        zone_incursions(
            table(fly("d", 0, ROW)), [disc("s", 15, 23, 2.0)], crs=LOCAL
        ).zone_incursions
        == 0
    )


def test_hovering_inside_and_on_the_ground():
    hover = fly("h", 0, [(20, 20), (20, 20), (20, 20)])
    landed = [("g", 0, 20.0, 20.0, 0.0, False), ("g", 1, 20.0, 20.0, 0.0, False)]
    report = zone_incursions(table(hover + landed), [MID], crs=LOCAL)
    assert report.examples == [
        {"operation": "h", "t": 0, "zone": "mid"},
        {"operation": "h", "t": 1, "zone": "mid"},
    ]


def test_the_band_is_met_within_the_step():
    climb = [("e", 0, 10.0, 20.0, 0.0, True), ("e", 1, 30.0, 20.0, 100.0, False)]
    # z is in [80, 100] for the last fifth of the step, at x >= 26: outside the square
    high = square("high", 15, 15, 25, 25, lower_m=80, upper_m=100)
    assert zone_incursions(table(climb), [high], crs=LOCAL).zone_incursions == 0
    # z is in [40, 60] for x in [18, 22]: inside
    mid = square("mid", 15, 15, 25, 25, lower_m=40, upper_m=60)
    assert zone_incursions(table(climb), [mid], crs=LOCAL).zone_incursions == 1
    level = fly("f", 0, ROW, z=70.0)
    assert zone_incursions(table(level), [mid], crs=LOCAL).zone_incursions == 0


def test_one_count_per_operation_and_step_with_overlapping_zones():
    both = [MID, disc("c", 20, 20, 3.0)]
    report = zone_incursions(table(fly("a", 0, ROW)), both, crs=LOCAL)
    assert report.zones == 2
    assert report.zone_incursions == 2


def test_a_hole_is_outside():
    from skylanes.zones import Zone
    from tests.zones.helpers import lonlat

    outer = lonlat([0, 40, 40, 0, 0], [0, 0, 40, 40, 0]).tolist()
    hole = lonlat([12, 28, 28, 12, 12], [12, 12, 28, 28, 12]).tolist()
    ring = Zone.from_polygon("ring", [outer, hole])
    hover = fly("h", 0, [(20, 20), (20, 20)]) + fly("k", 0, [(5, 5), (5, 5)])
    report = zone_incursions(table(hover), [ring], crs=LOCAL)
    assert [e["operation"] for e in report.examples] == ["k"]


# -- what verify counts is blocked -----------------------------------------------------
@st.composite
def walks(draw):
    unit = grid()
    trajectories = {}
    for k in range(draw(st.integers(1, 4))):
        v = draw(st.integers(0, unit.n_vertices - 1))
        path = [v]
        for _ in range(draw(st.integers(1, 10))):
            if draw(st.booleans()):
                path.append(path[-1])  # hover
            else:
                out = unit.neighbors(path[-1])
                path.append(int(out[draw(st.integers(0, len(out) - 1))]))
        trajectories[f"op{k}"] = Trajectory(draw(st.integers(0, 5)), path)
    x0, y0 = draw(st.floats(-5, 40)), draw(st.floats(-5, 40))
    if draw(st.booleans()):
        zone = square(
            "z",
            x0,
            y0,
            x0 + draw(st.floats(1, 25)),
            y0 + draw(st.floats(1, 25)),
            margin_m=draw(st.sampled_from([0.0, 2.5, 7.0])),
            start=draw(st.integers(0, 8)),
        )
    else:
        zone = disc(
            "z", x0, y0, draw(st.floats(0.5, 15)), margin_m=draw(st.sampled_from([0.0, 4.0]))
        )
    return unit, trajectories, zone


@settings(max_examples=examples(100, 20), deadline=None)
@given(walks())
def test_every_incursion_uses_a_blocked_resource(case):
    unit, trajectories, zone = case
    df = schedule_table(unit, trajectories)
    report = zone_incursions(df, [zone], crs=LOCAL, max_examples=10**6)
    blocked = set(blocked_resources(unit, zone).resources.tolist())
    for ex in report.examples:
        tr = trajectories[ex["operation"]]
        i = ex["t"] - tr.t0
        u, v = int(tr.vertices[i]), int(tr.vertices[i + 1])
        resource = unit.n_edges + u if u == v else unit.find_edge(u, v)
        assert zone.active(ex["t"])
        assert resource in blocked, (ex, resource)
