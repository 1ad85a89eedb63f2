"""The schedule table: every approved trajectory, one row per operation per step.

Columns (docs/model.md section 4): ``operation_id, t, vertex, x, y, z, airborne, lon,
lat``; ``x, y, z`` in metres in the graph's projected CRS, ``lon, lat`` the same position
in WGS84 degrees (empty for maps without a CRS), ``airborne`` true when the drone is in
the air during ``[t, t + 1)``. The landing row and ground stops have ``airborne = false``.
Parquet files carry the CRS and ``d`` in their schema metadata; every file also gets a
``<file>.json`` sidecar with the same metadata, so CSV files keep it too. Files written
before ``lon, lat`` existed are read as they are, the two columns computed from the
recorded CRS.
"""

from __future__ import annotations

import json
import threading
import weakref
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pandas as pd

from skylanes.errors import OutputError, ScheduleError

if TYPE_CHECKING:
    from collections.abc import Mapping

    from skylanes.airspace import Airspace
    from skylanes.graph.unit import UnitGraph
    from skylanes.trajectory import Trajectory

__all__ = [
    "COLUMNS",
    "GEO_COLUMNS",
    "export_airspace",
    "lonlat",
    "read_schedule",
    "schedule_table",
    "write_schedule",
]

COLUMNS = ("operation_id", "t", "vertex", "x", "y", "z", "airborne")
"""The columns every schedule table has (and every checker needs)."""
GEO_COLUMNS = ("lon", "lat")
"""The WGS84 position columns written after :data:`COLUMNS` (``NaN`` without a CRS)."""
_META_KEY = b"skylanes"
_VERTEX_LONLAT: weakref.WeakKeyDictionary[UnitGraph, npt.NDArray[np.float64]] = (
    weakref.WeakKeyDictionary()
)
_LOCK = threading.Lock()


def lonlat(x: npt.ArrayLike, y: npt.ArrayLike, crs: str | None) -> npt.NDArray[np.float64]:
    """``(n, 2)`` WGS84 longitude and latitude of projected ``x, y`` (``NaN`` without a CRS).

    Examples
    --------
    >>> lonlat([500000.0], [0.0], "EPSG:32617").round(6).tolist()
    [[-81.0, 0.0]]
    """
    xs = np.asarray(x, dtype=np.float64).ravel()
    ys = np.asarray(y, dtype=np.float64).ravel()
    if crs is None:
        return np.full((xs.shape[0], 2), np.nan)
    from pyproj import Transformer

    tr = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(xs, ys)
    return np.column_stack([np.asarray(lon, dtype=np.float64), np.asarray(lat, np.float64)])


def _vertex_lonlat(unit: UnitGraph) -> npt.NDArray[np.float64]:
    """The WGS84 position of every unit vertex, computed once per graph."""
    with _LOCK:
        found = _VERTEX_LONLAT.get(unit)
        if found is None:
            found = lonlat(unit.xyz[:, 0], unit.xyz[:, 1], unit.crs)
            found.flags.writeable = False
            _VERTEX_LONLAT[unit] = found
        return found


def schedule_table(unit: UnitGraph, trajectories: Mapping[Any, Trajectory]) -> pd.DataFrame:
    """The schedule table of ``trajectories`` (keyed by operation id) on ``unit``.

    Examples
    --------
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> from skylanes.trajectory import Trajectory
    >>> unit = build_unit_graph(load_map("grid:1x2:20"), d=10)
    >>> schedule_table(unit, {"op1": Trajectory(4, [0, 2, 1])})[["t", "vertex", "airborne"]]
       t  vertex  airborne
    0  4       0      True
    1  5       2      True
    2  6       1     False
    """
    try:  # rows by operation id, then step (the order the checks read them in)
        ops = sorted(trajectories)
    except TypeError:  # ids that do not compare: as given
        ops = list(trajectories)
    if not ops:
        return pd.DataFrame({c: pd.Series(dtype=_dtype(c)) for c in COLUMNS + GEO_COLUMNS})
    parts = [trajectories[op].vertices for op in ops]
    lengths = np.fromiter((p.shape[0] for p in parts), dtype=np.int64, count=len(parts))
    verts = np.concatenate(parts).astype(np.int64, copy=False)
    if verts.size and (verts.min() < 0 or verts.max() >= unit.n_vertices):
        bad = (verts < 0) | (verts >= unit.n_vertices)
        first = int(np.searchsorted(np.cumsum(lengths), int(np.flatnonzero(bad)[0]), "right"))
        msg = f"operation {ops[first]!r} uses a vertex outside the unit graph"
        raise ScheduleError(msg)
    starts = np.cumsum(lengths) - lengths  # first row of each operation
    t0 = np.fromiter((trajectories[op].t0 for op in ops), dtype=np.int64, count=len(ops))
    t = np.arange(verts.shape[0], dtype=np.int64) - np.repeat(starts - t0, lengths)
    airborne = np.zeros(verts.shape[0], dtype=bool)
    flags = [trajectories[op].airborne() for op in ops]
    inner = np.ones(verts.shape[0], dtype=bool)
    inner[starts + lengths - 1] = False  # the landing rows stay on the ground
    if flags:
        airborne[inner] = np.concatenate(flags)
    names = np.empty(len(ops), dtype=object)
    names[:] = ops
    xyz = unit.xyz[verts]
    geo = _vertex_lonlat(unit)[verts]
    return pd.DataFrame(
        {
            "operation_id": np.repeat(names, lengths),
            "t": t,
            "vertex": verts,
            "x": xyz[:, 0],
            "y": xyz[:, 1],
            "z": xyz[:, 2],
            "airborne": airborne,
            "lon": geo[:, 0],
            "lat": geo[:, 1],
        }
    )


def export_airspace(airspace: Airspace, path: str | Path) -> Path:
    """Write the trajectories held by ``airspace`` as a schedule table (Parquet or CSV)."""
    unit = airspace.unit
    table = schedule_table(unit, airspace.trajectories())
    return write_schedule(table, path, crs=unit.crs, d=unit.d)


def _dtype(column: str) -> str:
    return {"operation_id": "object", "t": "int64", "vertex": "int64", "airborne": "bool"}.get(
        column, "float64"
    )


def write_schedule(
    table: pd.DataFrame,
    path: str | Path,
    *,
    crs: str | None,
    d: float | None = None,
    lead: int | None = None,
) -> Path:
    """Write a schedule table as Parquet (``.parquet``) or CSV (``.csv``).

    The CRS (and ``d``, and the in-flight replanning ``lead`` of a run that replanned)
    go into the Parquet schema metadata and a ``<file>.json`` sidecar. A table without
    ``lon, lat`` gets them, from ``x, y`` in ``crs``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    missing = [c for c in COLUMNS if c not in table.columns]
    if missing:
        msg = f"schedule table lacks columns {missing}"
        raise ScheduleError(msg)
    columns = list(COLUMNS + GEO_COLUMNS)
    meta = {"crs": crs, "d": d, "columns": columns, "lonlat_crs": "EPSG:4326"}
    if lead is not None:
        meta["lead"] = lead
    if path.suffix not in (".parquet", ".csv"):
        msg = f"schedule file must end in .parquet or .csv, got {path.name!r}"
        raise ScheduleError(msg)
    table = _with_lonlat(table, crs)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix == ".parquet":
            arrow = pa.Table.from_pandas(table[columns], preserve_index=False)
            arrow = arrow.replace_schema_metadata(
                {**(arrow.schema.metadata or {}), _META_KEY: json.dumps(meta).encode()}
            )
            pq.write_table(arrow, path)
        else:
            table[columns].to_csv(path, index=False)
        path.with_name(path.name + ".json").write_text(json.dumps(meta), encoding="utf-8")
    except OSError as exc:
        msg = f"cannot write schedule {path}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    return path


def read_schedule(path: str | Path) -> tuple[pd.DataFrame, dict[str, Any]]:
    """Read a schedule table (Parquet or CSV) and its metadata (``crs``, ``d``, if known).

    Raises
    ------
    ScheduleError
        Missing file, unknown format, unreadable content or missing columns.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        msg = f"schedule file {path} not found"
        raise ScheduleError(msg)
    meta: dict[str, Any] = {}
    try:
        if path.suffix == ".parquet":
            arrow = pq.read_table(path)
            raw = (arrow.schema.metadata or {}).get(_META_KEY)
            if raw:
                meta = json.loads(raw)
            table = arrow.to_pandas()
        elif path.suffix == ".csv":
            table = pd.read_csv(path)
        else:
            msg = f"schedule file must end in .parquet or .csv, got {path.name!r}"
            raise ScheduleError(msg)
    except (OSError, ValueError, pa.ArrowException, pd.errors.ParserError) as exc:
        msg = f"cannot read schedule {path}: {exc}"
        raise ScheduleError(msg) from exc
    sidecar = path.with_name(path.name + ".json")
    if not meta and sidecar.is_file():
        try:
            meta = json.loads(sidecar.read_text(encoding="utf-8"))
        except ValueError:
            meta = {}
    missing = [c for c in COLUMNS if c not in table.columns]
    if missing:
        msg = f"schedule {path} lacks columns {missing} (needs {', '.join(COLUMNS)})"
        raise ScheduleError(msg)
    crs = meta.get("crs")
    return _with_lonlat(table, crs if isinstance(crs, str) else None), meta


def _with_lonlat(table: pd.DataFrame, crs: str | None) -> pd.DataFrame:
    """``table`` with ``lon, lat`` (computed from ``x, y`` in ``crs`` when it lacks them)."""
    if all(c in table.columns for c in GEO_COLUMNS):
        return table
    geo = lonlat(table["x"].to_numpy(), table["y"].to_numpy(), crs)
    return table.assign(lon=geo[:, 0], lat=geo[:, 1])
