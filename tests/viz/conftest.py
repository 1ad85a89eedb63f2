"""A small simulation with one zone, written as ``skylanes simulate`` writes it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import pytest

from skylanes.requests import Dwell, GroupRequest
from skylanes.schedule import read_schedule
from skylanes.sim import (
    InFlightOptions,
    PlannerOptions,
    StreamRequest,
    WorkloadConfig,
    generate_requests,
    simulate,
)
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
    # a stop in the air and one on the ground at a corner of the grid, on the way across
    corner, far = 0, unit.n_vertices - 1
    for k, dwell in enumerate((Dwell(1, 6, ground=False), Dwell(1, 6, ground=True))):
        groups = ((far,), (corner,), (far,))
        request = GroupRequest(groups, 10 + k, (dwell,), operation_id=f"stop-{k}")
        stream.append(StreamRequest(1000 + k, 9.5 + k, request))
    result = simulate(unit, stream, PlannerOptions(planner="fast"), zones=[ZONE])
    folder = tmp_path_factory.mktemp("run")
    summary, paths = write_run(unit, stream, result, folder, extra={"map": MAP, "d": unit.d})
    assert summary["violations"] == 0 and summary["zone_incursions"] == 0
    table, _ = read_schedule(paths["schedule"])
    assert table["operation_id"].nunique() >= 20
    assert {"stop-0", "stop-1"} <= set(table["operation_id"])
    return Run(folder, table)


REPLANNED_MAP = "grid:6x6:10"
ANNOUNCE = 10
# over the middle of the grid, announced at step 10 while flights cross it
STORM = dataclasses.replace(
    square("storm", 12, 12, 38, 38), start=ANNOUNCE, end=30, announce=ANNOUNCE, reason="storm"
)


@dataclass(frozen=True)
class Replanned:
    folder: Path
    table: pd.DataFrame
    versions: pd.DataFrame


@pytest.fixture(scope="session")
def replanned_run(tmp_path_factory: pytest.TempPathFactory) -> Replanned:
    """A run with a zone announced in flight (and deviations): flights rerouted."""
    import numpy as np
    import pandas as pd

    unit = grid(REPLANNED_MAP)
    rng = np.random.default_rng(5)
    stream = []
    for k in range(40):
        a, b = (int(v) for v in rng.choice(unit.n_vertices, size=2, replace=False))
        arrival = float(rng.uniform(0, 30))
        request = GroupRequest(((a,), (b,)), int(np.ceil(arrival)), operation_id=f"op{k}")
        stream.append(StreamRequest(k, arrival, request))
    opts = InFlightOptions(lead=2, deviations=0.3, seed=1)
    result = simulate(unit, stream, PlannerOptions(), zones=[STORM], inflight=opts)
    folder = tmp_path_factory.mktemp("replanned")
    extra = {"map": REPLANNED_MAP, "d": unit.d}
    summary, paths = write_run(unit, stream, result, folder, extra=extra)
    assert summary["violations"] == 0 and summary["zone_incursions"] == 0
    assert summary["disruption"]["rerouted"] > 0
    table, _ = read_schedule(paths["schedule"])
    return Replanned(folder, table, pd.read_parquet(paths["versions"]))


def kinds_at(table: pd.DataFrame, step: int) -> dict[str, int]:
    """How many drones fly, hover and stand on the ground at ``step`` (from the schedule)."""
    out = {"moving": 0, "hovering": 0, "grounded": 0}
    for _, rows in table.groupby("operation_id"):
        here = rows[rows["t"] == step]
        after = rows[rows["t"] == step + 1]
        if here.empty or after.empty:
            continue
        if not bool(here["airborne"].iloc[0]):
            out["grounded"] += 1
        elif int(here["vertex"].iloc[0]) == int(after["vertex"].iloc[0]):
            out["hovering"] += 1
        else:
            out["moving"] += 1
    return out


def in_the_air(table: pd.DataFrame, step: int) -> set[str]:
    """The operations between take-off and landing at ``step`` (from the schedule)."""
    span = table.groupby("operation_id")["t"].agg(["min", "max"])
    return set(span.index[(span["min"] <= step) & (step < span["max"])])
