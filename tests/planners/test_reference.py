"""UTM_COMPUTE_PATH on canonical instances, and against the brute-force oracle."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace
from skylanes.errors import InvalidRequestError
from skylanes.graph import build_unit_graph, load_map, spatial_graph_from_segments
from skylanes.planners import utm_compute_path, validate_path
from skylanes.planners.bruteforce import brute_force_plan
from skylanes.plans import Plan, RejectionReason
from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.trajectory import Trajectory
from skylanes.verify import check_plan
from tests.airspace.test_airspace import random_walk

D = 10.0


def corridor():
    pts = [(0, 0), (10, 0), (20, 0), (30, 0)]
    return build_unit_graph(spatial_graph_from_segments(pts, [(0, 1), (1, 2), (2, 3)]), D)


def req(groups, t_s=0, *constraints, op="b", horizon=None):
    return GroupRequest(tuple(tuple(g) for g in groups), t_s, constraints, op, horizon)


# -- canonical instances -------------------------------------------------------------------
def test_corridor_second_drone_waits_for_the_first():
    air = Airspace(corridor(), hover="free")
    air.allocate("a", Trajectory(0, [0, 1, 2, 3]))
    plan = utm_compute_path(air, req([[0], [3]]), allocate=True)
    assert plan.approved
    assert plan.trajectory.path() == [(0, 0), (0, 1), (1, 2), (2, 3), (3, 4)]
    assert air.holdings("b")  # PRUNE_GRAPH: allocated on success


def test_corridor_under_reserved_hover_cannot_wait_in_the_air_at_the_start():
    # paper semantics: take-off at t_s; hovering at 0 next to a's first edge is a conflict
    air = Airspace(corridor(), hover="reserved")
    air.allocate("a", Trajectory(0, [0, 1, 2, 3]))
    r = utm_compute_path(air, req([[0], [3]]), allocate=True)
    assert not r.approved
    assert r.reason is RejectionReason.NO_PATH
    # one step later it simply follows, d behind
    assert utm_compute_path(air, req([[0], [3]], 1), allocate=True).trajectory.path()[0] == (0, 1)


def test_crossing_waits():
    unit = build_unit_graph(
        spatial_graph_from_segments(
            [(0, 0), (10, 0), (-10, 0), (0, 10), (0, -10)], [(0, 1), (0, 2), (0, 3), (0, 4)]
        ),
        D,
    )
    air = Airspace(unit, hover="free")
    air.allocate("a", Trajectory(0, [2, 0, 1]))
    plan = utm_compute_path(air, req([[4], [3]]), allocate=True)
    assert plan.trajectory.vertices.tolist() == [4, 4, 4, 0, 3]


def test_crossing_detours_around_a_long_hover():
    #   3 -- 6 -- 4        s = 0, J = 1, g = 2; cut points 5, 6, 7 on the 20 m streets
    #   5         7
    #   0 -- 1 -- 2
    unit = build_unit_graph(
        spatial_graph_from_segments(
            [(0, 0), (10, 0), (20, 0), (0, 20), (20, 20)], [(0, 1), (1, 2), (0, 3), (3, 4), (4, 2)]
        ),
        D,
    )
    air = Airspace(unit, hover="reserved")
    air.allocate("a", Trajectory(0, [1] * 11))  # hovers at J for 10 steps
    plan = utm_compute_path(air, req([[0], [2]]), allocate=True)
    assert plan.trajectory.vertices.tolist() == [0, 5, 3, 6, 4, 7, 2]


def test_swap_on_a_two_way_segment():
    air = Airspace(corridor(), hover="reserved")
    air.allocate("a", Trajectory(0, [0, 1]))
    assert utm_compute_path(air, req([[1], [0]]), allocate=True).trajectory.path() == [
        (1, 0),
        (0, 1),
    ]


def test_blocked_nearest_group_vertex_makes_it_choose_another():
    unit = build_unit_graph(load_map("grid:3x3:10"), D)  # vertex r * 3 + c at (10c, 10r)
    air = Airspace(unit, hover="reserved")
    air.allocate("a", Trajectory(0, [1] * 21))  # hovering at vertex 1 blocks its edges
    plan = utm_compute_path(air, req([[0], [1, 6], [8]]), allocate=True)
    assert plan.trajectory.vertices.tolist() == [0, 3, 6, 7, 8]
    assert [v.vertex for v in plan.visits] == [0, 6, 8]


def test_max_flight_makes_a_request_infeasible():
    air = Airspace(corridor())
    r = utm_compute_path(air, req([[0], [3]], 0, MaxFlight(0, 1, 2)), allocate=True)
    assert not r.approved
    assert r.reason is RejectionReason.CONSTRAINT
    assert utm_compute_path(air, req([[0], [3]], 0, MaxFlight(0, 1, 3)), allocate=True).approved


def test_deadline_and_horizon():
    air = Airspace(corridor())
    assert utm_compute_path(air, req([[0], [3]], 0, Deadline(1, 2)), allocate=True).reason is (
        RejectionReason.CONSTRAINT
    )
    assert (
        utm_compute_path(air, req([[0], [3]], 0, horizon=2), allocate=True).reason
        is RejectionReason.HORIZON
    )


def test_dwell_on_the_ground_between_groups():
    air = Airspace(corridor())
    plan = utm_compute_path(air, req([[0], [1], [3]], 0, Dwell(1, 3, ground=True)), allocate=True)
    assert plan.trajectory.vertices.tolist() == [0, 1, 1, 1, 1, 2, 3]
    assert plan.trajectory.ground_flags.tolist() == [False, True, True, True, False, False]
    assert [(v.arrival, v.departure) for v in plan.visits] == [(0, 0), (1, 4), (6, 6)]
    assert check_plan(req([[0], [1], [3]], 0, Dwell(1, 3)), plan) == []


def test_bad_requests():
    air = Airspace(corridor(), now=3)
    with pytest.raises(InvalidRequestError, match="unknown unit vertex"):
        utm_compute_path(air, req([[0], [42]], 3), allocate=True)
    with pytest.raises(InvalidRequestError, match="in the past"):
        utm_compute_path(air, req([[0], [3]], 1), allocate=True)
    with pytest.raises(InvalidRequestError, match="empty"):
        req([[0], []])
    with pytest.raises(InvalidRequestError, match="at least two groups"):
        req([[0]])
    with pytest.raises(InvalidRequestError, match="start < end"):
        req([[0], [3]], 0, MaxFlight(1, 1, 5))
    with pytest.raises(InvalidRequestError, match="before the earliest departure"):
        req([[0], [3]], 5, Deadline(1, 2))


def test_deterministic():
    unit = build_unit_graph(load_map("grid:3x3:20"), D)
    plans = []
    for _ in range(2):
        air = Airspace(unit, hover="reserved")
        rng = np.random.default_rng(3)
        out = []
        for k in range(30):
            groups = [rng.choice(unit.n_vertices, 2, replace=False).tolist() for _ in range(3)]
            r = utm_compute_path(
                air, req(groups, int(rng.integers(0, 5)), op=f"o{k}"), allocate=True
            )
            out.append(r.trajectory.path() if r.approved else r.reason)
        plans.append(out)
    assert plans[0] == plans[1]


# -- against the brute force ---------------------------------------------------------------
@st.composite
def instances(draw):
    rows, cols = draw(st.integers(2, 3)), draw(st.integers(2, 3))
    spacing = draw(st.sampled_from([10, 15, 20]))
    unit = build_unit_graph(load_map(f"grid:{rows}x{cols}:{spacing}"), D)
    hover = draw(st.sampled_from(["free", "reserved"]))
    seed = draw(st.integers(0, 2**32 - 1))
    n = unit.n_vertices
    k = draw(st.integers(2, 3))
    groups, prev = [], set()
    for _ in range(k):
        pool = [v for v in range(n) if v not in prev]
        g = draw(st.lists(st.sampled_from(pool), min_size=1, max_size=3, unique=True))
        groups.append(g)
        prev = set(g)
    constraints = []
    if draw(st.booleans()):
        a = draw(st.integers(0, k - 2))
        constraints.append(MaxFlight(a, draw(st.integers(a + 1, k - 1)), draw(st.integers(1, 12))))
    t_s = draw(st.integers(0, 4))
    if draw(st.booleans()):
        constraints.append(Deadline(draw(st.integers(1, k - 1)), t_s + draw(st.integers(2, 14))))
    if k == 3 and draw(st.booleans()):
        constraints.append(Dwell(1, draw(st.integers(1, 3)), ground=draw(st.booleans())))
    return (
        unit,
        hover,
        seed,
        GroupRequest(tuple(map(tuple, groups)), t_s, tuple(constraints), "x", 24),
    )


def background(unit, hover, seed):
    air = Airspace(unit, hover=hover)
    rng = np.random.default_rng(seed)
    for i in range(int(rng.integers(0, 12))):
        validate_path(
            air, f"bg{i}", random_walk(unit, rng, int(rng.integers(0, 8)), 6), allocate=True
        )
    return air


@settings(max_examples=120, deadline=None)
@given(instances())
def test_reference_against_brute_force(case):
    unit, hover, seed, request = case
    air = background(unit, hover, seed)
    before = air.copy()
    answer = utm_compute_path(air, request, allocate=True)
    brute = brute_force_plan(before, request, semantics="paper", max_steps=24)
    if answer.approved:
        assert before.first_conflict(answer.trajectory) is None  # VALIDATE_PATH before
        assert check_plan(request, answer) == []
        assert air.trajectories()["x"] is answer.trajectory
        assert brute.arrival is not None
        assert brute.arrival <= answer.arrival
    dwells = any(isinstance(c, Dwell) for c in request.constraints)
    if hover == "free" and not request.max_flights() and not dwells:
        # exact in the paper's own setting; a dwell makes a source vertex depart late and,
        # coloured gray from the start (lines 14, 22), opaque to earlier paths (reading 11)
        assert brute.arrival == (answer.arrival if answer.approved else None)
    if brute.trajectory is not None:
        assert before.first_conflict(brute.trajectory) is None
        assert check_plan(request, Plan("x", brute.trajectory, brute.visits)) == []


def test_path_request_through_validate_path():
    from skylanes.requests import PathRequest

    air = Airspace(corridor())
    assert validate_path(air, PathRequest("p", Trajectory(0, [0, 1])), allocate=True).approved
    assert air.operations == ["p"]
    with pytest.raises(InvalidRequestError, match="not both"):
        validate_path(
            air, PathRequest("q", Trajectory(0, [0, 1])), Trajectory(0, [0, 1]), allocate=True
        )


@pytest.mark.parametrize("hover", ["reserved", "free"])
def test_planned_traffic_and_the_separation_check(hover):
    from skylanes.schedule import schedule_table
    from skylanes.verify import check_separation

    unit = build_unit_graph(load_map("grid:4x4:15"), D)
    air = Airspace(unit, hover=hover)
    rng = np.random.default_rng(11)
    admitted = 0
    for k in range(150):
        groups = [rng.choice(unit.n_vertices, 2, replace=False).tolist() for _ in range(3)]
        r = utm_compute_path(air, req(groups, int(rng.integers(0, 30)), op=f"o{k}"), allocate=True)
        admitted += r.approved
    assert admitted > 20
    report = check_separation(schedule_table(unit, air.trajectories()), d=D)
    if hover == "reserved":
        assert report.violations == 0, report.examples
    else:  # the paper's model: only hovering drones can come too close
        assert report.violations == report.violations_with_hover
