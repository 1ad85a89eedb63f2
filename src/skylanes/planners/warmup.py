"""The fast planner's kernels, compiled (or loaded) before anything is timed.

The planner's kernels are compiled by numba on their first call after an install, and
cached on disk for the processes after it (:mod:`skylanes._numba`). :func:`warm_up`
makes that first call on a scratch airspace of the graph, so that neither the compile
nor the load from the cache falls inside the first request's planning time: the
simulator (:func:`skylanes.sim.simulate`) calls it before it plans (the service's
start-up makes a warm-up of its own, which also decides and releases).
:func:`kernels_cached` tells beforehand whether the compile is still to come, for a
line that says so.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

from skylanes.airspace import CompiledAirspace
from skylanes.planners import _fast_kernel as fk
from skylanes.planners.fast import fast_plan, hop_table_of
from skylanes.requests import GroupRequest, MaxFlight

if TYPE_CHECKING:
    from skylanes.airspace import HoverPolicy
    from skylanes.graph.unit import UnitGraph
    from skylanes.planners.fast import Clocks
    from skylanes.requests import Semantics

__all__ = ["COMPILING", "kernels_cached", "warm_up"]

logger = logging.getLogger(__name__)

COMPILING = "compiling the planner's kernels (first run only, about {seconds} s)..."
"""The line to show before a :func:`warm_up` that compiles (``seconds``: a rough figure)."""

FIRST_COMPILE_SECONDS = 20
"""About how long the first compile of the planner's kernels takes, for :data:`COMPILING`."""


def kernels_cached() -> bool:
    """Whether the planner's main kernels are in numba's cache for the current sources.

    ``False`` on the first run after an install (or an edit of a kernel module): the next
    :func:`warm_up` compiles them.
    """
    return fk.kernels_cached()


def compiling_message() -> str:
    """:data:`COMPILING` with its rough figure filled in."""
    return COMPILING.format(seconds=FIRST_COMPILE_SECONDS)


def warm_up(
    unit: UnitGraph,
    *,
    hover: HoverPolicy = "reserved",
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
) -> float:
    """Plan and allocate one flight on a scratch airspace of ``unit``.

    What the simulator times for each request: the kernels it calls are then compiled
    (first run) or loaded from the cache, with the argument types they get there, and the
    graph's hop table is built (:func:`~skylanes.planners.fast.hop_table_of`). Nothing of
    it reaches any other airspace.

    Parameters
    ----------
    unit
        The flight graph that will be planned on.
    hover, semantics, clocks
        As the planning to come.

    Returns
    -------
    float
        The seconds it took.
    """
    t0 = time.perf_counter()
    if not kernels_cached():
        logger.info(compiling_message())
    hop_table_of(unit)
    if unit.n_edges:
        a, b = int(unit.edge_src[0]), int(unit.edge_dst[0])
        request = GroupRequest(((a,), (b,)), 1, (MaxFlight(0, 1, 8),), operation_id="warm-up")
        scratch = CompiledAirspace(unit, hover=hover)
        fast_plan(scratch, request, semantics=semantics, clocks=clocks, allocate=True)
    seconds = time.perf_counter() - t0
    logger.debug("the planner's kernels ready in %.1f s", seconds)
    return seconds
