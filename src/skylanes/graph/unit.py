"""The unit graph ``G_u(V_u, E_u)`` and its static conflict sets (PRUNE-RULE).

Every spatial segment is cut *along its polyline* into pieces of length exactly ``d``
plus one shorter remainder at its ``v`` end (docs/model.md section 2). A piece is flown as the
straight chord between its two cut points, in one time step. Piece ``p`` gives the two
directed unit edges ``2p`` (``a -> b``) and ``2p + 1`` (``b -> a``), so the reverse of edge
``e`` is ``e ^ 1``.

Resources (docs/model.md section 3) are numbered ``0 .. E-1`` for the directed unit edges and
``E + v`` for the hover point of unit vertex ``v``. The conflict relation is stored as a
symmetric CSR matrix over resources; every resource conflicts with itself.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from skylanes.errors import ParameterError
from skylanes.graph import _kernels

if TYPE_CHECKING:
    from skylanes.graph.spatial import SpatialGraph

__all__ = ["EPS", "UnitGraph", "build_unit_graph", "compute_conflicts"]

logger = logging.getLogger(__name__)

EPS = 1e-6
"""Distance tolerance in metres (docs/model.md section 3)."""

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
Int32Array = npt.NDArray[np.int32]
BoolArray = npt.NDArray[np.bool_]


def _ro(a: npt.NDArray[np.generic]) -> npt.NDArray[np.generic]:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class UnitGraph:
    """The unit graph with its conflict sets, as read-only arrays ready for kernels.

    Attributes
    ----------
    d
        Safety distance and maximum unit-edge length, in metres.
    eps
        Distance tolerance used by the conflict rule, in metres.
    xyz
        ``(V, 3)`` unit vertex coordinates in metres (the spatial graph's CRS).
    vertex_spatial
        ``(V,)`` index of the spatial vertex a unit vertex is, ``-1`` for cut points.
    vertex_osmid
        ``(V,)`` OpenStreetMap node id, ``-1`` for cut points and synthetic vertices.
    edge_src, edge_dst
        ``(E,)`` endpoints of the directed unit edges; ``edge_src[e ^ 1] == edge_dst[e]``.
    edge_length
        ``(E,)`` chord length of each unit edge (at most ``d + eps``).
    edge_spatial
        ``(E,)`` index of the spatial segment a unit edge was cut from.
    edge_osmid
        ``(E,)`` OpenStreetMap way id of that segment (``-1`` when synthetic).
    out_ptr, out_edge
        CSR out-adjacency: the edges leaving ``v`` are ``out_edge[out_ptr[v]:out_ptr[v+1]]``,
        in increasing edge id.
    conflict_ptr, conflict_idx
        CSR conflict sets over the ``E + V`` resources, each row sorted.
    crs
        CRS of the coordinates (``None`` for synthetic maps).
    source
        Description of the map the graph was built from.
    spatial_vertices, spatial_edges, total_length_m
        Size of the spatial graph it was built from (undirected segments; metres of street).
    """

    d: float
    eps: float
    xyz: FloatArray
    vertex_spatial: IntArray
    vertex_osmid: IntArray
    edge_src: IntArray
    edge_dst: IntArray
    edge_length: FloatArray
    edge_spatial: IntArray
    edge_osmid: IntArray
    out_ptr: IntArray
    out_edge: IntArray
    conflict_ptr: IntArray
    conflict_idx: Int32Array
    crs: str | None
    source: str
    spatial_vertices: int
    spatial_edges: int
    total_length_m: float
    build_seconds: float = field(default=0.0, compare=False)

    def __post_init__(self) -> None:
        for name in (
            "xyz",
            "vertex_spatial",
            "vertex_osmid",
            "edge_src",
            "edge_dst",
            "edge_length",
            "edge_spatial",
            "edge_osmid",
            "out_ptr",
            "out_edge",
            "conflict_ptr",
            "conflict_idx",
        ):
            object.__setattr__(self, name, _ro(getattr(self, name)))

    # -- sizes ---------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        """Number of unit vertices ``|V_u|``."""
        return int(self.xyz.shape[0])

    @property
    def n_edges(self) -> int:
        """Number of directed unit edges ``|E_u|``."""
        return int(self.edge_src.shape[0])

    @property
    def n_resources(self) -> int:
        """Number of resources: directed unit edges plus one hover point per vertex."""
        return self.n_edges + self.n_vertices

    # -- navigation ----------------------------------------------------------------------
    def hover_resource(self, v: int) -> int:
        """Resource id of the hover point ``h(v)``."""
        self._check_vertex(v)
        return self.n_edges + v

    def out_edges(self, v: int) -> IntArray:
        """Ids of the unit edges leaving vertex ``v``."""
        self._check_vertex(v)
        return self.out_edge[self.out_ptr[v] : self.out_ptr[v + 1]]

    def neighbors(self, v: int) -> IntArray:
        """Heads of the unit edges leaving vertex ``v`` (one entry per edge)."""
        return self.edge_dst[self.out_edges(v)]

    def find_edge(self, u: int, v: int) -> int:
        """Id of a unit edge ``u -> v``, or ``-1`` when there is none.

        When several pieces join ``u`` and ``v`` (rare: duplicated ways), the one with the
        smallest id is returned.
        """
        self._check_vertex(v)
        out = self.out_edges(u)
        hit = out[self.edge_dst[out] == v]
        return int(hit[0]) if hit.size else -1

    def conflicts(self, resource: int) -> Int32Array:
        """The resources that conflict with ``resource`` (itself included), sorted."""
        if not 0 <= resource < self.n_resources:
            msg = f"resource {resource} out of range [0, {self.n_resources})"
            raise ParameterError(msg)
        return self.conflict_idx[self.conflict_ptr[resource] : self.conflict_ptr[resource + 1]]

    def _check_vertex(self, v: int) -> None:
        if not 0 <= v < self.n_vertices:
            msg = f"unit vertex {v} out of range [0, {self.n_vertices})"
            raise ParameterError(msg)


def _split_segments(
    spatial: SpatialGraph, d: float, eps: float
) -> tuple[FloatArray, IntArray, IntArray, IntArray, IntArray]:
    """Cut every polyline into pieces; return vertices and the undirected pieces.

    Returns ``(xyz, vertex_spatial, piece_a, piece_b, piece_edge)``.
    """
    n_nodes = spatial.n_vertices
    ptr = spatial.geom_ptr
    pts = spatial.geom_xyz
    n_seg = spatial.n_edges
    seglen = np.linalg.norm(np.diff(pts, axis=0), axis=1) if pts.shape[0] > 1 else np.zeros(0)
    seglen[ptr[1:-1] - 1] = 0.0  # no length across the jump from one polyline to the next
    cum = np.concatenate(([0.0], np.cumsum(seglen)))  # cum[j]: length up to point j
    start, last = ptr[:-1], ptr[1:] - 1
    length = cum[last] - cum[start]
    keep = length > eps
    if not keep.all():
        logger.debug("dropping %d zero-length spatial segments", int((~keep).sum()))
    n_pieces = np.where(keep, np.ceil(np.maximum(length - eps, 0.0) / d), 0).astype(np.int64)
    n_pieces[keep] = np.maximum(n_pieces[keep], 1)
    n_cuts = np.maximum(n_pieces - 1, 0)
    total_cuts = int(n_cuts.sum())

    # cut points: k * d along segment i, for k = 1 .. n_pieces[i] - 1
    cut_seg = np.repeat(np.arange(n_seg, dtype=np.int64), n_cuts)
    first_cut = np.concatenate(([0], np.cumsum(n_cuts)[:-1])) if n_seg else np.zeros(0, np.int64)
    k = np.arange(total_cuts, dtype=np.int64) - np.repeat(first_cut, n_cuts) + 1
    pos = cum[start[cut_seg]] + k * d
    j = np.searchsorted(cum, pos, side="right") - 1
    j = np.clip(j, start[cut_seg], last[cut_seg] - 1)
    frac = (pos - cum[j]) / np.where(seglen[j] > 0, seglen[j], 1.0)
    cut_xyz = pts[j] + frac[:, None] * (pts[j + 1] - pts[j])

    xyz = np.concatenate([spatial.node_xyz, cut_xyz])
    vertex_spatial = np.concatenate(
        [np.arange(n_nodes, dtype=np.int64), np.full(total_cuts, -1, dtype=np.int64)]
    )

    piece_a, piece_b = _piece_ends(spatial, keep, n_pieces, total_cuts)
    piece_edge = np.repeat(np.arange(n_seg, dtype=np.int64), n_pieces)

    # Zero-length segments and pieces (duplicate nodes, polylines that come back to a cut
    # point) join two vertex ids at one place: merge them rather than drop the link.
    chord = np.linalg.norm(xyz[piece_b] - xyz[piece_a], axis=1)
    degenerate = chord <= eps
    drop_seg = ~keep & (spatial.edge_u != spatial.edge_v)
    merge_a = np.concatenate([piece_a[degenerate], spatial.edge_u[drop_seg]])
    merge_b = np.concatenate([piece_b[degenerate], spatial.edge_v[drop_seg]])
    if merge_a.size:
        rep = _merge_vertices(xyz.shape[0], merge_a, merge_b)
        logger.debug("merging %d zero-length links between vertices", int(merge_a.size))
        piece_a, piece_b = rep[piece_a], rep[piece_b]
    good = ~degenerate & (piece_a != piece_b)
    piece_a, piece_b, piece_edge = piece_a[good], piece_b[good], piece_edge[good]
    return xyz, vertex_spatial, piece_a, piece_b, piece_edge


def _piece_ends(
    spatial: SpatialGraph, keep: BoolArray, n_pieces: IntArray, total_cuts: int
) -> tuple[IntArray, IntArray]:
    """The two end vertices of every piece of the kept segments, in segment order.

    A kept segment ``i`` is the vertex sequence ``u, cuts..., v`` of ``n_pieces[i] + 1``
    vertices; cut vertex ids are the number of spatial nodes plus a running cut index.
    """
    n_nodes = spatial.n_vertices
    # vertex sequence per kept segment: u, cuts..., v  (length n_pieces + 1)
    seq_len = np.where(keep, n_pieces + 1, 0)
    seq_ptr = np.concatenate(([0], np.cumsum(seq_len)))
    seq = np.empty(int(seq_ptr[-1]), dtype=np.int64)
    kept = np.flatnonzero(keep)
    seq[seq_ptr[kept]] = spatial.edge_u[kept]
    seq[seq_ptr[kept + 1] - 1] = spatial.edge_v[kept]
    # cut vertex ids are n_nodes + running cut index, placed between the endpoints
    inner_mask = np.ones(seq.shape[0], dtype=bool)
    inner_mask[seq_ptr[kept]] = False
    inner_mask[seq_ptr[kept + 1] - 1] = False
    seq[inner_mask] = n_nodes + np.arange(total_cuts, dtype=np.int64)

    piece_mask = np.ones(seq.shape[0], dtype=bool)
    piece_mask[seq_ptr[kept + 1] - 1] = False  # a piece starts at every element but the last
    piece_a = seq[piece_mask]
    piece_b = seq[np.flatnonzero(piece_mask) + 1]
    return piece_a, piece_b


def _merge_vertices(n: int, a: IntArray, b: IntArray) -> IntArray:
    """Representative (smallest id) of every vertex after merging the pairs ``(a, b)``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    links = coo_matrix((np.ones(a.shape[0]), (a, b)), shape=(n, n))
    n_comp, labels = connected_components(links, directed=False)
    smallest = np.full(n_comp, n, dtype=np.int64)
    np.minimum.at(smallest, labels, np.arange(n, dtype=np.int64))
    return np.asarray(smallest[labels], dtype=np.int64)


def compute_conflicts(
    xyz: FloatArray, piece_a: IntArray, piece_b: IntArray, d: float, eps: float = EPS
) -> tuple[IntArray, Int32Array]:
    """Conflict sets of the resources of a unit graph, as a symmetric CSR.

    Candidate pairs come from a k-d tree over the midpoints of pieces and the hover points
    (two objects can only be closer than ``d`` when their midpoints are within ``d`` plus
    the longest piece), then the exact 3D segment distance and the three exceptions of
    PRUNE-RULE decide (docs/model.md section 3).

    Parameters
    ----------
    xyz
        ``(V, 3)`` unit vertex coordinates.
    piece_a, piece_b
        ``(P,)`` endpoints of the undirected pieces (directed edges ``2p`` and ``2p + 1``).
    d
        Safety distance.
    eps
        Tolerance: resources conflict when closer than ``d - eps``.

    Returns
    -------
    (ptr, idx)
        CSR over the ``2P + V`` resources, rows sorted, self pairs included.
    """
    from scipy.spatial import cKDTree

    n_v = xyz.shape[0]
    n_p = piece_a.shape[0]
    mids = np.concatenate([0.5 * (xyz[piece_a] + xyz[piece_b]), xyz])
    max_len = float(np.linalg.norm(xyz[piece_b] - xyz[piece_a], axis=1).max()) if n_p else 0.0
    tree = cKDTree(mids)
    cand = tree.query_pairs(r=d + max_len, output_type="ndarray").astype(np.int64)
    src, dst = _kernels.conflict_pairs(
        np.ascontiguousarray(xyz), piece_a, piece_b, np.ascontiguousarray(cand), d, eps
    )
    return _kernels.symmetric_csr(2 * n_p + n_v, src, dst)


def build_unit_graph(spatial: SpatialGraph, d: float = 10.0, *, eps: float = EPS) -> UnitGraph:
    """Cut a spatial graph into unit edges of at most ``d`` and compute conflict sets.

    Parameters
    ----------
    spatial
        The spatial graph (metric coordinates).
    d
        Safety distance in metres: the length of a unit edge, and the conflict distance.
    eps
        Distance tolerance in metres.

    Returns
    -------
    UnitGraph

    Raises
    ------
    ParameterError
        If ``d`` is not a positive finite number, or ``eps`` is not in ``[0, d)``.

    Examples
    --------
    >>> from skylanes.graph import spatial_graph_from_segments
    >>> g = spatial_graph_from_segments([(0, 0), (25, 0)], [(0, 1)])
    >>> u = build_unit_graph(g, d=10)
    >>> [round(float(x), 6) for x in u.edge_length[::2]]
    [10.0, 10.0, 5.0]
    """
    if not (isinstance(d, int | float) and math.isfinite(d) and d > 0):
        msg = f"d must be a positive number of metres, got {d!r}"
        raise ParameterError(msg)
    if not (math.isfinite(eps) and 0 <= eps < d):
        msg = f"eps must be in [0, d), got {eps!r}"
        raise ParameterError(msg)
    d = float(d)
    t0 = time.perf_counter()
    xyz, vertex_spatial, piece_a, piece_b, piece_edge = _split_segments(spatial, d, eps)
    n_v = xyz.shape[0]
    edge_src = np.empty(2 * piece_a.shape[0], dtype=np.int64)
    edge_dst = np.empty_like(edge_src)
    edge_src[0::2], edge_src[1::2] = piece_a, piece_b
    edge_dst[0::2], edge_dst[1::2] = piece_b, piece_a
    edge_spatial = np.repeat(piece_edge, 2)
    edge_length = np.linalg.norm(xyz[edge_dst] - xyz[edge_src], axis=1)
    order = np.argsort(edge_src, kind="stable")
    out_ptr = np.zeros(n_v + 1, dtype=np.int64)
    np.cumsum(np.bincount(edge_src, minlength=n_v), out=out_ptr[1:])
    conflict_ptr, conflict_idx = compute_conflicts(xyz, piece_a, piece_b, d, eps)
    vertex_osmid = np.full(n_v, -1, dtype=np.int64)
    vertex_osmid[: spatial.n_vertices] = spatial.node_osmid
    unit = UnitGraph(
        d=d,
        eps=eps,
        xyz=xyz,
        vertex_spatial=vertex_spatial,
        vertex_osmid=vertex_osmid,
        edge_src=edge_src,
        edge_dst=edge_dst,
        edge_length=edge_length,
        edge_spatial=edge_spatial,
        edge_osmid=spatial.edge_osmid[edge_spatial],
        out_ptr=out_ptr,
        out_edge=order.astype(np.int64),
        conflict_ptr=conflict_ptr,
        conflict_idx=conflict_idx,
        crs=spatial.crs,
        source=spatial.source,
        spatial_vertices=spatial.n_vertices,
        spatial_edges=spatial.n_edges,
        total_length_m=float(spatial.edge_lengths().sum()),
        build_seconds=time.perf_counter() - t0,
    )
    logger.info(
        "unit graph of %s: %d vertices, %d directed edges, %d conflict entries in %.2f s",
        spatial.source,
        unit.n_vertices,
        unit.n_edges,
        unit.conflict_idx.shape[0],
        unit.build_seconds,
    )
    return unit
