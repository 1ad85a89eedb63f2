"""Independent checks of a schedule: separation and kinematics (docs/model.md section 6).

Nothing here uses conflict sets or the airspace: the checks read positions from the
schedule table alone and interpolate linearly within each step, so they can prove (or
refute) what the planners claim.

* **Separation.** For two operations airborne during the same step ``[t, t + 1)``, the
  minimum distance between their linearly interpolated positions over the step is at least
  ``d - eps``, except for two drones that swap ends of one segment (opposite directions of
  one unit segment, PRUNE-RULE exception 3). A violation that involves a hovering drone
  (airborne, not moving) is also counted in ``violations_with_hover``.
* **Kinematics.** No step is longer than ``d + eps``; with a unit graph, every airborne
  step follows a unit edge or hovers, positions are those of the named vertices, and ground
  steps do not move.
* **Zones.** No airborne drone is inside an active zone's volume (its margin included) at
  any instant of a step: :func:`zone_incursions` projects each zone with pyproj and
  computes the exact distance between the part of each step's segment inside the zone's
  altitude band and the zone's shape, with its own geometry (no STRtree, nothing of
  :mod:`skylanes.zones` but the zones' fields).

Examples
--------
>>> import pandas as pd
>>> rows = [("a", 0, 0, 0.0, 0.0, True), ("a", 1, 1, 10.0, 0.0, False),
...         ("b", 0, 2, 5.0, 5.0, True), ("b", 1, 2, 5.0, 5.0, False)]
>>> df = pd.DataFrame(rows, columns=["operation_id", "t", "vertex", "x", "y", "airborne"])
>>> df["z"] = 0.0
>>> r = check_separation(df, d=10.0)
>>> r.violations, r.violations_with_hover, round(r.min_separation_m, 3)
(1, 1, 5.0)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from skylanes.errors import ParameterError, ScheduleError
from skylanes.schedule import COLUMNS

if TYPE_CHECKING:
    from collections.abc import Sequence

    import pandas as pd

    from skylanes.graph.unit import UnitGraph
    from skylanes.plans import Plan, Visit
    from skylanes.requests import GroupRequest, Semantics
    from skylanes.trajectory import Trajectory
    from skylanes.zones import Zone

__all__ = [
    "KinematicsReport",
    "Motions",
    "SeparationReport",
    "ZoneReport",
    "check_kinematics",
    "check_plan",
    "check_separation",
    "motions",
    "zone_incursions",
]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Motions:
    """Every airborne step of a schedule: operation code, step, start and end positions."""

    op: IntArray
    t: IntArray
    v0: IntArray
    v1: IntArray
    p0: FloatArray
    p1: FloatArray
    op_names: list[Any]
    ground_moves: int
    operations: int


def motions(table: pd.DataFrame) -> Motions:
    """Extract the airborne steps of a schedule table.

    Raises
    ------
    ScheduleError
        Missing columns, duplicated ``(operation_id, t)`` rows, gaps in an operation's
        times, or an operation airborne at its last row (no landing row).
    """
    import pandas as pd

    missing = [c for c in COLUMNS if c not in table.columns]
    if missing:
        msg = f"schedule lacks columns {missing}"
        raise ScheduleError(msg)
    # rows in (operation, t) order: factorize the names once, then sort integer keys
    codes, names = pd.factorize(table["operation_id"], sort=True)
    t_raw = table["t"].to_numpy(dtype=np.int64)
    span = int(t_raw.max() - t_raw.min()) if t_raw.size else 0
    order: npt.NDArray[np.int64] | slice
    if span < 1 << 31:  # one integer key sorts faster than two
        key = np.asarray(codes, dtype=np.int64) << 31 | (t_raw - (t_raw.min() if span else 0))
        # a table already in that order (as schedule_table makes it) needs no sort
        order = slice(None) if (key[1:] >= key[:-1]).all() else np.argsort(key, kind="stable")
    else:
        order = np.lexsort((t_raw, codes))
    op = np.asarray(codes, dtype=np.int64)[order]
    t = t_raw[order]
    same_op = op[1:] == op[:-1]
    dt = np.diff(t)
    if (same_op & (dt == 0)).any():
        i = int(np.flatnonzero(same_op & (dt == 0))[0])
        msg = f"operation {names[op[i]]!r} has two rows for step {t[i]}"
        raise ScheduleError(msg)
    if (same_op & (dt != 1)).any():
        i = int(np.flatnonzero(same_op & (dt != 1))[0])
        msg = f"operation {names[op[i]]!r} jumps from step {t[i]} to {t[i + 1]}"
        raise ScheduleError(msg)
    air = table["airborne"].to_numpy(dtype=bool)[order]
    last = np.ones(len(t), dtype=bool)
    last[:-1] = ~same_op
    if (air & last).any():
        i = int(np.flatnonzero(air & last)[0])
        msg = f"operation {names[op[i]]!r} is airborne at its last row (step {t[i]})"
        raise ScheduleError(msg)
    xyz = table[["x", "y", "z"]].to_numpy(dtype=np.float64)[order]
    vert = table["vertex"].to_numpy(dtype=np.int64)[order]
    rows = np.flatnonzero(air)
    ground = np.flatnonzero(~air & ~last)
    ground_moves = int((np.linalg.norm(xyz[ground + 1] - xyz[ground], axis=1) > 1e-6).sum())
    return Motions(
        op=op[rows],
        t=t[rows],
        v0=vert[rows],
        v1=vert[rows + 1],
        p0=xyz[rows],
        p1=xyz[rows + 1],
        op_names=list(names),
        ground_moves=ground_moves,
        operations=len(names),
    )


@dataclass(frozen=True)
class SeparationReport:
    """Result of :func:`check_separation` (and of :func:`check_kinematics`, merged in).

    ``min_separation_m`` is the smallest distance between two airborne drones during one
    step, among pairs that come within twice ``d`` of each other (``None`` if none do).
    ``examples`` lists up to ``max_examples`` violations as dicts.
    """

    operations: int
    airborne_steps: int
    violations: int
    violations_with_hover: int
    min_separation_m: float | None
    max_step_m: float
    examples: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def _min_distance(d0: FloatArray, d1: FloatArray) -> FloatArray:
    """Minimum over ``tau`` in [0, 1] of ``|d0 + tau (d1 - d0)|``, row-wise."""
    v = d1 - d0
    vv = np.einsum("ij,ij->i", v, v)
    tau = np.where(vv > 0, -np.einsum("ij,ij->i", d0, v) / np.where(vv > 0, vv, 1.0), 0.0)
    tau = np.clip(tau, 0.0, 1.0)
    closest = d0 + tau[:, None] * v
    return np.asarray(np.linalg.norm(closest, axis=1), dtype=np.float64)


_THREADED_STEPS = 512
"""Schedules over at least this many time steps share the k-d trees among two threads."""


@dataclass(frozen=True)
class _AirborneSteps:
    """The airborne steps of a schedule grouped by time, for the close-pair searches."""

    m: Motions
    step_len: FloatArray
    mid: FloatArray
    order: IntArray
    spans: list[tuple[int, int]]

    @classmethod
    def of(cls, m: Motions, step_len: FloatArray) -> _AirborneSteps:
        n = m.t.shape[0]
        order = np.argsort(m.t, kind="stable")
        cuts = np.flatnonzero(np.diff(m.t[order])) + 1
        spans = list(zip([0, *cuts.tolist()], [*cuts.tolist(), n], strict=True))
        return cls(m, step_len, 0.5 * (m.p0 + m.p1), order, spans)

    def _close_pairs(self, part: list[tuple[int, int]], r: float) -> list[IntArray]:
        from scipy.spatial import cKDTree

        out = []
        for lo, hi in part:
            if hi - lo > 1:
                rows = self.order[lo:hi]
                pairs = cKDTree(self.mid[rows]).query_pairs(r=r, output_type="ndarray")
                if pairs.size:
                    out.append(rows[pairs])
        return out

    def pairs_within(self, r: float) -> IntArray | None:
        """Airborne steps of two drones at one step whose midpoints are within ``r``."""
        spans = self.spans
        # the trees of different steps are independent: two threads share them (SciPy
        # releases the GIL while it builds and queries); the pairs come back in step order
        parts = 2 if len(spans) >= _THREADED_STEPS else 1
        chunk = -(-len(spans) // parts)
        if parts > 1:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(max_workers=parts) as pool:
                split = [spans[i : i + chunk] for i in range(0, len(spans), chunk)]
                chunks = list(pool.map(self._close_pairs, split, [r] * len(split)))
        else:
            chunks = [self._close_pairs(spans, r)]
        found = [p for c in chunks for p in c]
        return np.concatenate(found) if found else None

    def distances(self, both: IntArray, eps: float) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """Closest approach of each pair during its step, and whether the two swap ends."""
        m, step_len = self.m, self.step_len
        a, b = both[:, 0], both[:, 1]
        dist = _min_distance(m.p0[a] - m.p0[b], m.p1[a] - m.p1[b])
        swap = (
            (step_len[a] > eps)
            & (step_len[b] > eps)
            & (np.linalg.norm(m.p0[a] - m.p1[b], axis=1) <= eps)
            & (np.linalg.norm(m.p1[a] - m.p0[b], axis=1) <= eps)
        )
        return dist, swap


def check_separation(
    table: pd.DataFrame,
    *,
    d: float = 10.0,
    eps: float = 1e-6,
    max_examples: int = 10,
    steps: Motions | None = None,
) -> SeparationReport:
    """Check the separation invariant over a schedule table, from positions alone.

    Parameters
    ----------
    table
        A schedule table (columns of :data:`skylanes.schedule.COLUMNS`).
    d
        Safety distance in metres.
    eps
        Tolerance in metres.
    max_examples
        How many violations to describe in ``examples``.
    steps
        ``motions(table)``, when the caller has it already.

    Returns
    -------
    SeparationReport
    """
    if not (math.isfinite(d) and d > 0):
        msg = f"d must be a positive number of metres, got {d!r}"
        raise ParameterError(msg)
    m = motions(table) if steps is None else steps
    n = m.t.shape[0]
    step_len = np.linalg.norm(m.p1 - m.p0, axis=1)
    max_step = float(step_len.max()) if n else 0.0
    if n < 2:
        return SeparationReport(m.operations, n, 0, 0, None, max_step)
    radius = 2.0 * d
    air = _AirborneSteps.of(m, step_len)
    # Two drones closer than `r` during a step have midpoints within r + max_step. Every
    # violation is closer than d, so midpoints within d + max_step find them all; the
    # closest pair among those within 2d is among them too when it is d or closer (any
    # pair not found stays farther than d). Only otherwise is the wider search needed.
    both = air.pairs_within(d + max_step)
    if both is None:
        both = np.empty((0, 2), dtype=np.int64)
    dist, swap = air.distances(both, eps)
    close = dist[~swap & (dist < radius)]
    if not (close.size and close.min() <= d):
        wide = air.pairs_within(radius + max_step)
        if wide is not None:
            wide_dist, wide_swap = air.distances(wide, eps)
            close = wide_dist[~wide_swap & (wide_dist < radius)]
    a, b = both[:, 0], both[:, 1]
    moving_a, moving_b = step_len[a] > eps, step_len[b] > eps
    bad = (dist < d - eps) & ~swap
    hover = bad & (~moving_a | ~moving_b)
    examples = []
    for k in np.flatnonzero(bad)[:max_examples]:
        ia, ib = int(a[k]), int(b[k])
        examples.append(
            {
                "operation_a": m.op_names[m.op[ia]],
                "operation_b": m.op_names[m.op[ib]],
                "t": int(m.t[ia]),
                "distance_m": round(float(dist[k]), 6),
                "hover": bool(hover[k]),
            }
        )
    return SeparationReport(
        operations=m.operations,
        airborne_steps=n,
        violations=int(bad.sum()),
        violations_with_hover=int(hover.sum()),
        min_separation_m=float(close.min()) if close.size else None,
        max_step_m=max_step,
        examples=examples,
    )


@dataclass(frozen=True)
class KinematicsReport:
    """Result of :func:`check_kinematics`."""

    max_step_m: float
    too_long: int
    ground_moves: int
    off_graph: int
    wrong_position: int
    examples: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """Whether every step is legal."""
        return not (self.too_long or self.ground_moves or self.off_graph or self.wrong_position)


def check_kinematics(
    table: pd.DataFrame,
    *,
    d: float = 10.0,
    eps: float = 1e-6,
    unit: UnitGraph | None = None,
    steps: Motions | None = None,
) -> KinematicsReport:
    """Check that every step moves along one unit edge, hovers, or stays on the ground.

    Without ``unit``, only lengths are checked (no step longer than ``d + eps``, no
    movement on the ground). With ``unit``, every airborne step must follow a unit edge of
    it or hover, and every position must be its vertex's. ``steps`` is ``motions(table)``
    when the caller has it already.
    """
    m = motions(table) if steps is None else steps
    step_len = np.linalg.norm(m.p1 - m.p0, axis=1)
    too_long = step_len > d + eps
    examples = [
        f"operation {m.op_names[m.op[i]]!r} moves {step_len[i]:.3f} m during step {m.t[i]}"
        for i in np.flatnonzero(too_long)[:5]
    ]
    off_graph = wrong_pos = 0
    if unit is not None:
        verts = table["vertex"].to_numpy(dtype=np.int64)
        inside = (verts >= 0) & (verts < unit.n_vertices)
        off_graph += int((~inside).sum())
        ok_v = np.clip(verts, 0, max(unit.n_vertices - 1, 0))
        pos = table[["x", "y", "z"]].to_numpy(dtype=np.float64)
        wrong = inside & (np.linalg.norm(unit.xyz[ok_v] - pos, axis=1) > 1e-3)
        wrong_pos = int(wrong.sum())
        n = unit.n_vertices
        moving = (m.v0 != m.v1) & (m.v0 >= 0) & (m.v0 < n) & (m.v1 >= 0) & (m.v1 < n)
        keys = np.unique(unit.edge_src.astype(np.int64) * n + unit.edge_dst)
        wanted = m.v0[moving] * n + m.v1[moving]
        at = np.minimum(np.searchsorted(keys, wanted), max(keys.shape[0] - 1, 0))
        found = keys[at] == wanted if keys.size else np.zeros(wanted.shape[0], dtype=bool)
        missing = np.flatnonzero(moving)[~found]
        off_graph += int(missing.shape[0])
        examples.extend(
            f"operation {m.op_names[m.op[k]]!r} flies {m.v0[k]} -> {m.v1[k]} at step "
            f"{m.t[k]}, which is not a unit edge"
            for k in missing[: max(0, 10 - len(examples))]
        )
    return KinematicsReport(
        max_step_m=float(step_len.max()) if step_len.size else 0.0,
        too_long=int(too_long.sum()),
        ground_moves=m.ground_moves,
        off_graph=off_graph,
        wrong_position=wrong_pos,
        examples=examples,
    )


def check_plan(request: GroupRequest, plan: Plan, *, semantics: Semantics = "paper") -> list[str]:
    """Check a plan against its group request (docs/model.md section 6, "Requests").

    Groups are visited in order, each at a vertex of its group where the trajectory is at
    that time (and stays for its dwell), every constraint holds, nothing departs before
    ``t_s`` (under paper semantics: the take-off is ``t_s``), and the trajectory ends at the
    last visit. Returns the problems found (empty when the plan is right).
    """
    problems: list[str] = []
    tr = plan.trajectory
    visits = plan.visits
    if len(visits) != request.n_groups:
        return [f"plan has {len(visits)} visits for {request.n_groups} groups"]
    if tr.t0 < request.earliest_departure:
        problems.append(f"takes off at {tr.t0}, before t_s = {request.earliest_departure}")
    if semantics == "paper" and tr.t0 != request.earliest_departure:
        problems.append(f"takes off at {tr.t0}, not at t_s = {request.earliest_departure}")
    previous = tr.t0
    for g, visit in enumerate(visits):
        problems.extend(_visit_problems(request, tr, visit, g, previous))
        previous = visit.departure
    if visits[-1].arrival != tr.t_end:
        problems.append(f"lands at {tr.t_end}, not at the last visit {visits[-1].arrival}")
    for c in request.max_flights():
        start = visits[c.start].departure if semantics == "skylanes" else visits[c.start].arrival
        if visits[c.end].arrival - start > c.steps:
            problems.append(f"{c} violated: {visits[c.end].arrival - start} steps")
    problems.extend(
        f"{d} violated: arrival {visits[d.group].arrival}"
        for d in request.deadlines()
        if visits[d.group].arrival > d.step
    )
    if request.horizon is not None and tr.t_end > request.earliest_departure + request.horizon:
        problems.append(f"lands at {tr.t_end}, beyond the horizon")
    return problems


def _visit_problems(
    request: GroupRequest, tr: Trajectory, visit: Visit, g: int, previous: int
) -> list[str]:
    """What is wrong with ``visit`` of group ``g``, made after a departure at ``previous``."""
    problems: list[str] = []
    if visit.group != g:
        problems.append(f"visit {g} is for group {visit.group}")
    if visit.vertex not in request.groups[g]:
        problems.append(f"group {g} visited at vertex {visit.vertex}, not in the group")
    if visit.arrival < previous:
        problems.append(f"group {g} visited at {visit.arrival}, before group {g - 1}")
    for t in range(visit.arrival, visit.departure + 1):
        i = t - tr.t0
        if not 0 <= i <= tr.n_steps or int(tr.vertices[i]) != visit.vertex:
            problems.append(f"the trajectory is not at vertex {visit.vertex} at step {t}")
            break
    steps, _ = request.dwell(g)
    if g < request.n_groups - 1 and visit.departure - visit.arrival != steps:
        problems.append(f"group {g}: dwell of {visit.departure - visit.arrival}, not {steps}")
    return problems


# -- zones -----------------------------------------------------------------------------
_ZONE_DENSIFY_DEG = 1e-3
"""Polygon edges are straight in lon/lat: cut into equal parts of at most this many
degrees before projecting (docs/model.md section 9)."""
_CHUNK = 1 << 21
"""Segment-edge pairs computed at once."""


@dataclass(frozen=True)
class ZoneReport:
    """Result of :func:`zone_incursions`.

    ``zone_incursions`` counts the (operation, step) pairs in which an airborne drone is
    inside an active zone's volume; ``examples`` describes up to ``max_examples`` of
    them (operation, step, zone), in operation and step order.
    """

    zones: int
    airborne_steps: int
    zone_incursions: int
    examples: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return asdict(self)


def _cross(ax: FloatArray, ay: FloatArray, bx: FloatArray, by: FloatArray) -> FloatArray:
    return np.asarray(ax * by - ay * bx, dtype=np.float64)


_XY = tuple[FloatArray, FloatArray]


def _point_segment(p: _XY, a: _XY, b: _XY) -> FloatArray:
    """Distance from points ``p`` to segments ``ab``, each an ``(x, y)`` pair (broadcast)."""
    vx, vy = b[0] - a[0], b[1] - a[1]
    wx, wy = p[0] - a[0], p[1] - a[1]
    vv = vx * vx + vy * vy
    tau = np.where(vv > 0, (wx * vx + wy * vy) / np.where(vv > 0, vv, 1.0), 0.0)
    tau = np.clip(tau, 0.0, 1.0)
    return np.asarray(np.hypot(wx - tau * vx, wy - tau * vy), dtype=np.float64)


def _segments_to_rings(seg: FloatArray, rings: list[FloatArray]) -> FloatArray:
    """Exact 2D distance from each segment ``(x0, y0, x1, y1)`` to a polygon's area."""
    edges = np.vstack([np.column_stack([r[:-1], r[1:]]) for r in rings])  # (K, 4)
    out = np.empty(seg.shape[0], dtype=np.float64)
    rows = max(1, _CHUNK // max(edges.shape[0], 1))
    ex0, ey0, ex1, ey1 = (edges[:, k][None, :] for k in range(4))
    for lo in range(0, seg.shape[0], rows):
        s = seg[lo : lo + rows]
        ax, ay, bx, by = (s[:, k][:, None] for k in range(4))
        # the segment's start inside the polygon (even-odd over every ring): distance 0
        crosses = (ey0 > ay) != (ey1 > ay)
        dy = np.where(ey1 != ey0, ey1 - ey0, 1.0)
        inside = (crosses & (ax < ex0 + (ay - ey0) * (ex1 - ex0) / dy)).sum(axis=1) % 2 == 1
        # a proper crossing of an edge: distance 0; otherwise the nearest endpoint pair
        d1 = _cross(ex1 - ex0, ey1 - ey0, ax - ex0, ay - ey0)
        d2 = _cross(ex1 - ex0, ey1 - ey0, bx - ex0, by - ey0)
        d3 = _cross(bx - ax, by - ay, ex0 - ax, ey0 - ay)
        d4 = _cross(bx - ax, by - ay, ex1 - ax, ey1 - ay)
        proper = (d1 * d2 < 0) & (d3 * d4 < 0)
        a, b, e0, e1 = (ax, ay), (bx, by), (ex0, ey0), (ex1, ey1)
        near = np.minimum(
            np.minimum(_point_segment(a, e0, e1), _point_segment(b, e0, e1)),
            np.minimum(_point_segment(e0, a, b), _point_segment(e1, a, b)),
        )
        dist = np.where(proper, 0.0, near).min(axis=1)
        out[lo : lo + rows] = np.where(inside, 0.0, dist)
    return out


def _dense_ring(lonlat: FloatArray) -> FloatArray:
    n = np.maximum(np.ceil(np.abs(np.diff(lonlat, axis=0)).max(axis=1) / _ZONE_DENSIFY_DEG), 1)
    pts = [
        lonlat[i] + (lonlat[i + 1] - lonlat[i]) * (np.arange(int(k))[:, None] / k)
        for i, k in enumerate(n.tolist())
    ]
    return np.vstack([*pts, lonlat[-1:]])


def _band(m: Motions, lower: float, upper: float) -> tuple[FloatArray, FloatArray]:
    """The part ``[lo, hi]`` of each step (as a fraction of it) spent inside the band."""
    z0, z1 = m.p0[:, 2], m.p1[:, 2]
    dz = z1 - z0
    flat = np.abs(dz) < 1e-12
    safe = np.where(flat, 1.0, dz)
    with np.errstate(invalid="ignore"):
        ta, tb = (lower - z0) / safe, (upper - z0) / safe
    in_band = (z0 >= lower) & (z0 <= upper)
    lo = np.where(flat, np.where(in_band, 0.0, 1.0), np.maximum(np.minimum(ta, tb), 0.0))
    hi = np.where(flat, np.where(in_band, 1.0, 0.0), np.minimum(np.maximum(ta, tb), 1.0))
    return lo, hi


def _zone_hits(m: Motions, zone: Zone, crs: str) -> IntArray:
    """The airborne steps (rows of ``m``) inside ``zone``'s volume."""
    from pyproj import Proj, Transformer

    start = -np.inf if zone.start is None else zone.start
    end = np.inf if zone.end is None else zone.end
    lo, hi = _band(m, zone.lower_m, zone.upper_m)
    rows = np.flatnonzero((m.t >= start) & (m.t < end) & (lo <= hi))
    if rows.size == 0:
        return rows
    d = m.p1[rows, :2] - m.p0[rows, :2]
    seg = np.column_stack(
        [m.p0[rows, :2] + lo[rows, None] * d, m.p0[rows, :2] + hi[rows, None] * d]
    )
    to_crs = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    if zone.polygon is None:
        assert zone.center is not None
        assert zone.radius_m is not None
        lon, lat = zone.center
        cx, cy = to_crs.transform(lon, lat)
        k = Proj(crs).get_factors(lon, lat).tissot_semimajor
        reach = zone.radius_m * k + zone.margin_m
        if not math.isfinite(reach + cx + cy):
            return rows[:0]
        centre = (np.array([float(cx)]), np.array([float(cy)]))
        dist = _point_segment(centre, (seg[:, 0], seg[:, 1]), (seg[:, 2], seg[:, 3]))
        return rows[dist <= reach]
    rings = []
    for ring in [zone.polygon.exterior, *zone.polygon.interiors]:
        dense = _dense_ring(np.asarray(ring.coords, dtype=np.float64)[:, :2])
        x, y = to_crs.transform(dense[:, 0], dense[:, 1])
        rings.append(np.column_stack([x, y]))
    if not all(np.isfinite(r).all() for r in rings):
        return rows[:0]
    box_lo = rings[0].min(axis=0) - zone.margin_m
    box_hi = rings[0].max(axis=0) + zone.margin_m
    near = (
        (np.maximum(seg[:, 0], seg[:, 2]) >= box_lo[0])
        & (np.minimum(seg[:, 0], seg[:, 2]) <= box_hi[0])
        & (np.maximum(seg[:, 1], seg[:, 3]) >= box_lo[1])
        & (np.minimum(seg[:, 1], seg[:, 3]) <= box_hi[1])
    )
    rows, seg = rows[near], seg[near]
    inside: IntArray = rows[_segments_to_rings(seg, rings) <= zone.margin_m]
    return inside


def _after_lead(m: Motions, rows: IntArray, first: int) -> IntArray:
    """``rows`` (ascending) from step ``first`` on, without the way out of a drone inside then."""
    rows = rows[m.t[rows] >= first]
    if rows.size == 0:
        return rows
    keep = np.ones(rows.shape[0], dtype=bool)
    for start in np.flatnonzero(m.t[rows] == first).tolist():  # inside then: its way out
        k = start
        keep[k] = False
        while (
            k + 1 < rows.shape[0]
            and m.op[rows[k + 1]] == m.op[rows[k]]
            and m.t[rows[k + 1]] == m.t[rows[k]] + 1
        ):
            k += 1
            keep[k] = False
    return rows[keep]


def zone_incursions(
    table: pd.DataFrame,
    zones: Sequence[Zone],
    *,
    crs: str,
    max_examples: int = 10,
    steps: Motions | None = None,
    lead: int | None = None,
) -> ZoneReport:
    """Count the steps in which an airborne drone is inside an active zone, from positions.

    A drone flies the straight segment between its positions at ``t`` and ``t + 1``. It
    is inside a zone during step ``t`` when ``t`` is in the zone's window ``[start,
    end)`` and some point of that segment within the altitude band ``[lower_m,
    upper_m]`` is at most ``margin_m`` from the zone's shape, horizontally, in ``crs``
    (docs/model.md section 9). The distance is computed exactly, not sampled. The
    announcement is not looked at: a drone inside a zone announced after its take-off
    is inside all the same, unless ``lead`` is given.

    With ``lead`` (the steps an in-flight replan needs to reach a drone), a zone
    announced at step ``T`` counts only the steps from ``T + lead`` on, and not the way
    out of a drone already inside it at ``T + lead``: the steps inside from ``T + lead``
    on, one after the other without a break, of a drone inside at ``T + lead``. What is
    counted then is a drone that enters the zone after ``T + lead`` (or comes back). A
    zone without an announcement counts every step, as without ``lead``.

    Parameters
    ----------
    table
        A schedule table (columns of :data:`skylanes.schedule.COLUMNS`).
    zones
        The zones (:func:`skylanes.zones.load_zones`).
    crs
        The projected CRS of the table's ``x, y`` (the schedule records it).
    max_examples
        How many incursions to describe.
    steps
        ``motions(table)``, when the caller has it already.
    lead
        The replanning lead in steps (``None``: every step inside counts).
    """
    m = motions(table) if steps is None else steps
    hit_rows: list[IntArray] = []
    hit_zone: list[IntArray] = []
    for k, zone in enumerate(zones):
        rows = _zone_hits(m, zone, crs)
        if lead is not None and zone.announce is not None:
            rows = _after_lead(m, rows, zone.announce + lead)
        hit_rows.append(rows)
        hit_zone.append(np.full(rows.shape[0], k, dtype=np.int64))
    rows = np.concatenate(hit_rows) if hit_rows else np.empty(0, dtype=np.int64)
    which = np.concatenate(hit_zone) if hit_zone else np.empty(0, dtype=np.int64)
    unique, first = np.unique(rows, return_index=True)  # (airborne rows: one per op and step)
    order = np.lexsort((m.t[unique], m.op[unique]))[:max_examples]
    examples = [
        {
            "operation": m.op_names[m.op[unique[i]]],
            "t": int(m.t[unique[i]]),
            "zone": zones[int(which[first[i]])].id,
        }
        for i in order
    ]
    return ZoneReport(
        zones=len(zones),
        airborne_steps=int(m.t.shape[0]),
        zone_incursions=int(unique.shape[0]),
        examples=examples,
    )
