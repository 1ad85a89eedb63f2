"""The zones of a USS: posted by an authority, stored, and in the airspace until lifted.

A zone goes into the airspace the moment it is posted (the post is its announcement)
and blocks its resources over its window from then on; approved operations that cross
it keep their plans and are flagged (``affected_by``). Zones are stored as GeoJSON
Features with their times in steps (table ``zones``) and put back into the airspace on
start-up, after the stored operations (which were approved before them).
"""

from __future__ import annotations

import logging
import math
import threading
from typing import TYPE_CHECKING, Any, Protocol

from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError

from skylanes.errors import (
    InvalidZoneError,
    StaleAirspaceError,
    StorageError,
    UnknownZoneError,
)
from skylanes.service._server import Server
from skylanes.service.db import ZoneRow
from skylanes.zones import blocked_resources, parse_zones

if TYPE_CHECKING:
    import datetime as dt

    from sqlalchemy.orm import Session

    from skylanes.airspace import CompiledAirspace
    from skylanes.graph.unit import UnitGraph
    from skylanes.service._inflight import InFlight
    from skylanes.service.settings import ServiceSettings
    from skylanes.zones import Blocked, Zone

__all__ = ["ZoneBook"]

logger = logging.getLogger(__name__)

_ATTEMPTS = 5
"""Times a zone is posted before another server's changes meanwhile fail it (503)."""
_STORED, _ABSENT, _UNKNOWN = "stored", "absent", "unknown"
"""Outcomes of :meth:`ZoneBook._settle`."""


def _operations_in(air: CompiledAirspace, zone_id: str) -> set[str]:
    """The operations crossing a zone.

    Not the steps a rejoined drone keeps of a version before (held as ``"<id>@<n>"``):
    they come before the rejoin and cannot change.
    """
    return {op for op in air.operations_in_zone(zone_id) if "@" not in op}


class _Uss(Server, Protocol):
    """What the zone book needs of :class:`skylanes.service.core.Uss`."""

    unit: UnitGraph
    epoch: dt.datetime
    settings: ServiceSettings
    inflight: InFlight

    def stamp(self, step: int) -> dict[str, Any]: ...


class ZoneBook:
    """The zones in force in one USS (its airspace and its table ``zones``).

    Parameters
    ----------
    uss
        The USS; its airspace holds the zones, its database stores them.
    """

    def __init__(self, uss: _Uss) -> None:
        self._uss = uss
        self._zones: dict[str, tuple[Zone, Blocked]] = {}
        self._crossing: dict[str, set[str]] = {}  # zone -> operations crossing it
        self._lock = threading.Lock()  # (one change of the zones at a time)

    def restore(self) -> None:
        """Put the stored zones into the airspace (at start-up, before any request).

        Raises
        ------
        ServiceStateError
            A stored zone is not valid any more.
        """
        from skylanes.errors import ServiceStateError

        with self._uss.session() as s:
            rows = list(s.scalars(select(ZoneRow).order_by(ZoneRow.created_at, ZoneRow.id)))
        air = self._uss.airspace
        for row in rows:
            try:
                (zone,) = parse_zones(row.feature)
            except (InvalidZoneError, ValueError) as exc:
                msg = f"stored zone {row.id!r} cannot be read again: {exc}"
                raise ServiceStateError(msg) from exc
            blocked = blocked_resources(self._uss.unit, zone)
            air.add_zone(blocked, start=zone.start, end=zone.end)
            self._zones[zone.id] = (zone, blocked)
            self._crossing[zone.id] = _operations_in(air, zone.id)
        if rows:
            logger.info("%d zones back in the airspace", len(rows))

    def reload(self) -> None:
        """Forget the zones and put the stored ones into the airspace again (a rebuild).

        Held with the airspace alone (as every change of the zones is). If it fails, the
        zones are as they were (the caller keeps the airspace they are in).
        """
        zones, crossing = self._zones, self._crossing
        self._zones, self._crossing = {}, {}
        try:
            self.restore()
        except BaseException:
            self._zones, self._crossing = zones, crossing
            raise

    # -- reads ---------------------------------------------------------------------------
    def affecting(self, operation_id: str) -> list[str]:
        """Ids of the zones in force that ``operation_id`` crosses."""
        return sorted(z for z, ops in self._crossing.items() if operation_id in ops)

    def all(self) -> list[dict[str, Any]]:
        """Every zone in force, as :meth:`get` gives it, in the order posted."""
        return [self._public(z) for z in list(self._zones)]

    def placed(self) -> list[tuple[Zone, Blocked]]:
        """Every zone in force and what it blocks, in the order posted."""
        return list(self._zones.values())

    def get(self, zone_id: str) -> dict[str, Any]:
        """What zone ``zone_id`` is and blocks (``UnknownZoneError`` if not in force)."""
        if zone_id not in self._zones:
            msg = f"no zone {zone_id!r}"
            raise UnknownZoneError(msg)
        return self._public(zone_id)

    def _public(self, zone_id: str) -> dict[str, Any]:
        zone, blocked = self._zones[zone_id]
        uss = self._uss
        return {
            "id": zone.id,
            "reason": zone.reason,
            "start": None if zone.start is None else uss.stamp(zone.start),
            "end": None if zone.end is None else uss.stamp(zone.end),
            "lower_m": zone.lower_m if math.isfinite(zone.lower_m) else None,
            "upper_m": zone.upper_m if math.isfinite(zone.upper_m) else None,
            "blocked_edges": int(blocked.edges.size),
            "blocked_hover_points": int(blocked.vertices.size),
            "crossing_operations": len(self._crossing.get(zone_id, ())),
            "feature": zone.to_geojson(),
        }

    # -- changes -------------------------------------------------------------------------
    def add(self, actor_id: int, doc: object) -> tuple[list[dict[str, Any]], dict[str, int]]:
        """Put the zones of a GeoJSON Feature or FeatureCollection in force, all or none.

        Times are steps or ISO 8601 instants (read with the service's epoch and step).
        Every approved operation that crosses them is replanned in one batch
        (:meth:`~skylanes.service._inflight.InFlight.reroute`), stored in the same
        transaction as the zones. Returns the zones and the outcome counts.

        Raises
        ------
        InvalidZoneError
            A bad document or zone, an id already in force, or a window already over
            (nothing changes).
        StorageError
            The zones could not be stored (nothing changes), or their commit raised and
            storage could not tell whether it landed: they are then in force (a zone that
            may be stored is never left out of the airspace) and the message says so.
        BusyError
            An operation they cross is still being stored (nothing changes).
        """
        uss = self._uss
        zones = self._parse(doc)
        placed = [(z, blocked_resources(uss.unit, z)) for z in zones]
        for attempt in range(_ATTEMPTS):
            try:
                counts, stored = self._add_once(actor_id, zones, placed)
                break
            except StaleAirspaceError:  # (another server changed the airspace meanwhile)
                if attempt == _ATTEMPTS - 1:
                    raise
        if stored == _UNKNOWN:
            ids = ", ".join(repr(z.id) for z in zones)
            msg = (
                f"the zones {ids} are in force, but whether they are stored is unknown "
                "(a restart may lift them): delete them and post them again"
            )
            raise StorageError(msg)
        logger.info("zones in force: %s (%s)", ", ".join(z.id for z in zones), counts)
        return [self._public(z.id) for z in zones], counts

    def _add_once(
        self, actor_id: int, zones: list[Zone], placed: list[tuple[Zone, Blocked]]
    ) -> tuple[dict[str, int], str]:
        """:meth:`add` on the airspace as it is now: ``(counts, stored)``."""
        uss = self._uss
        with self._lock, uss._alone() as now:
            for z in zones:
                if z.id in self._zones:
                    msg = f"zone {z.id!r} is already in force; delete it first"
                    raise InvalidZoneError(msg)
                if z.end is not None and z.end <= now:
                    msg = f"zone {z.id!r} ends at step {z.end}, which is past (now {now})"
                    raise InvalidZoneError(msg)
            air = uss.airspace
            added: list[str] = []
            try:
                for z, b in placed:
                    air.add_zone(b, start=z.start, end=z.end)
                    added.append(z.id)
                crossing = sorted({op for z in zones for op in _operations_in(air, z.id)})
                counts, stored = uss.inflight.reroute(
                    crossing,
                    [z.id for z in zones],
                    now,
                    extra=lambda s: self._rows(s, actor_id, zones),
                    extra_settle=lambda: self._settle(actor_id, zones),
                )
            except BaseException:
                if uss.inflight.stuck is None:  # (else they may be stored: kept in force)
                    for zid in added:
                        air.remove_zone(zid)
                raise
            for z, b in placed:
                self._zones[z.id] = (z, b)
                self._crossing[z.id] = _operations_in(air, z.id)
        return counts, stored

    def _parse(self, doc: object) -> list[Zone]:
        """The zones of a posted document (``InvalidZoneError`` for a bad one).

        A window whose steps no instant can name (past the year 9999) is refused too.
        """
        uss = self._uss
        if not (isinstance(doc, dict) and doc.get("type") in ("Feature", "FeatureCollection")):
            msg = "a zone must be posted as a GeoJSON Feature or FeatureCollection"
            raise InvalidZoneError(msg)
        zones = parse_zones(doc, epoch=uss.epoch, step_s=uss.settings.step_seconds)
        if not zones:
            msg = "the document holds no zone"
            raise InvalidZoneError(msg)
        for zone in zones:
            for step in (zone.start, zone.end):
                try:
                    if step is not None:
                        uss.stamp(step)
                except OverflowError:
                    msg = f"zone {zone.id!r}: step {step} is beyond any instant that can be told"
                    raise InvalidZoneError(msg) from None
        return zones

    @staticmethod
    def _rows(session: Session, actor_id: int, zones: list[Zone]) -> None:
        """Add the zones' rows to ``session`` (committed with the batch's replans)."""
        for z in zones:
            session.add(ZoneRow(id=z.id, feature=z.to_geojson(), created_by=actor_id))

    def _settle(self, actor_id: int, zones: list[Zone]) -> str:
        """Whether ``zones`` are stored after their commit raised: stored, absent or unknown.

        A read proves them absent only with SQLite (this process its only writer); a
        database server may still commit a transaction whose client is gone, so there
        they are written again (a row already there is kept): once that commit is in,
        they are stored whatever the lost one does. Any failure here leaves it unknown.
        """
        ids = [z.id for z in zones]
        try:
            with self._uss.session() as s:
                found = set(s.scalars(select(ZoneRow.id).where(ZoneRow.id.in_(ids))))
                if found == set(ids):
                    return _STORED
                if not found and s.get_bind().dialect.name == "sqlite":
                    return _ABSENT
                self._uss.log_guard(s, "zone", ids)
                for z in zones:
                    if z.id not in found:
                        s.merge(ZoneRow(id=z.id, feature=z.to_geojson(), created_by=actor_id))
                s.commit()
        except Exception:
            logger.exception("cannot tell whether the zones %s are stored", ", ".join(ids))
            return _UNKNOWN
        return _STORED

    def remove(self, zone_id: str) -> None:
        """Lift zone ``zone_id``: its resources are free again, and it is deleted.

        Raises
        ------
        UnknownZoneError
            No such zone in force.
        StorageError
            The deletion could not be stored (the zone stays in force). A deletion whose
            commit raised but which storage shows done lifts the zone.
        """
        uss = self._uss
        with self._lock, uss._alone():
            if zone_id not in self._zones:
                msg = f"no zone {zone_id!r}"
                raise UnknownZoneError(msg)
            try:
                with uss.session() as s:
                    uss.log_guard(s, "zone", [zone_id])
                    row = s.get(ZoneRow, zone_id)
                    if row is not None:
                        s.delete(row)
                    s.commit()
            except SQLAlchemyError as exc:
                # a deletion can land and still raise: lift the zone once it is gone; while
                # that is unknown it stays in force (the safe side)
                if not self._gone(zone_id):
                    msg = f"the zone's deletion could not be stored: {exc.__class__.__name__}"
                    raise StorageError(msg) from exc
            uss.airspace.remove_zone(zone_id)
            del self._zones[zone_id]
            self._crossing.pop(zone_id, None)
        logger.info("zone %s lifted", zone_id)

    def _gone(self, zone_id: str) -> bool:
        """Whether zone ``zone_id`` is absent from storage (``False`` when it cannot tell).

        Read once a deletion still in flight, its client gone, has ended (several
        servers: it holds the log's lock until it does).
        """
        try:
            with self._uss.session() as s:
                self._uss.log_settled(s)
                return s.get(ZoneRow, zone_id) is None
        except Exception:
            logger.exception("cannot tell whether zone %s is deleted", zone_id)
            return False
