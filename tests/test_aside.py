"""Compiling a kernel in a second process (``skylanes._aside``) and the search's types."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numba
import pytest

from skylanes._numba import JIT_DISABLED
from skylanes.airspace import CompiledAirspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import _fast_kernel as fk
from skylanes.planners.fast import fast_plan
from skylanes.planners.warmup import search_arguments, warm_up_request
from skylanes.requests import GroupRequest, MaxFlight

pytestmark = pytest.mark.skipif(JIT_DISABLED, reason="nothing is compiled without the JIT")

UNIT = build_unit_graph(load_map("grid:3x4:15"), 10.0)

_ASIDE = textwrap.dedent(
    """
    import logging, sys
    import numpy as np
    from skylanes._aside import compile_aside
    from skylanes._numba import cached
    from skylanes.airspace._blockstore import touched_size

    logging.basicConfig(level=logging.WARNING, stream=sys.stdout)
    size = np.zeros(4, dtype=np.int64)
    ptr = np.arange(5, dtype=np.int64)
    idx = np.arange(4, dtype=np.int32)
    res = np.arange(3, dtype=np.int64)
    args = (size, ptr, idx, res) if sys.argv[1] == "right" else (size, ptr, idx, 1.5)
    before = cached(touched_size)
    done = compile_aside(touched_size, args).wait()
    print("before", before, "done", done, "after", cached(touched_size))
    if done:
        touched_size(*args)
        hits = sum(touched_size.stats.cache_hits.values())
        misses = sum(touched_size.stats.cache_misses.values())
        print("hits", hits, "misses", misses)
    """
)


def _run(tmp_path, which):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    out = subprocess.run(
        [sys.executable, "-c", _ASIDE, which],
        capture_output=True,
        text=True,
        env=env,
        check=True,
        timeout=600,
    )
    return out.stdout


def test_a_kernel_compiled_aside_is_loaded_from_the_cache(tmp_path):
    out = _run(tmp_path, "right")
    assert "before False done True after True" in out
    assert "hits 1 misses 0" in out  # loaded, not compiled again


def test_a_failed_compile_aside_is_told_and_leaves_the_kernel_to_this_process(tmp_path):
    out = _run(tmp_path, "wrong")  # (no touched_size for a float)
    assert "before False done False after False" in out
    assert "compiling touched_size aside failed (exit status 1)" in out


@pytest.mark.parametrize("hover", ["free", "reserved"])
@pytest.mark.parametrize("semantics", ["paper", "skylanes"])
@pytest.mark.parametrize("clocks", ["greedy", "certified", "pareto"])
def test_the_search_is_compiled_aside_for_the_types_fast_plan_gives_it(
    monkeypatch, hover, semantics, clocks
):
    """Else a first run would compile the search twice (aside, then here for other types)."""
    given: list[tuple[object, ...]] = []
    real = fk.search

    def spy(*args):
        given.append(tuple(numba.typeof(a) for a in args))
        return real(*args)

    air = CompiledAirspace(UNIT, hover=hover)
    request = warm_up_request(UNIT)
    wanted = tuple(
        numba.typeof(a) for a in search_arguments(air, request, semantics=semantics, clocks=clocks)
    )
    monkeypatch.setattr(fk, "search", spy)
    fast_plan(air, request, semantics=semantics, clocks=clocks, allocate=True)
    other = GroupRequest(((0, 1), (5,), (11, 10)), 2, (MaxFlight(0, 2, 40),), operation_id="b")
    fast_plan(air, other, semantics=semantics, clocks=clocks)
    fast_plan(air, GroupRequest(((3,), (8,)), 3, operation_id="c"), semantics=semantics)
    assert len(given) >= 3
    assert all(types == wanted for types in given)


def test_a_cancelled_compile_aside_leaves_no_child():
    import numpy as np

    from skylanes._aside import compile_aside
    from skylanes.airspace._blockstore import touched_size

    args = (
        np.zeros(4, dtype=np.int64),
        np.arange(5, dtype=np.int64),
        np.arange(4, dtype=np.int32),
        np.arange(3, dtype=np.int64),
    )
    aside = compile_aside(touched_size, args)
    assert aside is not None
    child = aside._child
    assert child is not None
    aside.cancel()
    assert child.poll() is not None  # stopped and reaped
    assert aside.wait() is False  # nothing left to wait for


def test_the_warm_up_plans_only_once_the_search_compiled_aside(monkeypatch):
    """First run: the child starts, the airspace's kernels meanwhile, then the plan."""
    import skylanes.planners.warmup as wu

    events: list[object] = []
    real_aside, real_exercise, real_plan = wu.compile_aside, wu.exercise_airspace, wu.fast_plan

    def aside(kernel, args):
        started = real_aside(kernel, args)
        events.append(("aside", kernel.py_func.__name__))
        real_wait = started.wait

        def wait(timeout=None):
            done = real_wait(timeout)
            events.append(("waited", done))
            return done

        started.wait = wait
        return started

    def exercise(scratch, request):
        events.append("exercise")
        real_exercise(scratch, request)

    def plan(*args, **kwargs):
        events.append("plan")
        return real_plan(*args, **kwargs)

    monkeypatch.setattr(wu, "cached", lambda kernel: False)  # (as on a first run)
    monkeypatch.setattr(wu, "compile_aside", aside)
    monkeypatch.setattr(wu, "exercise_airspace", exercise)
    monkeypatch.setattr(wu, "fast_plan", plan)
    wu.warm_up(UNIT, hover="reserved", semantics="skylanes")
    assert events == [("aside", "search"), "exercise", ("waited", True), "plan"]
