"""``skylanes serve`` and ``skylanes operators``: one-line errors, keys printed once."""

from __future__ import annotations

import json

import pytest

from skylanes.cli import main


def test_operators_add_and_list(tmp_path, capsys: pytest.CaptureFixture[str]):
    db = f"sqlite:///{tmp_path / 'o.db'}"
    assert main(["operators", "add", "acme", "--db", db, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["name"], out["role"]) == ("acme", "operator")
    assert out["api_key"].startswith("sky.")
    assert main(["operators", "add", "boss", "--admin", "--db", db]) == 0
    text = capsys.readouterr().out
    assert "admin" in text
    assert text.strip().splitlines()[-1].startswith("sky.")
    assert main(["operators", "list", "--db", db]) == 0
    listing = capsys.readouterr().out
    assert "acme" in listing
    assert "boss" in listing
    assert "sky." not in listing  # keys are never shown again


def test_operators_add_takes_a_role(tmp_path, capsys: pytest.CaptureFixture[str]):
    db = f"sqlite:///{tmp_path / 'o.db'}"
    for name, option in (
        ("watch", ["--role", "authority"]),
        ("root", ["--role", "admin"]),
        ("lead", ["--admin"]),
        ("acme", ["--role", "operator"]),
    ):
        assert main(["operators", "add", name, *option, "--db", db, "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["name"] == name
    assert main(["operators", "list", "--db", db]) == 0
    roles = {line.split()[1]: line.split()[2] for line in capsys.readouterr().out.splitlines()}
    assert roles == {"watch": "authority", "root": "admin", "lead": "admin", "acme": "operator"}
    # --admin with another role is a contradiction; an unknown role is refused
    assert main(["operators", "add", "x", "--admin", "--role", "authority", "--db", db]) == 2
    assert "contradict" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["operators", "add", "y", "--role", "pilot", "--db", db])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["operators", "add", "acme", "--db", "nonsense://x"], "database URL"),
        (["operators", "add", " ", "--db", "sqlite://"], "1 to 128 characters"),
        (["serve", "grid:2x2:20", "--db", "sqlite://", "--port", "0"], "--port"),
        (["serve", "grid:2x2:20", "--db", "sqlite://", "--step-seconds", "-1"], "step_seconds"),
        (["serve", "no-such-map.osm", "--db", "sqlite://"], "no-such-map.osm"),
    ],
)
def test_bad_arguments_give_one_line_errors(argv, needle, capsys: pytest.CaptureFixture[str]):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert needle in err


def test_a_taken_name_is_a_one_line_error(tmp_path, capsys: pytest.CaptureFixture[str]):
    db = f"sqlite:///{tmp_path / 'o.db'}"
    assert main(["operators", "add", "acme", "--db", db]) == 0
    # a refusal by the rules (a name taken), not bad input
    assert main(["operators", "add", "acme", "--db", db]) == 1
    assert "already exists" in capsys.readouterr().err


def test_serve_takes_options_then_environment_then_defaults(monkeypatch: pytest.MonkeyPatch):
    from skylanes.service._cli import _settings

    monkeypatch.setenv("SKYLANES_HOVER", "free")
    monkeypatch.setenv("SKYLANES_DB_URL", "sqlite:///from-env.db")
    assert _settings({}).hover == "free"
    assert _settings({}).db_url == "sqlite:///from-env.db"
    assert _settings({"hover": "reserved"}).hover == "reserved"
    assert _settings({}).step_seconds == 1.0


def test_the_clocks_come_from_the_option_then_the_environment(monkeypatch: pytest.MonkeyPatch):
    from skylanes.errors import ParameterError
    from skylanes.service._cli import _settings

    assert _settings({}).clocks == "greedy"  # the USS's default, for latency
    monkeypatch.setenv("SKYLANES_CLOCKS", "certified")
    assert _settings({}).clocks == "certified"
    assert _settings({"clocks": "pareto"}).clocks == "pareto"
    monkeypatch.setenv("SKYLANES_CLOCKS", "exact")
    with pytest.raises(ParameterError, match="clocks"):
        _settings({})


@pytest.mark.parametrize("option", [["--clocks", "exact"], ["--exact"]])
def test_serve_refuses_an_unknown_clocks_option(option, capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit) as exc:
        main(["serve", "grid:2x2:20", "--db", "sqlite://", *option])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
