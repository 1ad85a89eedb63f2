"""Planners: functions of (airspace, request) that return a plan or a rejection.

Every planner reads the airspace and leaves it unchanged, unless it is called with
``allocate=True``: then an approved plan is also allocated in it, in the same call. So two
planners can be compared on one airspace state without copying it, and a caller that
keeps the plan allocates it by asking for it.

* :func:`validate_path` -- VALIDATE_PATH: checks an operator's trajectory
  (:class:`~skylanes.requests.PathRequest`).
* :func:`utm_compute_path` -- UTM_COMPUTE_PATH, the paper's planner, written like its
  pseudocode: the reference. Paper semantics only; any airspace.
* :func:`fast_plan` -- the compiled search; a
  :class:`~skylanes.airspace.CompiledAirspace` only.
* :func:`baseline_plan` -- the paper's baseline: shortest legs, waiting in place.
* :func:`brute_force_plan` -- the exhaustive oracle of the tests, for small graphs. It
  returns the earliest arrival and a witness, and never allocates.
* :func:`replan` -- in-flight replanning of an approved operation (rerouted, diverted,
  holding or unchanged), with the fast planner; it changes the airspace as its answer
  says (docs/inflight.md).

The planners of waypoint-group requests take the same keywords: ``semantics`` (``"paper"``
by default, see :mod:`skylanes.requests`) and ``allocate`` (``False``).
:func:`skylanes.delivery.plan_delivery` tries the paper's delivery cases with any of them
and takes ``allocate`` too.

The ``max_flight`` clocks
-------------------------
``fast_plan(..., clocks=...)`` says how the search treats the clocks of ``max_flight``
constraints (:data:`~skylanes.planners.fast.Clocks`; without such constraints the three
give the same plans):

* ``"greedy"``: one search with the paper's greedy clocks (a later label at a vertex is
  dropped whatever its clocks). Fastest; not exact with ``max_flight``.
* ``"certified"``: the greedy search, kept when it is proven exact from the least key of
  a label a constraint cut, else searched again with Pareto labels. Exact.
* ``"pareto"``: Pareto labels from the start. Exact.

The same word names the option everywhere, each entry point with the default that fits
what it is for:

* the library, :func:`fast_plan`: ``"certified"``. One call answers one request, so it
  gives the exact answer, and pays for a second search only when the first cannot be
  proven.
* the simulator (:func:`skylanes.sim.simulate`, ``skylanes simulate --clocks``,
  ``skylanes bench --clocks``) and the sweeps of ``skylanes experiment``, which run it:
  ``"greedy"``. They reproduce the paper's figures, whose planner has greedy clocks, and
  they are measured by throughput. For an exact run, ``"pareto"`` is the cheaper of the
  two exact modes under the paper load, where most requests would be searched again.
* the USS (``skylanes serve --clocks``, ``SKYLANES_CLOCKS``): ``"greedy"``, for latency:
  a second search makes the slowest answers slower still. ``"certified"`` makes it exact.

``docs/fast-planner.md`` shows why the certified answer is exact and what each mode costs
(``benchmarks/bench_exactness.py``). The other planners take no ``clocks``: the reference
planner has the paper's greedy clocks, the baseline does not search, the oracle is exact.
"""

from __future__ import annotations

from skylanes.planners.baseline import baseline_plan
from skylanes.planners.bruteforce import brute_force_plan
from skylanes.planners.fast import CLOCKS, Clocks, fast_plan
from skylanes.planners.reference import utm_compute_path
from skylanes.planners.replan import Replanned, replan
from skylanes.planners.validate import validate_path

__all__ = [
    "CLOCKS",
    "Clocks",
    "Replanned",
    "baseline_plan",
    "brute_force_plan",
    "fast_plan",
    "replan",
    "utm_compute_path",
    "validate_path",
]
