"""Synthetic grid maps ``grid:ROWSxCOLS:SPACING_M``."""

from __future__ import annotations

import re

import numpy as np

from skylanes.errors import MapFormatError
from skylanes.graph.spatial import SpatialGraph

GRID_RE = re.compile(r"^grid:(\d+)x(\d+):([-+]?\d+(?:\.\d+)?)$")
MAX_GRID_VERTICES = 50_000_000


def is_grid_spec(source: str) -> bool:
    """Whether ``source`` is meant as a grid spec (starts with ``grid:``)."""
    return source.startswith("grid:")


def grid_graph(spec: str) -> SpatialGraph:
    """Build the rectangular street grid described by ``grid:ROWSxCOLS:SPACING_M``.

    Vertex ``(r, c)`` has index ``r * COLS + c`` and coordinates ``(c * s, r * s, 0)``;
    streets join horizontal and vertical neighbours.

    Examples
    --------
    >>> g = grid_graph("grid:2x3:50")
    >>> g.n_vertices, g.n_edges
    (6, 7)
    """
    m = GRID_RE.match(spec.strip())
    if m is None:
        msg = (
            f"malformed grid spec {spec!r}: expected grid:ROWSxCOLS:SPACING_M, e.g. grid:20x20:100"
        )
        raise MapFormatError(msg)
    rows, cols, spacing = int(m.group(1)), int(m.group(2)), float(m.group(3))
    if rows < 1 or cols < 1 or rows * cols < 2:
        msg = f"grid {spec!r} needs at least two vertices (ROWS, COLS >= 1)"
        raise MapFormatError(msg)
    if rows * cols > MAX_GRID_VERTICES:
        msg = f"grid {spec!r} has more than {MAX_GRID_VERTICES:,} vertices"
        raise MapFormatError(msg)
    if spacing <= 0:
        msg = f"grid spacing must be positive, got {spacing:g} in {spec!r}"
        raise MapFormatError(msg)
    idx = np.arange(rows * cols, dtype=np.int64).reshape(rows, cols)
    rr, cc = np.divmod(np.arange(rows * cols, dtype=np.int64), cols)
    xyz = np.column_stack([cc * spacing, rr * spacing, np.zeros(rows * cols)])
    u = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    v = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    geom = np.empty((2 * u.shape[0], 3))
    geom[0::2], geom[1::2] = xyz[u], xyz[v]
    return SpatialGraph(
        node_xyz=xyz,
        node_osmid=np.full(rows * cols, -1, dtype=np.int64),
        edge_u=u,
        edge_v=v,
        edge_osmid=np.full(u.shape[0], -1, dtype=np.int64),
        geom_ptr=np.arange(0, 2 * u.shape[0] + 1, 2, dtype=np.int64),
        geom_xyz=geom,
        crs=None,
        source=spec,
    )
