"""Cutting spatial segments into unit edges along their geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.errors import ParameterError
from skylanes.graph import build_unit_graph, load_map, spatial_graph_from_segments


def piece_lengths(unit) -> list[float]:
    return [round(float(x), 9) for x in unit.edge_length[0::2]]


@pytest.mark.parametrize(
    ("length", "expected"),
    [
        (25.0, [10.0, 10.0, 5.0]),
        (30.0, [10.0, 10.0, 10.0]),
        (10.0, [10.0]),
        (4.0, [4.0]),
        (20.0000001, [10.0, 10.0000001]),  # no zero-length (or 1e-7 m) remainder
    ],
)
def test_straight_segment_pieces(length, expected):
    unit = build_unit_graph(spatial_graph_from_segments([(0, 0), (length, 0)], [(0, 1)]), 10)
    assert piece_lengths(unit) == expected
    assert unit.n_vertices == 2 + len(expected) - 1
    assert unit.n_edges == 2 * len(expected)
    # the remainder is at the v end
    assert np.allclose(unit.xyz[unit.edge_src[0]], (0, 0, 0))


def test_cut_along_polyline_geometry():
    # an L-shaped street of 30 m: cuts at 10 m (on the first leg) and 20 m (on the second)
    g = spatial_graph_from_segments(
        [(0, 0), (15, 15)], [(0, 1)], geometries=[[(0, 0), (15, 0), (15, 15)]]
    )
    unit = build_unit_graph(g, 10)
    assert np.allclose(unit.xyz[2], (10, 0, 0))
    assert np.allclose(unit.xyz[3], (15, 5, 0))
    # the piece across the corner is flown as its chord, shorter than d
    assert piece_lengths(unit) == [10.0, round(math.hypot(5, 5), 9), 10.0]


def test_3d_polyline_is_cut_in_3d():
    g = spatial_graph_from_segments([(0, 0, 0), (0, 0, 25)], [(0, 1)])
    unit = build_unit_graph(g, 10)
    assert np.allclose(unit.xyz[2:], [(0, 0, 10), (0, 0, 20)])


def test_arrays_are_consistent_and_read_only():
    unit = build_unit_graph(load_map("grid:4x5:35"), 10)
    e = np.arange(unit.n_edges)
    assert (unit.edge_src[e ^ 1] == unit.edge_dst[e]).all()
    assert (unit.edge_dst[e ^ 1] == unit.edge_src[e]).all()
    assert unit.out_ptr[-1] == unit.n_edges
    for v in range(unit.n_vertices):
        out = unit.out_edges(v)
        assert (unit.edge_src[out] == v).all()
        assert (np.diff(out) > 0).all()
    assert (unit.edge_length <= unit.d + unit.eps).all()
    assert (unit.edge_length > 0).all()
    assert (unit.vertex_spatial[: unit.spatial_vertices] == np.arange(unit.spatial_vertices)).all()
    assert (unit.vertex_spatial[unit.spatial_vertices :] == -1).all()
    for name in ("xyz", "edge_src", "out_edge", "conflict_idx", "conflict_ptr"):
        arr = getattr(unit, name)
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = arr[0]
    with pytest.raises(AttributeError):
        unit.d = 5.0  # type: ignore[misc]


def test_grid_counts():
    # 3 x 3 grid, 25 m spacing: 12 streets of 10 + 10 + 5 m
    unit = build_unit_graph(load_map("grid:3x3:25"), 10)
    assert (unit.spatial_vertices, unit.spatial_edges) == (9, 12)
    assert (unit.n_vertices, unit.n_edges) == (9 + 24, 72)
    assert unit.total_length_m == pytest.approx(300.0)


@pytest.mark.parametrize("d", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_d_raises(d):
    with pytest.raises(ParameterError, match="d must be"):
        build_unit_graph(load_map("grid:2x2:10"), d)


def test_find_edge_and_bounds_checks():
    unit = build_unit_graph(load_map("grid:1x2:10"), 10)
    assert unit.find_edge(0, 1) == 0
    assert unit.find_edge(1, 0) == 1
    assert unit.find_edge(0, 0) == -1
    with pytest.raises(ParameterError, match="out of range"):
        unit.out_edges(5)
    with pytest.raises(ParameterError, match="out of range"):
        unit.conflicts(unit.n_resources)


segments = st.lists(
    st.tuples(
        st.floats(min_value=-100, max_value=100, allow_nan=False),
        st.floats(min_value=-100, max_value=100, allow_nan=False),
    ),
    min_size=2,
    max_size=6,
)


@settings(max_examples=100, deadline=None)
@given(segments, st.sampled_from([3.0, 10.0, 12.5]))
def test_pieces_partition_the_polyline(poly, d):
    pts = np.asarray(poly)
    arc = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    g = spatial_graph_from_segments([pts[0], pts[-1]], [(0, 1)], geometries=[pts])
    unit = build_unit_graph(g, d)
    if arc <= 1e-6:
        assert unit.n_edges == 0
        return
    assert unit.n_vertices - 2 == math.ceil((arc - 1e-6) / d) - 1
    assert (unit.edge_length <= d + 1e-6).all()
    # every cut point lies on the polyline, at arc length k * d from its start
    cum = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
    for k, v in enumerate(range(2, unit.n_vertices), start=1):
        p = unit.xyz[v, :2]
        arcs = [
            cum[i] + float(np.linalg.norm(p - pts[i]))
            for i in range(len(pts) - 1)
            if _point_seg(p, pts[i], pts[i + 1]) < 1e-6
        ]
        assert any(abs(a - k * d) < 1e-6 for a in arcs), f"cut {k} is not at {k * d} m"


def _point_seg(p, a, b) -> float:
    ab = b - a
    denom = float(np.dot(ab, ab))
    t = 0.0 if denom == 0 else float(np.clip(np.dot(p - a, ab) / denom, 0, 1))
    return float(np.linalg.norm(p - (a + t * ab)))


def _connected(unit) -> bool:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    used = np.unique(np.concatenate([unit.edge_src, unit.edge_dst]))
    m = coo_matrix((np.ones(unit.n_edges), (unit.edge_src, unit.edge_dst)), (unit.n_vertices,) * 2)
    _, labels = connected_components(m, directed=False)
    return np.unique(labels[used]).size == 1


def test_polyline_back_through_its_start_stays_connected():
    g = spatial_graph_from_segments(
        [(0, 0), (0, 20)], [(0, 1)], geometries=[[(0, 0), (5, 0), (0, 0), (0, 20)]]
    )
    unit = build_unit_graph(g, 10)
    assert unit.out_edges(0).size > 0
    assert _connected(unit)
    assert (unit.edge_length > 1e-6).all()


def test_zero_length_segment_between_duplicate_nodes_is_merged():
    g = spatial_graph_from_segments([(0, 0), (0, 0), (30, 0)], [(0, 1), (1, 2)])
    unit = build_unit_graph(g, 10)
    assert unit.out_edges(0).size > 0
    assert _connected(unit)
