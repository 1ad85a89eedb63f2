"""The Dask sweep end to end on a LocalCluster of two worker processes: the tidy table, the
graph loaded once per worker, resume after an interruption, figures, the CLI, SLURM."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING

import pandas as pd
import pytest

from skylanes.errors import ParameterError
from skylanes.experiments import load_config
from skylanes.experiments.plots import plot_results, series_columns
from skylanes.experiments.sweep import (
    METRICS,
    SlurmOptions,
    graph_loads,
    make_slurm_cluster,
    open_client,
    read_results,
    run_sweep,
)

if TYPE_CHECKING:
    from pathlib import Path

GROUPS_TOML = """
name = "tiny"
version = 3
title = "tiny sweep"
workload = "groups"
x = "rate"
map = "grid:4x4:30"
seed = 11
iterations = 2

[parameters]
duration = 30.0
groups = 3
hover = "free"

[grid]
rate = [0.3, 0.6]
group_size = [1, 2]

[quick]
iterations = 1
[quick.grid]
rate = [0.3]
"""

DELIVERY_TOML = """
name = "tinyd"
version = 1
workload = "delivery"
x = "chargers"
map = "grid:4x4:30"
seed = 5
iterations = 1

[parameters]
rate = 0.3
duration = 30.0
battery = 60
client_deadline = 60
return_deadline = 200

[grid]
chargers = [0, 2]
algorithm = ["groups", "baseline"]
"""


@pytest.fixture(scope="module")
def client():
    with open_client(workers=2) as c:
        yield c


@pytest.fixture
def tiny(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(GROUPS_TOML, encoding="utf-8")
    return path


def _timeless(df: pd.DataFrame) -> pd.DataFrame:
    timing = [c for c in df if c.startswith(("plan_", "wall_", "task_"))]
    return df.drop(columns=timing)


def test_sweep_end_to_end_and_resume(client, tiny, tmp_path):
    cfg = load_config(str(tiny))
    out = tmp_path / "out"
    seen: list[tuple[int, int]] = []
    report = run_sweep(cfg, out, client, progress=lambda d, t: seen.append((d, t)))
    assert (report.total, report.skipped, report.executed) == (8, 0, 8)
    assert seen[-1] == (8, 8) and len(seen) == 8
    df = pd.read_parquet(out / "results.parquet")
    csv = pd.read_csv(out / "results.csv")
    assert len(df) == len(csv) == 8
    assert df["run_id"].is_unique
    assert set(METRICS) <= set(df.columns)
    assert {"config", "config_version", "variant", "map", "d", "point", "iteration"} <= set(df)
    assert {"rate", "group_size", "groups", "leg_limit", "hover", "semantics"} <= set(df)
    assert (df["config"] == "tiny").all() and (df["config_version"] == 3).all()
    assert sorted(zip(df["rate"], df["group_size"], strict=True)) == sorted(
        [(r, s) for r in (0.3, 0.6) for s in (1, 2)] * 2
    )
    assert (df["groups"] == 3).all() and (df["hover"] == "free").all()
    assert (df["admitted"] <= df["requests"]).all()
    assert (df["admission_ratio"] == df["admitted"] / df["requests"]).all()
    assert df["kinematics_ok"].all()
    # the graph is built once into the directory and loaded once by each worker
    assert (out / "graph.npz").is_file()
    loads = client.run(graph_loads)
    assert len(loads) == 2 and all(n <= 1 for n in loads.values())
    assert sum(loads.values()) >= 1

    # a rerun does nothing; after losing three run files only those three run again
    again = run_sweep(cfg, out, client)
    assert (again.skipped, again.executed) == (8, 0)
    lost = sorted((out / "runs").glob("*.parquet"))[:3]
    for p in lost:
        p.unlink()
    seen.clear()
    resumed = run_sweep(cfg, out, client, progress=lambda d, t: seen.append((d, t)))
    assert (resumed.skipped, resumed.executed) == (5, 3)
    assert seen[-1] == (3, 3)
    assert {p.stem for p in lost} <= {p.stem for p in (out / "runs").glob("*.parquet")}
    df2 = pd.read_parquet(out / "results.parquet")
    # seeded runs: the three rerun runs reproduce the lost rows exactly (timings aside)
    pd.testing.assert_frame_equal(_timeless(df2), _timeless(df))
    assert sum(client.run(graph_loads).values()) == sum(loads.values())  # no reload

    # the figure from the table alone
    paths = plot_results(read_results(out), cfg.x, tmp_path / "fig" / "tiny", title="t")
    assert [p.suffix for p in paths] == [".png", ".svg"]
    assert all(p.stat().st_size > 1000 for p in paths)
    assert series_columns(df, "rate") == ["group_size"]


def test_quick_variant_and_a_different_definition_do_not_mix(client, tiny, tmp_path):
    out = tmp_path / "out"
    quick = run_sweep(load_config(str(tiny), quick=True), out, client)
    assert (quick.total, quick.executed) == (2, 2)
    full = run_sweep(load_config(str(tiny)), out, client)
    assert (full.total, full.skipped, full.executed) == (8, 0, 8)
    assert len(read_results(out)) == 8
    assert set(read_results(out)["variant"]) == {"full"}


def test_delivery_sweep_compares_groups_and_baseline(client, tmp_path):
    path = tmp_path / "tinyd.toml"
    path.write_text(DELIVERY_TOML, encoding="utf-8")
    cfg = load_config(str(path))
    report = run_sweep(cfg, tmp_path / "d", client)
    df = read_results(tmp_path / "d")
    assert report.executed == 4
    assert set(df["algorithm"]) == {"groups", "baseline"}
    assert df["mean_delay_to_client_s"].notna().any()
    # both algorithms plan exactly the same stream at a point
    for _, sub in df.groupby("chargers"):
        assert sub["run_seed"].nunique() == 1
        assert sub["requests"].nunique() == 1
    cases = [json.loads(c) for c in df["cases"]]
    assert sum(sum(c.values()) for c in cases) == df["admitted"].sum()
    paths = plot_results(df, "chargers", tmp_path / "d" / "fig", title=None)
    assert all(p.is_file() for p in paths)
    assert sorted(series_columns(df, "chargers")) == ["algorithm"]


def test_read_results_needs_a_table(tmp_path):
    with pytest.raises(ParameterError, match="no results table"):
        read_results(tmp_path)
    with pytest.raises(ParameterError, match="no rows"):
        plot_results(pd.DataFrame({"rate": []}), "rate", tmp_path / "x")


def test_open_client_rejects_bad_settings():
    with pytest.raises(ParameterError, match="workers must be at least 1"), open_client(workers=0):
        pass
    with (
        pytest.raises(ParameterError, match="choose one of"),
        open_client(scheduler="tcp://127.0.0.1:1", slurm=SlurmOptions()),
    ):
        pass


def test_slurm_job_script_from_options():
    cluster = make_slurm_cluster(
        SlurmOptions(cores=4, memory="8GB", walltime="01:30:00", queue="shortq", account="utm")
    )
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    assert "#SBATCH -p shortq" in script
    assert "#SBATCH -A utm" in script
    assert "#SBATCH --cpus-per-task=4" in script
    assert "#SBATCH --mem=8G" in script
    assert "#SBATCH -t 01:30:00" in script
    assert "#SBATCH -J skylanes" in script
    assert "--nworkers 4" in script and "--nthreads 1" in script
    with pytest.raises(ParameterError, match="cores per job"):
        SlurmOptions(cores=0)


def test_interrupted_sweep_resumes_with_the_missing_runs(client, tiny, tmp_path):
    cfg = load_config(str(tiny))
    out = tmp_path / "out"

    def stop_after_three(done: int, total: int) -> None:
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, out, client, progress=stop_after_three)
    kept = {p.stem for p in (out / "runs").glob("*.parquet")}
    assert len(kept) == 3
    assert not (out / "results.parquet").exists()
    resumed = run_sweep(cfg, out, client)
    assert (resumed.skipped, resumed.executed) == (3, 5)
    df = read_results(out)
    assert len(df) == 8 and kept <= set(df["run_id"])
    assert set(df["run_id"]) == {r.run_id for r in cfg.runs()}


def test_joining_an_existing_scheduler(client, tiny, tmp_path):
    address = client.scheduler.address
    with open_client(scheduler=address) as joined:
        assert joined.scheduler.address == address
        report = run_sweep(load_config(str(tiny), quick=True), tmp_path / "j", joined)
    assert report.executed == 2
    assert len(read_results(tmp_path / "j")) == 2
    with (
        pytest.raises(ParameterError, match="cannot reach the Dask scheduler"),
        open_client(scheduler="tcp://127.0.0.1:9", connect_timeout=1.0),
    ):
        pass
