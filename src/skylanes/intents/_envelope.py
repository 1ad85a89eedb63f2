"""The 4D envelope of a trajectory: time-segmented volumes that contain it with a margin.

A drone's position between two integer steps is the linear interpolation of its positions
at them (docs/model.md section 6). The envelope cuts the trajectory's time into pieces
and gives each piece one volume: the 2D path of the piece grown by the margin (shapely's
buffer, made a little larger so that its polygonal arcs lie outside the true circle),
without holes, times the piece's height range grown by the margin, over the piece's time
window. Every position of the piece then lies in the volume with the margin to spare.

How finely time is cut is chosen per trajectory: as finely as the vertex budget allows
(up to ``max_substeps`` pieces per step), and coarser, several steps per piece, only when
one piece per step would already need more vertices than the budget.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import shapely
from shapely.geometry import Polygon

from skylanes.errors import ParameterError

if TYPE_CHECKING:
    from collections.abc import Iterator

__all__ = [
    "MAX_SUBSTEPS",
    "MAX_VERTICES",
    "QUAD_SEGS",
    "TOLERANCE_M",
    "Envelope",
    "EnvelopeVolume",
    "envelope",
]

FloatArray = npt.NDArray[np.float64]

MAX_VERTICES = 10_000
"""Most polygon vertices an operational intent may have (ASTM F3548's ``OiMaxVertices``)."""
MAX_SUBSTEPS = 8
"""The finest cut in time, in pieces per step, unless told otherwise."""
TOLERANCE_M = 0.01
"""Added to the margin on every side: the geodesic edges F3548 reads between the
polygon's vertices and the rounding of coordinates stay far inside it (F3548 asks
intersections to be computed to 1 cm)."""
QUAD_SEGS = (2, 3, 4)
"""The arcs' resolutions tried: a quarter circle in 2, 3 or 4 segments. Fewer vertices
per volume leave room for finer pieces; more hug the circle closer."""
_SIMPLIFY_M = 0.01
"""How far a piece of several steps may move its path when it is simplified (straight
runs lose their inner points); added to the margin of those pieces."""


@dataclass(frozen=True, eq=False)
class EnvelopeVolume:
    """One volume of an envelope, in the trajectory's projected CRS and its height datum.

    Attributes
    ----------
    polygon
        The horizontal outline, without holes, margin included.
    z_low, z_high
        The height range, margin included, in the positions' own datum (the graph's ``z``).
    t_start, t_end
        The time window ``[t_start, t_end]`` in steps (fractions of a step when pieces are
        shorter than a step).
    """

    polygon: Polygon
    z_low: float
    z_high: float
    t_start: float
    t_end: float

    @property
    def n_vertices(self) -> int:
        """Vertices of the outline (its closing point not counted)."""
        return len(self.polygon.exterior.coords) - 1

    @property
    def area_m2(self) -> float:
        """The outline's area."""
        return float(self.polygon.area)


@dataclass(frozen=True, eq=False)
class Envelope:
    """A set of volumes that contains a trajectory, with its measures of tightness.

    Attributes
    ----------
    volumes
        The volumes, in time order.
    margin_m
        The margin every position keeps from the volume's boundary, horizontally and
        vertically (``d / 2``).
    t_start, t_end
        The trajectory's first and last instant, in steps.
    pieces_per_step
        How finely time was cut for the moving parts: pieces per moving step on average
        when at least 1 (every step gets ``m`` or ``m + 1``), ``1 / k`` (``k`` steps per
        piece) when less. Stationary runs (hovers and ground stops at one place) are always
        one piece each.
    quad_segs
        The arcs' resolution (segments per quarter circle).
    """

    volumes: tuple[EnvelopeVolume, ...]
    margin_m: float
    t_start: float
    t_end: float
    pieces_per_step: float
    quad_segs: int

    @property
    def n_vertices(self) -> int:
        """Vertices of all outlines together (what F3548's limit counts)."""
        return sum(v.n_vertices for v in self.volumes)

    @property
    def volume_m2_steps(self) -> float:
        """The envelope's size: the sum of area times duration over its volumes."""
        return sum(v.area_m2 * (v.t_end - v.t_start) for v in self.volumes)

    @property
    def swept_m2_steps(self) -> float:
        """The trajectory's own swept volume: its margin disk's area times its duration.

        The least size any envelope can have: at every instant it must hold the disk of
        radius ``margin_m`` around the drone.
        """
        return math.pi * self.margin_m**2 * (self.t_end - self.t_start)

    @property
    def ratio(self) -> float:
        """:attr:`volume_m2_steps` over :attr:`swept_m2_steps` (1 would be a perfect fit)."""
        swept = self.swept_m2_steps
        return self.volume_m2_steps / swept if swept > 0 else math.nan


@dataclass(frozen=True)
class _Runs:
    """The steps of a trajectory as maximal runs of stationary and of moving steps."""

    starts: npt.NDArray[np.int64]
    ends: npt.NDArray[np.int64]
    moving: npt.NDArray[np.bool_]


def _runs(xyz: FloatArray) -> _Runs:
    n = xyz.shape[0] - 1
    moves = (xyz[1:] != xyz[:-1]).any(axis=1)
    cuts = np.flatnonzero(moves[1:] != moves[:-1]) + 1
    starts = np.concatenate([[0], cuts]).astype(np.int64)
    ends = np.concatenate([cuts, [n]]).astype(np.int64)
    return _Runs(starts, ends, moves[starts])


def _grown(margin: float, quad_segs: int) -> float:
    """The buffer distance whose polygonal arcs stay outside the circle of ``margin``."""
    return margin / math.cos(math.pi / (4 * quad_segs))


def _outlines(
    paths: npt.NDArray[np.object_],
    originals: npt.NDArray[np.object_],
    distance: float,
    arcs: _Arcs,
) -> npt.NDArray[np.object_]:
    """The buffers of ``paths``, without holes, that keep ``originals`` ``arcs.margin`` inside.

    GEOS rounds the number of segments of a join to the nearest whole number (a join can
    cut a little deeper than a chord of the nominal resolution) and simplifies its input
    a little; a vertex within 1 mm of the one before it is dropped. The clearance of every
    outline is then measured, and the outlines that fall short are buffered again, farther
    by the shortfall.
    """
    grow = np.full(paths.shape[0], distance)
    shapes = shapely.buffer(paths, grow, quad_segs=arcs.quad_segs)
    for _ in range(_GROW_ROUNDS):
        shapes = np.array(
            [Polygon(p.exterior) if p.interiors else p for p in shapes.tolist()], dtype=object
        )
        # GEOS leaves some vertices a hair apart, which WGS84 coordinates would merge
        shapes = np.asarray(
            shapely.remove_repeated_points(shapes, tolerance=_REPEATED_M), dtype=object
        )
        clearance = shapely.distance(shapely.get_exterior_ring(shapes), originals)
        short = np.flatnonzero(clearance < arcs.margin)
        if short.size == 0:
            return shapes
        grow[short] += (arcs.margin - clearance[short]) / math.cos(math.pi / 4) + 1e-6
        shapes[short] = shapely.buffer(paths[short], grow[short], quad_segs=arcs.quad_segs)
    msg = "an outline could not be grown to its margin"  # pragma: no cover - GEOS bug
    raise AssertionError(msg)


_GROW_ROUNDS = 8
_REPEATED_M = 1e-3


def _volumes(
    polygons: npt.NDArray[np.object_],
    z: tuple[FloatArray, FloatArray],
    times: tuple[FloatArray, FloatArray],
    margin: float,
) -> Iterator[EnvelopeVolume]:
    z_lo, z_hi = z
    t_lo, t_hi = times
    for i, poly in enumerate(polygons.tolist()):
        yield EnvelopeVolume(
            poly,
            float(z_lo[i]) - margin,
            float(z_hi[i]) + margin,
            float(t_lo[i]),
            float(t_hi[i]),
        )


@dataclass(frozen=True)
class _Arcs:
    """The margin around the path and the arcs' resolution."""

    margin: float
    quad_segs: int


def _fine(
    xyz: FloatArray, t0: int, runs: _Runs, substeps: npt.NDArray[np.int64], arcs: _Arcs
) -> list[EnvelopeVolume]:
    """Stationary runs as one disk each, moving step ``i`` cut into ``substeps[i]`` pieces."""
    out: list[tuple[float, EnvelopeVolume]] = []
    margin, quad_segs = arcs.margin, arcs.quad_segs
    grown = _grown(margin, quad_segs)
    still = ~runs.moving
    if still.any():
        a, b = runs.starts[still], runs.ends[still]
        centres = shapely.points(xyz[a, :2])
        disks = _outlines(centres, centres, grown, arcs)
        zs = xyz[a, 2]
        vols = _volumes(disks, (zs, zs), (t0 + a.astype(float), t0 + b.astype(float)), margin)
        out.extend((float(s), v) for s, v in zip(a.tolist(), vols, strict=True))
    steps = _moving_steps(runs)
    if steps.size:
        # piece j of k of a step runs over the fractions [j / k, (j + 1) / k] of it
        step = np.repeat(steps, substeps)
        k = np.repeat(substeps, substeps).astype(np.float64)
        j = np.arange(step.shape[0]) - np.repeat(np.cumsum(substeps) - substeps, substeps)
        f0, f1 = j / k, (j + 1) / k
        p, q = xyz[step], xyz[step + 1]
        a_pos = p + f0[:, None] * (q - p)  # the positions at the cuts, interpolated linearly
        b_pos = p + f1[:, None] * (q - p)
        lines = shapely.linestrings(np.stack([a_pos[:, :2], b_pos[:, :2]], axis=1))
        shapes = _outlines(lines, lines, grown, arcs)
        z_lo = np.minimum(a_pos[:, 2], b_pos[:, 2])
        z_hi = np.maximum(a_pos[:, 2], b_pos[:, 2])
        start = step + f0
        vols = _volumes(shapes, (z_lo, z_hi), (t0 + start, t0 + step + f1), margin)
        out.extend((float(s), v) for s, v in zip(start.tolist(), vols, strict=True))
    out.sort(key=lambda item: item[0])
    return [v for _, v in out]


def _moving_steps(runs: _Runs) -> npt.NDArray[np.int64]:
    """The steps of the moving runs, in order."""
    parts = [
        np.arange(s, e, dtype=np.int64)
        for s, e in zip(runs.starts[runs.moving], runs.ends[runs.moving], strict=True)
    ]
    return np.concatenate([np.zeros(0, dtype=np.int64), *parts])


def _coarse(
    xyz: FloatArray, t0: int, runs: _Runs, steps_per_piece: int, arcs: _Arcs
) -> list[EnvelopeVolume]:
    """Stationary runs as one disk each, moving runs in pieces of ``steps_per_piece``."""
    margin, quad_segs = arcs.margin, arcs.quad_segs
    bounds: list[tuple[int, int]] = []
    for s, e, moving in zip(
        runs.starts.tolist(), runs.ends.tolist(), runs.moving.tolist(), strict=True
    ):
        if not moving:
            bounds.append((s, e))
            continue
        cuts = [*range(s, e, steps_per_piece), e]
        bounds.extend(itertools.pairwise(cuts))
    grown = _grown(margin + _SIMPLIFY_M, quad_segs)
    paths, originals = [], []
    for a, b in bounds:
        pts = xyz[a : b + 1, :2]
        if (pts == pts[0]).all():
            paths.append(shapely.points(pts[0]))
            originals.append(paths[-1])
        else:
            line = shapely.linestrings(pts)
            # noded and dissolved: GEOS buffers a path that doubles back on itself wrongly
            simple = shapely.simplify(line, _SIMPLIFY_M, preserve_topology=False)
            paths.append(shapely.union_all(simple))
            originals.append(line)
    shapes = _outlines(
        np.array(paths, dtype=object), np.array(originals, dtype=object), grown, arcs
    )
    z_lo = np.array([xyz[a : b + 1, 2].min() for a, b in bounds])
    z_hi = np.array([xyz[a : b + 1, 2].max() for a, b in bounds])
    t_lo = np.array([t0 + a for a, _ in bounds], dtype=np.float64)
    t_hi = np.array([t0 + b for _, b in bounds], dtype=np.float64)
    return list(_volumes(shapes, (z_lo, z_hi), (t_lo, t_hi), margin))


def _fine_costs(xyz: FloatArray, runs: _Runs, quad_segs: int) -> tuple[int, npt.NDArray[np.int64]]:
    """Vertices of the fine cut: those of the disks, and those of one piece of each step.

    A disk has ``4 q`` vertices, a piece that moves horizontally ``4 q + 2`` (a stadium),
    one that only climbs or descends ``4 q``.
    """
    steps = _moving_steps(runs)
    horizontal = (xyz[steps + 1, :2] != xyz[steps, :2]).any(axis=1)
    disks = 4 * quad_segs * int((~runs.moving).sum())
    return disks, np.where(horizontal, 4 * quad_segs + 2, 4 * quad_segs).astype(np.int64)


def _substeps(
    costs: npt.NDArray[np.int64], budget: int, max_substeps: int
) -> npt.NDArray[np.int64] | None:
    """Pieces per moving step: as many as the budget allows, spread evenly.

    Every step gets ``m`` pieces, the most that fit (at most ``max_substeps``), and what is
    left of the budget gives one piece more to steps spread evenly over the flight.
    ``None`` when not even one piece per step fits.
    """
    n = costs.shape[0]
    total = int(costs.sum())
    m = max_substeps if total == 0 else min(max_substeps, budget // total)
    if m < 1:
        return None
    out = np.full(n, m, dtype=np.int64)
    if m < max_substeps and n:
        extra = min(n, (budget - m * total) // int(costs.max()))
        if extra:
            out[(np.arange(extra) * n) // extra] += 1
    return out


def _coarse_ladder(n: int) -> Iterator[int]:
    k = 2
    while k < n:
        yield k
        k = k * 3 // 2 if k >= 4 else k + 1
    yield max(n, 2)


def _candidates(
    xyz: FloatArray, t0: int, margin: float, max_vertices: int, max_substeps: int
) -> Iterator[tuple[float, int, list[EnvelopeVolume]]]:
    runs = _runs(xyz)
    for q in QUAD_SEGS:
        disks, costs = _fine_costs(xyz, runs, q)
        substeps = _substeps(costs, max_vertices - disks, max_substeps)
        if substeps is not None:
            vols = _fine(xyz, t0, runs, substeps, _Arcs(margin, q))
            if sum(v.n_vertices for v in vols) <= max_vertices:
                mean = float(substeps.mean()) if substeps.size else float(max_substeps)
                yield mean, q, vols
                continue
        for k in _coarse_ladder(xyz.shape[0] - 1):
            vols = _coarse(xyz, t0, runs, k, _Arcs(margin, q))
            if sum(v.n_vertices for v in vols) <= max_vertices:
                yield 1.0 / k, q, vols
                break


def envelope(
    xyz: npt.ArrayLike,
    t0: int,
    margin_m: float,
    *,
    max_vertices: int = MAX_VERTICES,
    max_substeps: int = MAX_SUBSTEPS,
) -> Envelope:
    """The tightest envelope of a trajectory within a vertex budget.

    Parameters
    ----------
    xyz
        ``(n + 1, 3)`` positions at the steps ``t0 .. t0 + n``, in metres in a projected
        CRS; the drone moves in a straight line at constant speed between two of them.
    t0
        The first step.
    margin_m
        The distance every position keeps from each volume's boundary, horizontally and
        vertically (``d / 2``); :data:`TOLERANCE_M` is added to it.
    max_vertices
        The most polygon vertices all volumes may have together.
    max_substeps
        The finest cut in time, in pieces per step.

    Returns
    -------
    Envelope
        Of the arcs' resolutions in :data:`QUAD_SEGS`, each with its finest cut in time
        that fits the budget, the one of least size (area times duration). A trajectory
        of one position (no step) gets one disk over ``[t0, t0 + 1]``.

    Raises
    ------
    ParameterError
        Positions that are not an ``(n + 1, 3)`` array of finite numbers, a margin that is
        not positive, a budget below 16 vertices or a ``max_substeps`` below 1, or a
        trajectory that even one volume per run cannot hold within the budget.

    Examples
    --------
    >>> env = envelope([[0, 0, 0], [10, 0, 0], [20, 0, 0], [20, 0, 0]], 5, 5.0)
    >>> len(env.volumes), env.pieces_per_step, env.t_start, env.t_end
    (17, 8.0, 5.0, 8.0)
    >>> round(env.ratio, 2)
    1.13
    """
    pos = _positions(xyz)
    if not (isinstance(margin_m, int | float) and math.isfinite(margin_m) and margin_m > 0):
        msg = f"the margin must be a positive number of metres, got {margin_m!r}"
        raise ParameterError(msg)
    if isinstance(max_vertices, bool) or not isinstance(max_vertices, int) or max_vertices < 16:
        msg = f"max_vertices must be an integer of at least 16, got {max_vertices!r}"
        raise ParameterError(msg)
    if isinstance(max_substeps, bool) or not isinstance(max_substeps, int) or max_substeps < 1:
        msg = f"max_substeps must be a positive integer, got {max_substeps!r}"
        raise ParameterError(msg)
    margin = float(margin_m) + TOLERANCE_M
    t_end = float(t0 + pos.shape[0] - 1)
    if pos.shape[0] == 1:  # one position: the step it is at
        pos = np.vstack([pos, pos])
        t_end = float(t0 + 1)
    best: Envelope | None = None
    for pieces, q, vols in _candidates(pos, t0, margin, max_vertices, max_substeps):
        found = Envelope(tuple(vols), float(margin_m), float(t0), t_end, pieces, q)
        if best is None or found.volume_m2_steps < best.volume_m2_steps:
            best = found
    if best is None:
        msg = (
            f"a trajectory of {pos.shape[0] - 1} steps cannot be enclosed in "
            f"{max_vertices:,} vertices"
        )
        raise ParameterError(msg)
    return best


def _positions(xyz: npt.ArrayLike) -> FloatArray:
    try:
        pos = np.asarray(xyz, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        msg = f"positions must be numbers: {exc}"
        raise ParameterError(msg) from exc
    if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 1:
        msg = f"positions must have shape (n + 1, 3), got {pos.shape}"
        raise ParameterError(msg)
    if not np.isfinite(pos).all():
        msg = "positions must be finite"
        raise ParameterError(msg)
    return np.ascontiguousarray(pos)
