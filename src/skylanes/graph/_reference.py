"""Plain reference implementations of the flight-graph kernels (the tests' oracles).

Nothing here is fast: the conflict relation is computed over all pairs of resources with a
geometric formulation different from the compiled kernel's (closest points of the two
lines when they fall inside both segments, else the four endpoint-to-segment distances).
Use it on small graphs only.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

    from skylanes.graph.unit import UnitGraph

__all__ = ["brute_force_conflicts", "point_segment_distance", "segment_distance"]

Point = tuple[float, float, float]


def _sub(p: Sequence[float], q: Sequence[float]) -> Point:
    return (p[0] - q[0], p[1] - q[1], p[2] - q[2])


def _dot(p: Sequence[float], q: Sequence[float]) -> float:
    return p[0] * q[0] + p[1] * q[1] + p[2] * q[2]


def point_segment_distance(p: Sequence[float], a: Sequence[float], b: Sequence[float]) -> float:
    """Distance from point ``p`` to segment ``[a, b]`` (a point when ``a == b``)."""
    ab = _sub(b, a)
    ap = _sub(p, a)
    denom = _dot(ab, ab)
    t = 0.0 if denom == 0 else min(1.0, max(0.0, _dot(ap, ab) / denom))
    c = (a[0] + t * ab[0], a[1] + t * ab[1], a[2] + t * ab[2])
    return math.dist(p, c)


def segment_distance(
    p0: Sequence[float], p1: Sequence[float], q0: Sequence[float], q1: Sequence[float]
) -> float:
    """Minimum distance between segments ``[p0, p1]`` and ``[q0, q1]`` in 3D."""
    best = min(
        point_segment_distance(p0, q0, q1),
        point_segment_distance(p1, q0, q1),
        point_segment_distance(q0, p0, p1),
        point_segment_distance(q1, p0, p1),
    )
    u, v, w = _sub(p1, p0), _sub(q1, q0), _sub(p0, q0)
    a, b, c = _dot(u, u), _dot(u, v), _dot(v, v)
    denom = a * c - b * b
    if a > 0 and c > 0 and denom > 1e-12 * a * c:
        d, e = _dot(u, w), _dot(v, w)
        s = (b * e - c * d) / denom
        t = (a * e - b * d) / denom
        if 0 <= s <= 1 and 0 <= t <= 1:
            x = (p0[0] + s * u[0], p0[1] + s * u[1], p0[2] + s * u[2])
            y = (q0[0] + t * v[0], q0[1] + t * v[1], q0[2] + t * v[2])
            best = min(best, math.dist(x, y))
    return best


def _straight_follow(
    xyz: np.ndarray, first: tuple[int, int], second: tuple[int, int], d: float, eps: float
) -> bool:
    """``second`` starts where ``first`` ends, both have length d, on one straight line."""
    (a, b), (u, v) = first, second
    if b != u:
        return False
    w1 = xyz[b] - xyz[a]
    w2 = xyz[v] - xyz[u]
    if abs(float(np.linalg.norm(w1)) - d) > eps or abs(float(np.linalg.norm(w2)) - d) > eps:
        return False
    # drones on both pieces during one step are w1 + tau (w2 - w1) apart: the minimum of
    # that distance is at an end of the step or at the vertex of the quadratic
    v = w2 - w1
    taus = [0.0, 1.0]
    if float(v @ v) > 0:
        taus.append(min(1.0, max(0.0, -float(w1 @ v) / float(v @ v))))
    return min(float(np.linalg.norm(w1 + t * v)) for t in taus) >= d - eps


def brute_force_conflicts(unit: UnitGraph) -> set[tuple[int, int]]:
    """All ordered pairs of conflicting resources of ``unit``, by PRUNE-RULE over all pairs.

    Resources: directed edges ``0 .. E-1`` then hover points ``E + v``.
    """
    xyz = np.asarray(unit.xyz)
    d, eps = unit.d, unit.eps
    n_e = unit.n_edges
    geoms: list[tuple[int, int]] = [
        (int(unit.edge_src[e]), int(unit.edge_dst[e])) for e in range(n_e)
    ] + [(v, v) for v in range(unit.n_vertices)]
    out: set[tuple[int, int]] = set()
    for r in range(len(geoms)):
        out.add((r, r))
        for s in range(r + 1, len(geoms)):
            (a, b), (u, v) = geoms[r], geoms[s]
            if segment_distance(xyz[a], xyz[b], xyz[u], xyz[v]) >= d - eps:
                continue
            if r < n_e and s < n_e:
                if (a, b) == (v, u):  # exception 3: an edge and its reverse
                    continue
                if _straight_follow(xyz, (a, b), (u, v), d, eps) or _straight_follow(
                    xyz, (u, v), (a, b), d, eps
                ):  # exceptions 1 and 2
                    continue
            out.add((r, s))
            out.add((s, r))
    return out
