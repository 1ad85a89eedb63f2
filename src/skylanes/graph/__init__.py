"""The flight graph: OpenStreetMap roads -> spatial graph -> unit graph -> conflict sets.

Examples
--------
>>> from skylanes.graph import build_unit_graph, graph_stats, load_map
>>> unit = build_unit_graph(load_map("grid:2x2:20"), d=10)
>>> graph_stats(unit).unit_edges
16
"""

from __future__ import annotations

from skylanes.graph.io import (
    load_graph,
    open_flight_graph,
    save_graph,
    unit_graph_geojson,
    write_geojson,
)
from skylanes.graph.maps import DEFAULT_MAP, EMBEDDED_MAPS, load_map
from skylanes.graph.spatial import SpatialGraph, spatial_graph_from_segments
from skylanes.graph.stats import GraphStats, graph_stats
from skylanes.graph.unit import EPS, UnitGraph, build_unit_graph, compute_conflicts

__all__ = [
    "DEFAULT_MAP",
    "EMBEDDED_MAPS",
    "EPS",
    "GraphStats",
    "SpatialGraph",
    "UnitGraph",
    "build_unit_graph",
    "compute_conflicts",
    "graph_stats",
    "load_graph",
    "load_map",
    "open_flight_graph",
    "save_graph",
    "spatial_graph_from_segments",
    "unit_graph_geojson",
    "write_geojson",
]
