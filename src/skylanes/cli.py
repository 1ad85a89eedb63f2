"""The ``skylanes`` command line.

Every error caused by bad input is reported as one line on stderr with exit code 2;
``--debug`` shows the traceback of unexpected failures instead of a one-line message.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from skylanes import __version__
from skylanes._extras import EXTRAS, require_extra
from skylanes.errors import ParameterError, SkylanesError

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from skylanes.experiments.config import ExperimentConfig

logger = logging.getLogger(__name__)

EXIT_USAGE = 2
EXIT_INTERNAL = 1

CLOCKS = ("greedy", "certified", "pareto")
"""``--clocks``: :data:`skylanes.planners.fast.CLOCKS`, without importing the planners."""


HOVER = ("free", "reserved")
SEMANTICS = ("paper", "skylanes")
DEFAULT_HOVER = "reserved"
"""The hover policy of ``simulate``, ``bench`` and ``demo`` unless told otherwise."""
DEFAULT_SEMANTICS = "paper"
"""The semantics of ``simulate`` and ``demo`` unless told otherwise."""

_DEFAULTS_NOTE = (
    "simulate, bench and demo plan with hover 'reserved' and the paper's semantics unless "
    "told otherwise: every planner implements the paper's semantics (the paper's own planner "
    "no other), and with reserved hover points the independent separation check must find "
    "no violation. experiment takes both from its definition instead: fig4 ... fig9 fix "
    "hover 'free' and the paper's semantics, the paper's model, to reproduce its figures."
)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows the default of every option that has one.

    A default of ``None`` (or ``False`` for a flag) means "not given"; the option's help
    says what that means.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, exit code 2, and whose help shows defaults."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # noqa: ANN401 - argparse's own
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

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
        help="safety distance and unit-edge length (default: 10, or a .npz graph's own)",
    )
    if crop:
        p.add_argument(
            "--crop", action="store_true", help="crop to the bounds recorded in the file"
        )


def _add_policy_args(p: argparse.ArgumentParser, *, semantics: bool = True) -> None:
    p.add_argument(
        "--hover", choices=HOVER, default=DEFAULT_HOVER, help="hover policy of the airspace"
    )
    if semantics:
        p.add_argument(
            "--semantics",
            choices=SEMANTICS,
            default=DEFAULT_SEMANTICS,
            help="paper: take off at t_s, MaxFlight between arrivals; skylanes: may wait on "
            "the ground, MaxFlight from departures",
        )


def _parser() -> _Parser:
    parser = _Parser(
        prog="skylanes",
        description="Collision-free drone trajectories for UTM on a space-time graph.",
        epilog=_DEFAULTS_NOTE,
    )
    parser.add_argument("--version", action="version", version=f"skylanes {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of failures")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _add_graph_commands(sub)
    _add_zones(sub)
    _add_verify(sub)
    _add_intents(sub)
    _add_simulate(sub)
    _add_bench(sub)
    _add_experiment(sub)
    _add_plot(sub)
    _add_view(sub)
    _add_demo(sub)
    _add_compile(sub)
    _add_service_commands(sub)
    return parser


def _add_graph_commands(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers
    p = sub.add_parser("graph-stats", help="build the flight graph of a map and print its sizes")
    _add_map_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")

    p = sub.add_parser("graph-export", help="write the unit graph as WGS84 GeoJSON")
    _add_map_args(p)
    p.add_argument("--geojson", required=True, metavar="FILE", help="output GeoJSON file")
    p.add_argument(
        "--zones",
        default=None,
        metavar="FILE",
        help="mark the pieces these zones block (properties blocked and zones)",
    )
    _add_zone_time_args(p)

    p = sub.add_parser("graph-build", help="build a flight graph once and save it (.npz)")
    _add_map_args(p)
    p.add_argument("-o", "--out", required=True, metavar="FILE", help="output .npz file")


def _add_zone_time_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--epoch",
        default=None,
        metavar="INSTANT",
        help="zone files with ISO 8601 times: the instant at which step 0 starts",
    )
    p.add_argument(
        "--step-seconds",
        type=float,
        default=None,
        metavar="S",
        help="zone files with ISO 8601 times: the length of one step (d / v_max)",
    )


def _add_zones(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser(
        "zones",
        help="report what each zone of a GeoJSON or ED-269 file blocks in a map's flight graph",
        description="Reads the zones (no-fly zones, temporary restrictions) of FILE and "
        "counts the directed unit edges and hover points each blocks. Exit code 0: done; "
        "2: bad input.",
    )
    _add_map_args(p)
    p.add_argument("file", metavar="FILE", help="zones: GeoJSON or EUROCAE ED-269 JSON")
    _add_zone_time_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _add_verify(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser(
        "verify",
        help="check separation and kinematics of a schedule table, from positions alone",
        description="Exit code 0: no violation; 1: violations, illegal steps or zone "
        "incursions found; 2: bad input.",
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
    p.add_argument(
        "--zones",
        default=None,
        metavar="FILE",
        help="also count zone incursions: steps in which a drone is inside an active zone",
    )
    p.add_argument(
        "--lead",
        type=int,
        default=None,
        metavar="STEPS",
        help="zones: count from each zone's announce + STEPS on, but the way out of a drone "
        "inside it then (default: the lead the schedule records, if any)",
    )
    _add_zone_time_args(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _add_intents(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser(
        "intents",
        help="write a schedule's operations as ASTM F3548 operational intents (JSON)",
        description="Every operation of SCHEDULE becomes an operational intent whose 4D "
        "volumes contain its trajectory with the margin d / 2, in WGS84 (docs/f3548.md). "
        "Exit code 0: written; 2: bad input.",
    )
    p.add_argument("schedule", metavar="SCHEDULE", help="schedule table (.parquet or .csv)")
    p.add_argument("--map", required=True, help="the map (or .npz graph) the schedule is on")
    p.add_argument(
        "--epoch", required=True, metavar="INSTANT", help="ISO 8601 instant at which step 0 starts"
    )
    p.add_argument("--out", required=True, metavar="FILE", help="output JSON file")
    p.add_argument(
        "--step-seconds",
        type=float,
        default=1.0,
        metavar="S",
        help="the length of one step (d / v_max)",
    )
    p.add_argument(
        "--altitude-offset",
        type=float,
        default=0.0,
        metavar="METRES",
        help="the map's WGS84 height of z = 0 (an altitude is z + offset)",
    )
    p.add_argument("--manager", default="skylanes", help="the USS publishing the intents")
    p.add_argument(
        "--uss-base-url",
        default="http://localhost:8000",
        metavar="URL",
        help="the base URL of this USS's F3548 API",
    )
    p.add_argument(
        "--max-substeps",
        type=int,
        default=8,
        metavar="N",
        help="the finest cut of the volumes in time, in pieces per step",
    )
    p.add_argument(
        "--max-vertices",
        type=int,
        default=10_000,
        metavar="N",
        help="the most polygon vertices of one intent (at most F3548's 10,000)",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def _add_simulate(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser(
        "simulate",
        help="simulate a request stream on a map and verify the schedule",
        description="Exit code 0: done; 1: a run with hover 'reserved' produced a "
        "separation violation; 2: bad input. The planner, hover policy and semantics are "
        "printed with the results.",
        epilog=_DEFAULTS_NOTE,
    )
    _add_map_args(p)
    _add_workload_args(p)
    _add_policy_args(p)
    p.add_argument(
        "--planner", choices=["fast", "paper", "baseline"], default="fast", help="group planner"
    )
    p.add_argument(
        "--workload", choices=["groups", "delivery"], default="groups", help="request kind"
    )
    p.add_argument(
        "--algorithm",
        choices=["groups", "baseline"],
        default=None,
        help="delivery planner: the group planner (--planner, the default) or the paper's "
        "baseline",
    )
    p.add_argument("--warehouses", type=int, default=1, help="delivery: warehouses (Nw)")
    p.add_argument("--chargers", type=int, default=0, help="delivery: chargers (Nch)")
    p.add_argument("--battery", type=int, default=250, help="delivery: battery H in steps")
    p.add_argument("--client-deadline", type=int, default=250, help="delivery: steps to client")
    p.add_argument("--return-deadline", type=int, default=1000, help="delivery: steps to return")
    p.add_argument("--charge-time", type=int, default=10, help="delivery: charging steps")
    p.add_argument("--requests", default=None, metavar="FILE", help="replay this stream")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="threads planning at once (fast planner, group requests)",
    )
    p.add_argument(
        "--clocks",
        choices=CLOCKS,
        default="greedy",
        help="fast planner, max_flight clocks: greedy (the paper's, default), certified or "
        "pareto (exact, slower)",
    )
    p.add_argument(
        "--zones",
        default=None,
        metavar="FILE",
        help="airspace constraints (GeoJSON or ED-269), each in force from its announce step; "
        "the flights one crosses are rerouted then (fast planner, one worker, groups)",
    )
    _add_zone_time_args(p)
    p.add_argument(
        "--lead",
        type=int,
        default=3,
        metavar="STEPS",
        help="in-flight replanning: the steps an answer needs to reach a drone (1 to 10)",
    )
    p.add_argument(
        "--deviations",
        type=float,
        default=0.0,
        metavar="P",
        help="each flight deviates once with probability P (a navigation error beyond "
        "conformance_m, at a random step) and is replanned from where it is",
    )
    p.add_argument(
        "--comm-loss",
        type=float,
        default=0.0,
        metavar="P",
        help="each flight loses its link once with probability P (past comm_loss_s it "
        "hovers, then is replanned)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def _add_bench(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser(
        "bench",
        help="plan one stream with the paper's planner and with fast, side by side",
        description="Both planners plan under the paper's semantics, the only ones the "
        "paper's planner implements.",
    )
    _add_map_args(p)
    _add_workload_args(p, duration=120.0)
    _add_policy_args(p, semantics=False)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--clocks",
        choices=CLOCKS,
        default="greedy",
        help="fast, max_flight clocks: greedy (the paper's, default), certified or pareto "
        "(exact, slower)",
    )


def _add_experiment(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser(
        "experiment",
        help="run a sweep of the paper's Section V (fig4 ... fig9) on Dask",
        description="Every (point, iteration) is one Dask task; finished runs are kept in "
        "DIR/runs/, so a rerun resumes. The hover policy and semantics come from the "
        "definition (fig4 ... fig9: hover free, paper semantics, the paper's model) unless "
        "--hover or --semantics is given; they are printed with the results. Needs the "
        "'experiments' extra. Exit code 0: done; 2: bad input.",
    )
    p.add_argument("name", metavar="NAME", help="fig4 ... fig9, or a definition file (.toml)")
    p.add_argument("--quick", action="store_true", help="the short variant ([quick] table)")
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", default=None, metavar="ADDRESS", help="join a cluster")
    where.add_argument("--slurm", action="store_true", help="start workers as SLURM jobs")
    p.add_argument("--slurm-cores", type=int, default=1, help="SLURM: workers per job")
    p.add_argument("--slurm-memory", default="4GB", help="SLURM: memory per job")
    p.add_argument("--slurm-walltime", default="02:00:00", help="SLURM: walltime per job")
    p.add_argument("--slurm-queue", default=None, help="SLURM: partition")
    p.add_argument("--slurm-account", default=None, help="SLURM: account")
    p.add_argument("--map", default=None, help="map to use instead of the definition's")
    p.add_argument(
        "--hover", choices=HOVER, default=None, help="fix the hover (default: the definition's)"
    )
    p.add_argument(
        "--semantics",
        choices=SEMANTICS,
        default=None,
        help="fix the semantics (default: the definition's)",
    )
    p.add_argument(
        "--iterations", type=int, default=None, help="iterations (default: the definition's)"
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _add_plot(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser("plot", help="draw an experiment's figure from its results table")
    p.add_argument("name", metavar="NAME", help="fig4 ... fig9, or a definition file (.toml)")
    p.add_argument("--results", required=True, metavar="DIR", help="the experiment's --out")
    p.add_argument("--out", default=None, metavar="DIR", help="where to write (default: DIR)")


def _add_view(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser(
        "view",
        help="write the airspace viewer of a simulation's output folder (one HTML file)",
        description="Writes one self-contained HTML page (nothing is fetched when it is "
        "opened) with the unit graph, the run's zones, every drone in time and the "
        "occupancy per street. The map, d and crop come from RUN_DIR/summary.json unless "
        "given.",
    )
    p.add_argument("run_dir", metavar="RUN_DIR", help="the --out folder of skylanes simulate")
    p.add_argument(
        "--out", default=None, metavar="FILE.html", help="the page (default: RUN_DIR/view.html)"
    )
    p.add_argument("--map", default=None, metavar="MAP", help="the map the run was made on")
    p.add_argument("--d", type=float, default=None, metavar="METRES", help="its safety distance")
    p.add_argument(
        "--crop",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="crop the map to its recorded bounds (default: as the run did)",
    )
    p.add_argument(
        "--zones",
        default=None,
        metavar="FILE",
        help="zones to show (default: RUN_DIR/zones.geojson when the run had zones)",
    )
    p.add_argument(
        "--basemap",
        action="store_true",
        help="add the buildings, water and green areas of the map's OpenStreetMap file "
        "(a layer of the page, off until turned on)",
    )
    p.add_argument(
        "--serve", action="store_true", help="then serve the page on a local port until Ctrl-C"
    )
    p.add_argument("--port", type=int, default=0, help="--serve: the port (0: any free one)")


def _cmd_view(args: argparse.Namespace) -> int:
    from skylanes.viz.viewer import read_run, write_page

    t0 = time.perf_counter()
    data = read_run(
        args.run_dir,
        map_source=args.map,
        d=args.d,
        crop=args.crop,
        zones_file=args.zones,
        basemap=args.basemap,
    )
    out = Path(args.out) if args.out is not None else Path(args.run_dir) / "view.html"
    path = write_page(data, out)
    size = path.stat().st_size
    shown = f"{size / 1e6:.1f} MB" if size >= 1e6 else f"{size / 1e3:.0f} kB"
    print(
        f"wrote {path} ({shown}: {data['traffic']['count']:,} operations, "
        f"{len(data['zones'])} zones) in {time.perf_counter() - t0:.1f} s"
    )
    if args.serve:
        _serve_file(path, args.port)
    return 0


def _serve_file(path: Path, port: int) -> None:
    """Serve ``path`` alone at ``http://127.0.0.1:PORT/`` until interrupted."""
    import http.server
    import webbrowser

    body = path.read_bytes()

    class _Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            if self.path not in ("/", f"/{path.name}"):
                self.send_error(404)
                return
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002, ANN401
            logger.info(format, *args)

    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", port), _Page)
    except OSError as exc:
        msg = f"cannot serve on port {port}: {exc.strerror or exc}"
        raise ParameterError(msg) from exc
    url = f"http://127.0.0.1:{server.server_address[1]}/"
    print(f"serving the page at {url} (Ctrl-C to stop)", flush=True)
    webbrowser.open(url)
    try:
        server.serve_forever()
    finally:
        server.server_close()


def _add_demo(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    p = sub.add_parser(
        "demo",
        help="the main job: simulate traffic on the embedded map",
        description="Simulates a stream of group requests (3 groups of 2) with the fast "
        "planner, checks the schedule independently and draws a sample of the routes.",
        epilog=_DEFAULTS_NOTE,
    )
    p.add_argument("--map", default=None, help="map to use instead of the default (helsinki)")
    p.add_argument("--d", type=float, default=10.0, metavar="METRES", help="safety distance")
    p.add_argument("--out", default="skylanes-demo", metavar="DIR", help="output directory")
    p.add_argument("--duration", type=float, default=300.0, help="simulated seconds")
    p.add_argument("--rate", type=float, default=1.0, help="requests per second")
    _add_policy_args(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the request stream")


def _add_compile(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers action
    sub.add_parser(
        "compile",
        help="compile the numba kernels into the cache now (else the first run does)",
        description="Compiles (or loads) every kernel a first run of demo, simulate or "
        "serve calls, on a small built-in map, into numba's cache; `make demo` and `make "
        "test` run it after installing. Nothing is written but the cache.",
    )


_SERVICE_COMMANDS = {
    "serve": "run the USS: the HTTP API for operators",
    "operators": "manage the USS's operators and their API keys",
}


def _add_service_commands(sub: Any) -> None:  # noqa: ANN401 - argparse's private subparsers
    try:
        from skylanes.service._cli import add_parsers
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in EXTRAS["service"]:
            raise
        # without the service extra the commands are listed; running one says what to install
        for name, text in _SERVICE_COMMANDS.items():
            p = sub.add_parser(name, help=f"{text} (needs skylanes[service])", add_help=False)
            p.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        return
    add_parsers(sub)


def _add_workload_args(p: argparse.ArgumentParser, *, duration: float = 600.0) -> None:
    p.add_argument("--rate", type=float, default=1.0, help="requests per second (lambda)")
    p.add_argument("--duration", type=float, default=duration, help="simulated seconds")
    p.add_argument("--groups", type=int, default=3, help="waypoint groups per request (k)")
    p.add_argument("--group-size", type=int, default=2, help="vertices per group (p)")
    p.add_argument("--leg-limit", type=int, default=200, help="max flight steps per leg")
    p.add_argument("--seed", type=int, default=0, help="seed of the request stream")


class _Progress:
    """A one-line progress bar on stderr, only when stderr is a terminal."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.enabled = sys.stderr.isatty()
        self.t0 = time.monotonic()
        self.last = 0.0

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.last < 0.2 and done < total:
            return
        self.last = now
        elapsed = now - self.t0
        eta = elapsed / done * (total - done) if done else 0.0
        width = 30
        fill = int(width * done / max(total, 1))
        sys.stderr.write(
            f"\r{self.label} [{'#' * fill}{'.' * (width - fill)}] {done}/{total} "
            f"{elapsed:5.1f}s elapsed, ~{eta:4.0f}s left "
        )
        if done >= total:
            sys.stderr.write("\n")
        sys.stderr.flush()


def _say_if_compiling(planner: str) -> None:
    """One line on stderr when the planner's kernels are still to be compiled (first run)."""
    if planner != "fast":
        return
    from skylanes.planners.warmup import compiling_message, kernels_cached

    if not kernels_cached():
        print(compiling_message(), file=sys.stderr, flush=True)


def _load_unit(source: str, d: float | None, *, crop: bool = False) -> tuple[object, float]:
    """Load or build the unit graph of ``source``; returns it and the seconds it took."""
    from skylanes.graph import open_flight_graph

    t0 = time.perf_counter()
    unit = open_flight_graph(source, d=d, crop=crop)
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


def _load_zone_file(args: argparse.Namespace, path: str) -> list[Any]:
    from skylanes.zones import load_zones

    return load_zones(path, epoch=args.epoch, step_s=args.step_seconds)


def _cmd_graph_export(args: argparse.Namespace) -> int:
    from skylanes.graph import UnitGraph, write_geojson
    from skylanes.zones import write_blocked_geojson

    zones = _load_zone_file(args, args.zones) if args.zones is not None else None
    unit, _ = _load_unit(args.map, args.d, crop=args.crop)
    assert isinstance(unit, UnitGraph)
    if zones is None:
        path = write_geojson(unit, args.geojson)
    else:
        path = write_blocked_geojson(unit, zones, args.geojson)
    print(f"wrote {unit.n_edges // 2:,} unit segments ({unit.n_edges:,} directed edges) to {path}")
    return 0


def _cmd_zones(args: argparse.Namespace) -> int:
    import numpy as np

    from skylanes.graph import UnitGraph
    from skylanes.zones import blocked_resources

    zones = _load_zone_file(args, args.file)
    unit, _ = _load_unit(args.map, args.d, crop=args.crop)
    assert isinstance(unit, UnitGraph)
    t0 = time.perf_counter()
    blocked = [blocked_resources(unit, z) for z in zones]
    seconds = time.perf_counter() - t0
    empty = np.empty(0, dtype=np.int64)
    edges = np.unique(np.concatenate([b.edges for b in blocked] or [empty]))
    verts = np.unique(np.concatenate([b.vertices for b in blocked] or [empty]))
    per_zone = [
        {
            "id": z.id,
            "edges": int(b.edges.shape[0]),
            "hover_points": int(b.vertices.shape[0]),
            "area_m2": round(z.area_m2, 1),
        }
        for z, b in zip(zones, blocked, strict=True)
    ]
    report = {
        "zones": len(zones),
        "blocked_edges": int(edges.shape[0]),
        "blocked_hover_points": int(verts.shape[0]),
        "per_zone": per_zone,
        "seconds": round(seconds, 6),
    }
    if args.json:
        print(json.dumps(report))
        return 0
    print(
        f"{len(zones)} zones on {unit.source} (d = {unit.d:g} m): {edges.shape[0]:,} of "
        f"{unit.n_edges:,} directed unit edges and {verts.shape[0]:,} of "
        f"{unit.n_vertices:,} hover points blocked, in {seconds:.3f} s"
    )
    width = max([len(z["id"]) for z in per_zone] + [4])
    print(f"  {'zone':<{width}}  {'edges':>8}  {'hover points':>12}  {'area m2':>14}")
    for z in per_zone:
        print(
            f"  {z['id']:<{width}}  {z['edges']:>8,}  {z['hover_points']:>12,}  "
            f"{z['area_m2']:>14,.0f}"
        )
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
    zones = _load_zone_file(args, args.zones) if args.zones is not None else None
    unit = None
    if args.map is not None:
        loaded, _ = _load_unit(args.map, d)
        assert isinstance(loaded, UnitGraph)
        unit = loaded
    sep = check_separation(table, d=d)
    kin = check_kinematics(table, d=d, unit=unit)
    zone_report = None
    if zones is not None:
        from skylanes.verify import zone_incursions

        crs = meta.get("crs") or (unit.crs if unit is not None else None)
        if not isinstance(crs, str):
            msg = (
                f"{args.schedule} records no CRS (and --map gives none): zones in WGS84 "
                "cannot be placed on its positions"
            )
            raise ParameterError(msg)
        lead = args.lead if args.lead is not None else meta.get("lead")
        if lead is not None and (not isinstance(lead, int) or lead < 0):
            msg = f"--lead must be a whole number of steps >= 0, got {lead!r}"
            raise ParameterError(msg)
        zone_report = zone_incursions(table, zones, crs=crs, lead=lead)
    report = sep.to_dict()
    report.update(
        d=d,
        too_long_steps=kin.too_long,
        ground_moves=kin.ground_moves,
        off_graph_steps=kin.off_graph if unit is not None else None,
        wrong_positions=kin.wrong_position if unit is not None else None,
        kinematics_ok=kin.ok,
    )
    if zone_report is not None:
        report.update(
            zones=zone_report.zones,
            zone_incursions=zone_report.zone_incursions,
            zone_examples=zone_report.examples,
        )
    incursions = zone_report.zone_incursions if zone_report is not None else 0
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
        if zone_report is not None:
            print(f"  zone incursions        {incursions} ({zone_report.zones} zones)")
        for ex in sep.examples:
            print(f"  violation: {ex}")
        for text in kin.examples:
            print(f"  illegal step: {text}")
        for ex in zone_report.examples if zone_report is not None else []:
            print(
                f"  zone incursion: operation {ex['operation']!r} in zone {ex['zone']!r} "
                f"at step {ex['t']}"
            )
    return 0 if sep.violations == 0 and kin.ok and incursions == 0 else 1


def _schedule_on_map(table: Any, unit: Any, path: str) -> None:  # noqa: ANN401 - pandas
    """Refuse a schedule whose rows are not at their vertices of ``unit``."""
    import numpy as np

    from skylanes.errors import ScheduleError

    verts = table["vertex"].to_numpy()
    if verts.size and (verts.min() < 0 or verts.max() >= unit.n_vertices):
        msg = f"{path} names unit vertices that {unit.source} does not have"
        raise ScheduleError(msg)
    xyz = table[["x", "y", "z"]].to_numpy(dtype=np.float64)
    if verts.size and not np.allclose(xyz, unit.xyz[verts], rtol=0.0, atol=1e-6):
        msg = f"the positions of {path} are not those of its vertices on {unit.source}"
        raise ScheduleError(msg)


def _cmd_intents(args: argparse.Namespace) -> int:
    from skylanes.errors import OutputError
    from skylanes.graph import UnitGraph
    from skylanes.intents import IntentConfig, schedule_intents
    from skylanes.schedule import read_schedule

    config = IntentConfig(
        args.epoch,
        step_s=args.step_seconds,
        altitude_offset_m=args.altitude_offset,
        manager=args.manager,
        uss_base_url=args.uss_base_url,
        max_substeps=args.max_substeps,
        max_vertices=args.max_vertices,
    )
    table, meta = read_schedule(args.schedule)
    recorded = meta.get("d")
    unit, _ = _load_unit(args.map, float(recorded) if recorded else None)
    assert isinstance(unit, UnitGraph)
    if recorded and abs(float(recorded) - unit.d) > 1e-9:
        msg = f"{args.schedule} was planned with d = {recorded}, {args.map} is built with {unit.d}"
        raise ParameterError(msg)
    crs = meta.get("crs") or unit.crs
    if not isinstance(crs, str):
        msg = f"neither {args.schedule} nor {args.map} records a CRS: intents are in WGS84"
        raise ParameterError(msg)
    _schedule_on_map(table, unit, args.schedule)
    intents = schedule_intents(table, d=unit.d, crs=crs, config=config)
    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps([i.to_dict() for i in intents]), encoding="utf-8")
    except OSError as exc:
        msg = f"cannot write {out}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    ratios = [i.envelope.ratio for i in intents]
    summary = {
        "operations": len(intents),
        "volumes": sum(len(i.envelope.volumes) for i in intents),
        "max_vertices": max((i.envelope.n_vertices for i in intents), default=0),
        "mean_ratio": round(sum(ratios) / len(ratios), 4) if ratios else None,
        "out": str(out),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        shown = "n/a" if summary["mean_ratio"] is None else f"{summary['mean_ratio']:.3f}"
        print(
            f"wrote {len(intents):,} operational intents ({summary['volumes']:,} volumes, "
            f"at most {summary['max_vertices']:,} vertices each) to {out}; envelope / "
            f"swept volume {shown} on average"
        )
    return 0


def _workload(args: argparse.Namespace, unit: object) -> list[object]:
    from skylanes.graph import UnitGraph
    from skylanes.sim import WorkloadConfig, generate_requests, read_requests

    assert isinstance(unit, UnitGraph)
    if getattr(args, "requests", None):
        stream = read_requests(args.requests)
        for r in stream:
            r.request.check_vertices(unit)
        return list(stream)
    if getattr(args, "workload", "groups") == "delivery":
        from skylanes.sim import DeliveryWorkload, generate_deliveries

        return list(
            generate_deliveries(
                unit,
                DeliveryWorkload(
                    rate=args.rate,
                    duration=args.duration,
                    warehouses=args.warehouses,
                    chargers=args.chargers,
                    battery=args.battery,
                    client_deadline=args.client_deadline,
                    return_deadline=args.return_deadline,
                    charge_time=args.charge_time,
                    seed=args.seed,
                ),
            )
        )
    config = WorkloadConfig(
        rate=args.rate,
        duration=args.duration,
        groups=args.groups,
        group_size=args.group_size,
        leg_limit=args.leg_limit,
        seed=args.seed,
    )
    return list(generate_requests(unit, config))


def _summary_table(summary: dict[str, object]) -> str:
    keys = [
        "requests",
        "admitted",
        "admission_ratio",
        "mean_tour_delay_s",
        "plan_ms_median",
        "plan_ms_p99",
        "plan_seconds_total",
        "wall_seconds",
        "peak_in_flight",
        "violations",
        "violations_with_hover",
        "min_separation_m",
        "max_step_m",
        "zones",
        "zone_incursions",
    ]
    stats = {k: summary[k] for k in keys if k in summary and summary[k] is not None}
    for key in ("rejections", "zone_rejections"):  # by reason; by zone (reason zone)
        counts = summary.get(key)
        if isinstance(counts, dict) and counts:
            stats[key] = ", ".join(f"{k} {v:,}" for k, v in counts.items())
    return _stats_table(stats)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from skylanes.graph import UnitGraph
    from skylanes.sim import InFlightOptions, PlannerOptions, simulate
    from skylanes.sim.outputs import write_run

    unit, seconds = _load_unit(args.map, args.d, crop=args.crop)
    assert isinstance(unit, UnitGraph)
    logger.info("flight graph of %s in %.1f s", unit.source, seconds)
    t0 = time.perf_counter()
    stream = _workload(args, unit)
    logger.info("stream of %d requests in %.1f s", len(stream), time.perf_counter() - t0)
    planner = "baseline" if args.algorithm == "baseline" else args.planner
    zones = _load_zone_file(args, args.zones) if args.zones is not None else []
    replans = planner == "fast" and args.workload == "groups" and args.workers == 1
    inflight = None
    if replans or args.deviations or args.comm_loss:
        inflight = InFlightOptions(
            lead=args.lead, deviations=args.deviations, comm_loss=args.comm_loss, seed=args.seed
        )
    _say_if_compiling(planner)
    result = simulate(
        unit,
        stream,  # type: ignore[arg-type]
        PlannerOptions(
            planner=planner,
            hover=args.hover,
            semantics=args.semantics,
            clocks=args.clocks,
            workers=args.workers,
        ),
        progress=_Progress("simulate"),
        zones=zones,
        inflight=inflight,
    )
    logger.info("simulated in %.1f s", result.wall_seconds)
    extra = {
        "map": unit.source,
        "d": unit.d,
        "crop": args.crop,
        "seed": args.seed,
        "workers": args.workers,
    }
    t0 = time.perf_counter()
    summary, paths = write_run(unit, stream, result, args.out, extra=extra)  # type: ignore[arg-type]
    logger.info("verified and wrote the files in %.1f s", time.perf_counter() - t0)
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"simulated {summary['requests']} requests on {unit.source} (planner {planner}, "
            f"hover {args.hover}, {args.semantics} semantics)"
        )
        print(_summary_table(summary))
        for block in ("disruption", "deviations"):
            if block in summary:
                parts = ", ".join(f"{k} {v}" for k, v in summary[block].items())
                print(f"{block}: {parts}")
        print(f"files in {Path(args.out).resolve()}: " + ", ".join(p.name for p in paths.values()))
    if args.hover == "reserved" and summary["violations"]:
        ex = summary["violation_examples"][0]
        print(
            f"skylanes simulate: separation violated: operations {ex['operation_a']!r} and "
            f"{ex['operation_b']!r} at step {ex['t']} ({ex['distance_m']} m)",
            file=sys.stderr,
        )
        return 1
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    import numpy as np

    from skylanes.graph import UnitGraph
    from skylanes.sim import PlannerOptions, simulate

    unit, _ = _load_unit(args.map, args.d, crop=args.crop)
    assert isinstance(unit, UnitGraph)
    stream = _workload(args, unit)
    out: dict[str, object] = {"map": unit.source, "requests": len(stream), "clocks": args.clocks}
    planners: dict[str, dict[str, object]] = {}
    for name in ("paper", "fast"):
        _say_if_compiling(name)
        result = simulate(
            unit,
            stream,  # type: ignore[arg-type]
            PlannerOptions(
                planner=name,
                hover=args.hover,
                semantics="paper",
                clocks=args.clocks if name == "fast" else "greedy",
            ),
            progress=_Progress(f"bench {name}"),
        )
        s = result.summary()
        legs = result.records["groups"].to_numpy() - 1
        per_leg = result.records["plan_ms"].to_numpy() / np.maximum(legs, 1)
        s["plan_ms_per_leg_median"] = round(float(np.median(per_leg)), 4) if len(per_leg) else None
        planners[name] = s
    out["planners"] = planners
    paper_ms = planners["paper"]["plan_ms_median"]
    fast_ms = planners["fast"]["plan_ms_median"]
    speedup = (
        round(float(paper_ms) / float(fast_ms), 1)  # type: ignore[arg-type]
        if paper_ms is not None and fast_ms
        else None
    )
    out["speedup_median"] = speedup
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{len(stream)} requests on {unit.source}, hover {args.hover}, paper semantics")
        for name, s in planners.items():
            print(
                f"  {name:>5}: admitted {s['admitted']}/{s['requests']}, "
                f"plan ms median {s['plan_ms_median']}, p99 {s['plan_ms_p99']}, "
                f"per leg {s['plan_ms_per_leg_median']}"
            )
        print(f"  speedup (median paper / median fast): {speedup}")
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from skylanes.graph import DEFAULT_MAP, UnitGraph, graph_stats
    from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate
    from skylanes.sim.outputs import write_run
    from skylanes.viz import plot_routes

    source = args.map or DEFAULT_MAP
    print(f"skylanes demo: the flight graph of {source!r} (d = {args.d:g} m)")
    unit, seconds = _load_unit(source, args.d)
    assert isinstance(unit, UnitGraph)
    print(_stats_table(graph_stats(unit, build_seconds=seconds).to_dict()))
    config = WorkloadConfig(
        rate=args.rate, duration=args.duration, groups=3, group_size=2, seed=args.seed
    )
    stream = generate_requests(unit, config)
    print(
        f"\nsimulating {len(stream)} requests ({config.rate:g}/s for {config.duration:g} s, "
        f"{config.groups} groups of {config.group_size}, fast planner, hover {args.hover}, "
        f"{args.semantics} semantics)"
    )
    _say_if_compiling("fast")
    result = simulate(
        unit,
        stream,
        PlannerOptions(planner="fast", hover=args.hover, semantics=args.semantics),
        progress=_Progress("demo"),
    )
    summary, paths = write_run(unit, stream, result, args.out, extra={"map": unit.source})
    png = plot_routes(
        unit, result, Path(args.out) / "routes.png", duration_s=config.duration, seed=args.seed
    )
    print(_summary_table(summary))
    # hover 'free' reserves no hover point: a drone hovering too close is its known cost
    allowed = summary["violations_with_hover"] if args.hover == "free" else 0
    ok = summary["kinematics_ok"] and summary["violations"] <= allowed
    verdict = "PASSED" if ok else "FAILED"
    print(
        f"\nindependent separation check: {verdict} ({summary['violations']} violations, "
        f"{summary['violations_with_hover']} with a hovering drone; closest approach "
        f"{summary['min_separation_m']} m, d = {unit.d:g} m)"
    )
    where = Path(args.out).resolve()
    print(f"files in {where}: {png.name}, " + ", ".join(p.name for p in paths.values()))
    print("Map data (c) OpenStreetMap contributors, ODbL.")
    return 0 if verdict == "PASSED" else 1


def _cmd_compile(_args: argparse.Namespace) -> int:
    from skylanes._compile import compile_kernels
    from skylanes.planners.warmup import kernels_cached

    if not kernels_cached():
        print("skylanes compile: compiling the numba kernels...", file=sys.stderr, flush=True)
    seconds = compile_kernels()
    print(f"skylanes compile: the kernels are in numba's cache ({seconds:.1f} s)")
    return 0


def _setting(config: ExperimentConfig, key: str) -> str:
    """``reserved``, or ``free, reserved`` when swept: the value of ``key`` in every run."""
    from skylanes.experiments.config import DEFAULTS

    swept = dict(config.grid).get(key)
    if swept is not None:
        return ", ".join(str(v) for v in swept)
    return str(dict(config.parameters).get(key, DEFAULTS[key]))


def _cmd_experiment(args: argparse.Namespace) -> int:
    require_extra("skylanes experiment", "experiments")
    from skylanes.experiments import load_config
    from skylanes.experiments.sweep import SlurmOptions, open_client, run_sweep

    config = load_config(args.name, quick=args.quick).with_overrides(
        map_source=args.map,
        hover=args.hover,
        semantics=args.semantics,
        iterations=args.iterations,
    )
    slurm = (
        SlurmOptions(
            cores=args.slurm_cores,
            memory=args.slurm_memory,
            walltime=args.slurm_walltime,
            queue=args.slurm_queue,
            account=args.slurm_account,
        )
        if args.slurm
        else None
    )
    import distributed  # noqa: F401 (its import sets its loggers to INFO; quiet them after)

    if not args.verbose:
        logging.getLogger("distributed").setLevel(logging.ERROR)
    with open_client(workers=args.workers, scheduler=args.scheduler, slurm=slurm) as client:
        report = run_sweep(
            config, args.out, client, progress=_Progress(f"experiment {config.name}")
        )
    out = {
        "experiment": config.name,
        "variant": config.variant,
        "planner": _setting(config, "planner"),
        "hover": _setting(config, "hover"),
        "semantics": _setting(config, "semantics"),
        "runs": report.total,
        "skipped": report.skipped,
        "executed": report.executed,
        "seconds": round(report.seconds, 3),
        "results": str(report.results),
        "csv": str(report.csv),
    }
    if args.json:
        print(json.dumps(out))
    else:
        print(
            f"{config.name} ({config.variant}; planner {out['planner']}, hover {out['hover']}, "
            f"{out['semantics']} semantics): {report.total} runs, {report.skipped} already "
            f"done, {report.executed} run in {report.seconds:.1f} s"
        )
        print(f"results: {report.results} and {report.csv.name}")
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from skylanes.experiments import load_config
    from skylanes.experiments.plots import plot_results
    from skylanes.experiments.sweep import read_results

    config = load_config(args.name)
    results = read_results(args.results)
    if "config" in results and not (results["config"] == config.name).all():
        found = ", ".join(sorted(set(results["config"].astype(str))))
        msg = f"{args.results} holds results of {found}, not {config.name}"
        raise ParameterError(msg)
    variants = sorted(set(results["variant"].astype(str))) if "variant" in results else []
    stem = Path(args.out or args.results) / (
        config.name + ("-quick" if variants == ["quick"] else "")
    )
    title = f"{config.title}: {len(results)} runs"
    paths = plot_results(results, config.x, stem, title=title)
    print("wrote " + " and ".join(str(p) for p in paths))
    return 0


_COMMANDS = {
    "graph-stats": _cmd_graph_stats,
    "graph-export": _cmd_graph_export,
    "graph-build": _cmd_graph_build,
    "zones": _cmd_zones,
    "verify": _cmd_verify,
    "intents": _cmd_intents,
    "simulate": _cmd_simulate,
    "bench": _cmd_bench,
    "experiment": _cmd_experiment,
    "plot": _cmd_plot,
    "view": _cmd_view,
    "demo": _cmd_demo,
    "compile": _cmd_compile,
}


def _command(name: str) -> Callable[[argparse.Namespace], int]:
    if name in _COMMANDS:
        return _COMMANDS[name]
    require_extra(f"skylanes {name}", "service")
    from skylanes.service._cli import COMMANDS as SERVICE_COMMANDS

    return SERVICE_COMMANDS[name]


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
        return _command(args.command)(args)
    except SkylanesError as exc:  # the exit code follows from its branch in skylanes.errors
        print(f"skylanes {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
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
