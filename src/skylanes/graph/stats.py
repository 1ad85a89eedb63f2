"""Summary statistics of a unit graph (``skylanes graph-stats``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from skylanes.graph.unit import UnitGraph

__all__ = ["GraphStats", "graph_stats"]


@dataclass(frozen=True)
class GraphStats:
    """Sizes of a flight graph.

    ``mean_conflicts`` and ``max_conflicts`` count, per directed unit edge, the *other*
    resources (unit edges and hover points) it conflicts with.
    """

    spatial_vertices: int
    spatial_edges: int
    unit_vertices: int
    unit_edges: int
    max_out_degree: int
    mean_out_degree: float
    total_length_m: float
    mean_conflicts: float
    max_conflicts: int
    bbox_m: tuple[float, float]
    build_seconds: float

    def to_dict(self) -> dict[str, Any]:
        """The statistics as a JSON-ready dict."""
        out = asdict(self)
        out["bbox_m"] = list(self.bbox_m)
        return out


def graph_stats(unit: UnitGraph, *, build_seconds: float | None = None) -> GraphStats:
    """Compute the :class:`GraphStats` of ``unit``.

    Examples
    --------
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> s = graph_stats(build_unit_graph(load_map("grid:1x2:20"), d=10))
    >>> s.unit_vertices, s.unit_edges, s.max_out_degree, s.bbox_m
    (3, 4, 2, (20.0, 0.0))
    """
    deg = np.diff(unit.out_ptr)
    per_edge = np.diff(unit.conflict_ptr[: unit.n_edges + 1]) - 1
    span = unit.xyz.max(axis=0) - unit.xyz.min(axis=0) if unit.n_vertices else np.zeros(3)
    return GraphStats(
        spatial_vertices=unit.spatial_vertices,
        spatial_edges=unit.spatial_edges,
        unit_vertices=unit.n_vertices,
        unit_edges=unit.n_edges,
        max_out_degree=int(deg.max()) if deg.size else 0,
        mean_out_degree=round(float(deg.mean()), 4) if deg.size else 0.0,
        total_length_m=round(unit.total_length_m, 3),
        mean_conflicts=round(float(per_edge.mean()), 4) if per_edge.size else 0.0,
        max_conflicts=int(per_edge.max()) if per_edge.size else 0,
        bbox_m=(round(float(span[0]), 3), round(float(span[1]), 3)),
        build_seconds=round(unit.build_seconds if build_seconds is None else build_seconds, 4),
    )
