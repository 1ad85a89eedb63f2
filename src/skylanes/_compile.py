"""Every kernel a first run calls, compiled into numba's cache ahead (``skylanes compile``).

The kernels are compiled on their first call after an install and cached on disk
(:mod:`skylanes._numba`). :func:`compile_kernels` makes those first calls on a small
built-in map, so that the first run of the demo, the simulator or the service that
follows compiles nothing; the Makefile's set-up runs it after installing.
"""

from __future__ import annotations

import logging
import tempfile
import time

import numpy as np

from skylanes.airspace import CompiledAirspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners.fast import fast_plan
from skylanes.planners.warmup import exercise_airspace, search_aside, warm_up_request
from skylanes.plans import Plan
from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate
from skylanes.sim.outputs import write_run
from skylanes.trajectory import Trajectory

__all__ = ["COMPILE_MAP", "compile_kernels"]

logger = logging.getLogger(__name__)

COMPILE_MAP = "grid:4x4:20"
"""The map :func:`compile_kernels` plans on (the kernels' types do not depend on its size)."""


def compile_kernels(map_source: str = COMPILE_MAP) -> float:
    """Compile (or load) into numba's cache the kernels a first run calls, on a small map.

    What ``skylanes demo`` and :func:`skylanes.sim.simulate` call (the flight graph's
    construction, the warm-up, planning a short stream and checking it with
    :mod:`skylanes.verify`), and what the service adds at its start: allocating on an
    airspace that merges its block lists, and the rebuild's bulk load of operations that
    hover (:meth:`~skylanes.airspace.CompiledAirspace.allocate_all`). The search compiles
    in a second process (:func:`skylanes.planners.warmup.search_aside`) while this one
    compiles the airspace's kernels, those of the bulk load included; it plans once the
    search is in the cache. Nothing is written but numba's cache.

    Parameters
    ----------
    map_source
        The map to plan on (any map :func:`skylanes.graph.load_map` reads).

    Returns
    -------
    float
        The seconds it took.
    """
    t0 = time.perf_counter()
    unit = build_unit_graph(load_map(map_source), d=10.0)
    request = warm_up_request(unit)
    scratch = CompiledAirspace(unit)
    aside = search_aside(scratch, request)  # (None once it is cached)
    try:  # meanwhile, here: the airspace's kernels that do not plan
        exercise_airspace(scratch, request)
        exercise_airspace(CompiledAirspace(unit, merge=True), request)
        (a,), (b,) = request.groups[0][:1], request.groups[1][:1]
        hovers = Trajectory(0, np.array([a, a, a, a, a, b]), np.zeros(5, dtype=bool))
        for merge in (False, True):  # the rebuild's bulk load, with a hold
            loaded = CompiledAirspace(unit, merge=merge)
            loaded.allocate_all([("hovers", hovers)])
            loaded.advance(1)
    except BaseException:
        if aside is not None:
            aside.cancel()
        raise
    if aside is not None:
        aside.wait()
    stream = generate_requests(unit, WorkloadConfig(rate=1, duration=5, groups=2, group_size=2))
    result = simulate(unit, stream, PlannerOptions(planner="fast"))  # (its warm-up first)
    with tempfile.TemporaryDirectory(prefix="skylanes-compile-") as out:
        write_run(unit, stream, result, out)
    merged = CompiledAirspace(unit, merge=True)
    plan = fast_plan(merged, request, allocate=True)
    assert isinstance(plan, Plan)  # (the airspace is empty)
    merged.fits(plan.trajectory)
    lists = merged.lists_of(plan.trajectory)  # (what the service's decision reads)
    merged.growth_bound(lists, merged.list_lengths(lists))
    merged.release(request.operation_id)
    seconds = time.perf_counter() - t0
    logger.debug("kernels compiled or loaded in %.1f s", seconds)
    return seconds
