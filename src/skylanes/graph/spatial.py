"""The spatial graph ``G(V, E)``: street segments with their polyline geometry.

A :class:`SpatialGraph` is the input of the unit-graph construction. It is undirected
(every street segment is flyable both ways, docs/model.md section 2), lives in one metric CRS
(UTM for OpenStreetMap maps), and stores every polyline from its edge's ``u`` end to its
``v`` end, as arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from skylanes.errors import ParameterError

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = ["SpatialGraph", "spatial_graph_from_segments"]

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def _frozen(a: npt.ArrayLike, dtype: type) -> npt.NDArray[np.generic]:
    arr: npt.NDArray[np.generic] = np.ascontiguousarray(a, dtype=dtype)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class SpatialGraph:
    """An undirected street graph in a metric CRS, stored as read-only arrays.

    Parameters
    ----------
    node_xyz
        ``(N, 3)`` vertex coordinates in metres.
    node_osmid
        ``(N,)`` OpenStreetMap node ids, ``-1`` for synthetic vertices.
    edge_u, edge_v
        ``(S,)`` endpoint indices of each undirected street segment.
    edge_osmid
        ``(S,)`` OpenStreetMap way id of each segment (the first one when osmnx merged
        several ways into one segment), ``-1`` for synthetic segments.
    geom_ptr
        ``(S + 1,)`` offsets into ``geom_xyz``: segment ``i`` has the polyline
        ``geom_xyz[geom_ptr[i]:geom_ptr[i + 1]]``, from ``u`` to ``v``.
    geom_xyz
        ``(K, 3)`` polyline coordinates of all segments, concatenated.
    crs
        The projected CRS of the coordinates (e.g. ``"EPSG:32617"``), ``None`` for
        synthetic maps without a geographic reference.
    source
        A human description of where the graph came from.
    """

    node_xyz: FloatArray
    node_osmid: IntArray
    edge_u: IntArray
    edge_v: IntArray
    edge_osmid: IntArray
    geom_ptr: IntArray
    geom_xyz: FloatArray
    crs: str | None = None
    source: str = "custom"

    def __post_init__(self) -> None:
        for name, dtype in (
            ("node_xyz", np.float64),
            ("node_osmid", np.int64),
            ("edge_u", np.int64),
            ("edge_v", np.int64),
            ("edge_osmid", np.int64),
            ("geom_ptr", np.int64),
            ("geom_xyz", np.float64),
        ):
            object.__setattr__(self, name, _frozen(getattr(self, name), dtype))
        n, s = self.node_xyz.shape[0], self.edge_u.shape[0]
        if self.node_xyz.ndim != 2 or self.node_xyz.shape[1] != 3:
            msg = f"node_xyz must have shape (N, 3), got {self.node_xyz.shape}"
            raise ParameterError(msg)
        if self.node_osmid.shape != (n,):
            msg = "node_osmid must have one entry per vertex"
            raise ParameterError(msg)
        if self.edge_v.shape != (s,) or self.edge_osmid.shape != (s,):
            msg = "edge_u, edge_v and edge_osmid must have the same length"
            raise ParameterError(msg)
        if self.geom_ptr.shape != (s + 1,) or self.geom_ptr[0] != 0:
            msg = "geom_ptr must have S + 1 entries starting at 0"
            raise ParameterError(msg)
        if self.geom_xyz.ndim != 2 or self.geom_xyz.shape != (int(self.geom_ptr[-1]), 3):
            msg = "geom_xyz must have shape (geom_ptr[-1], 3)"
            raise ParameterError(msg)
        if s and (np.diff(self.geom_ptr) < 2).any():
            msg = "every segment polyline needs at least two points"
            raise ParameterError(msg)
        if s and (
            self.edge_u.min() < 0
            or self.edge_v.min() < 0
            or max(self.edge_u.max(), self.edge_v.max()) >= n
        ):
            msg = "edge endpoints must be vertex indices in [0, N)"
            raise ParameterError(msg)

    @property
    def n_vertices(self) -> int:
        """Number of vertices ``|V|``."""
        return int(self.node_xyz.shape[0])

    @property
    def n_edges(self) -> int:
        """Number of undirected street segments ``|E|``."""
        return int(self.edge_u.shape[0])

    def edge_lengths(self) -> FloatArray:
        """Polyline length of every segment, in metres."""
        seg = np.linalg.norm(np.diff(self.geom_xyz, axis=0), axis=1)
        # drop the jumps between consecutive polylines
        starts = self.geom_ptr[:-1]
        cum = np.concatenate(([0.0], np.cumsum(seg)))
        ends = self.geom_ptr[1:] - 1
        return np.asarray(cum[ends] - cum[starts], dtype=np.float64)

    def geometry(self, i: int) -> FloatArray:
        """Polyline of segment ``i`` as an ``(m, 3)`` array from ``u`` to ``v``."""
        return self.geom_xyz[self.geom_ptr[i] : self.geom_ptr[i + 1]]


def spatial_graph_from_segments(
    vertices: npt.ArrayLike,
    edges: Sequence[tuple[int, int]],
    *,
    geometries: Sequence[npt.ArrayLike | None] | None = None,
    crs: str | None = None,
    source: str = "custom",
) -> SpatialGraph:
    """Build a :class:`SpatialGraph` from vertex coordinates and an edge list.

    Parameters
    ----------
    vertices
        ``(N, 2)`` or ``(N, 3)`` coordinates in metres; 2D vertices get ``z = 0``.
    edges
        Undirected segments as ``(u, v)`` vertex index pairs.
    geometries
        Optional polyline per edge (``(m, 2)`` or ``(m, 3)``, from ``u`` to ``v``,
        including both endpoints); ``None`` or a missing list means a straight segment.
    crs
        The CRS of the coordinates, if any.
    source
        Description stored with the graph.

    Returns
    -------
    SpatialGraph

    Examples
    --------
    >>> g = spatial_graph_from_segments([(0, 0), (30, 0)], [(0, 1)])
    >>> g.n_vertices, g.n_edges, float(g.edge_lengths()[0])
    (2, 1, 30.0)
    """
    xyz = _as_xyz(vertices, "vertices")
    n = xyz.shape[0]
    pairs = np.asarray(list(edges), dtype=np.int64).reshape(-1, 2)
    if geometries is not None and len(geometries) != pairs.shape[0]:
        msg = f"got {len(geometries)} geometries for {pairs.shape[0]} edges"
        raise ParameterError(msg)
    if pairs.size and (pairs.min() < 0 or pairs.max() >= n):
        msg = f"edge endpoints must be vertex indices in [0, {n})"
        raise ParameterError(msg)
    polylines: list[FloatArray] = []
    for i, (u, v) in enumerate(pairs):
        geom = None if geometries is None else geometries[i]
        if geom is None:
            polylines.append(np.stack([xyz[u], xyz[v]]))
        else:
            line = _as_xyz(geom, f"geometry of edge {i}")
            if line.shape[0] < 2:
                msg = f"geometry of edge {i} needs at least two points"
                raise ParameterError(msg)
            polylines.append(line)
    ptr = np.zeros(len(polylines) + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([p.shape[0] for p in polylines])
    geom_xyz = np.concatenate(polylines) if polylines else np.zeros((0, 3))
    return SpatialGraph(
        node_xyz=xyz,
        node_osmid=np.full(n, -1, dtype=np.int64),
        edge_u=pairs[:, 0].copy(),
        edge_v=pairs[:, 1].copy(),
        edge_osmid=np.full(pairs.shape[0], -1, dtype=np.int64),
        geom_ptr=ptr,
        geom_xyz=geom_xyz,
        crs=crs,
        source=source,
    )


def _as_xyz(points: npt.ArrayLike, what: str) -> FloatArray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        msg = f"{what} must be an array of 2D or 3D points, got shape {arr.shape}"
        raise ParameterError(msg)
    if not np.isfinite(arr).all():
        msg = f"{what} contains non-finite coordinates"
        raise ParameterError(msg)
    if arr.shape[1] == 2:
        arr = np.column_stack([arr, np.zeros(arr.shape[0])])
    return np.ascontiguousarray(arr)
