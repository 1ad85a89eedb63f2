"""Zones from a GeoJSON FeatureCollection (or a single Feature)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from skylanes.errors import InvalidZoneError
from skylanes.zones._model import Zone, to_step

if TYPE_CHECKING:
    import datetime as dt

__all__ = ["is_geojson", "zones_from_geojson"]

_TYPES = ("FeatureCollection", "Feature")


def is_geojson(doc: object) -> bool:
    """Whether ``doc`` is meant as GeoJSON (a FeatureCollection or a Feature)."""
    return isinstance(doc, dict) and doc.get("type") in _TYPES


def _height(props: dict[str, Any], name: str, default: float, zid: str) -> float:
    value = props.get(name)
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, int | float):
        msg = f"zone {zid!r}: {name} must be a number of metres, got {value!r}"
        raise InvalidZoneError(msg)
    return float(value)


def _feature_zones(
    feature: object, index: int, epoch: dt.datetime | None, step_s: float | None
) -> list[Zone]:
    if not isinstance(feature, dict) or feature.get("type") != "Feature":
        msg = f"feature {index} is not a GeoJSON Feature"
        raise InvalidZoneError(msg)
    props = feature.get("properties") or {}
    if not isinstance(props, dict):
        msg = f"feature {index}: properties must be an object"
        raise InvalidZoneError(msg)
    raw_id = props.get("id", feature.get("id", str(index)))
    zid = str(raw_id) if isinstance(raw_id, str | int) and not isinstance(raw_id, bool) else ""
    if not zid:
        msg = f"feature {index}: id must be a non-empty string or an integer, got {raw_id!r}"
        raise InvalidZoneError(msg)

    def step(name: str, *, round_up: bool = False) -> int | None:
        return to_step(
            props.get(name), name=name, zone_id=zid, epoch=epoch, step_s=step_s, round_up=round_up
        )

    common: dict[str, Any] = {
        "lower_m": _height(props, "lower_m", -math.inf, zid),
        "upper_m": _height(props, "upper_m", math.inf, zid),
        "start": step("start"),
        "end": step("end", round_up=True),
        "announce": step("announce"),
        "margin_m": 0.0 if props.get("margin_m") is None else props["margin_m"],
        "reason": props.get("reason") or "",
    }
    return _shapes(zid, feature.get("geometry"), props, common)


def _shapes(
    zid: str, geometry: object, props: dict[str, Any], common: dict[str, Any]
) -> list[Zone]:
    """The zones of one feature's geometry."""
    if not isinstance(geometry, dict):
        msg = f"zone {zid!r}: the feature has no geometry"
        raise InvalidZoneError(msg)
    kind, coords = geometry.get("type"), geometry.get("coordinates")
    if kind == "Polygon":
        if not isinstance(coords, list):
            msg = f"zone {zid!r}: a Polygon needs a list of rings"
            raise InvalidZoneError(msg)
        return [Zone.from_polygon(zid, coords, **common)]
    if kind == "MultiPolygon":  # one zone per part, named ID/0, ID/1, ...
        if not isinstance(coords, list) or not coords:
            msg = f"zone {zid!r}: a MultiPolygon needs a list of polygons"
            raise InvalidZoneError(msg)
        return [Zone.from_polygon(f"{zid}/{k}", part, **common) for k, part in enumerate(coords)]
    if kind == "Point":
        radius = props.get("radius_m")
        if radius is None:
            msg = (
                f"zone {zid!r}: a Point is a circle only with a radius_m property "
                "(GeoJSON has no circle)"
            )
            raise InvalidZoneError(msg)
        if not isinstance(coords, list) or len(coords) < 2:
            msg = f"zone {zid!r}: a Point needs [lon, lat] coordinates"
            raise InvalidZoneError(msg)
        return [Zone.circle(zid, coords[:2], radius, **common)]
    msg = f"zone {zid!r}: geometry {kind!r} is not a zone (Polygon, MultiPolygon, or Point)"
    raise InvalidZoneError(msg)


def zones_from_geojson(
    doc: dict[str, Any], *, epoch: dt.datetime | None = None, step_s: float | None = None
) -> list[Zone]:
    """The zones of a GeoJSON FeatureCollection or Feature (docs/zones.md).

    Raises
    ------
    InvalidZoneError
        A feature that is not a valid zone.
    """
    if doc.get("type") == "Feature":
        features: object = [doc]
    else:
        features = doc.get("features")
        if not isinstance(features, list):
            msg = "a GeoJSON FeatureCollection needs a list of features"
            raise InvalidZoneError(msg)
    out: list[Zone] = []
    assert isinstance(features, list)
    for i, feature in enumerate(features):
        out.extend(_feature_zones(feature, i, epoch, step_s))
    return out
