"""The compiled conflict sets equal a brute-force all-pairs PRUNE-RULE (hypothesis)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from skylanes.graph import _kernels, _reference, build_unit_graph, spatial_graph_from_segments
from tests.nojit import examples

pytestmark = pytest.mark.nojit

coord = st.integers(min_value=0, max_value=8).map(lambda k: 5.0 * k)  # lattice: exact d pieces
jitter = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False)


@st.composite
def geometric_graphs(draw):
    n = draw(st.integers(min_value=2, max_value=7))
    use_jitter = draw(st.booleans())
    three_d = draw(st.booleans())
    pts = []
    for _ in range(n):
        x, y = draw(coord), draw(coord)
        if use_jitter:
            x, y = x + draw(jitter), y + draw(jitter)
        z = draw(st.sampled_from([0.0, 5.0, 15.0])) if three_d else 0.0
        pts.append((x, y, z))
    m = draw(st.integers(min_value=1, max_value=8))
    edges = []
    for _ in range(m):
        u = draw(st.integers(0, n - 1))
        v = draw(st.integers(0, n - 1).filter(lambda k, u=u: k != u))
        edges.append((u, v))
    if draw(st.booleans()):  # a duplicated street segment, in either orientation
        u, v = edges[draw(st.integers(0, len(edges) - 1))]
        edges.append(draw(st.sampled_from([(u, v), (v, u)])))
    d = draw(st.sampled_from([5.0, 10.0, 7.5]))
    return pts, edges, d


def csr_pairs(unit) -> set[tuple[int, int]]:
    rows = np.repeat(np.arange(unit.n_resources), np.diff(unit.conflict_ptr))
    return set(zip(rows.tolist(), unit.conflict_idx.tolist(), strict=True))


@settings(max_examples=examples(150, 20), deadline=None)
@given(geometric_graphs())
def test_conflict_sets_equal_brute_force(case):
    pts, edges, d = case
    spatial = spatial_graph_from_segments(pts, edges)
    unit = build_unit_graph(spatial, d)
    fast = csr_pairs(unit)
    assert fast == _reference.brute_force_conflicts(unit)
    assert fast == {(s, r) for r, s in fast}  # symmetric
    assert all((r, r) in fast for r in range(unit.n_resources))  # reflexive


finite = st.floats(min_value=-50, max_value=50, allow_nan=False, allow_infinity=False)
points = st.tuples(finite, finite, finite)


@settings(max_examples=examples(300, 100), deadline=None)
@given(points, points, points, points, st.booleans(), st.booleans())
def test_kernel_segment_distance_matches_reference(p0, p1, q0, q1, p_point, q_point):
    if p_point:
        p1 = p0
    if q_point:
        q1 = q0
    a = [np.array(x, dtype=np.float64) for x in (p0, p1, q0, q1)]
    fast = _kernels.segment_distance(*a)
    ref = _reference.segment_distance(p0, p1, q0, q1)
    assert abs(fast - ref) <= 1e-7 * max(1.0, ref)


def test_segment_distance_known_values():
    z = np.zeros(3)
    x10 = np.array([10.0, 0, 0])
    assert _kernels.segment_distance(z, x10, np.array([5.0, 5, 0]), np.array([5.0, 9, 0])) == 5.0
    # skew lines in 3D: closest points in both interiors
    d = _kernels.segment_distance(
        np.array([-1.0, 0, 0]),
        np.array([1.0, 0, 0]),
        np.array([0, -1.0, 3]),
        np.array([0, 1.0, 3]),
    )
    assert abs(d - 3.0) < 1e-12
    # collinear, disjoint
    assert _kernels.segment_distance(z, x10, np.array([13.0, 0, 0]), np.array([20.0, 0, 0])) == 3.0


tiny = st.floats(min_value=-2e-6, max_value=2e-6, allow_nan=False)


@settings(max_examples=examples(400, 50), deadline=None)
@given(tiny, tiny, tiny, tiny, st.floats(min_value=-1e-3, max_value=1e-3, allow_nan=False))
@example(-0.999e-6, 0.999e-6, 0.0, 0.0, 8e-4)  # fine at mid-step, too close early in it
def test_straight_exemption_never_lets_drones_closer_than_d(dl1, dl2, dx, dy, bend):
    # two pieces a -> b -> c of length ~d, nearly straight: exempt only when two drones on
    # them during one step never come closer than d - eps (dense sampling as the judge)
    d, eps = 10.0, 1e-6
    xyz = np.array([[0.0, 0.0, 0.0], [d + dl1, 0.0, 0.0], [0.0, 0.0, 0.0]])
    ang = bend
    xyz[2] = xyz[1] + (d + dl2) * np.array([np.cos(ang), np.sin(ang), 0.0]) + [dx, dy, 0.0]
    if _kernels.follows_straight(xyz, 0, 1, 1, 2, d, eps):
        tau = np.linspace(0.0, 1.0, 100001)[:, None]
        a = xyz[1] + tau * (xyz[2] - xyz[1])
        b = xyz[0] + tau * (xyz[1] - xyz[0])
        assert np.linalg.norm(a - b, axis=1).min() >= d - eps - 1e-9
