"""skylanes: collision-free drone trajectories for UAS Traffic Management.

skylanes implements "Generalized Path Planning for UTM Systems With a Space-Time Graph"
(the paper) and the model of ``docs/model.md``: a flight graph built from
OpenStreetMap roads, cut into unit edges of at most ``d`` metres, with static conflict
sets (PRUNE-RULE) between the resources drones use during one time step.

Examples
--------
>>> from skylanes.graph import build_unit_graph, load_map
>>> spatial = load_map("grid:3x3:25")
>>> unit = build_unit_graph(spatial, d=10.0)
>>> unit.n_vertices, unit.n_edges
(33, 72)
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
