"""Occupancy of the airspace over a window, computed from a snapshot with numpy.

The snapshot (:meth:`skylanes.airspace.CompiledAirspace.held_arrays` of the airspace and of
the overlay) is taken holding the airspace's lock shared, which costs a list of
references per operation; everything else runs after the lock is let go, so an
occupancy query never stops planning.

Two views: *streets* (every caller) counts the operations on each street (a segment of
the map, :attr:`~skylanes.graph.UnitGraph.edge_spatial`) per interval of steps, and never
tells one operation's trajectory; *resources* (authorities and admins) lists the
resources in use at each step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from skylanes.viz.viewer import street_of_resource

if TYPE_CHECKING:
    import numpy.typing as npt

    IntArray = npt.NDArray[np.int64]

__all__ = [
    "Uses",
    "resources_per_step",
    "street_of_resource",
    "streets_per_interval",
    "uses_between",
]


@dataclass(frozen=True)
class Uses:
    """Resource uses in a window: step, resource and operation index of each."""

    steps: np.ndarray
    resources: np.ndarray
    operations: np.ndarray


def uses_between(holdings: list[tuple[str, IntArray, IntArray]], first: int, last: int) -> Uses:
    """The uses of ``holdings`` at steps ``first .. last``."""
    steps, res, ops = [], [], []
    for i, (_op, times, r) in enumerate(holdings):
        if not times.size or times[-1] < first or times[0] > last:
            continue
        lo, hi = np.searchsorted(times, [first, last + 1])
        if hi > lo:
            steps.append(times[lo:hi])
            res.append(r[lo:hi])
            ops.append(np.full(hi - lo, i, dtype=np.int64))
    if not steps:
        empty = np.empty(0, dtype=np.int64)
        return Uses(empty, empty, empty)
    return Uses(np.concatenate(steps), np.concatenate(res), np.concatenate(ops))


def streets_per_interval(
    uses: Uses, streets: np.ndarray, first: int, interval: int
) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """``(interval start, streets, operations)`` per interval that has traffic.

    ``operations[j]`` is how many operations use street ``streets[j]`` during the interval
    (each counted once, however many steps or unit edges of it they fly).
    """
    if not uses.steps.size:
        return []
    bucket = (uses.steps - first) // interval
    street = streets[uses.resources]
    n_streets = int(streets.max()) + 1
    n_ops = int(uses.operations.max()) + 1
    cell = bucket * n_streets + street
    distinct = np.unique(cell * n_ops + uses.operations) // n_ops  # (cell, op) once each
    cells, counts = np.unique(distinct, return_counts=True)
    b, s = np.divmod(cells, n_streets)
    cuts = np.flatnonzero(np.diff(b)) + 1
    out = []
    for part_b, part_s, part_c in zip(
        np.split(b, cuts), np.split(s, cuts), np.split(counts, cuts), strict=True
    ):
        out.append((first + int(part_b[0]) * interval, part_s, part_c))
    return out


def resources_per_step(uses: Uses) -> list[tuple[int, np.ndarray]]:
    """``(step, resources in use, sorted)`` per step that has traffic."""
    if not uses.steps.size:
        return []
    order = np.lexsort((uses.resources, uses.steps))
    t, r = uses.steps[order], uses.resources[order]
    keep = np.ones(t.size, dtype=bool)
    keep[1:] = (t[1:] != t[:-1]) | (r[1:] != r[:-1])
    t, r = t[keep], r[keep]
    cuts = np.flatnonzero(np.diff(t)) + 1
    return [(int(pt[0]), pr) for pt, pr in zip(np.split(t, cuts), np.split(r, cuts), strict=True)]
