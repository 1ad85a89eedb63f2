"""A small simulation with one zone, written as ``skylanes simulate`` writes it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import pytest

from skylanes.schedule import read_schedule
from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate
from skylanes.sim.outputs import write_run
from tests.zones.helpers import grid, square

if TYPE_CHECKING:
    from pathlib import Path

    import pandas as pd

MAP = "grid:8x8:20"
ZONE_START = 40
# over the middle of the grid, from step 40 to 400, known from the beginning
ZONE = square("closure", 55, 55, 85, 85, start=ZONE_START, end=400, reason="crane")


@dataclass(frozen=True)
class Run:
    folder: Path
    table: pd.DataFrame


@pytest.fixture(scope="session")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    unit = grid(MAP)
    stream = generate_requests(
        unit, WorkloadConfig(rate=0.5, duration=120, groups=2, group_size=2, seed=3)
    )
    result = simulate(unit, stream, PlannerOptions(planner="fast"), zones=[ZONE])
    folder = tmp_path_factory.mktemp("run")
    summary, paths = write_run(unit, stream, result, folder, extra={"map": MAP, "d": unit.d})
    assert summary["violations"] == 0 and summary["zone_incursions"] == 0
    table, _ = read_schedule(paths["schedule"])
    assert table["operation_id"].nunique() >= 20
    return Run(folder, table)


def in_the_air(table: pd.DataFrame, step: int) -> set[str]:
    """The operations between take-off and landing at ``step`` (from the schedule)."""
    span = table.groupby("operation_id")["t"].agg(["min", "max"])
    return set(span.index[(span["min"] <= step) & (step < span["max"])])
