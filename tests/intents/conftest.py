from __future__ import annotations

import pytest

from skylanes.graph import build_unit_graph, load_map
from tests.conftest import small_osm_xml


@pytest.fixture(scope="session")
def small_map(tmp_path_factory):
    path = tmp_path_factory.mktemp("map") / "small.osm"
    path.write_text(small_osm_xml(), encoding="utf-8")
    return path


@pytest.fixture(scope="session")
def small_unit(small_map):
    return build_unit_graph(load_map(small_map), d=10)


@pytest.fixture(scope="session")
def small_simulation(small_unit):
    """A short simulation on the small map (the paper's planner: nothing to compile)."""
    from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate

    stream = generate_requests(small_unit, WorkloadConfig(rate=0.2, duration=60, seed=3))
    return simulate(small_unit, stream, PlannerOptions(planner="paper"))


@pytest.fixture(scope="session")
def schedule_file(small_unit, small_simulation, tmp_path_factory):
    from skylanes.schedule import schedule_table, write_schedule

    table = schedule_table(small_unit, small_simulation.trajectories)
    path = tmp_path_factory.mktemp("sim") / "schedule.parquet"
    return write_schedule(table, path, crs=small_unit.crs, d=small_unit.d)
