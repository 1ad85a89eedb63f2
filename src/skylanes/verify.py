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
    import pandas as pd

    from skylanes.graph.unit import UnitGraph
    from skylanes.plans import Plan, Visit
    from skylanes.requests import GroupRequest, Semantics
    from skylanes.trajectory import Trajectory

__all__ = [
    "KinematicsReport",
    "Motions",
    "SeparationReport",
    "check_kinematics",
    "check_plan",
    "check_separation",
    "motions",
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
