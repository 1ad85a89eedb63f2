"""Every planner has one shape: it reads the airspace, and allocates only when asked."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from skylanes.airspace import CompiledAirspace
from skylanes.delivery import DeliveryRequest, plan_delivery
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import (
    baseline_plan,
    brute_force_plan,
    fast_plan,
    utm_compute_path,
    validate_path,
)
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.trajectory import Trajectory
from skylanes.verify import check_plan
from tests.airspace.test_airspace import random_walk

UNIT = build_unit_graph(load_map("grid:3x3:20"), 10.0)
H = 40


def busy_airspace(seed: int, hover: str = "reserved") -> CompiledAirspace:
    """A compiled airspace with random background traffic (some walks are refused)."""
    rng = np.random.default_rng(seed)
    air = CompiledAirspace(UNIT, hover=hover)  # type: ignore[arg-type]
    for i in range(12):
        tr = random_walk(UNIT, rng, int(rng.integers(0, 6)), 8)
        validate_path(air, f"bg{i}", tr, allocate=True)
    assert air.n_operations >= 2
    return air


def state(air: CompiledAirspace) -> tuple[object, ...]:
    """Everything a planner could change: holders, their trajectories, every block count."""
    last = H + 20
    counts = [air.block_count(r, t) for t in range(air.now, last) for r in range(UNIT.n_resources)]
    trajectories = {op: tr.path() for op, tr in air.trajectories().items()}
    return air.operations, trajectories, air.in_use_between(air.now, last), counts


def _group_request(op: str) -> GroupRequest:
    return GroupRequest(((0, 2), (4,), (6, 8)), 1, (MaxFlight(0, 2, 30),), op, H)


def _delivery(op: str) -> DeliveryRequest:
    return DeliveryRequest(4, (0,), (0, 8), (2,), 1, 30, 60, 30, 2, op)


PLANNERS = {
    "validate_path": lambda air, op, **kw: validate_path(
        air, op, Trajectory(2, [0, 9, 9, 1]), **kw
    ),
    "utm_compute_path": lambda air, op, **kw: utm_compute_path(air, _group_request(op), **kw),
    "fast_plan greedy": lambda air, op, **kw: fast_plan(
        air, _group_request(op), clocks="greedy", **kw
    ),
    "fast_plan certified": lambda air, op, **kw: fast_plan(air, _group_request(op), **kw),
    "fast_plan pareto": lambda air, op, **kw: fast_plan(
        air, _group_request(op), clocks="pareto", **kw
    ),
    "baseline_plan": lambda air, op, **kw: baseline_plan(
        air, _group_request(op), semantics="skylanes", **kw
    ),
    "plan_delivery": lambda air, op, **kw: (
        plan_delivery(
            air, _delivery(op), lambda a, r: fast_plan(a, r, semantics="skylanes"), **kw
        ).answer
    ),
}


@pytest.mark.parametrize("name", list(PLANNERS))
def test_a_planner_leaves_the_airspace_unchanged_unless_asked_to_allocate(name):
    plan = PLANNERS[name]
    for seed in range(6):
        air = busy_airspace(seed)
        before = state(air)
        answer = plan(air, "x")
        assert state(air) == before, seed  # planned, nothing changed ...
        again = plan(air, "x", allocate=False)  # ... and the same answer twice
        assert again.approved == answer.approved
        if answer.approved:
            assert again.trajectory.path() == answer.trajectory.path()
            break
    else:
        pytest.fail(f"{name} approved nothing on six airspaces")
    allocated = plan(air, "x", allocate=True)
    assert allocated.trajectory.path() == answer.trajectory.path()
    assert air.operations == [*before[0], "x"]
    assert air.trajectories()["x"].path() == answer.trajectory.path()
    assert not air.fits(answer.trajectory)  # now it holds its own resources


@pytest.mark.parametrize("name", ["utm_compute_path", "fast_plan certified", "baseline_plan"])
def test_a_rejection_allocates_nothing_even_when_asked(name):
    air = busy_airspace(1)
    before = state(air)
    request = GroupRequest(((0,), (8,)), 1, (MaxFlight(0, 1, 2),), "x", H)  # 4 steps needed
    planner = {"utm_compute_path": utm_compute_path, "baseline_plan": baseline_plan}
    answer = planner.get(name, fast_plan)(air, request, allocate=True)
    assert not answer.approved
    assert state(air) == before


@pytest.mark.parametrize("hover", ["free", "reserved"])
def test_planners_compare_on_one_airspace_state_without_a_copy(hover):
    """The paper's planner, the fast one in each mode and the oracle, on one airspace.

    Paper semantics: the fast planner's exact modes give the oracle's arrival; its greedy
    clocks are never later than the paper's planner (under hover ``free``, the paper's
    model); every plan fits the state it was planned on.
    """
    compared = 0
    for seed in range(20):
        air = busy_airspace(seed, hover)
        before = state(air)
        request = _group_request(f"r{seed}")
        paper = utm_compute_path(air, request)
        greedy = fast_plan(air, request, clocks="greedy")
        certified = fast_plan(air, request)
        pareto = fast_plan(air, request, clocks="pareto")
        brute = brute_force_plan(air, request, max_steps=H)
        assert state(air) == before
        for answer in (paper, greedy, certified, pareto):
            if answer.approved:
                assert air.fits(answer.trajectory)
                assert check_plan(request, answer) == []
        for exact in (certified, pareto):
            assert (exact.arrival if exact.approved else None) == brute.arrival
        if hover == "free" and paper.approved:
            assert greedy.approved
            assert greedy.arrival <= paper.arrival
        compared += paper.approved and certified.approved
    assert compared >= 5


def test_the_planners_share_their_keywords():
    """``semantics`` means one thing with one default; ``allocate`` is off by default."""
    group_planners = (fast_plan, utm_compute_path, baseline_plan, brute_force_plan)
    for planner in group_planners:
        semantics = inspect.signature(planner).parameters["semantics"]
        assert semantics.kind is inspect.Parameter.KEYWORD_ONLY, planner
        assert semantics.default == "paper", planner
    for planner in (fast_plan, utm_compute_path, baseline_plan, validate_path, plan_delivery):
        allocate = inspect.signature(planner).parameters["allocate"]
        assert allocate.kind is inspect.Parameter.KEYWORD_ONLY, planner
        assert allocate.default is False, planner


def test_the_paper_planner_refuses_another_semantics():
    from skylanes.errors import InvalidRequestError

    with pytest.raises(InvalidRequestError, match="paper's semantics"):
        utm_compute_path(CompiledAirspace(UNIT), _group_request("x"), semantics="skylanes")
    with pytest.raises(InvalidRequestError, match="semantics"):
        baseline_plan(CompiledAirspace(UNIT), _group_request("x"), semantics="other")  # type: ignore[arg-type]


def test_mypy_catches_a_plain_airspace_given_to_fast_plan(tmp_path):
    from mypy import api

    snippet = tmp_path / "snippet.py"
    snippet.write_text(
        "from skylanes.airspace import Airspace, CompiledAirspace\n"
        "from skylanes.graph import UnitGraph\n"
        "from skylanes.planners import fast_plan\n"
        "from skylanes.requests import GroupRequest\n"
        "\n"
        "def plan(unit: UnitGraph, request: GroupRequest) -> None:\n"
        "    fast_plan(CompiledAirspace(unit), request)\n"
        "    fast_plan(Airspace(unit), request)\n",
        encoding="utf-8",
    )
    out, _, code = api.run(["--strict", "--no-error-summary", str(snippet)])
    assert code == 1
    errors = out.strip().splitlines()
    assert len(errors) == 1, out
    assert "snippet.py:8:" in errors[0]
    assert '"Airspace"; expected "CompiledAirspace"' in errors[0]
