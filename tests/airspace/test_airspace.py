"""The space-time airspace and VALIDATE_PATH, and their agreement with the separation check."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.airspace import Airspace, AllocationError, UnknownOperationError
from skylanes.errors import InvalidRequestError
from skylanes.graph import build_unit_graph, load_map, spatial_graph_from_segments
from skylanes.planners import validate_path
from skylanes.plans import RejectionReason
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_separation

D = 10.0


@pytest.fixture(scope="module")
def corridor():
    # 0 --10-- 1 --10-- 2 --10-- 3, straight
    return build_unit_graph(
        spatial_graph_from_segments([(0, 0), (10, 0), (20, 0), (30, 0)], [(0, 1), (1, 2), (2, 3)]),
        D,
    )


@pytest.fixture(scope="module")
def cross():
    # a + crossing at vertex 0: arms to 1 (east), 2 (west), 3 (north), 4 (south), 10 m each
    return build_unit_graph(
        spatial_graph_from_segments(
            [(0, 0), (10, 0), (-10, 0), (0, 10), (0, -10)], [(0, 1), (0, 2), (0, 3), (0, 4)]
        ),
        D,
    )


def test_corridor_follow_at_d_and_same_edge_conflict(corridor):
    air = Airspace(corridor)
    assert validate_path(air, "a", Trajectory(0, [0, 1, 2, 3]), allocate=True).approved
    same = validate_path(air, "b", Trajectory(0, [0, 1, 2, 3]), allocate=True)
    assert not same.approved
    assert same.reason is RejectionReason.CONFLICT
    assert (same.conflict.step, same.conflict.resource, same.conflict.holder) == (
        0,
        corridor.find_edge(0, 1),
        "a",
    )
    # one step later it follows exactly d behind: allowed
    assert validate_path(air, "b", Trajectory(1, [0, 1, 2, 3]), allocate=True).approved


def test_swap_on_two_way_segment_is_allowed(corridor):
    air = Airspace(corridor)
    assert validate_path(air, "east", Trajectory(0, [0, 1, 2]), allocate=True).approved
    assert validate_path(
        air, "west", Trajectory(0, [1, 0]), allocate=True
    ).approved  # reverse lane, step 0
    # but two drones flying into the same vertex from both sides conflict
    assert not validate_path(air, "head-on", Trajectory(1, [3, 2]), allocate=True).approved


def test_crossing_waits_or_detours(cross):
    air = Airspace(cross)
    assert validate_path(air, "ew", Trajectory(0, [2, 0, 1]), allocate=True).approved
    r = validate_path(air, "ns", Trajectory(0, [4, 0, 3]), allocate=True)
    assert not r.approved and r.conflict.step == 0
    # under "reserved", hovering at 4 (10 m south of the junction) for a step is fine
    assert validate_path(air, "ns", Trajectory(0, [4, 4, 4, 0, 3]), allocate=True).approved


def test_hover_policies(cross):
    reserved, free = Airspace(cross, hover="reserved"), Airspace(cross, hover="free")
    for air in (reserved, free):
        assert validate_path(air, "hover", Trajectory(0, [0, 0, 0]), allocate=True).approved
    # an edge leaving the hover point is blocked only when hovering is reserved
    tr = Trajectory(0, [1, 0])
    assert not validate_path(reserved, "x", tr, allocate=True).approved
    assert validate_path(free, "x", tr, allocate=True).approved
    assert reserved.holdings("hover") == [
        (0, cross.hover_resource(0)),
        (1, cross.hover_resource(0)),
    ]
    assert free.holdings("hover") == []


def test_ground_stop_uses_no_resource(corridor):
    air = Airspace(corridor)
    validate_path(
        air, "a", Trajectory(0, [0, 1, 1, 2], ground=[False, True, False]), allocate=True
    )
    assert air.holdings("a") == [(0, corridor.find_edge(0, 1)), (2, corridor.find_edge(1, 2))]


def test_release_keeps_the_other_operations_blocks(cross):
    air = Airspace(cross)
    validate_path(air, "a", Trajectory(0, [2, 0]), allocate=True)
    # b is on the reverse lane of a: allowed, and it blocks much of the same
    assert validate_path(air, "b", Trajectory(0, [0, 2]), allocate=True).approved
    probe = cross.find_edge(3, 0)  # conflicts with both a and b at step 0
    assert air.block_count(probe, 0) == 2
    air.release("a")
    assert air.block_count(probe, 0) == 1
    assert not air.available(probe, 0)
    assert air.first_conflict(Trajectory(0, [3, 0])).holder == "b"
    air.release("b")
    assert air.available(probe, 0)
    assert air.in_use(0) == {}
    with pytest.raises(UnknownOperationError):
        air.release("b")


def test_allocate_is_atomic_and_ids_are_unique(corridor):
    air = Airspace(corridor)
    air.allocate("a", Trajectory(2, [1, 2]))
    with pytest.raises(AllocationError, match="held by operation 'a'"):
        air.allocate("b", Trajectory(0, [3, 2, 1, 0]))  # free at steps 0-1, blocked at 2
    assert air.operations == ["a"]
    # b's first two steps were not allocated
    assert air.available(corridor.find_edge(3, 2), 0)
    assert air.available(corridor.find_edge(2, 1), 1)
    assert air.in_use(0) == {} and air.in_use(1) == {}
    with pytest.raises(InvalidRequestError, match="already holds"):
        air.allocate("a", Trajectory(5, [0, 1]))
    # try_allocate: the same verdict, without raising, and nothing held when it fails
    assert not air.fits(Trajectory(0, [3, 2, 1, 0]))
    assert not air.try_allocate("b", Trajectory(0, [3, 2, 1, 0]))
    assert air.operations == ["a"] and air.in_use(0) == {}
    assert air.fits(Trajectory(5, [3, 2, 1, 0]))
    assert air.try_allocate("b", Trajectory(5, [3, 2, 1, 0]))
    assert air.operations == ["a", "b"] and air.in_use(5) == {corridor.find_edge(3, 2): "b"}
    with pytest.raises(InvalidRequestError, match="already holds"):
        air.try_allocate("a", Trajectory(9, [0, 1]))


def test_invalid_trajectories(corridor):
    air = Airspace(corridor, now=5)
    with pytest.raises(InvalidRequestError, match="not a unit edge"):
        validate_path(air, "x", Trajectory(5, [0, 2]), allocate=True)
    with pytest.raises(InvalidRequestError, match="unknown unit vertex"):
        validate_path(air, "x", Trajectory(5, [0, 99]), allocate=True)
    with pytest.raises(InvalidRequestError, match="in the past"):
        validate_path(air, "x", Trajectory(4, [0, 1]), allocate=True)
    with pytest.raises(InvalidRequestError, match="consecutive"):
        Trajectory.from_path([(0, 5), (1, 7)])
    with pytest.raises(InvalidRequestError, match="ground but moves"):
        Trajectory(5, [0, 1], ground=[True])
    with pytest.raises(InvalidRequestError, match="hover policy"):
        Airspace(corridor, hover="maybe")  # type: ignore[arg-type]


def test_rolling_horizon_drops_the_past(corridor):
    air = Airspace(corridor)
    validate_path(air, "a", Trajectory(0, [0, 1, 2, 3]), allocate=True)
    validate_path(air, "b", Trajectory(10, [3, 2]), allocate=True)
    air.advance(2)
    assert air.now == 2
    assert air.holdings("a") == [(2, corridor.find_edge(2, 3))]
    assert air.in_use(0) == {} and air.in_use(1) == {}
    air.advance(3)
    assert air.operations == ["b"]  # a has landed and is forgotten
    assert not air.available(corridor.find_edge(3, 2), 2)  # the past is never available
    with pytest.raises(InvalidRequestError, match="back in time"):
        air.advance(1)
    air.release("b")
    assert air.in_use(10) == {}


# -- the airspace and the independent separation check agree ------------------------------
def random_walk(unit, rng: np.random.Generator, t0: int, steps: int) -> Trajectory:
    v = int(rng.integers(unit.n_vertices))
    verts = [v]
    for _ in range(steps):
        out = unit.neighbors(v)
        if rng.random() < 0.2 or out.size == 0:
            verts.append(v)  # hover
        else:
            v = int(out[rng.integers(out.size)])
            verts.append(v)
    return Trajectory(t0, verts)


GRID = build_unit_graph(load_map("grid:3x3:20"), D)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["reserved", "free"]))
def test_random_traffic_passes_the_separation_check(seed, hover):
    rng = np.random.default_rng(seed)
    air = Airspace(GRID, hover=hover)
    approved = {}
    for k in range(60):
        tr = random_walk(GRID, rng, int(rng.integers(0, 8)), int(rng.integers(1, 8)))
        if validate_path(air, f"op{k}", tr, allocate=True).approved:
            approved[f"op{k}"] = tr
    assert approved
    report = check_separation(schedule_table(GRID, approved), d=D)
    if hover == "reserved":
        assert report.violations == 0, report.examples
    else:
        assert report.violations == report.violations_with_hover, report.examples
