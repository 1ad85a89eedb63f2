"""The airspace viewer: one self-contained HTML page of a run's graph, zones and flights.

The page (``skylanes view RUN_DIR``, and ``/view`` of the service) draws the unit graph
in the map's projected coordinates, the zones shaded while they are active, every drone
at its interpolated position with a time slider, and an occupancy heat layer (operations
per street and interval). Its data is columnar: typed arrays in base64 (vertex positions
as ``Float32Array``, the schedule's vertices as ``Uint16Array`` or ``Int32Array``, the
airborne flags as bits), never one object per row. Nothing is fetched when a written page
is opened: its script, style and data are inside it.

A run that replanned in flight has a versions table (``versions.parquet``, one row per
version of every flight, see :meth:`skylanes.sim.SimulationResult.versions`): a selected
operation shows each of its versions, the earlier ones drawn dashed, and a drone is
marked ``rerouted``, ``diverted`` or ``holding`` from the first step its version with that
outcome decides (its ``since``), and ``nonconforming`` from the step a deviation was
seen (a version whose ``cause`` is ``telemetry``).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from skylanes.errors import OutputError, ScheduleError
from skylanes.viz._columns import b64

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    import numpy.typing as npt
    import pandas as pd

    from skylanes.graph.unit import UnitGraph
    from skylanes.zones import Blocked, Zone

__all__ = [
    "FORMAT",
    "MARKS",
    "NEVER",
    "OCCUPANCY_INTERVAL",
    "TrafficColumns",
    "b64",
    "graph_payload",
    "occupancy_payload",
    "page_html",
    "read_run",
    "run_payload",
    "schedule_traffic",
    "street_of_resource",
    "traffic_payload",
    "write_page",
    "zones_payload",
]

logger = logging.getLogger(__name__)

FORMAT = 1
"""Version of the page's data layout."""
OCCUPANCY_INTERVAL = 60
"""Steps per interval of the occupancy heat layer of a written page."""
NEVER = 2**31 - 1
"""The step of a mark that an operation never gets (``rerouted``, ``nonconforming``)."""
MARKS = ("rerouted", "diverted", "holding", "nonconforming")
"""The marks an operation may get from a step on (from its versions)."""


def _vertex_dtype(n_vertices: int) -> tuple[str, str]:
    """The narrowest array type holding every vertex id: (numpy dtype, page name)."""
    return ("<u2", "u16") if n_vertices <= 0xFFFF else ("<i4", "i32")


def graph_payload(unit: UnitGraph) -> dict[str, Any]:
    """The unit graph for the page: vertex positions, undirected pieces, streets.

    Positions are ``Float32`` metres relative to ``origin`` (the lower-left corner), in
    the graph's projected CRS; a piece is one pair of opposite directed unit edges
    (``2k`` and ``2k + 1``), drawn as one segment; ``piece_street`` is its street (a
    segment of the map, :attr:`~skylanes.graph.UnitGraph.edge_spatial`), as the
    occupancy counts name them.
    """
    xyz = unit.xyz
    origin = xyz[:, :2].min(axis=0) if unit.n_vertices else np.zeros(2)
    xy = xyz[:, :2] - origin
    src, dst = unit.edge_src[0::2], unit.edge_dst[0::2]
    size = xy.max(axis=0) if unit.n_vertices else np.zeros(2)
    return {
        "source": unit.source,
        "crs": unit.crs,
        "d": unit.d,
        "n_vertices": unit.n_vertices,
        "n_edges": unit.n_edges,
        "origin": [float(origin[0]), float(origin[1])],
        "size": [float(size[0]), float(size[1])],
        "xy": b64(xy.ravel(), "<f4"),
        "z": b64(xyz[:, 2], "<f4"),
        "pieces": b64(np.column_stack([src, dst]).ravel(), "<i4"),
        "piece_street": b64(unit.edge_spatial[0::2], "<i4"),
    }


def zones_payload(
    unit: UnitGraph,
    zones: Sequence[Zone],
    *,
    crs: str | None = None,
    blocked: Sequence[Blocked] | None = None,
) -> list[dict[str, Any]]:
    """Each zone's window, outline in map coordinates and blocked pieces and hover points.

    ``crs``: the CRS to place the zones in when the graph has none; ``blocked``: what each
    zone blocks, when known already (else found with
    :func:`~skylanes.zones.blocked_resources`).
    """
    from shapely.geometry import Point, Polygon

    from skylanes.zones import blocked_resources, project_zone

    origin = unit.xyz[:, :2].min(axis=0) if unit.n_vertices else np.zeros(2)
    out = []
    for i, zone in enumerate(zones):
        held = blocked[i] if blocked is not None else blocked_resources(unit, zone, crs=crs)
        shape, reach = project_zone(zone, crs or unit.crs or "EPSG:4326")
        rings: list[str] = []
        if isinstance(shape, Point):
            shape = shape.buffer(max(reach, 0.0), 32)
        if isinstance(shape, Polygon):
            for ring in [shape.exterior, *shape.interiors]:
                coords = np.asarray(ring.coords, dtype=np.float64)[:, :2] - origin
                rings.append(b64(coords.ravel(), "<f4"))
        out.append(
            {
                "id": zone.id,
                "reason": zone.reason,
                "start": zone.start,
                "end": zone.end,
                "announce": zone.announce,
                "rings": rings,
                "pieces": b64(np.unique(held.edges // 2), "<i4"),
                "hover": b64(held.vertices, "<i4"),
            }
        )
    return out


@dataclass(frozen=True)
class TrafficColumns:
    """Operations as columns, their rows (steps) joined one operation after another.

    Parameters
    ----------
    ids
        The operation ids, in the order of the rows.
    t0, lengths
        Each operation's first step and number of rows (steps, landing included).
    vertices, airborne
        Every row's vertex and airborne flag (``airborne[i]``: in the air during
        ``[t, t + 1)``).
    version
        Per operation, the current plan's version (1 when ``None``).
    marks
        Per mark of :data:`MARKS`, the step from which each operation has it
        (:data:`NEVER`: not at all).
    info
        Per operation, columns shown when one is selected (``{"name": [values]}``).
    versions
        Every version of the trajectories of operations with more than one, shown when
        one is selected (the earlier ones dashed): ``{"op": [operation index],
        "version": [...], "outcome": [...], "since": [...], "t0": [...], "lengths":
        [...], "vertices": [...], "airborne": [...]}`` (``since``: the first step the
        version decides).
    """

    ids: Sequence[str]
    t0: npt.ArrayLike
    lengths: npt.ArrayLike
    vertices: npt.ArrayLike
    airborne: npt.ArrayLike
    version: npt.ArrayLike | None = None
    marks: Mapping[str, npt.ArrayLike] | None = None
    info: Mapping[str, list[Any]] | None = None
    versions: Mapping[str, Any] | None = None


def traffic_payload(unit: UnitGraph, columns: TrafficColumns) -> dict[str, Any]:
    """The operations of ``columns`` for the page, one base64 array per column.

    Raises
    ------
    ScheduleError
        The columns do not match (lengths against rows) or a vertex outside the graph.
    """
    ids, version, marks = columns.ids, columns.version, columns.marks or {}
    t0 = np.asarray(columns.t0, dtype=np.int64)
    lengths = np.asarray(columns.lengths, dtype=np.int64)
    verts = np.asarray(columns.vertices, dtype=np.int64)
    air = np.asarray(columns.airborne, dtype=bool)
    versions = columns.versions
    n = len(ids)
    if t0.shape != (n,) or lengths.shape != (n,) or int(lengths.sum()) != verts.size:
        msg = "the traffic columns do not match: one t0 and one length per operation"
        raise ScheduleError(msg)
    if air.shape != verts.shape:
        msg = "the traffic columns do not match: one airborne flag per row"
        raise ScheduleError(msg)
    if verts.size and (verts.min() < 0 or verts.max() >= unit.n_vertices):
        msg = "the traffic uses a vertex outside the unit graph"
        raise ScheduleError(msg)
    vdt, vname = _vertex_dtype(unit.n_vertices)
    out: dict[str, Any] = {
        "count": n,
        "ids": [str(i) for i in ids],
        "t0": b64(t0, "<i4"),
        "lengths": b64(lengths, "<i4"),
        "version": b64(np.ones(n) if version is None else version, "<i4"),
        "marks": {m: b64(marks[m] if m in marks else np.full(n, NEVER), "<i4") for m in MARKS},
        "vertex_type": vname,
        "vertices": b64(verts, vdt),
        "airborne": b64(np.packbits(air, bitorder="little"), "u1"),
        "info": dict(columns.info or {}),
        "versions": None,
    }
    if versions is not None and len(versions["op"]):
        old_air = np.asarray(versions["airborne"], dtype=bool)
        out["versions"] = {
            "count": len(versions["op"]),
            "op": b64(versions["op"], "<i4"),
            "version": b64(versions["version"], "<i4"),
            "outcome": [str(o) for o in versions["outcome"]],
            "since": b64(versions["since"], "<i4"),
            "t0": b64(versions["t0"], "<i4"),
            "lengths": b64(versions["lengths"], "<i4"),
            "vertices": b64(versions["vertices"], vdt),
            "airborne": b64(np.packbits(old_air, bitorder="little"), "u1"),
        }
    return out


def street_of_resource(unit: UnitGraph) -> npt.NDArray[np.int64]:
    """``(E + V,)``: the street of each resource (a hover point: its vertex's first edge's)."""
    first_edge = unit.out_edge[np.minimum(unit.out_ptr[:-1], max(unit.out_edge.size - 1, 0))]
    return np.concatenate([unit.edge_spatial, unit.edge_spatial[first_edge]]).astype(np.int64)


def _row_resources(
    unit: UnitGraph,
    op_of_row: npt.NDArray[np.int64],
    verts: npt.NDArray[np.int64],
    air: npt.ArrayLike,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """The resource each row holds during ``[t, t + 1)`` and whether it holds one."""
    nxt = np.empty_like(verts)
    nxt[:-1], nxt[-1:] = verts[1:], verts[-1:]
    same_op = np.zeros(verts.size, dtype=bool)
    same_op[:-1] = op_of_row[1:] == op_of_row[:-1]
    holds = np.asarray(air, dtype=bool) & same_op
    key = unit.edge_src * unit.n_vertices + unit.edge_dst
    order = np.argsort(key, kind="stable")
    wanted = verts * unit.n_vertices + nxt
    pos = np.clip(np.searchsorted(key[order], wanted), 0, max(key.size - 1, 0))
    moving = holds & (verts != nxt)
    res = np.where(moving, order[pos] if key.size else 0, unit.n_edges + verts)
    if moving.any() and not np.array_equal(key[order][pos][moving], wanted[moving]):
        msg = "the schedule moves between vertices that no unit edge joins"
        raise ScheduleError(msg)
    return res.astype(np.int64), holds


def occupancy_payload(
    unit: UnitGraph,
    t: npt.ArrayLike,
    op_of_row: npt.ArrayLike,
    vertices: npt.ArrayLike,
    airborne: npt.ArrayLike,
    *,
    interval: int = OCCUPANCY_INTERVAL,
) -> dict[str, Any]:
    """Operations per street and interval (each operation once per street and interval).

    The same counts as the service's ``/v1/airspace/occupancy`` streets view: intervals
    of ``interval`` steps from the first step, a hovering drone on the street of its
    vertex's first edge. Columnar: interval ``starts``, and for interval ``k`` the entries
    ``ptr[k] .. ptr[k + 1]`` of ``streets`` and ``counts``.
    """
    t = np.asarray(t, dtype=np.int64)
    ops = np.asarray(op_of_row, dtype=np.int64)
    verts = np.asarray(vertices, dtype=np.int64)
    empty = {"interval": interval, "starts": b64([], "<i4"), "ptr": b64([0], "<i4")}
    empty.update(streets=b64([], "<i4"), counts=b64([], "<i4"), max=0)
    if not t.size:
        return empty
    res, holds = _row_resources(unit, ops, verts, airborne)
    if not holds.any():
        return empty
    first = int(t.min())
    bucket = (t[holds] - first) // interval
    street = street_of_resource(unit)[res[holds]]
    n_streets = int(street.max()) + 1
    n_ops = int(ops.max()) + 1
    cell = np.unique((bucket * n_streets + street) * n_ops + ops[holds]) // n_ops
    cells, counts = np.unique(cell, return_counts=True)
    b, s = np.divmod(cells, n_streets)
    starts, first_of = np.unique(b, return_index=True)
    ptr = np.append(first_of, b.size)
    return {
        "interval": interval,
        "starts": b64(first + starts * interval, "<i4"),
        "ptr": b64(ptr, "<i4"),
        "streets": b64(s, "<i4"),
        "counts": b64(counts, "<i4"),
        "max": int(counts.max()),
    }


def _per_operation(table: pd.DataFrame) -> dict[str, Any]:
    """The operations of a schedule table (sorted by operation and step) as columns."""
    ids = table["operation_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]]) if ids.size else np.array([], int)
    lengths = np.diff(np.r_[starts, ids.size])
    op_of_row = np.repeat(np.arange(starts.size), lengths)
    t = table["t"].to_numpy(dtype=np.int64)
    return {
        "ids": [str(i) for i in ids[starts]],
        "starts": starts,
        "lengths": lengths,
        "op_of_row": op_of_row,
        "t": t,
        "t0": t[starts] if starts.size else np.array([], np.int64),
    }


def _operation_of(schedule_id: str, known: set[str]) -> str:
    """The operation a schedule id belongs to (``"a@2"``: a stretch of ``a`` flown before)."""
    base, at, number = schedule_id.rpartition("@")
    return base if at and number.isdigit() and base in known else schedule_id


def _version_columns(
    ids: Sequence[str], versions: pd.DataFrame
) -> tuple[npt.NDArray[np.int64], dict[str, Any], dict[str, Any] | None]:
    """The version, marks and earlier versions of each schedule operation.

    ``versions`` is a run's versions table (numbered from 0; shown from 1, as the
    service numbers them).

    Raises
    ------
    ScheduleError
        A versions table without the columns a run writes.
    """
    import pandas as pd

    need = {"operation_id", "version", "outcome", "since", "take_off", "vertices", "ground"}
    if missing := sorted(need - set(versions.columns)):
        msg = f"the versions table has no {', '.join(missing)} column"
        raise ScheduleError(msg)
    n = len(ids)
    v = versions.sort_values(["operation_id", "version"], kind="stable")
    known = set(v["operation_id"].astype(str))
    owner = [_operation_of(i, known) for i in ids]
    version = np.ones(n, dtype=np.int64)
    marks = {m: np.full(n, NEVER, dtype=np.int64) for m in MARKS}
    by_op: dict[str, list[dict[str, Any]]] = {}
    for row in v.to_dict("records"):
        by_op.setdefault(str(row["operation_id"]), []).append(row)
    op_idx: list[int] = []
    old: dict[str, list[Any]] = {k: [] for k in ("version", "outcome", "since", "t0", "lengths")}
    verts: list[int] = []
    air: list[bool] = []
    for k, (sid, op) in enumerate(zip(ids, owner, strict=True)):
        rows = by_op.get(op)
        if not rows:
            continue
        base, at, number = sid.rpartition("@")
        version[k] = (int(number) if at and base == op else int(rows[-1]["version"])) + 1
        for row in rows:
            since = int(row["since"])
            outcome = str(row["outcome"])
            if outcome in marks and int(row["version"]) > 0:
                marks[outcome][k] = min(marks[outcome][k], since)
            if str(row.get("cause")) == "telemetry" and pd.notna(row.get("step")):
                marks["nonconforming"][k] = min(marks["nonconforming"][k], int(row["step"]))
        if len(rows) < 2:
            continue
        for row in rows:
            path = [int(x) for x in row["vertices"]]
            ground = [bool(x) for x in row["ground"]]
            op_idx.append(k)
            old["version"].append(int(row["version"]) + 1)
            old["outcome"].append(str(row["outcome"]))
            old["since"].append(int(row["since"]))
            old["t0"].append(int(row["take_off"]))
            old["lengths"].append(len(path))
            verts.extend(path)
            air.extend([not g for g in ground[: len(path) - 1]] + [False])
    earlier = None
    if op_idx:
        earlier = {"op": op_idx, **old, "vertices": verts, "airborne": air}
    return version, marks, earlier


def schedule_traffic(
    unit: UnitGraph,
    table: pd.DataFrame,
    records: pd.DataFrame | None = None,
    versions: pd.DataFrame | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The traffic and the occupancy of a schedule table (the run's records and versions).

    Raises
    ------
    ScheduleError
        A table whose rows are not sorted by operation and step, or which leaves the graph.
    """
    current = table.sort_values(["operation_id", "t"], kind="stable").reset_index(drop=True)
    cols = _per_operation(current)
    verts = current["vertex"].to_numpy(dtype=np.int64)
    air = current["airborne"].to_numpy(dtype=bool)
    info: dict[str, list[Any]] = {}
    if records is not None and len(records) and "operation_id" in records.columns:
        rec = records.drop_duplicates("operation_id", keep="last").set_index("operation_id")
        rec = rec.reindex(cols["ids"])
        for name in ("request_id", "arrival_s", "groups", "group_size", "tour_delay_s"):
            if name in rec.columns:
                values = rec[name].astype(object).where(rec[name].notna(), None).tolist()
                info[name] = [v.item() if isinstance(v, np.generic) else v for v in values]
    version = marks = earlier = None
    if versions is not None and len(versions):
        version, marks, earlier = _version_columns(cols["ids"], versions)
    traffic = traffic_payload(
        unit,
        TrafficColumns(
            cols["ids"],
            cols["t0"],
            cols["lengths"],
            verts,
            air,
            version=version,
            marks=marks,
            info=info,
            versions=earlier,
        ),
    )
    occupancy = occupancy_payload(unit, cols["t"], cols["op_of_row"], verts, air)
    return traffic, occupancy


def run_payload(
    unit: UnitGraph,
    table: pd.DataFrame,
    *,
    zones: Sequence[Zone] = (),
    zone_crs: str | None = None,
    records: pd.DataFrame | None = None,
    versions: pd.DataFrame | None = None,
) -> dict[str, Any]:
    """Everything a written page shows of a run: graph, zones, traffic, occupancy.

    ``versions``: the run's versions table (``versions.parquet``), when it replanned in
    flight.

    Its ``basemap`` is ``None``: set it to areas to draw under the graph when the page's
    basemap layer is turned on (as :func:`read_run` does with ``basemap=True``).
    """
    traffic, occupancy = schedule_traffic(unit, table, records, versions)
    t = table["t"].to_numpy(dtype=np.int64)
    return {
        "format": FORMAT,
        "mode": "run",
        "title": f"skylanes: {unit.source}",
        "t_min": int(t.min()) if t.size else 0,
        "t_max": int(t.max()) if t.size else 0,
        "graph": graph_payload(unit),
        "zones": zones_payload(unit, zones, crs=zone_crs) if zones else [],
        "traffic": traffic,
        "occupancy": occupancy,
        "basemap": None,
    }


def _asset(name: str) -> str:
    return resources.files("skylanes.viz").joinpath("_viewer", name).read_text(encoding="utf-8")


def page_html(data: dict[str, Any] | None = None) -> str:
    """The viewer page: its style and script inline, with ``data`` (a run) or without.

    Without data the page reads the service it is served by (``/view``).
    """
    page = _asset("viewer.html")
    blob = "null" if data is None else json.dumps(data, separators=(",", ":"))
    blob = blob.replace("</", "<\\/")  # nothing in the data may close the script element
    return (
        page.replace("/*STYLE*/", _asset("viewer.css"))
        .replace("/*SCRIPT*/", _asset("viewer.js"))
        .replace("/*DATA*/null", blob)
    )


def write_page(data: dict[str, Any], path: str | Path) -> Path:
    """Write the viewer page of ``data`` (see :func:`run_payload`) as one HTML file."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(page_html(data), encoding="utf-8")
    except OSError as exc:
        msg = f"cannot write the page {path}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    logger.info("viewer page %s: %d bytes", path, path.stat().st_size)
    return path


def _read_tables(run: Path) -> dict[str, pd.DataFrame | None]:
    """A run's ``records`` and ``versions`` tables (``None`` when not in the folder)."""
    import pandas as pd

    tables: dict[str, pd.DataFrame | None] = {"records": None, "versions": None}
    for name in tables:
        if (run / f"{name}.parquet").is_file():
            try:
                tables[name] = pd.read_parquet(run / f"{name}.parquet")
            except (OSError, ValueError) as exc:
                msg = f"cannot read {run / f'{name}.parquet'}: {exc}"
                raise ScheduleError(msg) from exc
    return tables


def read_run(
    run_dir: str | Path,
    *,
    map_source: str | None = None,
    d: float | None = None,
    crop: bool | None = None,
    zones_file: str | Path | None = None,
    basemap: bool = False,
) -> dict[str, Any]:
    """The page data of a simulation's output folder (``skylanes simulate --out DIR``).

    Reads ``schedule.parquet``, ``records.parquet`` and ``versions.parquet`` (when
    there: a run that replanned in flight), ``summary.json`` (the
    map, ``d`` and crop it ran on, unless given) and the run's zones (``zones.geojson``,
    written by runs with zones, unless ``zones_file`` names a file). With ``basemap``, the
    buildings, water and green areas of the map's OpenStreetMap file go in too.

    Raises
    ------
    ScheduleError
        No schedule in the folder, or one that does not fit the map.
    ParameterError
        No map given and none recorded in ``summary.json``.
    MapFormatError
        A basemap asked of a map that is no OpenStreetMap file.
    """
    from skylanes.errors import ParameterError
    from skylanes.graph import open_flight_graph
    from skylanes.schedule import read_schedule
    from skylanes.zones import load_zones

    run = Path(run_dir)
    schedule = run / "schedule.parquet"
    if not schedule.is_file() and (run / "schedule.csv").is_file():
        schedule = run / "schedule.csv"
    if not run.is_dir() or not schedule.is_file():
        msg = f"{run} is not a simulation's output folder (no schedule.parquet in it)"
        raise ScheduleError(msg)
    summary: dict[str, Any] = {}
    if (run / "summary.json").is_file():
        try:
            summary = json.loads((run / "summary.json").read_text(encoding="utf-8"))
        except ValueError as exc:
            msg = f"cannot read {run / 'summary.json'}: {exc}"
            raise ScheduleError(msg) from exc
    table, meta = read_schedule(schedule)
    source = map_source or summary.get("map")
    if not source:
        msg = f"{run}: summary.json names no map; give the map the run was made on (--map)"
        raise ParameterError(msg)
    if d is None:
        d = summary.get("d") or meta.get("d")
    if crop is None:
        crop = bool(summary.get("crop", False))
    unit = open_flight_graph(str(source), d=d, crop=crop)
    tables = _read_tables(run)
    if zones_file is None and (run / "zones.geojson").is_file():
        zones_file = run / "zones.geojson"
    zones = load_zones(zones_file) if zones_file is not None else []
    zone_crs = summary.get("zone_crs")
    data = run_payload(
        unit,
        table,
        zones=zones,
        zone_crs=zone_crs if isinstance(zone_crs, str) else None,
        records=tables["records"],
        versions=tables["versions"],
    )
    data["title"] = f"skylanes: {run.resolve().name} on {Path(str(unit.source)).name}"
    if basemap:
        from skylanes.viz._basemap import basemap_payload

        data["basemap"] = basemap_payload(unit, str(source))
    return data
