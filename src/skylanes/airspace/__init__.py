"""The space-time airspace: which resources are in use at every step, and by whom.

Resources are those of the unit graph (directed unit edges ``0 .. E-1``, hover points
``E + v``). Allocating a trajectory marks its resources in use at their steps and, through
the static conflict sets, *blocks* every resource that conflicts with them (the paper's
PRUNE-GRAPH). A resource is available at ``t`` when nothing in use at ``t`` conflicts
with it, i.e. when its block count is zero. Counts, not bits, so releasing one operation
never frees what another still blocks.

Hover policy (docs/model.md section 3): ``"reserved"`` (default) makes a hovering drone use
``h(v)`` like any other resource; ``"free"`` is the paper's model, where hover points are
neither checked nor allocated.

The airspace holds a rolling horizon: :meth:`Airspace.advance` drops the steps before
``now``, so memory stays proportional to the traffic still in flight.

The package holds two twins of one model: :class:`Airspace` (:mod:`.plain`, dicts per
step, the reference) and :class:`CompiledAirspace` (:mod:`.compiled`, numba arrays, what
the fast planner, the simulator and the service use). They share every rule and differ
only in the storage hooks named in :data:`~skylanes.airspace.plain.STORAGE_HOOKS`.

Examples
--------
>>> from skylanes.graph import build_unit_graph, load_map
>>> from skylanes.trajectory import Trajectory
>>> unit = build_unit_graph(load_map("grid:1x2:20"), d=10)
>>> air = Airspace(unit)
>>> air.allocate("op1", Trajectory(0, [0, 2, 1]))
>>> air.available(unit.find_edge(0, 2), 0), air.available(unit.find_edge(0, 2), 1)
(False, True)
>>> air.release("op1")
>>> air.available(unit.find_edge(0, 2), 0)
True
"""

from __future__ import annotations

from skylanes.airspace.compiled import CompiledAirspace
from skylanes.airspace.plain import STORAGE_HOOKS, Airspace, HoverPolicy
from skylanes.errors import AllocationError, UnknownOperationError

__all__ = [
    "STORAGE_HOOKS",
    "Airspace",
    "AllocationError",
    "CompiledAirspace",
    "HoverPolicy",
    "UnknownOperationError",
]
