"""The zone: a 4D volume of airspace that drones keep out of (docs/model.md section 9)."""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypedDict, Unpack

import numpy as np
import shapely
from shapely.geometry import Polygon

from skylanes.errors import InvalidZoneError

if TYPE_CHECKING:
    from collections.abc import Sequence

__all__ = ["MAX_AREA_M2", "MAX_VERTICES", "Zone", "ZoneFields", "to_step"]

MAX_VERTICES = 1_000
"""Most vertices a zone's polygon may have (ASTM F3548's limit for constraints)."""
MAX_AREA_M2 = 10_000e6
"""Largest area of a zone, 10,000 km² (ASTM F3548's limit for constraints)."""


def _geod_area(polygon: Polygon) -> float:
    from pyproj import Geod

    area, _ = Geod(ellps="WGS84").geometry_area_perimeter(polygon)
    return abs(float(area))


def _number(name: str, value: object, zone_id: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        msg = f"zone {zone_id!r}: {name} must be a number, got {value!r}"
        raise InvalidZoneError(msg)
    return float(value)


def _step(name: str, value: object, zone_id: str) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        msg = f"zone {zone_id!r}: {name} must be an integer step, got {value!r}"
        raise InvalidZoneError(msg)
    return int(value)


class ZoneFields(TypedDict, total=False):
    """The fields of a :class:`Zone` besides its id and shape, as keyword arguments."""

    lower_m: float
    upper_m: float
    start: int | None
    end: int | None
    announce: int | None
    margin_m: float
    reason: str


@dataclass(frozen=True)
class Zone:
    """A no-fly zone or temporary restriction: a 4D volume, validated on construction.

    Its horizontal shape is a polygon or a circle in WGS84 longitude/latitude (as GeoJSON
    has them); use :meth:`from_polygon` or :meth:`circle` to build one from coordinates.

    Parameters
    ----------
    id
        The zone's name, unique in its file.
    polygon
        The polygon in WGS84 ``(lon, lat)``, holes allowed; ``None`` for a circle.
    center
        The circle's centre ``(lon, lat)``; ``None`` for a polygon.
    radius_m
        The circle's radius in metres on the ground; ``None`` for a polygon.
    lower_m, upper_m
        The altitude band ``[lower_m, upper_m]`` in the flight graph's own height datum
        (its ``z``); the defaults mean "from the ground" and "unlimited".
    start, end
        The time window ``[start, end)`` in steps; ``None`` for "from the beginning" and
        "permanent".
    announce
        The step at which the zone becomes known; ``None`` for "before anything is
        planned". Never after ``start``.
    margin_m
        The keep-out margin in metres around the shape (horizontal).
    reason
        Why the zone exists (free text).

    Raises
    ------
    InvalidZoneError
        A self-intersecting or degenerate polygon, coordinates off the globe, more than
        :data:`MAX_VERTICES` vertices or more than :data:`MAX_AREA_M2`, ``lower_m >=
        upper_m``, ``end <= start``, ``announce > start``, a negative margin or radius.

    Examples
    --------
    >>> z = Zone.circle("stadium", (-80.19, 25.77), 300, upper_m=120, start=10, end=70)
    >>> z.kind, z.active(9), z.active(10), z.active(70)
    ('circle', False, True, False)
    >>> Zone.from_polygon("x", [[(0, 0), (1, 0), (2, 0)]])
    Traceback (most recent call last):
    ...
    skylanes.errors.InvalidZoneError: zone 'x': the polygon is degenerate (it encloses no area)
    """

    id: str
    polygon: Polygon | None = None
    center: tuple[float, float] | None = None
    radius_m: float | None = None
    lower_m: float = -math.inf
    upper_m: float = math.inf
    start: int | None = None
    end: int | None = None
    announce: int | None = None
    margin_m: float = 0.0
    reason: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.id, str) or not self.id:
            msg = f"a zone needs a non-empty string id, got {self.id!r}"
            raise InvalidZoneError(msg)
        zid = self.id
        if (self.polygon is None) == (self.center is None):
            msg = f"zone {zid!r}: give either a polygon or a circle (center and radius_m)"
            raise InvalidZoneError(msg)
        if self.polygon is not None:
            self._check_polygon(self.polygon)
        else:
            self._check_circle()
        lower = _number("lower_m", self.lower_m, zid)
        upper = _number("upper_m", self.upper_m, zid)
        if math.isnan(lower) or math.isnan(upper) or not lower < upper:
            msg = f"zone {zid!r}: lower_m ({lower:g}) must be below upper_m ({upper:g})"
            raise InvalidZoneError(msg)
        object.__setattr__(self, "lower_m", lower)
        object.__setattr__(self, "upper_m", upper)
        start = _step("start", self.start, zid)
        end = _step("end", self.end, zid)
        announce = _step("announce", self.announce, zid)
        if start is not None and end is not None and end <= start:
            msg = f"zone {zid!r}: its window ends (step {end}) before it starts ({start})"
            raise InvalidZoneError(msg)
        if announce is not None and (start is None or announce > start):
            since = "the beginning" if start is None else f"step {start}"
            msg = (
                f"zone {zid!r}: announced at step {announce}, after it starts ({since}); "
                "a zone is known at or before its start"
            )
            raise InvalidZoneError(msg)
        margin = _number("margin_m", self.margin_m, zid)
        if not (math.isfinite(margin) and margin >= 0):
            msg = f"zone {zid!r}: margin_m must be a finite number >= 0, got {margin!r}"
            raise InvalidZoneError(msg)
        object.__setattr__(self, "margin_m", margin)
        reason: object = self.reason
        if not isinstance(reason, str):
            msg = f"zone {zid!r}: reason must be a string, got {reason!r}"
            raise InvalidZoneError(msg)

    def _check_polygon(self, polygon: object) -> None:
        zid = self.id
        if not isinstance(polygon, Polygon):
            msg = f"zone {zid!r}: the shape must be a polygon, got {type(polygon).__name__}"
            raise InvalidZoneError(msg)
        if polygon.is_empty:
            msg = f"zone {zid!r}: the polygon is empty"
            raise InvalidZoneError(msg)
        coords = shapely.get_coordinates(polygon)
        if not np.isfinite(coords).all():
            msg = f"zone {zid!r}: the polygon has coordinates that are not finite numbers"
            raise InvalidZoneError(msg)
        if (abs(coords[:, 0]) > 180).any() or (abs(coords[:, 1]) > 90).any():
            msg = (
                f"zone {zid!r}: coordinates must be WGS84 longitude in [-180, 180] and "
                "latitude in [-90, 90] (in that order, as GeoJSON has them)"
            )
            raise InvalidZoneError(msg)
        rings = [polygon.exterior, *polygon.interiors]
        n_vertices = sum(len(r.coords) - 1 for r in rings)
        if n_vertices > MAX_VERTICES:
            msg = f"zone {zid!r}: {n_vertices:,} vertices, more than the {MAX_VERTICES:,} allowed"
            raise InvalidZoneError(msg)
        if polygon.exterior.convex_hull.area <= 0:  # fewer than 3 points off one line
            msg = f"zone {zid!r}: the polygon is degenerate (it encloses no area)"
            raise InvalidZoneError(msg)
        if not polygon.is_valid:
            msg = f"zone {zid!r}: the polygon is not valid: {shapely.is_valid_reason(polygon)}"
            raise InvalidZoneError(msg)
        self._check_area(_geod_area(polygon))

    def _check_circle(self) -> None:
        zid = self.id
        center = self.center
        if (
            not isinstance(center, tuple | list)
            or len(center) != 2
            or not all(isinstance(c, int | float) and not isinstance(c, bool) for c in center)
        ):
            msg = f"zone {zid!r}: a circle's center must be (lon, lat), got {center!r}"
            raise InvalidZoneError(msg)
        lon, lat = float(center[0]), float(center[1])
        if not (math.isfinite(lon) and math.isfinite(lat) and abs(lon) <= 180 and abs(lat) <= 90):
            msg = f"zone {zid!r}: the circle's center ({lon}, {lat}) is not a WGS84 (lon, lat)"
            raise InvalidZoneError(msg)
        object.__setattr__(self, "center", (lon, lat))
        if self.radius_m is None:
            msg = f"zone {zid!r}: a circle needs radius_m"
            raise InvalidZoneError(msg)
        radius = _number("radius_m", self.radius_m, zid)
        if not (math.isfinite(radius) and radius > 0):
            msg = f"zone {zid!r}: radius_m must be a positive number of metres, got {radius!r}"
            raise InvalidZoneError(msg)
        object.__setattr__(self, "radius_m", radius)
        self._check_area(math.pi * radius * radius)

    def _check_area(self, area: float) -> None:
        if area > MAX_AREA_M2:
            msg = (
                f"zone {self.id!r}: {area / 1e6:,.1f} km², more than the "
                f"{MAX_AREA_M2 / 1e6:,.0f} km² allowed"
            )
            raise InvalidZoneError(msg)

    # -- construction --------------------------------------------------------------------
    @classmethod
    def from_polygon(
        cls, zone_id: str, rings: Sequence[Sequence[Sequence[float]]], **kwargs: Unpack[ZoneFields]
    ) -> Zone:
        """A polygon zone from GeoJSON-style rings: the exterior first, then any holes.

        Each ring is a list of ``(lon, lat)`` positions; it is closed if it is not already.
        ``kwargs`` are the other fields of :class:`Zone`.
        """
        if not rings:
            msg = f"zone {zone_id!r}: a polygon needs at least its exterior ring"
            raise InvalidZoneError(msg)
        try:
            parts = [[(float(p[0]), float(p[1])) for p in ring] for ring in rings]
            polygon = Polygon(parts[0], holes=parts[1:] or None)
        except (TypeError, ValueError, IndexError, shapely.errors.GEOSException) as exc:
            msg = f"zone {zone_id!r}: the polygon's coordinates are malformed ({exc})"
            raise InvalidZoneError(msg) from exc
        return cls(zone_id, polygon=polygon, **kwargs)

    @classmethod
    def circle(
        cls,
        zone_id: str,
        center: Sequence[float],
        radius_m: float,
        **kwargs: Unpack[ZoneFields],
    ) -> Zone:
        """A circle zone around ``center`` ``(lon, lat)``, ``radius_m`` metres on the ground."""
        lon_lat = tuple(center)
        return cls(zone_id, center=lon_lat, radius_m=radius_m, **kwargs)  # type: ignore[arg-type]

    # -- questions -----------------------------------------------------------------------
    @property
    def kind(self) -> str:
        """``"polygon"`` or ``"circle"``."""
        return "polygon" if self.polygon is not None else "circle"

    @property
    def area_m2(self) -> float:
        """The shape's area on the ellipsoid, in m² (the margin not included)."""
        if self.polygon is not None:
            return _geod_area(self.polygon)
        assert self.radius_m is not None
        return math.pi * self.radius_m * self.radius_m

    def active(self, t: int) -> bool:
        """Whether step ``t`` is in the window ``[start, end)``."""
        return (self.start is None or t >= self.start) and (self.end is None or t < self.end)

    def known(self, t: int) -> bool:
        """Whether the zone is known at step ``t`` (announced at or before it)."""
        return self.announce is None or t >= self.announce

    def to_geojson(self) -> dict[str, Any]:
        """The zone as a GeoJSON Feature (times as integer steps), as :func:`load_zones` reads."""
        if self.polygon is not None:
            rings = [self.polygon.exterior, *self.polygon.interiors]
            geometry: dict[str, Any] = {
                "type": "Polygon",
                "coordinates": [[list(c) for c in r.coords] for r in rings],
            }
        else:
            assert self.center is not None
            geometry = {"type": "Point", "coordinates": list(self.center)}
        props: dict[str, Any] = {"id": self.id}
        if self.radius_m is not None:
            props["radius_m"] = self.radius_m
        for name in ("lower_m", "upper_m"):
            value = getattr(self, name)
            if math.isfinite(value):
                props[name] = value
        for name in ("start", "end", "announce"):
            if getattr(self, name) is not None:
                props[name] = getattr(self, name)
        if self.margin_m:
            props["margin_m"] = self.margin_m
        if self.reason:
            props["reason"] = self.reason
        return {"type": "Feature", "geometry": geometry, "properties": props}


def to_step(
    value: object,
    *,
    name: str,
    zone_id: str,
    epoch: dt.datetime | None,
    step_s: float | None,
    round_up: bool,
) -> int | None:
    """A time of a zone file as a step.

    An integer step stays as it is; an ISO 8601 instant is counted from ``epoch`` in
    steps of ``step_s`` seconds. Instants are rounded outwards, so the window covers every
    step it touches: a start (or an announcement) down to the step that holds it, an end
    (``round_up``) up to the first step that starts at or after it. An instant without a
    time zone is UTC.

    Raises
    ------
    InvalidZoneError
        Neither an integer nor an instant; an instant without ``epoch`` and ``step_s``.
    """
    if value is None or (isinstance(value, int) and not isinstance(value, bool)):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    when: dt.datetime
    if isinstance(value, dt.datetime):
        when = value
    elif isinstance(value, str):
        try:
            when = dt.datetime.fromisoformat(value.strip())
        except ValueError as exc:
            msg = (
                f"zone {zone_id!r}: {name} {value!r} is neither an integer step nor an "
                "ISO 8601 instant"
            )
            raise InvalidZoneError(msg) from exc
    else:
        msg = f"zone {zone_id!r}: {name} must be an integer step or an ISO 8601 instant"
        raise InvalidZoneError(msg)
    if epoch is None or step_s is None:
        msg = (
            f"zone {zone_id!r}: {name} is the instant {value!s}; instants need a reference "
            "epoch and a step length (epoch=..., step_s=...; on the command line --epoch "
            "and --step-seconds)"
        )
        raise InvalidZoneError(msg)
    if not (math.isfinite(step_s) and step_s > 0):
        msg = f"the step length must be a positive number of seconds, got {step_s!r}"
        raise InvalidZoneError(msg)
    seconds = (_utc(when) - _utc(epoch)).total_seconds()
    steps = seconds / step_s
    # (a hair of tolerance, so that an instant on a step boundary is that boundary)
    return math.ceil(steps - 1e-9) if round_up else math.floor(steps + 1e-9)


def _utc(when: dt.datetime) -> dt.datetime:
    return when.replace(tzinfo=dt.UTC) if when.tzinfo is None else when
