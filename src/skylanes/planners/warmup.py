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

import numpy as np

from skylanes._aside import Aside, compile_aside
from skylanes._numba import JIT_DISABLED, cached
from skylanes.airspace import CompiledAirspace
from skylanes.planners import _fast_kernel as fk
from skylanes.planners.fast import (
    LABELS_KEPT,
    MAX_LABELS,
    _air,
    _encode,
    _graph,
    _labels,
    _scratch,
    fast_plan,
    hop_table_of,
)
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from skylanes.airspace import HoverPolicy
    from skylanes.graph.unit import UnitGraph
    from skylanes.planners.fast import Clocks
    from skylanes.requests import Semantics

__all__ = [
    "COMPILING",
    "exercise_airspace",
    "kernels_cached",
    "search_arguments",
    "search_aside",
    "warm_up",
    "warm_up_request",
]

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


def warm_up_request(unit: UnitGraph) -> GroupRequest:
    """The request of the warm-ups: the first unit edge, one ``MaxFlight`` clock."""
    a, b = int(unit.edge_src[0]), int(unit.edge_dst[0])
    return GroupRequest(((a,), (b,)), 1, (MaxFlight(0, 1, 8),), operation_id="warm-up")


def search_aside(
    scratch: CompiledAirspace,
    request: GroupRequest,
    *,
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
) -> Aside | None:
    """Compile the search in a second process if the cache lacks it (first run only).

    The search is most of the planner's first compile: in a child process
    (:func:`skylanes._aside.compile_aside`) it compiles while this process compiles the
    airspace's kernels. The argument types are those :func:`fast_plan` gives it for
    ``request`` on ``scratch`` (:func:`search_arguments`; it makes the bitmap). Until
    :meth:`Aside.wait` returns, the caller must not plan (the child alone compiles the
    search and the helpers it calls). ``None`` when the search is cached or no child
    could start.
    """
    if JIT_DISABLED or cached(fk.search):
        return None
    args = search_arguments(scratch, request, semantics=semantics, clocks=clocks)
    return compile_aside(fk.search, args)


def search_arguments(
    scratch: CompiledAirspace,
    request: GroupRequest,
    *,
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
) -> tuple[object, ...]:
    """Arguments of the types :func:`fast_plan` gives the search for ``request``.

    Made without the search's bounds (tables of zeros of the same type) and with a
    window of one step: what :func:`search_aside` sends is their types only.
    """
    unit = scratch.unit
    enc = _encode(request)
    k = len(enc.group_ptr) - 1
    # (the bounds as lower_bounds_pair_from_table makes them: C-contiguous int64 tables)
    bound = np.zeros((k, unit.n_vertices), dtype=np.int64)
    t_s = request.earliest_departure
    opts = fk.Options(t_s, t_s + 1, semantics == "skylanes", clocks == "pareto", MAX_LABELS)
    width = fk.REF + max(len(enc.mf_start), 1)
    labels = _labels(width, LABELS_KEPT // width)
    scratch_ = fk.Scratch(_scratch(unit, k), labels)
    return (_graph(unit), _air(scratch), enc, fk.Bounds(bound, bound), opts, scratch_)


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
    it reaches any other airspace. On a first run the search compiles in a second
    process (:func:`search_aside`) while this one compiles the airspace's kernels.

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
    if unit.n_edges:
        request = warm_up_request(unit)
        scratch = CompiledAirspace(unit, hover=hover)
        aside = search_aside(scratch, request, semantics=semantics, clocks=clocks)
        try:
            hop_table_of(unit)
            if aside is not None:  # meanwhile: the airspace's kernels (no search)
                exercise_airspace(scratch, request)
        except BaseException:
            if aside is not None:
                aside.cancel()
            raise
        if aside is not None:
            aside.wait()
        fast_plan(scratch, request, semantics=semantics, clocks=clocks, allocate=True)
    else:
        hop_table_of(unit)
    seconds = time.perf_counter() - t0
    logger.debug("the planner's kernels ready in %.1f s", seconds)
    return seconds


def exercise_airspace(scratch: CompiledAirspace, request: GroupRequest) -> None:
    """Allocate, check and release a flight along ``request``'s first leg on ``scratch``.

    The airspace's kernels that planning and its allocations call, without the search:
    what a first run compiles while the search compiles aside. ``scratch`` is left as
    it was found.
    """
    (a,), (b,) = request.groups[0][:1], request.groups[1][:1]
    t = max(scratch.now, request.earliest_departure)
    trajectory = Trajectory(t, np.array([a, b]), np.zeros(1, dtype=bool))
    scratch.fits(trajectory)
    scratch.allocate("warm-up exercise", trajectory)
    scratch.release("warm-up exercise")
