"""Experiment definitions: versioned TOML files validated into frozen dataclasses.

A definition names the workload (``groups`` for the paper's Tables 4-5, ``delivery`` for
Table 6), the map, the fixed ``[parameters]`` and the swept ``[grid]`` (their Cartesian
product gives the points), the number of iterations and the figure's x axis. A ``[quick]``
table overrides ``iterations``, ``[quick.parameters]`` and ``[quick.grid]`` for a short
variant. The six studies of the paper's Section V ship with the package as ``fig4`` ...
``fig9`` (``skylanes/experiments/configs/``).

Examples
--------
>>> cfg = load_config("fig6", quick=True)
>>> cfg.name, cfg.variant, cfg.x
('fig6', 'quick', 'groups')
>>> len(cfg.runs()) == len(cfg.points()) * cfg.iterations
True
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from skylanes.errors import ParameterError

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping

__all__ = [
    "CONFIG_NAMES",
    "DEFAULTS",
    "SEED_KEYS",
    "ExperimentConfig",
    "RunSpec",
    "Value",
    "load_config",
    "parse_config",
]

Value = int | float | str
Workload = Literal["groups", "delivery"]

CONFIG_NAMES: tuple[str, ...] = ("fig4", "fig5", "fig6", "fig7", "fig8", "fig9")

#: The version of the definition format this module reads.
FORMAT_VERSION = 1

_CHOICES: dict[str, tuple[str, ...]] = {
    "planner": ("fast", "paper", "baseline"),
    "algorithm": ("groups", "baseline"),
    "hover": ("free", "reserved"),
    "semantics": ("paper", "skylanes"),
}

_COMMON = ("rate", "duration", "planner", "hover", "semantics")
_KEYS: dict[str, tuple[str, ...]] = {
    "groups": (*_COMMON, "groups", "group_size", "leg_limit"),
    "delivery": (
        *_COMMON,
        "algorithm",
        "warehouses",
        "chargers",
        "battery",
        "client_deadline",
        "return_deadline",
        "charge_time",
    ),
}

#: Default of every parameter (the CLI's ``simulate`` defaults, Table 4/6 limits).
DEFAULTS: dict[str, Value] = {
    "rate": 1.0,
    "duration": 4000.0,
    "planner": "fast",
    "hover": "reserved",
    "semantics": "paper",
    "groups": 3,
    "group_size": 2,
    "leg_limit": 200,
    "algorithm": "groups",
    "warehouses": 1,
    "chargers": 0,
    "battery": 250,
    "client_deadline": 250,
    "return_deadline": 1000,
    "charge_time": 10,
}

#: Parameters that determine the request stream (and so its seed); the others (planner,
#: algorithm, hover, semantics) only say how it is planned, so two algorithms or hover
#: policies at the same point and iteration plan exactly the same requests.
SEED_KEYS: frozenset[str] = frozenset(DEFAULTS) - {"planner", "algorithm", "hover", "semantics"}

_INT_MIN = {
    "groups": 2,
    "group_size": 1,
    "leg_limit": 1,
    "warehouses": 1,
    "chargers": 0,
    "battery": 1,
    "client_deadline": 1,
    "return_deadline": 1,
    "charge_time": 0,
}
_TOP_KEYS = {
    "name",
    "version",
    "title",
    "figure",
    "workload",
    "x",
    "map",
    "crop",
    "d",
    "seed",
    "iterations",
    "parameters",
    "grid",
    "quick",
}
_QUICK_KEYS = {"iterations", "parameters", "grid"}


def _check_value(where: str, key: str, value: object) -> Value:
    """``value`` of parameter ``key`` converted to its type, or a ParameterError."""
    if key in _CHOICES:
        if not isinstance(value, str) or value not in _CHOICES[key]:
            msg = f"{where}: {key} must be one of {', '.join(_CHOICES[key])}, got {value!r}"
            raise ParameterError(msg)
        return value
    if key in _INT_MIN:
        if isinstance(value, bool) or not isinstance(value, int):
            msg = f"{where}: {key} must be an integer, got {value!r}"
            raise ParameterError(msg)
        if value < _INT_MIN[key]:
            msg = f"{where}: {key} must be at least {_INT_MIN[key]}, got {value}"
            raise ParameterError(msg)
        return value
    # rate and duration: positive finite numbers
    if isinstance(value, bool) or not isinstance(value, int | float):
        msg = f"{where}: {key} must be a number, got {value!r}"
        raise ParameterError(msg)
    if not (math.isfinite(value) and value > 0):
        msg = f"{where}: {key} must be a positive number, got {value!r}"
        raise ParameterError(msg)
    return float(value)


@dataclass(frozen=True)
class RunSpec:
    """One simulation of a sweep: a point of the grid and an iteration.

    ``run_id`` is a stable digest of everything that determines the run (definition name
    and version, variant, map, ``d``, crop, base seed, parameters, iteration), so a rerun of the
    same definition finds the runs it already did. ``seed`` drives the request stream.
    """

    run_id: str
    point: int
    iteration: int
    seed: int
    params: tuple[tuple[str, Value], ...]

    def param(self, key: str) -> Value:
        """The value of parameter ``key`` in this run."""
        return dict(self.params)[key]


@dataclass(frozen=True)
class ExperimentConfig:
    """A validated experiment definition (one variant: ``full`` or ``quick``).

    Attributes
    ----------
    name, version, title, figure
        Identity: the definition's name (``fig4`` ...), its version (bump it when a
        change alters results), a title and the paper figure it reproduces.
    workload
        ``"groups"`` (Tables 4-5) or ``"delivery"`` (Table 6).
    x
        The swept parameter on the figures' x axis.
    map, crop, d
        Map source (as ``skylanes simulate`` takes it), crop to the file's bounds, safety
        distance in metres.
    seed, iterations
        Base seed and number of iterations (random streams) per point.
    parameters, grid
        Fixed values and swept value lists, as sorted ``(key, value)`` pairs.
    variant
        ``"full"`` or ``"quick"``.
    """

    name: str
    version: int
    title: str
    figure: int
    workload: Workload
    x: str
    map: str
    crop: bool
    d: float
    seed: int
    iterations: int
    parameters: tuple[tuple[str, Value], ...]
    grid: tuple[tuple[str, tuple[Value, ...]], ...]
    variant: Literal["full", "quick"] = "full"
    source: str = field(default="", compare=False)

    def points(self) -> list[dict[str, Value]]:
        """Every point of the sweep: defaults, then fixed parameters, then grid values."""
        base: dict[str, Value] = {k: DEFAULTS[k] for k in _KEYS[self.workload]}
        base.update(self.parameters)
        keys = [k for k, _ in self.grid]
        out = []
        for combo in itertools.product(*(values for _, values in self.grid)):
            point = dict(base)
            point.update(zip(keys, combo, strict=True))
            out.append(point)
        return out

    def swept(self) -> tuple[str, ...]:
        """The swept parameters (grid keys), in definition order."""
        return tuple(k for k, _ in self.grid)

    def runs(self) -> list[RunSpec]:
        """Every (point, iteration) of the sweep, with its run id and seed."""
        out = []
        for i, point in enumerate(self.points()):
            params = tuple(sorted(point.items()))
            for it in range(self.iterations):
                ident = {
                    "config": self.name,
                    "version": self.version,
                    "variant": self.variant,
                    "map": self.map,
                    "crop": self.crop,
                    "d": self.d,
                    "seed": self.seed,
                    "iteration": it,
                    "params": params,
                }
                digest = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()
                out.append(RunSpec(digest[:16], i, it, self.run_seed(point, it), params))
        return out

    def run_seed(self, point: Mapping[str, Value], iteration: int) -> int:
        """The stream seed of ``point`` at ``iteration``.

        A SeedSequence of the base seed, the iteration and a digest of the
        stream-determining parameters (``SEED_KEYS``).
        """
        key = json.dumps({k: point[k] for k in sorted(point) if k in SEED_KEYS})
        words = np.frombuffer(hashlib.sha256(key.encode()).digest()[:8], dtype=np.uint32)
        ss = np.random.SeedSequence([self.seed, iteration, *(int(w) for w in words)])
        return int(ss.generate_state(1, dtype=np.uint32)[0])

    def with_overrides(
        self,
        *,
        map_source: str | None = None,
        hover: str | None = None,
        semantics: str | None = None,
        iterations: int | None = None,
    ) -> ExperimentConfig:
        """A copy with the map, hover policy, semantics or iteration count replaced.

        A replaced parameter becomes fixed (it leaves the grid if it was swept there).
        """
        cfg = self
        if map_source is not None:
            cfg = replace(cfg, map=map_source)
        for key, value in (("hover", hover), ("semantics", semantics)):
            if value is None:
                continue
            checked = _check_value("override", key, value)
            if key == cfg.x:
                msg = f"{cfg.name}: cannot fix {key}, it is the figure's x axis"
                raise ParameterError(msg)
            params = dict(cfg.parameters)
            params[key] = checked
            grid = tuple((k, v) for k, v in cfg.grid if k != key)
            cfg = replace(cfg, parameters=tuple(sorted(params.items())), grid=grid)
        if iterations is not None:
            if iterations < 1:
                msg = f"iterations must be at least 1, got {iterations}"
                raise ParameterError(msg)
            cfg = replace(cfg, iterations=iterations)
        return cfg

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready description (written beside the results)."""
        return {
            "name": self.name,
            "version": self.version,
            "variant": self.variant,
            "title": self.title,
            "figure": self.figure,
            "workload": self.workload,
            "x": self.x,
            "map": self.map,
            "crop": self.crop,
            "d": self.d,
            "seed": self.seed,
            "iterations": self.iterations,
            "parameters": dict(self.parameters),
            "grid": {k: list(v) for k, v in self.grid},
            "source": self.source,
        }


def _table(where: str, raw: Mapping[str, Any], key: str) -> dict[str, Any]:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        msg = f"{where}: [{key}] must be a table"
        raise ParameterError(msg)
    return value


def _typed(
    where: str,
    raw: Mapping[str, Any],
    key: str,
    kind: type,
    default: object = None,
) -> Any:  # noqa: ANN401 (the caller knows the kind it asked for)
    if key not in raw:
        if default is None:
            msg = f"{where}: missing required key {key!r}"
            raise ParameterError(msg)
        return default
    value = raw[key]
    ok = isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value, ok = float(value), True
    if not ok:
        msg = f"{where}: {key} must be of type {kind.__name__}, got {value!r}"
        raise ParameterError(msg)
    return value


def parse_config(
    raw: Mapping[str, Any], *, quick: bool = False, source: str = "<config>"
) -> ExperimentConfig:
    """Validate a parsed TOML document into an :class:`ExperimentConfig`.

    Raises
    ------
    ParameterError
        On an unknown or missing key, a value of the wrong type or out of its domain, a
        parameter both fixed and swept, an empty grid list, or an x axis that is not swept.
    """
    where = source
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        allowed_keys = ", ".join(sorted(_TOP_KEYS))
        msg = f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {allowed_keys}"
        raise ParameterError(msg)
    version = _typed(where, raw, "version", int)
    if version < 1:
        msg = f"{where}: version must be a positive integer, got {version}"
        raise ParameterError(msg)
    name = _typed(where, raw, "name", str)
    workload = _typed(where, raw, "workload", str)
    if workload not in _KEYS:
        msg = f"{where}: workload must be one of {', '.join(_KEYS)}, got {workload!r}"
        raise ParameterError(msg)
    params = _table(where, raw, "parameters")
    grid = _table(where, raw, "grid")
    iterations = _typed(where, raw, "iterations", int)
    if quick:
        iterations, params, grid = _with_quick(where, raw, iterations, params, grid)
    if iterations < 1:
        msg = f"{where}: iterations must be at least 1, got {iterations}"
        raise ParameterError(msg)
    fixed = _fixed(where, params, workload)
    swept = _swept(where, grid, workload, fixed)
    x = _typed(where, raw, "x", str)
    if x not in grid:
        msg = f"{where}: x axis {x!r} is not a swept parameter (grid: {', '.join(grid) or 'none'})"
        raise ParameterError(msg)
    d = _typed(where, raw, "d", float, 10.0)
    if not (math.isfinite(d) and d > 0):
        msg = f"{where}: d must be a positive number of metres, got {d}"
        raise ParameterError(msg)
    return ExperimentConfig(
        name=name,
        version=version,
        title=_typed(where, raw, "title", str, name),
        figure=_typed(where, raw, "figure", int, 0),
        workload=workload,
        x=x,
        map=_typed(where, raw, "map", str),
        crop=_typed(where, raw, "crop", bool, False),  # noqa: FBT003
        d=d,
        seed=_typed(where, raw, "seed", int, 0),
        iterations=iterations,
        parameters=tuple(sorted(fixed.items())),
        grid=tuple(swept),
        variant="quick" if quick else "full",
        source=source,
    )


def _with_quick(
    where: str,
    raw: Mapping[str, Any],
    iterations: int,
    params: dict[str, Any],
    grid: dict[str, Any],
) -> tuple[int, dict[str, Any], dict[str, Any]]:
    """``iterations``, ``params`` and ``grid`` with the ``[quick]`` table's overrides."""
    q = _table(where, raw, "quick")
    bad = sorted(set(q) - _QUICK_KEYS)
    if bad:
        msg = f"{where}: unknown key(s) in [quick]: {', '.join(bad)}"
        raise ParameterError(msg)
    iterations = _typed(f"{where} [quick]", q, "iterations", int, iterations)
    params = {**params, **_table(f"{where} [quick]", q, "parameters")}
    grid = {**grid, **_table(f"{where} [quick]", q, "grid")}
    return iterations, params, grid


def _fixed(where: str, params: Mapping[str, Any], workload: str) -> dict[str, Value]:
    """The checked ``[parameters]`` of a definition of ``workload``."""
    allowed = _KEYS[workload]
    fixed: dict[str, Value] = {}
    for key, value in params.items():
        if key not in allowed:
            msg = (
                f"{where}: unknown parameter {key!r} for workload {workload!r}; "
                f"allowed: {', '.join(allowed)}"
            )
            raise ParameterError(msg)
        fixed[key] = _check_value(f"{where} [parameters]", key, value)
    return fixed


def _swept(
    where: str, grid: Mapping[str, Any], workload: str, fixed: Mapping[str, Value]
) -> list[tuple[str, tuple[Value, ...]]]:
    """The checked ``[grid]`` of a definition of ``workload`` whose fixed values are ``fixed``."""
    allowed = _KEYS[workload]
    swept: list[tuple[str, tuple[Value, ...]]] = []
    for key, values in grid.items():
        if key not in allowed:
            msg = (
                f"{where}: unknown grid parameter {key!r} for workload {workload!r}; "
                f"allowed: {', '.join(allowed)}"
            )
            raise ParameterError(msg)
        if key in fixed:
            msg = f"{where}: {key} is both fixed in [parameters] and swept in [grid]"
            raise ParameterError(msg)
        if not isinstance(values, list) or not values:
            msg = f"{where}: grid {key} must be a non-empty list, got {values!r}"
            raise ParameterError(msg)
        checked = tuple(_check_value(f"{where} [grid]", key, v) for v in values)
        if len(set(checked)) != len(checked):
            msg = f"{where}: grid {key} lists a value twice: {list(checked)}"
            raise ParameterError(msg)
        swept.append((key, checked))
    return swept


def _read_toml(text_of: Callable[[], str], where: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text_of())
    except tomllib.TOMLDecodeError as exc:
        msg = f"{where}: not valid TOML: {exc}"
        raise ParameterError(msg) from exc


def load_config(name: str, *, quick: bool = False) -> ExperimentConfig:
    """Load a packaged definition (``fig4`` ... ``fig9``) or a ``.toml`` file by path.

    Raises
    ------
    ParameterError
        For an unknown name, an unreadable or invalid file.
    """
    if name in CONFIG_NAMES:
        ref = resources.files("skylanes.experiments") / "configs" / f"{name}.toml"
        raw = _read_toml(ref.read_text, f"{name}.toml")
        return parse_config(raw, quick=quick, source=f"{name}.toml")
    path = Path(name)
    if path.suffix != ".toml":
        msg = (
            f"unknown experiment {name!r}: choose one of {', '.join(CONFIG_NAMES)} or a .toml file"
        )
        raise ParameterError(msg)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        msg = f"cannot read {path}: {exc.strerror or exc}"
        raise ParameterError(msg) from exc
    return parse_config(_read_toml(lambda: text, str(path)), quick=quick, source=str(path))
