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


# -- defaults: shown by every command's help, one pair for simulate, bench and demo --------


def _subparsers():
    import argparse

    from skylanes.cli import _parser

    parser = _parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices


def test_every_help_shows_its_defaults():
    import argparse

    for name, sub in _subparsers().items():
        text = " ".join(sub.format_help().split())
        for action in sub._actions:
            default = action.default
            if not action.help or default in (None, False, argparse.SUPPRESS):
                continue
            if name in {"serve", "operators"} or not action.option_strings:
                continue
            shown = f"(default: {default})"
            assert shown in text, f"{name} {action.option_strings[0]}: no {shown}"


def test_simulate_help_shows_the_policy_defaults(capsys):
    from skylanes.cli import _parser

    with pytest.raises(SystemExit):
        _parser().parse_args(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for shown in (
        "hover policy of the airspace (default: reserved)",
        "(default: paper)",
        "simulated seconds (default: 600.0)",
        "group planner (default: fast)",
    ):
        assert shown in text


def test_simulate_bench_and_demo_share_one_default_pair(capsys):
    from skylanes.cli import DEFAULT_HOVER, DEFAULT_SEMANTICS, _parser

    parser = _parser()
    simulate = parser.parse_args(["simulate", "grid:2x2:10", "--out", "x"])
    demo = parser.parse_args(["demo"])
    bench = parser.parse_args(["bench", "grid:2x2:10"])
    assert (simulate.hover, simulate.semantics) == (DEFAULT_HOVER, DEFAULT_SEMANTICS)
    assert (demo.hover, demo.semantics) == (DEFAULT_HOVER, DEFAULT_SEMANTICS)
    assert bench.hover == DEFAULT_HOVER
    assert (DEFAULT_HOVER, DEFAULT_SEMANTICS) == ("reserved", "paper")
    # experiment takes them from its definition, and says so
    experiment = parser.parse_args(["experiment", "fig4", "--out", "x"])
    assert (experiment.hover, experiment.semantics) == (None, None)
    with pytest.raises(SystemExit):
        parser.parse_args(["experiment", "--help"])
    assert "hover free, paper semantics" in " ".join(capsys.readouterr().out.split())


def test_simulate_prints_planner_hover_and_semantics(capsys, tmp_path):
    argv = ["simulate", "grid:4x4:20", "--duration", "20", "--out", str(tmp_path / "s")]
    code, out, err = run(capsys, *argv)
    assert code == 0, err
    assert "(planner fast, hover reserved, paper semantics)" in out.splitlines()[0]
    code, out, err = run(capsys, *argv, "--hover", "free", "--semantics", "skylanes", "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert (summary["planner"], summary["hover"], summary["semantics"]) == (
        "fast",
        "free",
        "skylanes",
    )


# -- figures say what they show ------------------------------------------------------------


def _svg_text(path):
    return path.read_text(encoding="utf-8")


def test_route_map_names_planner_duration_hover_and_semantics(tmp_path):
    import matplotlib as mpl

    from skylanes.graph import open_flight_graph
    from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate
    from skylanes.viz import plot_routes

    unit = open_flight_graph("grid:4x4:20")
    stream = generate_requests(unit, WorkloadConfig(rate=0.5, duration=20, seed=1))
    result = simulate(unit, stream, PlannerOptions(hover="free", semantics="skylanes"))
    with mpl.rc_context({"svg.fonttype": "none"}):
        path = plot_routes(unit, result, tmp_path / "r.svg", duration_s=20)
    text = _svg_text(path)
    assert "grid:4x4:20" in text
    assert "planner fast, 20 s simulated, hover free, skylanes semantics" in text


def test_sweep_figure_names_its_settings_and_error_bars(tmp_path):
    import matplotlib as mpl
    import pandas as pd

    from skylanes.experiments.plots import plot_results

    results = _fake_results(iterations=3)
    with mpl.rc_context({"svg.fonttype": "none"}):
        _, svg = plot_results(results, "rate", tmp_path / "f", title="T")
    text = " ".join(_svg_text(svg).split())
    for needle in (
        "planner fast",
        "map grid:4x4:20",
        "600 s simulated",
        "hover free",
        "paper semantics",
        "mean over 3 iterations",
        "error bars: one standard deviation",
    ):
        assert needle in text, needle
    one = results[results["iteration"] == 0]
    swept = pd.concat([one, one.assign(hover="reserved")])
    with mpl.rc_context({"svg.fonttype": "none"}):
        _, svg = plot_results(swept, "rate", tmp_path / "g")
    text = " ".join(_svg_text(svg).split())
    assert "hover: see legend" in text and "no error bars" in text


def _fake_results(iterations=2):
    import pandas as pd

    rows = [
        {
            "config": "fig4",
            "variant": "full",
            "map": "grid:4x4:20",
            "iteration": it,
            "rate": rate,
            "duration": 600.0,
            "planner": "fast",
            "hover": "free",
            "semantics": "paper",
            "admission_ratio": 0.5 + 0.1 * it,
            "mean_tour_delay_s": 30.0 + it,
            "plan_seconds_total": 0.1 * (1 + it),
        }
        for it in range(iterations)
        for rate in (0.5, 1.0)
    ]
    return pd.DataFrame(rows)


# -- bad input: one line, exit 2 ------------------------------------------------------------


def _one_line_exit_2(capsys, *argv):
    code, _, err = run(capsys, *argv)
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1, err
    assert "internal error" not in err and "Traceback" not in err
    return err


def test_group_size_larger_than_the_map_is_refused(capsys, tmp_path):
    err = _one_line_exit_2(
        capsys, "simulate", "grid:2x2:10", "--group-size", "5", "--out", str(tmp_path / "o")
    )
    assert "group size 5 is larger than the map (4 unit vertices)" in err
    assert not (tmp_path / "o").exists()


def test_plot_into_an_unwritable_place_is_bad_input(capsys, tmp_path):
    results = tmp_path / "res"
    results.mkdir()
    _fake_results().to_parquet(results / "results.parquet")
    (tmp_path / "afile").write_text("x")
    err = _one_line_exit_2(
        capsys, "plot", "fig4", "--results", str(results), "--out", str(tmp_path / "afile" / "d")
    )
    assert "cannot write the figure" in err


def test_non_positive_d_on_a_saved_graph_says_d_must_be_positive(capsys, tmp_path):
    target = tmp_path / "g.npz"
    assert run(capsys, "graph-build", "grid:2x2:10", "-o", str(target))[0] == 0
    for d in ("0", "-5"):
        err = _one_line_exit_2(capsys, "graph-stats", str(target), "--d", d)
        assert "d must be a positive number of metres" in err
        assert "rebuild" not in err


def test_npz_that_is_not_a_zip_is_not_a_skylanes_graph(capsys, tmp_path):
    fake = tmp_path / "fake.npz"
    fake.write_text("not a zip archive")
    err = _one_line_exit_2(capsys, "graph-stats", str(fake))
    assert "is not a skylanes graph file" in err
    assert "allow_pickle" not in err


@pytest.mark.parametrize("spacing", ["-3", "0", "-0.5"])
def test_grid_spacing_must_be_positive(capsys, spacing):
    err = _one_line_exit_2(capsys, "graph-stats", f"grid:5x5:{spacing}")
    assert "grid spacing must be positive" in err
    assert "malformed" not in err


# -- the core runs without the service's and the sweeps' dependencies -----------------------

_BLOCKED = """
import sys
for name in {blocked!r}:
    sys.modules[name] = None  # `import name` now raises ModuleNotFoundError
import importlib, pkgutil
import skylanes
core = [m.name for m in pkgutil.walk_packages(skylanes.__path__, "skylanes.")
        if not m.name.startswith(("skylanes.service", "skylanes.experiments.sweep"))]
for name in core:
    importlib.import_module(name)
from skylanes.cli import main
sys.exit(main(sys.argv[1:]))
"""

SERVICE_AND_SWEEP_MODULES = [
    "fastapi",
    "fastapi_offline",
    "starlette",
    "uvicorn",
    "httptools",
    "uvloop",
    "sqlalchemy",
    "pydantic",
    "pydantic_settings",
    "psycopg",
    "prometheus_client",
    "dask",
    "distributed",
    "dask_jobqueue",
]


def _run_blocked(*argv):
    code = _BLOCKED.format(blocked=SERVICE_AND_SWEEP_MODULES)
    return subprocess.run(
        [sys.executable, "-c", code, *argv],
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )


def test_core_imports_and_runs_without_service_and_dask():
    proc = _run_blocked("graph-stats", "grid:3x3:25", "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["unit_vertices"] == 33


@pytest.mark.parametrize(
    ("argv", "extra"),
    [
        (["experiment", "fig4", "--out", "unused"], "experiments"),
        (["serve", "helsinki"], "service"),
        (["operators", "list"], "service"),
    ],
)
def test_a_command_without_its_extra_says_what_to_install(argv, extra):
    proc = _run_blocked(*argv)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr
    assert f"pip install 'skylanes[{extra}]'" in proc.stderr


def test_demo_prints_its_policy_and_passes_under_hover_free(capsys, tmp_path):
    out_dir = tmp_path / "demo"
    argv = ["demo", "--map", "grid:6x6:30", "--duration", "120", "--rate", "2"]
    code, out, err = run(capsys, *argv, "--hover", "free", "--out", str(out_dir))
    assert code == 0, out + err
    assert "fast planner, hover free, paper semantics)" in out
    assert "independent separation check: PASSED" in out
    assert (out_dir / "routes.png").is_file()


def test_experiment_reports_the_definitions_policy():
    from skylanes.cli import _setting
    from skylanes.experiments import load_config

    fig4 = load_config("fig4")
    assert (_setting(fig4, "hover"), _setting(fig4, "semantics")) == ("free", "paper")
    assert _setting(fig4.with_overrides(hover="reserved"), "hover") == "reserved"
    assert _setting(fig4, "group_size") == "1, 2, 4"  # swept: every value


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
