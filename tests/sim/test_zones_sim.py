"""The simulator with zones: each in force from its announcement, incursions counted."""

from __future__ import annotations

import json

import pytest

from skylanes.cli import main
from skylanes.graph import save_graph
from skylanes.requests import Deadline, GroupRequest
from skylanes.sim import PlannerOptions, StreamRequest, simulate
from skylanes.sim.outputs import verify_result
from tests.planners.test_zones import EAST, GRID, MIDDLE, WEST, no_blocked_use
from tests.zones.helpers import square

ZONE = square("mid", 15, 15, 25, 25, start=3, end=40, announce=2)


def stream():
    return [
        # approved before the announcement: flies through the middle at steps 2 and 3
        # (the zone starts at 3)
        StreamRequest(0, 0.5, GroupRequest(((WEST,), (EAST,)), 1, operation_id="before")),
        # planned after it: a detour
        StreamRequest(1, 2.5, GroupRequest(((WEST,), (EAST,)), 3, operation_id="after")),
        # into the middle before the zone ends: refused at once, by the zone
        StreamRequest(
            2, 3.5, GroupRequest(((WEST,), (MIDDLE,)), 4, (Deadline(1, 30),), operation_id="in")
        ),
    ]


@pytest.mark.parametrize(("planner", "workers"), [("fast", 1), ("fast", 2), ("paper", 1)])
def test_zones_take_effect_at_their_announcement(planner, workers):
    opts = PlannerOptions(planner=planner, hover="reserved", workers=workers)
    res = simulate(GRID, stream(), opts, zones=[ZONE])
    rec = res.records.set_index("operation_id")
    assert rec.loc["before", "landing"] == 5  # the straight line, planned before
    assert rec.loc["after", "landing"] == 3 + 6  # two steps of detour
    assert not rec.loc["in", "admitted"] and rec.loc["in", "reason"] == "zone"
    s = res.summary()
    assert s["zones"] == 1 and s["rejections"] == {"zone": 1}
    checks = verify_result(GRID, res)
    # the flight approved before keeps its plan: its steps in the zone are counted
    assert checks["zone_incursions"] == 1
    assert {e["operation"] for e in checks["zone_incursion_examples"]} == {"before"}
    air_zones = [z.id for z in res.zones]
    assert air_zones == ["mid"]


def test_without_the_announcement_nothing_enters():
    early = square("mid", 15, 15, 25, 25, start=3, end=40)  # known from the start
    res = simulate(GRID, stream(), PlannerOptions(planner="fast"), zones=[early])
    assert verify_result(GRID, res)["zone_incursions"] == 0
    from skylanes.airspace import Airspace

    air = Airspace(GRID)
    air.add_zone(early)
    assert all(no_blocked_use(air, tr) for tr in res.trajectories.values())


def test_simulate_cli_with_zones(tmp_path, capsys):
    graph = save_graph(GRID, tmp_path / "grid.npz")
    zones = tmp_path / "zones.geojson"
    doc = {"type": "FeatureCollection", "features": [ZONE.to_geojson()]}
    zones.write_text(json.dumps(doc), encoding="utf-8")
    requests = tmp_path / "requests.parquet"
    from skylanes.sim import write_requests

    write_requests(stream(), requests)
    out = tmp_path / "run"
    argv = ["simulate", str(graph), "--requests", str(requests), "--zones", str(zones)]
    code = main([*argv, "--out", str(out), "--json", "--lead", "1"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    # "before" is in the zone at step 3 = announce + lead: rerouted out of it at once
    assert summary["rejections"] == {"zone": 1}
    assert summary["disruption"]["affected"] == 1
    assert summary["disruption"]["inside_at_announce"] == 1
    assert summary["disruption"]["rerouted"] == 1
    assert summary["zone_incursions"] == 0 and summary["violations"] == 0
    assert json.loads((out / "summary.json").read_text())["zone_incursions"] == 0
    # the independent check reads the lead the schedule records
    schedule = str(out / "schedule.parquet")
    assert main(["verify", schedule, "--zones", str(zones), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["zone_incursions"] == 0
    # counted from the announcement itself, the way out of the zone is an incursion
    assert main(["verify", schedule, "--zones", str(zones), "--lead", "0"]) == 1
    capsys.readouterr()
    code = main([*argv[:-1], str(tmp_path / "missing.geojson"), "--out", str(out)])
    assert code == 2 and "missing.geojson" in capsys.readouterr().err
