"""An occupancy model written from docs/model.md alone, for the attack tests.

Nothing here uses :mod:`skylanes.airspace` (nor its conflict sets): the conflict relation
is computed by brute force over every pair of resources from the unit graph's geometry
(model section 3), and the occupancy of a set of trajectories is a plain dict per step.
It reads of the unit graph only its vertices' coordinates, its directed unit edges
(``edge_src``, ``edge_dst``) and ``d``.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

EPS = 1e-6

Point = tuple[float, float, float]


def _sub(a: Point, b: Point) -> Point:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _dot(a: Point, b: Point) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _clamp(x: float) -> float:
    return 0.0 if x < 0.0 else 1.0 if x > 1.0 else x


def segment_distance(p1: Point, q1: Point, p2: Point, q2: Point) -> float:
    """Least 3D distance between segments ``[p1, q1]`` and ``[p2, q2]`` (points allowed).

    Ericson, *Real-Time Collision Detection*, 5.1.9, with the degenerate cases.
    """
    d1, d2, r = _sub(q1, p1), _sub(q2, p2), _sub(p1, p2)
    a, e, f = _dot(d1, d1), _dot(d2, d2), _dot(d2, r)
    if a <= 1e-18 and e <= 1e-18:
        s = t = 0.0
    elif a <= 1e-18:
        s, t = 0.0, _clamp(f / e)
    else:
        c = _dot(d1, r)
        if e <= 1e-18:
            t, s = 0.0, _clamp(-c / a)
        else:
            b = _dot(d1, d2)
            denom = a * e - b * b
            s = _clamp((b * f - c * e) / denom) if denom > 1e-18 else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t, s = 0.0, _clamp(-c / a)
            elif t > 1.0:
                t, s = 1.0, _clamp((b - c) / a)
    c1 = (p1[0] + d1[0] * s, p1[1] + d1[1] * s, p1[2] + d1[2] * s)
    c2 = (p2[0] + d2[0] * t, p2[1] + d2[1] * t, p2[2] + d2[2] * t)
    diff = _sub(c1, c2)
    return math.sqrt(_dot(diff, diff))


@dataclass
class Model:
    """The resources of a unit graph and their conflicts, by brute force."""

    n_edges: int
    n_vertices: int
    d: float
    src: list[int]
    dst: list[int]
    xyz: list[Point]
    edge_of: dict[tuple[int, int], int]
    conflicts: list[set[int]] = field(default_factory=list)

    def geometry(self, r: int) -> tuple[Point, Point]:
        if r < self.n_edges:
            return self.xyz[self.src[r]], self.xyz[self.dst[r]]
        p = self.xyz[r - self.n_edges]
        return p, p

    def _length(self, e: int) -> float:
        p, q = self.geometry(e)
        return math.dist(p, q)

    def _straight_follow(self, e1: int, e2: int) -> bool:
        """``e1 = (a, u)`` then ``e2 = (u, v)``: straight, both of length ``d``."""
        if self.dst[e1] != self.src[e2] or self.src[e1] == self.dst[e2]:
            return False
        d = self.d
        if abs(self._length(e1) - d) > EPS or abs(self._length(e2) - d) > EPS:
            return False
        a, u, v = self.xyz[self.src[e1]], self.xyz[self.dst[e1]], self.xyz[self.dst[e2]]
        x, y = _sub(u, a), _sub(v, u)
        cos = _dot(x, y) / math.sqrt(_dot(x, x) * _dot(y, y))
        bend = math.acos(max(-1.0, min(1.0, cos)))
        return bend <= 2 * math.acos(1 - EPS / d) + 1e-12

    def compatible_by_exception(self, r1: int, r2: int) -> bool:
        if r1 >= self.n_edges or r2 >= self.n_edges:
            return False
        if self.src[r1] == self.dst[r2] and self.dst[r1] == self.src[r2]:
            return True  # an edge and its reverse (exception 3)
        return self._straight_follow(r1, r2) or self._straight_follow(r2, r1)

    def conflict(self, r1: int, r2: int) -> bool:
        return r2 in self.conflicts[r1]


def build_model(unit: Any) -> Model:
    """The brute-force conflict relation of ``unit`` (every pair of resources)."""
    n_e, n_v, d = int(unit.n_edges), int(unit.n_vertices), float(unit.d)
    src = [int(x) for x in unit.edge_src.tolist()]
    dst = [int(x) for x in unit.edge_dst.tolist()]
    xyz = [tuple(float(c) for c in row) for row in unit.xyz.tolist()]
    if len(xyz[0]) == 2:
        xyz = [(p[0], p[1], 0.0) for p in xyz]
    edge_of = {(s, t): e for e, (s, t) in enumerate(zip(src, dst, strict=True))}
    m = Model(n_e, n_v, d, src, dst, xyz, edge_of)  # type: ignore[arg-type]
    n = n_e + n_v
    geo = [m.geometry(r) for r in range(n)]
    mids = [tuple((p[i] + q[i]) / 2 for i in range(3)) for p, q in geo]
    half = [math.dist(p, q) / 2 for p, q in geo]
    m.conflicts = [{r} for r in range(n)]
    for r1 in range(n):
        for r2 in range(r1 + 1, n):
            if math.dist(mids[r1], mids[r2]) > half[r1] + half[r2] + d:
                continue
            dist = segment_distance(*geo[r1], *geo[r2])
            if dist < d - EPS and not m.compatible_by_exception(r1, r2):
                m.conflicts[r1].add(r2)
                m.conflicts[r2].add(r1)
    return m


class IllegalStepError(Exception):
    """A step that is neither a unit edge, a hover nor a ground stop."""


def uses(
    m: Model, t0: int, vertices: list[int], ground: list[int] | None, *, reserved: bool = True
) -> list[tuple[int, int]]:
    """The ``(step, resource)`` pairs of a trajectory (model section 4)."""
    ground = ground if ground is not None else [0] * (len(vertices) - 1)
    out = []
    for i in range(len(vertices) - 1):
        u, v = vertices[i], vertices[i + 1]
        if not (0 <= u < m.n_vertices and 0 <= v < m.n_vertices):
            raise IllegalStepError(i)
        if ground[i]:
            if u != v:
                raise IllegalStepError(i)
            continue
        if u == v:
            if reserved:
                out.append((t0 + i, m.n_edges + u))
            continue
        if (u, v) not in m.edge_of:
            raise IllegalStepError(i)
        out.append((t0 + i, m.edge_of[(u, v)]))
    return out


class Occupancy:
    """Resources in use per step, by whom: one-by-one allocation as the model says."""

    def __init__(self, m: Model) -> None:
        self.m = m
        self.at: dict[int, dict[int, str]] = defaultdict(dict)

    def blocker(self, t: int, r: int) -> tuple[int, str] | None:
        for other, op in self.at.get(t, {}).items():
            if self.m.conflict(r, other):
                return other, op
        return None

    def fits(self, pairs: list[tuple[int, int]]) -> bool:
        return all(self.blocker(t, r) is None for t, r in pairs)

    def add(self, op: str, pairs: list[tuple[int, int]]) -> None:
        for t, r in pairs:
            assert r not in self.at[t], (op, t, r)
            self.at[t][r] = op

    def block_count(self, r: int, t: int) -> int:
        return sum(1 for other in self.at.get(t, {}) if self.m.conflict(r, other))


def first_refused(
    m: Model, ops: list[tuple[str, list[tuple[int, int]]]]
) -> tuple[str | None, Occupancy]:
    """The first of ``ops`` (in order) that conflicts with one before it, and the occupancy."""
    occ = Occupancy(m)
    for op, pairs in ops:
        if not occ.fits(pairs):
            return op, occ
        occ.add(op, pairs)
    return None, occ


def pairwise_conflicts(
    m: Model, ops: dict[str, list[tuple[int, int]]]
) -> list[tuple[str, str, int, int, int]]:
    """Every ``(op1, op2, step, r1, r2)`` where two operations use conflicting resources."""
    by_step: dict[int, list[tuple[str, int]]] = defaultdict(list)
    for op, pairs in ops.items():
        for t, r in pairs:
            by_step[t].append((op, r))
    found = []
    for t, entries in by_step.items():
        for i in range(len(entries)):
            for j in range(i + 1, len(entries)):
                (o1, r1), (o2, r2) = entries[i], entries[j]
                if o1 != o2 and m.conflict(r1, r2):
                    found.append((o1, o2, t, r1, r2))
    return found
