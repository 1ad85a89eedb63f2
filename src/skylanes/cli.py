"""The ``skylanes`` command line.

Every error caused by bad input is reported as one line on stderr with exit code 2;
``--debug`` shows the traceback of unexpected failures instead of a one-line message.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from typing import TYPE_CHECKING, NoReturn

from skylanes import __version__
from skylanes.errors import ParameterError, SkylanesError

if TYPE_CHECKING:
    from collections.abc import Sequence

logger = logging.getLogger(__name__)

EXIT_USAGE = 2
EXIT_INTERNAL = 1


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _add_map_args(p: argparse.ArgumentParser, *, crop: bool = True) -> None:
    p.add_argument(
        "map",
        metavar="MAP",
        help="helsinki, finland-test, a .osm/.osm.bz2/.osm.pbf/.graphml file, "
        "grid:ROWSxCOLS:SPACING_M, or a graph built with graph-build (.npz)",
    )
    p.add_argument(
        "--d",
        type=float,
        default=None,
        metavar="METRES",
        help="safety distance and unit-edge length (default 10)",
    )
    if crop:
        p.add_argument(
            "--crop", action="store_true", help="crop to the bounds recorded in the file"
        )


def _parser() -> _Parser:
    parser = _Parser(
        prog="skylanes",
        description="Collision-free drone trajectories for UTM on a space-time graph.",
    )
    parser.add_argument("--version", action="version", version=f"skylanes {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of failures")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("graph-stats", help="build the flight graph of a map and print its sizes")
    _add_map_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("graph-export", help="write the unit graph as WGS84 GeoJSON")
    _add_map_args(p)
    p.add_argument("--geojson", required=True, metavar="FILE", help="output GeoJSON file")

    p = sub.add_parser("graph-build", help="build a flight graph once and save it (.npz)")
    _add_map_args(p)
    p.add_argument("-o", "--out", required=True, metavar="FILE", help="output .npz file")

    p = sub.add_parser(
        "verify",
        help="check separation and kinematics of a schedule table, from positions alone",
        description="Exit code 0: no violation; 1: violations or illegal steps found; "
        "2: bad input.",
    )
    p.add_argument("schedule", metavar="SCHEDULE", help="schedule table (.parquet or .csv)")
    p.add_argument("--map", default=None, help="also check every step against this map")
    p.add_argument(
        "--d",
        type=float,
        default=None,
        metavar="METRES",
        help="safety distance (default: the schedule's recorded d, else 10)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("demo", help="the main job, on the embedded default map")
    p.add_argument("--map", default=None, help="map to use instead of the default (helsinki)")
    p.add_argument("--d", type=float, default=10.0, metavar="METRES", help="safety distance")
    return parser


def _load_unit(source: str, d: float | None, *, crop: bool = False) -> tuple[object, float]:
    """Load or build the unit graph of ``source``; returns it and the seconds it took."""
    from skylanes.graph import build_unit_graph, load_graph, load_map

    t0 = time.perf_counter()
    if source.lower().endswith(".npz"):
        if crop:
            msg = "--crop does not apply to a built graph (.npz); crop when building it"
            raise ParameterError(msg)
        unit = load_graph(source)
        if d is not None and not (math.isfinite(d) and abs(d - unit.d) <= 1e-12):
            msg = f"{source} was built with d = {unit.d:g}; rebuild it for d = {d:g}"
            raise ParameterError(msg)
    else:
        spatial = load_map(source, crop_to_bounds=crop)
        unit = build_unit_graph(spatial, d=10.0 if d is None else d)
    return unit, time.perf_counter() - t0


def _stats_table(stats: dict[str, object]) -> str:
    width = max(len(k) for k in stats)
    lines = []
    for key, value in stats.items():
        if isinstance(value, float):
            text = f"{value:,.4f}".rstrip("0").rstrip(".")
        elif isinstance(value, int):
            text = f"{value:,}"
        elif isinstance(value, list):
            text = " x ".join(f"{v:,.1f}" for v in value)
        else:
            text = str(value)
        lines.append(f"  {key:<{width}}  {text}")
    return "\n".join(lines)


def _cmd_graph_stats(args: argparse.Namespace) -> int:
    from skylanes.graph import UnitGraph, graph_stats

    unit, seconds = _load_unit(args.map, args.d, crop=args.crop)
    assert isinstance(unit, UnitGraph)
    stats = graph_stats(unit, build_seconds=seconds).to_dict()
    if args.json:
        print(json.dumps(stats))
    else:
        print(f"flight graph of {unit.source} (d = {unit.d:g} m, CRS {unit.crs or 'local'})")
        print(_stats_table(stats))
    return 0


def _cmd_graph_export(args: argparse.Namespace) -> int:
    from skylanes.graph import UnitGraph, write_geojson

    unit, _ = _load_unit(args.map, args.d, crop=args.crop)
    assert isinstance(unit, UnitGraph)
    path = write_geojson(unit, args.geojson)
    print(f"wrote {unit.n_edges // 2:,} unit segments ({unit.n_edges:,} directed edges) to {path}")
    return 0


def _cmd_graph_build(args: argparse.Namespace) -> int:
    from skylanes.graph import UnitGraph, save_graph

    unit, seconds = _load_unit(args.map, args.d, crop=args.crop)
    assert isinstance(unit, UnitGraph)
    path = save_graph(unit, args.out)
    print(
        f"built {unit.n_vertices:,} unit vertices, {unit.n_edges:,} directed unit edges "
        f"in {seconds:.2f} s; saved to {path}"
    )
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from skylanes.graph import UnitGraph
    from skylanes.schedule import read_schedule
    from skylanes.verify import check_kinematics, check_separation

    table, meta = read_schedule(args.schedule)
    d = args.d if args.d is not None else float(meta.get("d") or 10.0)
    unit = None
    if args.map is not None:
        loaded, _ = _load_unit(args.map, d)
        assert isinstance(loaded, UnitGraph)
        unit = loaded
    sep = check_separation(table, d=d)
    kin = check_kinematics(table, d=d, unit=unit)
    report = sep.to_dict()
    report.update(
        d=d,
        too_long_steps=kin.too_long,
        ground_moves=kin.ground_moves,
        off_graph_steps=kin.off_graph if unit is not None else None,
        wrong_positions=kin.wrong_position if unit is not None else None,
        kinematics_ok=kin.ok,
    )
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"{args.schedule}: {sep.operations:,} operations, "
            f"{sep.airborne_steps:,} airborne steps"
        )
        print(
            f"  separation violations  {sep.violations} ({sep.violations_with_hover} with hover)"
        )
        shown = "n/a" if sep.min_separation_m is None else f"{sep.min_separation_m:.3f} m"
        print(f"  min separation         {shown} (d = {d:g} m)")
        print(f"  longest step           {kin.max_step_m:.3f} m")
        print(f"  kinematics             {'ok' if kin.ok else 'FAILED'}")
        for ex in sep.examples:
            print(f"  violation: {ex}")
        for text in kin.examples:
            print(f"  illegal step: {text}")
    return 0 if sep.violations == 0 and kin.ok else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from skylanes.graph import DEFAULT_MAP, UnitGraph, graph_stats

    source = args.map or DEFAULT_MAP
    print(f"skylanes demo: building the flight graph of {source!r} (d = {args.d:g} m)")
    unit, seconds = _load_unit(source, args.d)
    assert isinstance(unit, UnitGraph)
    print(_stats_table(graph_stats(unit, build_seconds=seconds).to_dict()))
    print("Map data (c) OpenStreetMap contributors, ODbL.")
    return 0


_COMMANDS = {
    "graph-stats": _cmd_graph_stats,
    "graph-export": _cmd_graph_export,
    "graph-build": _cmd_graph_build,
    "verify": _cmd_verify,
    "demo": _cmd_demo,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``skylanes`` command line; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return _COMMANDS[args.command](args)
    except SkylanesError as exc:
        print(f"skylanes {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("skylanes: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if args.debug:
            raise
        one_line = " ".join(str(exc).split()) or type(exc).__name__
        print(
            f"skylanes {args.command}: internal error: {one_line} (rerun with --debug)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
