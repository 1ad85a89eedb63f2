"""Hand-built cases for each rule and non-rule of PRUNE-RULE (docs/model.md section 3), d = 10."""

from __future__ import annotations

import numpy as np
import pytest

from skylanes.graph import UnitGraph, build_unit_graph, spatial_graph_from_segments

D = 10.0


def unit_of(vertices, edges, geometries=None) -> UnitGraph:
    return build_unit_graph(spatial_graph_from_segments(vertices, edges, geometries=geometries), D)


def edge(unit: UnitGraph, u: int, v: int) -> int:
    e = unit.find_edge(u, v)
    assert e >= 0, f"no unit edge {u}->{v}"
    return e


def conflict(unit: UnitGraph, r: int, s: int) -> bool:
    hit = bool(np.isin(s, unit.conflicts(r)))
    assert hit == bool(np.isin(r, unit.conflicts(s))), "conflict relation not symmetric"
    return hit


def test_every_resource_conflicts_with_itself():
    unit = unit_of([(0, 0), (10, 0)], [(0, 1)])
    for r in range(unit.n_resources):
        assert conflict(unit, r, r)


def test_perpendicular_crossing_without_shared_vertex_conflicts():
    unit = unit_of([(-5, 0), (5, 0), (0, -5), (0, 5)], [(0, 1), (2, 3)])
    for a, b in [(0, 1), (1, 0)]:
        for c, d in [(2, 3), (3, 2)]:
            assert conflict(unit, edge(unit, a, b), edge(unit, c, d))


def test_perpendicular_turn_at_shared_vertex_conflicts():
    # drones on (-10,0)->(0,0) and (0,0)->(0,10) during one step are 7.07 m apart mid-step
    unit = unit_of([(-10, 0), (0, 0), (0, 10)], [(0, 1), (1, 2)])
    assert conflict(unit, edge(unit, 0, 1), edge(unit, 1, 2))
    assert conflict(unit, edge(unit, 2, 1), edge(unit, 1, 0))


@pytest.mark.parametrize(("gap", "expected"), [(5.0, True), (15.0, False), (9.0, True)])
def test_parallel_lanes(gap, expected):
    unit = unit_of([(0, 0), (10, 0), (0, gap), (10, gap)], [(0, 1), (2, 3)])
    assert conflict(unit, edge(unit, 0, 1), edge(unit, 2, 3)) is expected
    assert conflict(unit, edge(unit, 0, 1), edge(unit, 3, 2)) is expected


def test_parallel_lanes_exactly_d_apart_do_not_conflict():
    unit = unit_of([(0, 0), (10, 0), (0, 10), (10, 10)], [(0, 1), (2, 3)])
    assert not conflict(unit, edge(unit, 0, 1), edge(unit, 2, 3))


def test_straight_continuation_with_both_pieces_of_length_d_does_not_conflict():
    unit = unit_of([(0, 0), (20, 0)], [(0, 1)])  # cut into 0 -(10 m)- 2 -(10 m)- 1
    assert unit.n_vertices == 3
    first, second = edge(unit, 0, 2), edge(unit, 2, 1)
    assert not conflict(unit, first, second)  # exception 1/2: same direction
    assert not conflict(unit, edge(unit, 1, 2), edge(unit, 2, 0))  # the other direction
    assert conflict(unit, first, edge(unit, 1, 2))  # head-on into the shared vertex
    assert conflict(unit, edge(unit, 2, 0), second)  # both leave the shared vertex


def test_straight_continuation_across_spatial_edges_does_not_conflict():
    unit = unit_of([(0, 0), (10, 0), (20, 0)], [(0, 1), (1, 2)])
    assert not conflict(unit, edge(unit, 0, 1), edge(unit, 1, 2))


def test_straight_continuation_with_short_remainder_conflicts():
    unit = unit_of([(0, 0), (15, 0)], [(0, 1)])  # pieces of 10 m and 5 m
    cut = 2
    assert np.allclose(unit.xyz[cut], (10, 0, 0))
    assert conflict(unit, edge(unit, 0, cut), edge(unit, cut, 1))
    assert conflict(unit, edge(unit, 1, cut), edge(unit, cut, 0))


def test_slightly_bent_continuation_conflicts():
    # pieces of length d meeting at 5 degrees: drones come 0.1 m closer than d at mid-step
    ang = np.deg2rad(5.0)
    unit = unit_of([(0, 0), (10, 0), (10 + 10 * np.cos(ang), 10 * np.sin(ang))], [(0, 1), (1, 2)])
    assert conflict(unit, edge(unit, 0, 1), edge(unit, 1, 2))


def test_reverse_edge_does_not_conflict():
    unit = unit_of([(0, 0), (10, 0)], [(0, 1)])
    assert not conflict(unit, edge(unit, 0, 1), edge(unit, 1, 0))
    assert edge(unit, 0, 1) ^ 1 == edge(unit, 1, 0)


def test_two_pieces_between_the_same_vertices_follow_the_reverse_rule():
    # two distinct (duplicated) street segments between the same vertices
    unit = unit_of([(0, 0), (10, 0)], [(0, 1), (0, 1)])
    e_fwd = list(unit.out_edges(0))
    assert len(e_fwd) == 2
    assert conflict(unit, int(e_fwd[0]), int(e_fwd[1]))  # same direction: one resource
    back = [int(e) for e in unit.out_edges(1)]
    assert not conflict(unit, int(e_fwd[0]), back[1])  # opposite directions: exception 3


def test_hover_point_beside_an_edge_conflicts():
    unit = unit_of([(0, 0), (10, 0), (5, 5), (5, 30)], [(0, 1), (2, 3)])
    e = edge(unit, 0, 1)
    assert conflict(unit, e, unit.hover_resource(2))  # 5 m from the edge
    far = next(v for v in range(unit.n_vertices) if np.allclose(unit.xyz[v], (5, 15, 0)))
    assert not conflict(unit, e, unit.hover_resource(far))  # 15 m away
    assert conflict(unit, e, unit.hover_resource(0))  # hovering on its own endpoint
    assert conflict(unit, e, unit.hover_resource(1))


def test_hover_points_conflict_with_each_other_when_close():
    unit = unit_of([(0, 0), (10, 0), (0, 4), (10, 4)], [(0, 1), (2, 3)])
    assert conflict(unit, unit.hover_resource(0), unit.hover_resource(2))  # 4 m apart
    assert not conflict(unit, unit.hover_resource(0), unit.hover_resource(1))  # 10 m


def test_hover_point_two_pieces_ahead_on_a_straight_line_does_not_conflict():
    unit = unit_of([(0, 0), (30, 0)], [(0, 1)])  # 0 - 2 - 3 - 1 every 10 m
    assert not conflict(unit, edge(unit, 0, 2), unit.hover_resource(3))


@pytest.mark.parametrize(("dz", "expected"), [(15.0, False), (5.0, True)])
def test_3d_layers(dz, expected):
    unit = unit_of([(0, 0, 0), (10, 0, 0), (0, 0, dz), (10, 0, dz)], [(0, 1), (2, 3)])
    assert conflict(unit, edge(unit, 0, 1), edge(unit, 2, 3)) is expected
    assert conflict(unit, unit.hover_resource(0), unit.hover_resource(2)) is expected


def test_3d_crossing_over_at_15m_does_not_conflict():
    unit = unit_of([(-5, 0, 0), (5, 0, 0), (0, -5, 15), (0, 5, 15)], [(0, 1), (2, 3)])
    assert not conflict(unit, edge(unit, 0, 1), edge(unit, 2, 3))
