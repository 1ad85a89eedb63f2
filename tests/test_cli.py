"""The ``skylanes`` command line: outputs and one-line errors with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from skylanes.cli import main

STATS_KEYS = {
    "spatial_vertices",
    "spatial_edges",
    "unit_vertices",
    "unit_edges",
    "max_out_degree",
    "mean_out_degree",
    "total_length_m",
    "mean_conflicts",
    "max_conflicts",
    "bbox_m",
    "build_seconds",
}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_graph_stats_json(capsys):
    code, out, err = run(capsys, "graph-stats", "grid:3x3:25", "--json")
    assert code == 0, err
    lines = out.strip().splitlines()
    assert len(lines) == 1
    stats = json.loads(lines[0])
    assert set(stats) == STATS_KEYS
    assert stats["unit_vertices"] == 33
    assert stats["unit_edges"] == 72
    assert stats["spatial_edges"] == 12
    assert stats["bbox_m"] == [50.0, 50.0]
    assert stats["max_out_degree"] == 4


def test_graph_stats_table_and_d(capsys):
    code, out, _ = run(capsys, "graph-stats", "grid:2x2:30", "--d", "15")
    assert code == 0
    assert "d = 15 m" in out
    assert "unit_edges" in out


def test_graph_stats_crop(capsys, small_osm):
    code, out, _ = run(capsys, "graph-stats", str(small_osm), "--crop", "--json")
    assert code == 0
    assert json.loads(out)["spatial_edges"] == 3


def test_build_then_stats_from_npz(capsys, tmp_path):
    target = tmp_path / "grid.npz"
    code, out, _ = run(capsys, "graph-build", "grid:4x4:20", "-o", str(target))
    assert code == 0 and target.is_file() and str(target) in out
    code, out, _ = run(capsys, "graph-stats", str(target), "--json")
    assert code == 0
    assert json.loads(out)["unit_edges"] == 2 * 24 * 2
    code, _, err = run(capsys, "graph-stats", str(target), "--d", "5")
    assert code == 2 and "built with d = 10" in err


def test_graph_export(capsys, tmp_path, small_osm):
    target = tmp_path / "out" / "unit.geojson"
    code, out, _ = run(capsys, "graph-export", str(small_osm), "--geojson", str(target))
    assert code == 0
    doc = json.loads(target.read_text())
    assert doc["features"]
    assert "wrote" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["graph-stats", "/nonexistent/map.osm"], "not found"),
        (["graph-stats", "grid:2x2"], "malformed grid spec"),
        (["graph-stats", "grid:2x2:10", "--d", "0"], "d must be"),
        (["graph-stats", "grid:2x2:10", "--d", "-3"], "d must be"),
        (["graph-stats", "grid:2x2:10", "--d", "ten"], "invalid float value"),
        (["graph-stats", "grid:2x2:10", "--crop"], "cannot be cropped"),
        (["graph-export", "grid:2x2:10", "--geojson", "x.geojson"], "no geographic reference"),
        (["graph-export", "grid:2x2:10"], "required"),
        (["no-such-command"], "invalid choice"),
        ([], "required"),
    ],
)
def test_bad_input_is_one_line_exit_2(capsys, argv, needle):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors exit from inside main
        code = exc.code
    _, err = capsys.readouterr()
    assert code == 2
    assert needle in err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err


def test_unknown_format_and_no_roads(capsys, tmp_path):
    other = tmp_path / "map.txt"
    other.write_text("hello")
    code, _, err = run(capsys, "graph-stats", str(other))
    assert code == 2 and "unknown map format" in err
    roads = tmp_path / "foot.osm"
    roads.write_text(
        '<?xml version="1.0"?><osm version="0.6">'
        '<node id="1" lat="60.0" lon="25.0"/><node id="2" lat="60.001" lon="25.0"/>'
        '<way id="9"><nd ref="1"/><nd ref="2"/><tag k="highway" v="path"/></way></osm>'
    )
    code, _, err = run(capsys, "graph-stats", str(roads))
    assert code == 2 and "no drivable roads" in err
    assert len(err.strip().splitlines()) == 1


def test_demo_prints_default_map_stats(capsys):
    code, out, _ = run(capsys, "demo")
    assert code == 0
    assert "helsinki" in out
    assert "unit_edges" in out


def test_console_script_runs(tmp_path):
    exe = Path(sys.executable).with_name("skylanes")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "skylanes.cli"]
    proc = subprocess.run(
        [*cmd, "graph-stats", "grid:2x3:40", "--json"],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["spatial_edges"] == 7
    proc = subprocess.run(
        [*cmd, "graph-stats", str(tmp_path / "missing.osm.pbf")],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "not found" in proc.stderr


def _write_schedule(tmp_path, trajectories, suffix=".parquet"):
    from skylanes.graph import build_unit_graph, load_map
    from skylanes.schedule import schedule_table, write_schedule

    unit = build_unit_graph(load_map("grid:3x3:20"), 10)
    return write_schedule(
        schedule_table(unit, trajectories), tmp_path / f"s{suffix}", crs=None, d=10.0
    )


def test_verify_clean_schedule(capsys, tmp_path):
    from skylanes.trajectory import Trajectory

    # grid:3x3:20 has vertices 0..8 then the cut points; (0)->cut->(1)
    path = _write_schedule(tmp_path, {"a": Trajectory(0, [0, 9, 1]), "b": Trajectory(0, [8, 8])})
    code, out, err = run(capsys, "verify", str(path), "--map", "grid:3x3:20", "--json")
    assert code == 0, err
    report = json.loads(out)
    for key in (
        "operations",
        "violations",
        "violations_with_hover",
        "min_separation_m",
        "max_step_m",
    ):
        assert key in report
    assert report["operations"] == 2
    assert report["violations"] == 0
    assert report["max_step_m"] == 10.0
    assert report["kinematics_ok"] is True


def test_verify_finds_violation_and_off_graph_step(capsys, tmp_path):
    from skylanes.trajectory import Trajectory

    # a hovers at vertex 9 (10 m from 0) while b flies 0 -> 9: closer than d
    path = _write_schedule(
        tmp_path, {"a": Trajectory(0, [9, 9]), "b": Trajectory(0, [0, 9])}, suffix=".csv"
    )
    code, out, _ = run(capsys, "verify", str(path), "--json")
    assert code == 1
    report = json.loads(out)
    assert report["violations"] == 1
    assert report["violations_with_hover"] == 1
    bad = _write_schedule(tmp_path, {"a": Trajectory(0, [0, 4])})  # diagonal, not an edge
    code, out, _ = run(capsys, "verify", str(bad), "--map", "grid:3x3:20")
    assert code == 1
    assert "not a unit edge" in out


def test_verify_bad_input(capsys, tmp_path):
    code, _, err = run(capsys, "verify", str(tmp_path / "none.parquet"))
    assert code == 2
    assert "not found" in err
    assert len(err.strip().splitlines()) == 1


def test_unwritable_outputs_are_one_line_exit_2(capsys, tmp_path):
    (tmp_path / "adir").mkdir()
    code, _, err = run(capsys, "graph-export", "finland-test", "--geojson", str(tmp_path / "adir"))
    assert code == 2 and "cannot write" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "afile").write_text("x")
    code, _, err = run(
        capsys, "graph-build", "grid:2x2:10", "-o", str(tmp_path / "afile" / "g.npz")
    )
    assert code == 2 and "cannot write" in err


def test_inconsistent_npz_is_refused(capsys, tmp_path):
    import numpy as np

    target = tmp_path / "g.npz"
    assert run(capsys, "graph-build", "grid:2x2:10", "-o", str(target))[0] == 0
    with np.load(target) as data:
        arrays = dict(data)
    arrays["edge_src"] = arrays["edge_src"][:-1]
    np.savez(target, **arrays)
    code, _, err = run(capsys, "graph-stats", str(target))
    assert code == 2 and "not a consistent" in err
    code, _, err = run(capsys, "graph-stats", str(target), "--d", "nan")
    assert code == 2


def test_clocks_is_one_word_with_one_set_of_values():
    """The library, every command that takes ``--clocks`` and the USS settings agree."""
    import argparse
    import typing

    from skylanes.cli import _parser
    from skylanes.planners import CLOCKS
    from skylanes.service.settings import ServiceSettings

    assert CLOCKS == ("greedy", "certified", "pareto")
    sub = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    found = {}
    for name, command in sub.choices.items():
        for action in command._actions:
            assert "--exact" not in action.option_strings, name
            if "--clocks" in action.option_strings:
                found[name] = tuple(action.choices)
    assert set(found) == {"simulate", "bench", "serve"}
    assert all(choices == CLOCKS for choices in found.values())
    field = ServiceSettings.model_fields["clocks"]
    assert typing.get_args(field.annotation) == CLOCKS
