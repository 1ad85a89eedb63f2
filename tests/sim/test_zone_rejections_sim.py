"""The simulator and ``skylanes simulate`` count the rejections a search makes for zones."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from skylanes.cli import main
from skylanes.graph import save_graph
from skylanes.requests import Deadline, Dwell, GroupRequest
from skylanes.sim import PlannerOptions, StreamRequest, simulate, write_requests
from tests.planners.test_zone_rejections import CORNER, EAST, GRID, WALL_30, WEST, vertex_at


def stream() -> list[StreamRequest]:
    return [
        # across the wall before it ends, with a deadline it cannot wait for: the zone
        StreamRequest(0, 0.5, GroupRequest(((WEST,), (EAST,)), 1, (Deadline(1, 20),), "wall1")),
        # a deadline no way can meet, wall or not: the time constraints
        StreamRequest(1, 1.5, GroupRequest(((WEST,), (EAST,)), 2, (Deadline(1, 4),), "tight")),
        # after the wall: approved
        StreamRequest(2, 2.5, GroupRequest(((WEST,), (EAST,)), 30, operation_id="late")),
    ]


@pytest.mark.parametrize(("planner", "workers"), [("fast", 1), ("fast", 2), ("paper", 1)])
def test_rejections_by_zone_are_counted_and_named(planner, workers):
    opts = PlannerOptions(planner=planner, hover="reserved", workers=workers)
    res = simulate(GRID, stream(), opts, zones=[WALL_30, CORNER])
    rec = res.records.set_index("operation_id")
    assert rec.loc["wall1", "reason"] == "zone" and rec.loc["wall1", "rejection_zones"] == "wall"
    assert rec.loc["tight", "reason"] == "constraint"
    assert pd.isna(rec.loc["tight", "rejection_zones"])
    assert bool(rec.loc["late", "admitted"])
    s = res.summary()
    assert s["rejections"] == {"zone": 1, "constraint": 1}
    assert s["zone_rejections"] == {"wall": 1}


def test_simulate_cli_counts_rejections_by_zone(tmp_path, capsys):
    graph = save_graph(GRID, tmp_path / "grid.npz")
    zones = tmp_path / "zones.geojson"
    doc = {"type": "FeatureCollection", "features": [WALL_30.to_geojson(), CORNER.to_geojson()]}
    zones.write_text(json.dumps(doc), encoding="utf-8")
    requests = tmp_path / "requests.parquet"
    write_requests(stream(), requests)
    out = tmp_path / "run"
    argv = ["simulate", str(graph), "--requests", str(requests), "--zones", str(zones)]
    code = main([*argv, "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["rejections"] == {"zone": 1, "constraint": 1}
    assert summary["zone_rejections"] == {"wall": 1}
    assert json.loads((out / "summary.json").read_text())["zone_rejections"] == {"wall": 1}
    code = main([*argv, "--out", str(tmp_path / "run2")])
    text = capsys.readouterr().out
    assert code == 0
    assert "zone 1" in text and "constraint 1" in text and "wall 1" in text


def test_planning_ahead_tells_zone_rejections_apart_as_the_sequential_run():
    """Planned ahead in one round, the second request would be told apart on an empty
    airspace (the wall alone keeps it out); in arrival order the first request's drone
    hovers over the east vertex and keeps it out with or without the wall: the reason
    is the time constraints in both runs."""
    north_of_east = vertex_at(40, 30)
    hover = GroupRequest(
        ((north_of_east,), (EAST,), (north_of_east,)),
        0,
        (Dwell(1, 60, ground=False),),
        "hover",
        horizon=100,
    )
    late = GroupRequest(((WEST,), (EAST,)), 2, (Deadline(1, 20),), "across")
    items = [StreamRequest(0, 0.5, hover), StreamRequest(1, 0.6, late)]
    reasons = {}
    for workers in (1, 2):
        opts = PlannerOptions(planner="fast", hover="reserved", workers=workers)
        res = simulate(GRID, items, opts, zones=[WALL_30])
        rec = res.records.set_index("operation_id")
        assert bool(rec.loc["hover", "admitted"])
        reasons[workers] = rec.loc["across", "reason"]
    assert reasons == {1: "constraint", 2: "constraint"}
