"""``skylanes intents``: a simulation's schedule as F3548 intents, and one-line errors."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pandas as pd
import pytest

from skylanes.cli import main
from skylanes.intents import IntentConfig
from skylanes.schedule import read_schedule, write_schedule
from tests.intents import _oracle

EPOCH = "2026-03-01T12:00:00Z"


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_intents_of_a_simulation(capsys, tmp_path, small_map, small_unit, schedule_file):
    target = tmp_path / "out" / "intents.json"
    code, out, err = run(
        capsys,
        "intents",
        str(schedule_file),
        "--map",
        str(small_map),
        "--epoch",
        EPOCH,
        "--altitude-offset",
        "12.5",
        "--step-seconds",
        "0.5",
        "--out",
        str(target),
        "--json",
    )
    assert code == 0, err
    summary = json.loads(out)
    table, _ = read_schedule(schedule_file)
    ops = sorted(table["operation_id"].unique())
    assert summary["operations"] == len(ops) >= 5
    assert summary["max_vertices"] <= 10_000
    assert summary["mean_ratio"] >= 1.0
    doc = json.loads(target.read_text(encoding="utf-8"))
    assert isinstance(doc, list)
    assert [item["operation_id"] for item in doc] == ops
    config = IntentConfig(EPOCH, step_s=0.5, altitude_offset_m=12.5)
    epoch = dt.datetime(2026, 3, 1, 12, tzinfo=dt.UTC)
    for item in doc:
        assert set(item) == {"operation_id", "operational_intent"}
        assert set(item["operational_intent"]) == {"reference", "details"}
        intent = _oracle.parse(item["operational_intent"])
        assert intent.reference.state.value == "Accepted"
        assert intent.reference.manager == "skylanes"
        rows = table[table["operation_id"] == item["operation_id"]].sort_values("t")
        xyz = rows[["x", "y", "z"]].to_numpy(dtype=float)
        vols = _oracle.volumes(intent, small_unit.crs, epoch, which="volumes")
        assert sum(v.vertices for v in vols) <= 10_000
        tau, pos = _oracle.samples(xyz, int(rows["t"].iloc[0]), 5)
        missed = _oracle.uncovered(
            vols, tau, pos, margin=small_unit.d / 2, step_s=config.step_s, offset=12.5
        )
        assert missed.size == 0


def test_intents_prints_a_summary(capsys, tmp_path, small_map, schedule_file):
    target = tmp_path / "i.json"
    argv = ["intents", str(schedule_file), "--map", str(small_map), "--epoch", EPOCH]
    code, out, err = run(
        capsys, *argv, "--out", str(target), "--max-substeps", "2", "--max-vertices", "500"
    )
    assert code == 0, err
    assert out.startswith("wrote ") and "operational intents" in out and str(target) in out
    for item in json.loads(target.read_text(encoding="utf-8")):
        details = _oracle.parse(item["operational_intent"]).details
        assert sum(len(v.volume.outline_polygon.vertices) for v in details.volumes) <= 500


def _one_line_error(capsys, *argv: str, match: str) -> None:
    code, out, err = run(capsys, "intents", *argv)
    assert code == 2, err
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert match in lines[0], lines[0]


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--epoch", "noon"], "ISO 8601"),
        (["--epoch", EPOCH, "--step-seconds", "0"], "step_s"),
        (["--epoch", EPOCH, "--max-substeps", "0"], "max_substeps"),
        (["--epoch", EPOCH, "--uss-base-url", "uss.example"], "base URL"),
        (["--epoch", EPOCH, "--altitude-offset", "nan"], "finite"),
        (["--epoch", EPOCH, "--max-vertices", "20000"], "F3548"),
    ],
)
def test_bad_options_are_one_line(capsys, tmp_path, small_map, schedule_file, extra, match):
    argv = [str(schedule_file), "--map", str(small_map), "--out", str(tmp_path / "x.json")]
    _one_line_error(capsys, *argv, *extra, match=match)
    assert not (tmp_path / "x.json").exists()


def test_missing_options_are_usage_errors(capsys, schedule_file):
    with pytest.raises(SystemExit) as exc:
        main(["intents", str(schedule_file), "--epoch", EPOCH])
    _, err = capsys.readouterr()
    assert exc.value.code == 2
    assert "--map" in err and "--out" in err


def test_a_missing_schedule(capsys, tmp_path, small_map):
    argv = [str(tmp_path / "none.parquet"), "--map", str(small_map), "--epoch", EPOCH]
    _one_line_error(capsys, *argv, "--out", str(tmp_path / "x.json"), match="not found")


def test_a_schedule_of_another_map(capsys, tmp_path, schedule_file):
    argv = [str(schedule_file), "--map", "grid:30x30:50", "--epoch", EPOCH]
    _one_line_error(capsys, *argv, "--out", str(tmp_path / "x.json"), match="grid:30x30:50")


def test_a_schedule_with_a_gap(capsys, tmp_path, small_map, small_unit, schedule_file):
    table, _ = read_schedule(schedule_file)
    first = table["operation_id"].iloc[0]
    rows = np.flatnonzero(table["operation_id"].to_numpy() == first)
    gapped = table.drop(index=table.index[rows[1]])
    path = write_schedule(gapped, tmp_path / "gap.parquet", crs=small_unit.crs, d=10.0)
    argv = [str(path), "--map", str(small_map), "--epoch", EPOCH]
    _one_line_error(capsys, *argv, "--out", str(tmp_path / "x.json"), match="not consecutive")


def test_a_schedule_without_crs_on_a_grid(capsys, tmp_path):
    table = pd.DataFrame(
        {
            "operation_id": ["a", "a"],
            "t": [0, 1],
            "vertex": [0, 1],
            "x": [0.0, 10.0],
            "y": [0.0, 0.0],
            "z": [0.0, 0.0],
            "airborne": [True, False],
        }
    )
    path = write_schedule(table, tmp_path / "grid.csv", crs=None, d=10.0)
    argv = [str(path), "--map", "grid:2x2:20", "--epoch", EPOCH]
    _one_line_error(capsys, *argv, "--out", str(tmp_path / "x.json"), match="CRS")


def test_an_output_that_cannot_be_written(capsys, tmp_path, small_map, schedule_file):
    argv = [str(schedule_file), "--map", str(small_map), "--epoch", EPOCH]
    _one_line_error(capsys, *argv, "--out", str(tmp_path), match="cannot write")
