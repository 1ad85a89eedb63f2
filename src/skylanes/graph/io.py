"""Saving and loading built unit graphs (``.npz``) and exporting them as GeoJSON."""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from skylanes.errors import GraphFileError, MapFormatError, OutputError, ParameterError
from skylanes.graph.unit import UnitGraph

__all__ = [
    "FORMAT_VERSION",
    "load_graph",
    "open_flight_graph",
    "save_graph",
    "unit_graph_geojson",
    "write_geojson",
]

FORMAT_VERSION = 1
"""Version of the ``.npz`` layout; files of another version are refused."""

_ARRAYS = (
    "xyz",
    "vertex_spatial",
    "vertex_osmid",
    "edge_src",
    "edge_dst",
    "edge_length",
    "edge_spatial",
    "edge_osmid",
    "out_ptr",
    "out_edge",
    "conflict_ptr",
    "conflict_idx",
)


def save_graph(unit: UnitGraph, path: str | Path) -> Path:
    """Write a unit graph with its conflict sets to ``path`` (``.npz``, uncompressed).

    Returns the path written (``.npz`` is appended when missing, as numpy does).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> unit = build_unit_graph(load_map("grid:2x2:20"), d=10)
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     p = save_graph(unit, pathlib.Path(tmp) / "g.npz")
    ...     load_graph(p).n_edges == unit.n_edges
    True
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    meta = {
        "format_version": FORMAT_VERSION,
        "d": unit.d,
        "eps": unit.eps,
        "crs": unit.crs,
        "source": unit.source,
        "spatial_vertices": unit.spatial_vertices,
        "spatial_edges": unit.spatial_edges,
        "total_length_m": unit.total_length_m,
        "build_seconds": unit.build_seconds,
    }
    arrays: dict[str, Any] = {name: getattr(unit, name) for name in _ARRAYS}
    arrays["meta"] = np.array(json.dumps(meta))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **arrays)
    except OSError as exc:
        msg = f"cannot write graph file {path}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    return path


def open_flight_graph(source: str, *, d: float | None = None, crop: bool = False) -> UnitGraph:
    """The unit graph of ``source``: a built graph (``.npz``) or a map to build it from.

    Parameters
    ----------
    source
        A ``.npz`` file written by :func:`save_graph`, or anything
        :func:`~skylanes.graph.load_map` reads.
    d
        Safety distance; ``None`` means 10 m for maps and the file's own for ``.npz``.
    crop
        Crop a map to its recorded bounds (not for ``.npz``).

    Raises
    ------
    ParameterError
        ``crop`` or a different ``d`` with a built graph; ``d`` not a positive number.

    Examples
    --------
    >>> open_flight_graph("grid:1x2:20").n_vertices
    3
    """
    from skylanes.graph.maps import load_map
    from skylanes.graph.unit import build_unit_graph

    if source.lower().endswith(".npz"):
        if crop:
            msg = "--crop does not apply to a built graph (.npz); crop when building it"
            raise ParameterError(msg)
        if d is not None and not (math.isfinite(d) and d > 0):
            msg = f"d must be a positive number of metres, got {d!r}"
            raise ParameterError(msg)
        unit = load_graph(source)
        if d is not None and abs(d - unit.d) > 1e-12:
            msg = f"{source} was built with d = {unit.d:g}; rebuild it for d = {d:g}"
            raise ParameterError(msg)
        return unit
    return build_unit_graph(load_map(source, crop_to_bounds=crop), d=10.0 if d is None else d)


def load_graph(path: str | Path) -> UnitGraph:
    """Read a unit graph written by :func:`save_graph`.

    Raises
    ------
    GraphFileError
        The file is missing, not a skylanes graph, or of another format version.
    """
    path = Path(path)
    if not path.is_file():
        msg = f"graph file {path} not found"
        raise GraphFileError(msg)
    if not zipfile.is_zipfile(path):  # (numpy would try it as a pickle and advise allow_pickle)
        msg = f"{path} is not a skylanes graph file (not a .npz archive written by graph-build)"
        raise GraphFileError(msg)
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {name: data[name] for name in _ARRAYS}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        msg = f"{path} is not a skylanes graph file: {exc}"
        raise GraphFileError(msg) from exc
    if meta.get("format_version") != FORMAT_VERSION:
        msg = (
            f"{path} has graph format version {meta.get('format_version')!r}, "
            f"this skylanes reads version {FORMAT_VERSION}; rebuild it"
        )
        raise GraphFileError(msg)
    try:
        _check_shapes(arrays)
        return UnitGraph(
            d=float(meta["d"]),
            eps=float(meta["eps"]),
            crs=meta["crs"],
            source=str(meta["source"]),
            spatial_vertices=int(meta["spatial_vertices"]),
            spatial_edges=int(meta["spatial_edges"]),
            total_length_m=float(meta["total_length_m"]),
            build_seconds=float(meta.get("build_seconds", 0.0)),
            **arrays,
        )
    except (KeyError, TypeError, ValueError) as exc:
        msg = f"{path} is not a consistent skylanes graph file: {exc}"
        raise GraphFileError(msg) from exc


_KINDS = {"xyz": "f", "edge_length": "f"}


def _check_shapes(arrays: dict[str, Any]) -> None:
    """Refuse arrays of the wrong kind or inconsistent lengths."""
    for name, arr in arrays.items():
        kind = _KINDS.get(name, "i")
        if arr.dtype.kind != kind:
            msg = f"array {name} has dtype {arr.dtype}, expected kind {kind!r}"
            raise ValueError(msg)
    n_v, n_e = arrays["xyz"].shape[0], arrays["edge_src"].shape[0]
    expected = {
        "xyz": (n_v, 3),
        "vertex_spatial": (n_v,),
        "vertex_osmid": (n_v,),
        "edge_dst": (n_e,),
        "edge_length": (n_e,),
        "edge_spatial": (n_e,),
        "edge_osmid": (n_e,),
        "out_ptr": (n_v + 1,),
        "out_edge": (n_e,),
        "conflict_ptr": (n_e + n_v + 1,),
    }
    for name, shape in expected.items():
        if arrays[name].shape != shape:
            msg = f"array {name} has shape {arrays[name].shape}, expected {shape}"
            raise ValueError(msg)
    if arrays["conflict_idx"].shape != (int(arrays["conflict_ptr"][-1]),):
        msg = "conflict_idx does not match conflict_ptr"
        raise ValueError(msg)


def unit_graph_geojson(unit: UnitGraph) -> dict[str, Any]:
    """The unit graph as a WGS84 GeoJSON FeatureCollection, one LineString per piece.

    Each feature carries the ids of its two directed unit edges (``edge`` for ``u -> v``
    and ``reverse_edge``), its endpoints, chord length, spatial segment and OSM way id.

    Raises
    ------
    MapFormatError
        The graph has no geographic reference (synthetic grids).
    """
    if unit.crs is None:
        msg = f"{unit.source} has no geographic reference (CRS); cannot export to WGS84"
        raise MapFormatError(msg)
    from pyproj import Transformer

    tr = Transformer.from_crs(unit.crs, "EPSG:4326", always_xy=True)
    lon, lat = tr.transform(unit.xyz[:, 0], unit.xyz[:, 1])
    lon = np.round(np.asarray(lon), 8)
    lat = np.round(np.asarray(lat), 8)
    features = []
    for p in range(unit.n_edges // 2):
        e = 2 * p
        a, b = int(unit.edge_src[e]), int(unit.edge_dst[e])
        features.append(
            {
                "type": "Feature",
                "geometry": {
                    "type": "LineString",
                    "coordinates": [
                        [float(lon[a]), float(lat[a]), float(unit.xyz[a, 2])],
                        [float(lon[b]), float(lat[b]), float(unit.xyz[b, 2])],
                    ],
                },
                "properties": {
                    "edge": e,
                    "reverse_edge": e + 1,
                    "u": a,
                    "v": b,
                    "length_m": round(float(unit.edge_length[e]), 6),
                    "spatial_edge": int(unit.edge_spatial[e]),
                    "osm_way": int(unit.edge_osmid[e]),
                },
            }
        )
    return {
        "type": "FeatureCollection",
        "name": f"skylanes unit graph of {unit.source} (d = {unit.d:g} m)",
        "features": features,
    }


def write_geojson(unit: UnitGraph, path: str | Path) -> Path:
    """Write :func:`unit_graph_geojson` to ``path``; returns the path."""
    return dump_geojson(unit_graph_geojson(unit), path)


def dump_geojson(doc: dict[str, Any], path: str | Path) -> Path:
    """Write the GeoJSON document ``doc`` to ``path`` (compact); returns the path.

    Raises
    ------
    OutputError
        ``path`` cannot be written.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("w", encoding="utf-8") as fh:
            json.dump(doc, fh, separators=(",", ":"))
    except OSError as exc:
        msg = f"cannot write GeoJSON file {path}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    return path
