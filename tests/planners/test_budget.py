"""The fast planner's work budget: labels over all searches, memory per search."""

from __future__ import annotations

import numpy as np
import pytest

from skylanes.airspace import CompiledAirspace
from skylanes.errors import WorkBudgetError
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import _fast_kernel as fk
from skylanes.planners import fast
from skylanes.planners.fast import WorkBudget, fast_plan
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.trajectory import Trajectory

UNIT = build_unit_graph(load_map("grid:4x4:40"), d=10.0)
HELD = 5


def _crowded() -> tuple[CompiledAirspace, GroupRequest]:
    """A goal whose hover point is held for 400 steps: Pareto labels pile up meanwhile."""
    air = CompiledAirspace(UNIT, hover="reserved")
    air.allocate("block", Trajectory(1, [HELD] * 400))
    starts = tuple(v for v in range(UNIT.n_vertices) if v != HELD)
    request = GroupRequest(
        (starts, (HELD,)), 1, (MaxFlight(0, 1, 60),), operation_id="x", horizon=500
    )
    return air, request


def _kept_bytes() -> int:
    """Bytes of the label tables this thread keeps between searches."""
    total = 0
    stack = [getattr(fast._LOCAL, "labels", None)]
    while stack:
        item = stack.pop()
        if isinstance(item, np.ndarray):
            total += item.nbytes
        elif hasattr(item, "values"):
            stack.extend(item.values())
    return total


def test_a_search_that_spends_its_labels_is_refused():
    air, request = _crowded()
    budget = WorkBudget(labels=20_000, memory=1 << 30)
    with pytest.raises(WorkBudgetError, match="work budget"):
        fast_plan(air, request, semantics="skylanes", clocks="pareto", budget=budget)
    degree = int(np.diff(UNIT.out_ptr).max())
    assert 20_000 <= budget.spent <= 20_000 + degree + 3


def test_the_searches_of_a_request_share_its_labels():
    air, request = _crowded()
    once = WorkBudget(labels=10**8, memory=1 << 30)
    assert fast_plan(air, request, semantics="skylanes", clocks="pareto", budget=once).approved
    # a draft and the plan made again of one request spend one budget
    shared = WorkBudget(labels=once.spent + once.spent // 2, memory=1 << 30)
    assert fast_plan(air, request, semantics="skylanes", clocks="pareto", budget=shared).approved
    assert shared.spent == once.spent
    with pytest.raises(WorkBudgetError):
        fast_plan(air, request, semantics="skylanes", clocks="pareto", budget=shared)


def test_a_memory_budget_caps_the_label_table():
    air, request = _crowded()
    memory = 4 << 20
    budget = WorkBudget(labels=10**8, memory=memory)
    with pytest.raises(WorkBudgetError):
        fast_plan(air, request, semantics="skylanes", clocks="pareto", budget=budget)
    row = 8 * (fk.REF + 1)
    assert budget.spent * row <= memory
    for width in (fk.REF + 1, fk.REF + 8, fk.REF + 64):
        for room in (1 << 16, 3 << 20, 100 << 20, 5 << 30):
            first, last = fast._table_rows(8 * width, room)
            assert last >= first >= 1
            # the kept table, and the last two while the last doubling copies
            peak = first if last == first else first + last + last // 2
            assert peak * 8 * width <= max(room, first * 8 * width)


def test_a_request_that_cannot_fit_is_refused_before_its_search(monkeypatch):
    def no_search(*_args, **_kwargs):
        msg = "searched"
        raise AssertionError(msg)

    monkeypatch.setattr(fk, "search", no_search)
    air = CompiledAirspace(UNIT, hover="reserved")
    groups = tuple(tuple(range(UNIT.n_vertices)) for _ in range(32))
    mfs = tuple(MaxFlight(0, 31, 1000 + i) for i in range(64))
    wide = GroupRequest(groups, 1, mfs, operation_id="w", horizon=86_400)
    with pytest.raises(WorkBudgetError, match="before its search can start"):
        fast_plan(air, wide, budget=WorkBudget(labels=10**6, memory=512 << 10))
    with pytest.raises(WorkBudgetError, match="at least"):
        fast_plan(air, wide, budget=WorkBudget(labels=50, memory=1 << 30))


def test_label_tables_are_given_back_after_a_search():
    air, request = _crowded()
    budget = WorkBudget(labels=10**8, memory=1 << 30)
    fast_plan(air, request, semantics="skylanes", clocks="pareto", budget=budget)
    assert budget.spent * (fk.REF + 1) > fast.LABELS_KEPT  # it grew a table of its own
    assert _kept_bytes() <= fast.LABELS_KEPT * 8


def test_a_budget_that_holds_changes_no_plan():
    air, request = _crowded()
    for clocks in ("greedy", "pareto"):
        free = fast_plan(air, request, semantics="skylanes", clocks=clocks)
        kept = fast_plan(
            air,
            request,
            semantics="skylanes",
            clocks=clocks,
            budget=WorkBudget(labels=10**7, memory=1 << 30),
        )
        assert free.trajectory.path() == kept.trajectory.path()
