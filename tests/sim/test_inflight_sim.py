"""The simulator with in-flight replanning: zones in the run, deviations, lost links."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from skylanes.conformance import ConformanceSettings
from skylanes.errors import ParameterError
from skylanes.requests import GroupRequest
from skylanes.schedule import schedule_table
from skylanes.sim import InFlightOptions, PlannerOptions, StreamRequest, simulate
from skylanes.sim.outputs import verify_result, write_run
from skylanes.verify import check_kinematics, zone_incursions
from tests.zones.helpers import LOCAL, grid, square

GRID = grid("grid:6x6:10")
KEYS = {
    "affected",
    "rerouted",
    "diverted",
    "holding",
    "landed",
    "cancelled",
    "after_holding",
    "inside_at_announce",
    "extra_delay_s_mean",
    "replan_batch_seconds",
    "replan_ms_max",
}
OUTCOME_KEYS = {"affected", "rerouted", "diverted", "holding", "landed", "cancelled"}


def traffic(seed: int, n: int = 40, span: float = 30.0) -> list[StreamRequest]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        a, b = (int(v) for v in rng.choice(GRID.n_vertices, size=2, replace=False))
        arrival = float(rng.uniform(0, span))
        req = GroupRequest(((a,), (b,)), int(np.ceil(arrival)), operation_id=f"op{k}")
        out.append(StreamRequest(k, arrival, req))
    return out


def checked(result, lead: int) -> dict:
    checks = verify_result(GRID, result)
    assert checks["violations"] == 0, checks["violation_examples"]
    assert checks["kinematics_ok"]
    table = schedule_table(GRID, result.trajectories)
    assert check_kinematics(table, unit=GRID, d=GRID.d).ok
    if result.zones:
        assert checks["zone_incursions"] == 0, checks["zone_incursion_examples"]
        again = zone_incursions(table, list(result.zones), crs=LOCAL, lead=lead)
        assert again.zone_incursions == 0
    return checks


def announced(seed: int) -> tuple[list, int]:
    """Two zones announced at random steps of the run, and a random lead."""
    rng = np.random.default_rng(100 + seed)
    zones = []
    for k in range(2):
        x, y = (int(v) for v in rng.integers(0, 4, size=2))
        at = int(rng.integers(3, 20))
        box = square(f"z{k}", 10 * x + 2, 10 * y + 2, 10 * x + 18, 10 * y + 18)
        zones.append(dataclasses.replace(box, start=at, end=at + 15, announce=at))
    return zones, int(rng.integers(1, 4))


def run(seed: int):
    zones, lead = announced(seed)
    opts = InFlightOptions(lead=lead)
    return simulate(GRID, traffic(seed), PlannerOptions(), zones=zones, inflight=opts), lead


@pytest.mark.parametrize("seed", range(4))
def test_zones_announced_during_the_run_are_rerouted_around(seed: int) -> None:
    res, lead = run(seed)
    summary = res.summary()
    assert set(summary["disruption"]) == KEYS
    assert set(summary["deviations"]) == OUTCOME_KEYS
    d = summary["disruption"]
    changed = sum(d[k] for k in OUTCOME_KEYS - {"affected"})
    assert d["affected"] >= changed
    checked(res, lead)
    # every version is listed, every flight's first is its approval
    versions = res.versions
    assert versions is not None
    first = versions.groupby("operation_id")["outcome"].first()
    assert (first == "approved").all()
    assert int((versions["version"] > 0).sum()) >= changed


def test_what_the_flights_a_zone_left_holding_became_is_counted() -> None:
    zones, lead = announced(20)
    opts = InFlightOptions(lead=lead)
    res = simulate(
        GRID, traffic(20, n=90, span=20.0), PlannerOptions(), zones=zones, inflight=opts
    )
    d = res.summary()["disruption"]
    assert d["holding"] >= 1
    assert sum(d["after_holding"].values()) == d["holding"]
    versions = res.versions
    assert versions is not None
    zone = versions[versions["cause"] == "zone"]
    held = set(zone.loc[zone["outcome"] == "holding", "operation_id"])
    last = versions[versions["operation_id"].isin(held)].groupby("operation_id")["outcome"].last()
    assert d["after_holding"] == {k: int((last == k).sum()) for k in d["after_holding"]}
    assert d["after_holding"]["holding"] < d["holding"]  # retried: some went on
    checked(res, lead)


def test_the_zones_of_those_runs_do_cross_flights() -> None:
    assert sum(run(seed)[0].inflight["disruption"]["rerouted"] for seed in range(4)) > 0


def test_without_announced_zones_nothing_changes() -> None:
    plain = simulate(GRID, traffic(7), PlannerOptions())
    tracked = simulate(GRID, traffic(7), PlannerOptions(), inflight=InFlightOptions())
    assert {k: v.path() for k, v in plain.trajectories.items()} == {
        k: v.path() for k, v in tracked.trajectories.items()
    }
    assert tracked.inflight["disruption"]["affected"] == 0


@pytest.mark.parametrize("seed", range(3))
def test_every_flight_deviates_once_and_is_replanned_from_where_it_is(seed: int) -> None:
    opts = InFlightOptions(lead=2, deviations=1.0, seed=seed)
    res = simulate(GRID, traffic(seed), PlannerOptions(), inflight=opts)
    dev = res.summary()["deviations"]
    assert set(dev) == OUTCOME_KEYS
    assert dev["affected"] > 0
    assert res.summary()["disruption"]["affected"] == 0
    checked(res, 2)
    versions = res.versions
    assert versions is not None
    assert versions["rejoined"].any()
    # seeded: the same run twice
    again = simulate(GRID, traffic(seed), PlannerOptions(), inflight=opts)
    assert again.summary()["deviations"] == dev


def test_a_lost_link_past_the_threshold_holds_then_is_replanned() -> None:
    opts = InFlightOptions(
        lead=1, comm_loss=1.0, seed=3, conformance=ConformanceSettings(comm_loss_s=2.0)
    )
    res = simulate(GRID, traffic(3, n=30), PlannerOptions(), inflight=opts)
    dev = res.summary()["deviations"]
    assert dev["affected"] > 0
    assert dev["holding"] > 0
    checked(res, 1)
    versions = res.versions
    assert versions is not None
    held = set(versions.loc[versions["outcome"] == "holding", "operation_id"])
    after = versions[versions["operation_id"].isin(held) & (versions["version"] >= 2)]
    assert len(after) > 0  # replanned again once the link was back


def test_replanned_runs_are_written_and_pass_the_independent_checks(tmp_path) -> None:
    zone = dataclasses.replace(square("z", 12, 12, 38, 38), start=10, end=30, announce=10)
    opts = InFlightOptions(lead=2, deviations=0.3, comm_loss=0.2, seed=1)
    res = simulate(GRID, traffic(5), PlannerOptions(), zones=[zone], inflight=opts)
    summary, paths = write_run(GRID, traffic(5), res, tmp_path)
    assert summary["violations"] == 0 and summary["zone_incursions"] == 0
    assert summary["lead"] == 2
    assert paths["versions"].is_file()
    import pandas as pd

    assert len(pd.read_parquet(paths["versions"])) == len(res.versions)


def test_bad_in_flight_settings_are_refused() -> None:
    for bad in ({"deviations": 1.5}, {"comm_loss": -0.1}, {"lead": 0}, {"lead": 11}, {"hold": -1}):
        with pytest.raises(ParameterError):
            InFlightOptions(**bad)
    with pytest.raises(ParameterError):
        simulate(GRID, traffic(1), PlannerOptions(planner="paper"), inflight=InFlightOptions())
    with pytest.raises(ParameterError):
        simulate(GRID, traffic(1), PlannerOptions(workers=2), inflight=InFlightOptions())


def test_the_versions_table_holds_each_versions_trajectory_and_cause() -> None:
    zone = dataclasses.replace(square("z", 12, 12, 38, 38), start=10, end=30, announce=10)
    opts = InFlightOptions(lead=2, deviations=0.3, seed=1)
    res = simulate(GRID, traffic(5), PlannerOptions(), zones=[zone], inflight=opts)
    v = res.versions
    assert v is not None
    for op, history in res.histories.items():
        rows = v[v["operation_id"] == op].sort_values("version")
        assert rows["version"].tolist() == [x.number for x in history.versions]
        for row, version in zip(rows.to_dict("records"), history.versions, strict=True):
            tr = version.trajectory
            assert list(row["vertices"]) == tr.vertices.tolist()
            assert list(row["ground"]) == tr.ground_flags.tolist()
            assert row["take_off"] == tr.t0
            if version.number == 0:
                assert pd.isna(row["cause"]) and pd.isna(row["step"])
            else:
                assert row["cause"] in {"zone", "telemetry", "comm_loss", "hold"}
                assert row["step"] <= row["since"]
    causes = set(v["cause"].dropna())
    assert {"zone", "telemetry"} <= causes
    zoned = v[v["cause"] == "zone"]
    assert (zoned["step"] == 10).all()  # planned when the zone was announced
