"""Airspace constraints: no-fly zones and temporary restrictions as 4D volumes.

A :class:`Zone` is a polygon or circle in WGS84, an altitude band in the flight graph's
height datum, a time window in steps, the step it becomes known, and a keep-out margin
(docs/model.md section 9). :func:`load_zones` reads them from GeoJSON or EUROCAE ED-269
JSON; :func:`blocked_resources` says which unit edges and hover points one blocks.

Examples
--------
>>> from skylanes.zones import Zone, parse_zones
>>> doc = {"type": "Feature", "properties": {"id": "fire", "radius_m": 200, "end": 600},
...        "geometry": {"type": "Point", "coordinates": [24.94, 60.17]}}
>>> [(z.id, z.kind, z.start, z.end) for z in parse_zones(doc)]
[('fire', 'circle', None, 600)]
"""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from skylanes.errors import InvalidZoneError, ZoneFileError
from skylanes.graph.io import dump_geojson
from skylanes.zones._blocking import (
    DENSIFY_DEG,
    TOLERANCE_M,
    Blocked,
    blocked_resources,
    blocked_resources_many,
    project_zone,
)
from skylanes.zones._ed269 import is_ed269, zones_from_ed269
from skylanes.zones._geojson import is_geojson, zones_from_geojson
from skylanes.zones._model import MAX_AREA_M2, MAX_VERTICES, Zone

if TYPE_CHECKING:
    from collections.abc import Sequence

    from skylanes.graph.unit import UnitGraph

__all__ = [
    "DENSIFY_DEG",
    "MAX_AREA_M2",
    "MAX_VERTICES",
    "TOLERANCE_M",
    "Blocked",
    "Zone",
    "blocked_geojson",
    "blocked_resources",
    "blocked_resources_many",
    "load_zones",
    "parse_zones",
    "project_zone",
    "write_blocked_geojson",
]


def _check_timing(epoch: dt.datetime | str | None, step_s: float | None) -> dt.datetime | None:
    if isinstance(epoch, str):
        try:
            epoch = dt.datetime.fromisoformat(epoch.strip())
        except ValueError as exc:
            msg = f"the epoch {epoch!r} is not an ISO 8601 instant"
            raise InvalidZoneError(msg) from exc
    if (epoch is None) != (step_s is None):
        msg = "instants need both a reference epoch and a step length (epoch and step_s)"
        raise InvalidZoneError(msg)
    if step_s is not None and not (
        isinstance(step_s, int | float) and math.isfinite(step_s) and step_s > 0
    ):
        msg = f"the step length must be a positive number of seconds, got {step_s!r}"
        raise InvalidZoneError(msg)
    return epoch


def parse_zones(
    doc: object, *, epoch: dt.datetime | str | None = None, step_s: float | None = None
) -> list[Zone]:
    """The zones of a parsed JSON document: GeoJSON or EUROCAE ED-269.

    Parameters
    ----------
    doc
        A GeoJSON FeatureCollection or Feature, or an ED-269 document.
    epoch
        The instant at which step 0 starts (a datetime or an ISO 8601 string; UTC when it
        has no time zone), needed only when the document gives times as instants.
    step_s
        The length of one step in seconds (``d / v_max``), with ``epoch``.

    Raises
    ------
    ZoneFileError
        The document is neither GeoJSON nor ED-269.
    InvalidZoneError
        A zone is not valid, two zones share an id, or an instant comes without
        ``epoch`` and ``step_s``.
    """
    when = _check_timing(epoch, step_s)
    if is_geojson(doc):
        assert isinstance(doc, dict)
        zones = zones_from_geojson(doc, epoch=when, step_s=step_s)
    elif is_ed269(doc):
        assert isinstance(doc, dict)
        zones = zones_from_ed269(doc, epoch=when, step_s=step_s)
    else:
        msg = (
            "neither GeoJSON (a FeatureCollection or Feature) nor EUROCAE ED-269 JSON "
            "(an object with a list of features of UAS zones)"
        )
        raise ZoneFileError(msg)
    seen: set[str] = set()
    for z in zones:
        if z.id in seen:
            msg = f"two zones have the id {z.id!r}; ids must be unique"
            raise InvalidZoneError(msg)
        seen.add(z.id)
    return zones


def load_zones(
    path: str | Path, *, epoch: dt.datetime | str | None = None, step_s: float | None = None
) -> list[Zone]:
    """Read the zones of a GeoJSON or EUROCAE ED-269 JSON file (docs/zones.md).

    ``epoch`` and ``step_s`` turn ISO 8601 instants into steps (:func:`parse_zones`).

    Raises
    ------
    ZoneFileError
        The file is missing, not JSON, or neither GeoJSON nor ED-269.
    InvalidZoneError
        A zone in it is not valid.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        msg = f"cannot read zone file {path}: {reason}"
        raise ZoneFileError(msg) from exc
    try:
        doc = json.loads(text)
    except ValueError as exc:
        msg = f"zone file {path} is not JSON: {exc}"
        raise ZoneFileError(msg) from exc
    try:
        return parse_zones(doc, epoch=epoch, step_s=step_s)
    except ZoneFileError as exc:
        msg = f"zone file {path} is {exc}"
        raise ZoneFileError(msg) from exc
    except InvalidZoneError as exc:
        msg = f"{path}: {exc}"
        raise InvalidZoneError(msg) from exc


def blocked_geojson(
    unit: UnitGraph, zones: Sequence[Zone], *, crs: str | None = None
) -> dict[str, Any]:
    """The unit graph as WGS84 GeoJSON with the zones' closures marked.

    Every piece (feature) of :func:`skylanes.graph.unit_graph_geojson` gains ``blocked``
    (whether any zone blocks it) and ``zones`` (the ids of those that do, comma
    separated), ready to colour in QGIS.
    """
    from dataclasses import replace

    from skylanes.graph import unit_graph_geojson

    doc = unit_graph_geojson(unit if crs is None else replace(unit, crs=crs))
    by_piece: dict[int, list[str]] = {}
    for b in blocked_resources_many(unit, zones, crs=crs):
        for piece in (b.edges[0::2] // 2).tolist():
            by_piece.setdefault(piece, []).append(b.zone_id)
    for feature in doc["features"]:
        ids = by_piece.get(feature["properties"]["edge"] // 2, [])
        feature["properties"]["blocked"] = bool(ids)
        feature["properties"]["zones"] = ",".join(ids)
    return doc


def write_blocked_geojson(
    unit: UnitGraph, zones: Sequence[Zone], path: str | Path, *, crs: str | None = None
) -> Path:
    """Write :func:`blocked_geojson` to ``path``; returns the path."""
    return dump_geojson(blocked_geojson(unit, zones, crs=crs), path)
