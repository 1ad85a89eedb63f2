"""Experiment definitions: the paper's grids, quick variants, validation, ids and seeds."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import pytest

from skylanes.errors import ParameterError
from skylanes.experiments import CONFIG_NAMES, load_config, parse_config
from skylanes.experiments.config import SEED_KEYS
from tests.conftest import MIAMI_PBF, needs_shared

TABLE5_RATES_EXP1 = [
    0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0,
]  # fmt: skip


def _raw(name: str) -> dict:
    ref = resources.files("skylanes.experiments") / "configs" / f"{name}.toml"
    return tomllib.loads(ref.read_text())


def test_paper_grids():
    fig4, fig5, fig6 = (dict(load_config(n).grid) for n in ("fig4", "fig5", "fig6"))
    assert list(fig4["rate"]) == TABLE5_RATES_EXP1
    assert fig4["groups"] == (2, 3, 4, 5)
    assert fig4["group_size"] == (1, 2, 4)
    assert fig5["rate"] == (0.01, 0.1, 1.0, 2.0, 4.0, 5.0)
    assert fig5["groups"] == (2, 4, 6)
    assert fig5["group_size"] == tuple(range(1, 11))
    assert fig6["rate"] == (1.0, 5.0)
    assert fig6["groups"] == tuple(range(2, 9))
    assert fig6["group_size"] == (1, 2, 4, 8)
    fig7, fig8, fig9 = (load_config(n) for n in ("fig7", "fig8", "fig9"))
    assert dict(fig7.grid)["warehouses"] == (1, 4)
    assert dict(fig7.grid)["chargers"] == (0, 1, 5)
    assert dict(fig8.grid)["warehouses"] == tuple(range(1, 10))
    assert dict(fig8.grid)["chargers"] == (0, 3, 6)
    assert dict(fig9.grid)["chargers"] == tuple(range(9))
    assert dict(fig9.grid)["warehouses"] == (1, 2, 4)
    for cfg in (fig7, fig8, fig9):
        assert dict(cfg.grid)["algorithm"] == ("groups", "baseline")
        p = dict(cfg.parameters)
        assert (p["battery"], p["client_deadline"], p["return_deadline"]) == (250, 250, 1000)
        assert cfg.iterations == 5
    for cfg in (fig8, fig9):
        assert dict(cfg.parameters)["rate"] == 5.0


@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_every_definition_and_its_quick_variant(name):
    full, quick = load_config(name), load_config(name, quick=True)
    assert full.name == quick.name == name
    assert full.version >= 1
    assert (full.variant, quick.variant) == ("full", "quick")
    assert full.figure == int(name[3:])
    assert quick.iterations < full.iterations
    assert len(quick.runs()) < len(full.runs())
    assert dict(quick.parameters)["duration"] < dict(full.parameters)["duration"]
    assert full.x in full.swept() and quick.x in quick.swept()
    # the paper's own model by default: hover free, paper semantics
    assert dict(full.parameters)["hover"] == "free"
    assert dict(full.parameters)["semantics"] == "paper"
    if full.workload == "groups":
        assert dict(full.parameters)["leg_limit"] == 200
        assert full.iterations == 10


def test_points_are_the_cartesian_product_with_defaults():
    cfg = load_config("fig6", quick=True)
    points = cfg.points()
    assert len(points) == 2 * 3 * 3
    assert {(p["rate"], p["groups"], p["group_size"]) for p in points} == {
        (r, k, s) for r in (1.0, 5.0) for k in (2, 4, 8) for s in (1, 4, 8)
    }
    assert all(p["leg_limit"] == 200 and p["planner"] == "fast" for p in points)


def test_run_ids_are_stable_and_unique():
    a, b = load_config("fig7", quick=True).runs(), load_config("fig7", quick=True).runs()
    assert [r.run_id for r in a] == [r.run_id for r in b]
    assert len({r.run_id for r in a}) == len(a)
    full = {r.run_id for r in load_config("fig7").runs()}
    assert not full & {r.run_id for r in a}  # a quick run is never taken for a full one
    free = load_config("fig7", quick=True).with_overrides(hover="reserved").runs()
    assert not {r.run_id for r in free} & {r.run_id for r in a}


def test_seeds_share_streams_across_algorithms_and_hover_only():
    cfg = load_config("fig7", quick=True)
    runs = cfg.runs()
    by_key: dict[tuple, set[int]] = {}
    for r in runs:
        key = (tuple((k, v) for k, v in r.params if k in SEED_KEYS), r.iteration)
        by_key.setdefault(key, set()).add(r.seed)
    assert all(len(s) == 1 for s in by_key.values())  # groups and baseline: same stream
    assert len({next(iter(s)) for s in by_key.values()}) == len(by_key)  # else all differ
    reserved = cfg.with_overrides(hover="reserved").runs()
    assert [r.seed for r in reserved] == [r.seed for r in runs]


def test_overrides():
    cfg = load_config("fig4", quick=True).with_overrides(
        map_source="helsinki", hover="reserved", semantics="skylanes", iterations=1
    )
    assert cfg.map == "helsinki"
    assert dict(cfg.parameters)["hover"] == "reserved"
    assert dict(cfg.parameters)["semantics"] == "skylanes"
    assert cfg.iterations == 1
    with pytest.raises(ParameterError, match="iterations must be at least 1"):
        cfg.with_overrides(iterations=0)
    with pytest.raises(ParameterError, match="hover must be one of"):
        cfg.with_overrides(hover="sometimes")


def _mutated(**changes) -> dict:
    raw = _raw("fig6")
    for dotted, value in changes.items():
        *path, key = dotted.split("__")
        node = raw
        for p in path:
            node = node[p]
        if value is None:
            del node[key]
        else:
            node[key] = value
    return raw


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"colour": "red"}, r"unknown key\(s\) colour"),
        ({"version": None}, "missing required key 'version'"),
        ({"version": "1"}, "version must be of type int"),
        ({"version": 0}, "version must be a positive integer"),
        ({"workload": "parcels"}, "workload must be one of groups, delivery"),
        ({"x": "leg_limit"}, "x axis 'leg_limit' is not a swept parameter"),
        ({"iterations": 0}, "iterations must be at least 1"),
        ({"d": -1.0}, "d must be a positive number"),
        ({"crop": "yes"}, "crop must be of type bool"),
        ({"parameters__warehouses": 2}, "unknown parameter 'warehouses' for workload 'groups'"),
        ({"parameters__rate": 1.0}, "rate is both fixed in .parameters. and swept"),
        ({"parameters__hover": "maybe"}, "hover must be one of free, reserved"),
        ({"parameters__duration": -5.0}, "duration must be a positive number"),
        ({"parameters__leg_limit": 2.5}, "leg_limit must be an integer"),
        ({"grid__groups": [1, 2]}, "groups must be at least 2"),
        ({"grid__groups": []}, "grid groups must be a non-empty list"),
        ({"grid__groups": 3}, "grid groups must be a non-empty list"),
        ({"grid__group_size": [1, 1]}, "lists a value twice"),
        ({"grid__rate": [True]}, "rate must be a number"),
        ({"grid__colour": [1]}, "unknown grid parameter 'colour'"),
        ({"quick__speed": 3}, r"unknown key\(s\) in \[quick\]: speed"),
        ({"quick__grid__groups": [0]}, "groups must be at least 2"),
    ],
)
def test_bad_definitions_are_named_precisely(changes, message):
    raw = _mutated(**changes)
    with pytest.raises(ParameterError, match=message):
        parse_config(raw, quick=any(k.startswith("quick") for k in changes), source="fig6.toml")


def test_load_config_errors(tmp_path):
    with pytest.raises(ParameterError, match="unknown experiment 'fig10'"):
        load_config("fig10")
    with pytest.raises(ParameterError, match="cannot read"):
        load_config(str(tmp_path / "missing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [", encoding="utf-8")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_config(str(bad))


@needs_shared
@pytest.mark.parametrize("name", CONFIG_NAMES)
def test_definitions_name_the_shared_miami_map(name):
    repo = Path(__file__).resolve().parents[2]
    cfg = load_config(name)
    assert (repo / cfg.map).resolve() == MIAMI_PBF.resolve()
    assert cfg.crop
    assert cfg.d == 10.0
