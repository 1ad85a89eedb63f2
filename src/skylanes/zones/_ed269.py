"""Zones from EUROCAE ED-269 JSON, read with the field's own types (``uas-standards``)."""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING, Any

from skylanes.errors import InvalidZoneError
from skylanes.zones._model import Zone, to_step

if TYPE_CHECKING:
    import datetime as dt

__all__ = ["FEET", "is_ed269", "zones_from_ed269"]

logger = logging.getLogger(__name__)

FEET = 0.3048
"""Metres in one foot (ED-269's ``uomDimensions`` ``FT``)."""


def is_ed269(doc: object) -> bool:
    """Whether ``doc`` is meant as ED-269: an object with a list of UAS zone versions.

    The standard's document has ``features``; some sources name the list ``UASZoneList``.
    """
    if not isinstance(doc, dict) or "type" in doc:  # (GeoJSON has a type, ED-269 none)
        return False
    return isinstance(doc.get("features"), list) or isinstance(doc.get("UASZoneList"), list)


def _limit(value: float | None, unit: str, default: float) -> float:
    if value is None:
        return default
    return float(value) * (FEET if unit == "FT" else 1.0)


def _horizontal(zid: str, volume: Any, unit: str) -> dict[str, Any]:  # noqa: ANN401 - ImplicitDict
    """``Zone`` keyword arguments for one ED-269 horizontal projection (lon, lat order)."""
    projection = volume.horizontalProjection
    kind = str(getattr(projection.type, "value", projection.type))
    if kind == "Circle":
        center, radius = projection.get("center"), projection.get("radius")
        if center is None or radius is None:
            msg = f"zone {zid!r}: an ED-269 Circle needs center and radius"
            raise InvalidZoneError(msg)
        return {"center": tuple(center), "radius_m": _limit(radius, unit, math.nan)}
    rings = projection.get("coordinates")
    if not rings:
        msg = f"zone {zid!r}: an ED-269 Polygon needs coordinates"
        raise InvalidZoneError(msg)
    zone = Zone.from_polygon(zid, rings)  # (validated again below, with the other fields)
    return {"polygon": zone.polygon}


def zones_from_ed269(
    doc: dict[str, Any], *, epoch: dt.datetime | None = None, step_s: float | None = None
) -> list[Zone]:
    """The zones of an ED-269 document: one per (zone version, time period, volume).

    A zone version with one applicable period and one volume keeps its ``identifier`` as
    its id; otherwise the parts are named ``IDENTIFIER/PERIOD/VOLUME``. Versions whose
    restriction is ``NO_RESTRICTION`` restrict nothing and are left out; every other
    restriction (prohibited, requiring an authorisation, conditional) is kept out of.
    Limits in feet are converted to metres, and both vertical references (AGL, AMSL) are
    read as the flight graph's ``z``. A period's daily ``schedule`` is not applied: the
    zone is active over the period's whole window (a superset of the schedule).

    Raises
    ------
    InvalidZoneError
        A document the ED-269 types refuse, or a zone that is not valid.
    """
    from uas_standards.eurocae_ed269 import ED269Schema

    raw = dict(doc)
    if "features" not in raw and isinstance(raw.get("UASZoneList"), list):
        raw["features"] = raw.pop("UASZoneList")
    try:
        schema = ED269Schema.from_dict(raw)
    except (ValueError, TypeError, KeyError) as exc:
        msg = f"not a valid ED-269 document: {' '.join(str(exc).split())}"
        raise InvalidZoneError(msg) from exc
    out: list[Zone] = []
    for version in schema.features:
        zid = str(version.identifier)
        restriction = str(getattr(version.restriction, "value", version.restriction))
        if restriction == "NO_RESTRICTION":
            logger.info("ED-269 zone %s restricts nothing: left out", zid)
            continue
        reasons = [str(getattr(r, "value", r)) for r in (version.get("reason") or [])]
        reason = ", ".join(reasons) or str(version.get("name") or "")
        periods = list(version.applicability) or [None]
        volumes = list(version.geometry)
        for p, period in enumerate(periods):
            start = end = None
            if period is not None and str(getattr(period.permanent, "value", "")) != "YES":
                times = {"start": period.get("startDateTime"), "end": period.get("endDateTime")}
                start = to_step(
                    times["start"] and times["start"].datetime,
                    name="startDateTime",
                    zone_id=zid,
                    epoch=epoch,
                    step_s=step_s,
                    round_up=False,
                )
                end = to_step(
                    times["end"] and times["end"].datetime,
                    name="endDateTime",
                    zone_id=zid,
                    epoch=epoch,
                    step_s=step_s,
                    round_up=True,
                )
                if period.get("schedule"):
                    logger.warning(
                        "ED-269 zone %s: its daily schedule is not applied; it is active "
                        "over its whole period",
                        zid,
                    )
            for v, volume in enumerate(volumes):
                name = zid if len(periods) == 1 and len(volumes) == 1 else f"{zid}/{p}/{v}"
                unit = str(getattr(volume.uomDimensions, "value", volume.uomDimensions))
                out.append(
                    Zone(
                        name,
                        **_horizontal(name, volume, unit),
                        lower_m=_limit(volume.get("lowerLimit"), unit, -math.inf),
                        upper_m=_limit(volume.get("upperLimit"), unit, math.inf),
                        start=start,
                        end=end,
                        reason=reason,
                    )
                )
    return out
