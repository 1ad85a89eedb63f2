"""``skylanes experiment`` and ``skylanes plot``: outputs and one-line errors (exit 2)."""

from __future__ import annotations

import json

import pytest

from skylanes.cli import main

TINY = """
name = "tiny"
version = 1
workload = "groups"
x = "rate"
map = "grid:4x4:30"
seed = 2
iterations = 1

[parameters]
duration = 20.0

[grid]
rate = [0.3, 0.6]

[quick]
[quick.grid]
rate = [0.5]
"""


@pytest.fixture
def tiny(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY, encoding="utf-8")
    return path


def test_cli_experiment_and_plot(tiny, tmp_path, capsys):
    out = tmp_path / "cli"
    code = main(
        ["experiment", str(tiny), "--quick", "--workers", "1", "--out", str(out), "--json"]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    info = json.loads(captured.out)
    assert (info["runs"], info["executed"], info["variant"]) == (1, 1, "quick")
    # the definition sets neither: the defaults of every parameter, printed with the results
    assert (info["planner"], info["hover"], info["semantics"]) == ("fast", "reserved", "paper")
    code = main(["plot", str(tiny), "--results", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert (out / "tiny-quick.png").is_file() and (out / "tiny-quick.svg").is_file()
    assert main(["plot", "fig6", "--results", str(out)]) == 2
    assert "holds results of tiny, not fig6" in capsys.readouterr().err
    assert main(["plot", "fig6", "--results", str(tmp_path / "none")]) == 2
    assert "no results table" in capsys.readouterr().err
    assert main(["experiment", "fig99", "--out", str(out)]) == 2
    assert "unknown experiment 'fig99'" in capsys.readouterr().err
    assert main(["experiment", str(tiny), "--workers", "0", "--out", str(out)]) == 2
    assert "workers must be at least 1" in capsys.readouterr().err
