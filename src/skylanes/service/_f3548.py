"""The USS-to-USS side of ASTM F3548-21: our intents for peers, and peers' intents for us.

- :meth:`F3548Desk.details` answers ``GET /uss/v1/operational_intents/{entityid}``: the
  operation's trajectory as an operational intent (:func:`skylanes.intents.operational_intent`)
  with its version, OVN and state (:func:`skylanes.intents.intent_status`; the version
  is the operation's ``trajectory_version``, so it and the OVN change with every new
  trajectory, and the OVN with every change of state too). The answer is built once per
  version and state and kept (an intent may hold 10,000 vertices).
- :meth:`F3548Desk.telemetry` answers ``.../telemetry`` from the operation's last
  reported position while it is Nonconforming or Contingent (409 otherwise, 412 while
  nothing has been heard).
- :meth:`F3548Desk.notify` takes ``POST /uss/v1/operational_intents``: a peer's intent
  becomes zones (:class:`skylanes.zones.Zone`, one per volume, nominal and off-nominal
  alike), rounded outwards by ``d / 2`` in space and to whole steps in time, put in force
  through the zone book (:class:`~skylanes.service._zones.ZoneBook`), so approved
  operations that cross them are replanned as for a zone posted by an authority. The
  zones are held by the peer: a new version replaces them (the new ones in force before
  the old are lifted) and a notification without an intent lifts them. They are stored
  as zones with ids ``f3548.<entity id>.<version tag>.<n>``, created by an operator row
  of the peer (``f3548.<subject>``, disabled: it has no key to use), and found again
  after a restart.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import hashlib
import json
import logging
import math
import re
import threading
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from implicitdict import ImplicitDict, StringBasedDateTime
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from uas_standards.astm.f3548.v21 import api

from skylanes.errors import (
    ForbiddenError,
    InvalidRequestError,
    InvalidZoneError,
    NoTelemetryError,
    NotFoundError,
    RefusalError,
    StorageError,
)
from skylanes.intents import IntentConfig, entity_id, intent_status, operational_intent
from skylanes.plans import Plan
from skylanes.service import crud
from skylanes.service._tokens import TokenVerifier
from skylanes.service.db import OperationRow, OperatorRow, ZoneRow
from skylanes.trajectory import Trajectory
from skylanes.zones import MAX_VERTICES, Zone

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from skylanes.service.core import Uss

__all__ = ["DETAILS_CACHE", "ZONE_PREFIX", "F3548Desk", "peer_operator_name", "zone_window"]

logger = logging.getLogger(__name__)

DETAILS_CACHE = 256
"""Answers of ``GET /uss/v1/operational_intents/{entityid}`` kept (the latest used)."""

ZONE_PREFIX = "f3548."
"""The ids of the zones that hold peers' intents begin with this."""

_OFF_NOMINAL = ("nonconforming", "contingent")
_NAME = re.compile(r"^[A-Za-z0-9_.@-]{1,122}$")


def peer_operator_name(subject: str) -> str:
    """The name of the operator row that holds a peer's zones: ``f3548.<subject>``.

    A subject that is no operator name (other characters, too long) is named by a hash.

    Examples
    --------
    >>> peer_operator_name("uss2.example.com")
    'f3548.uss2.example.com'
    >>> len(peer_operator_name("a b")), peer_operator_name("a b")[:6]
    (38, 'f3548.')
    """
    if _NAME.match(subject):
        return ZONE_PREFIX + subject
    return ZONE_PREFIX + hashlib.sha256(subject.encode()).hexdigest()[:32]


def zone_window(start: float | None, end: float | None) -> tuple[int | None, int | None]:
    """The steps ``[first, after)`` a window of (fractional) steps meets, rounded outwards.

    Step ``t`` flies from its vertex at ``t`` to the next at ``t + 1``: it meets every
    window that shares an instant with ``[t, t + 1]`` (its ends included).

    Examples
    --------
    >>> zone_window(10.0, 20.0), zone_window(10.5, 19.5), zone_window(None, 3.2)
    ((9, 21), (10, 20), (None, 4))
    """
    first = None if start is None else max(0, math.ceil(start) - 1)
    after = None if end is None else math.floor(end) + 1
    return first, after


@dataclass(frozen=True)
class _Held:
    """A peer's intent in force: whose, which version (a tag of its OVN), and its zones."""

    peer: str
    tag: str
    zones: tuple[str, ...]


def _tag(ovn: str) -> str:
    return hashlib.sha256(ovn.encode()).hexdigest()[:10]


def _instant(value: object, what: str) -> dt.datetime:
    try:
        when: dt.datetime = StringBasedDateTime(str(value)).datetime
    except (ValueError, TypeError, OverflowError) as exc:
        msg = f"{what} is not an RFC 3339 instant: {value!r}"
        raise InvalidRequestError(msg) from exc
    return when if when.tzinfo is not None else when.replace(tzinfo=dt.UTC)


class F3548Desk:
    """The F3548 USS-to-USS API of one USS (no HTTP here).

    Parameters
    ----------
    uss
        The USS: its settings, flight graph, storage, zones and clock.
    """

    def __init__(self, uss: Uss) -> None:
        self._uss = uss
        settings = uss.settings
        self.config = IntentConfig(
            uss.epoch,
            step_s=settings.step_seconds,
            altitude_offset_m=settings.altitude_offset_m,
            manager=settings.uss_manager,
            uss_base_url=settings.uss_base_url,
        )
        self._ids: dict[str, str] = {}  # entity id -> operation id
        self._known: set[str] = set()  # operation ids in _ids
        self._ids_lock = threading.Lock()
        self._cache: OrderedDict[tuple[str, int, str, str, str], bytes] = OrderedDict()
        self._cache_lock = threading.Lock()
        # one peer notification at a time; taken before the airspace's lock, never while
        # it is held (a notification places zones, which takes the airspace): _peers()
        self._peers_lock = threading.Lock()
        self._held: dict[str, _Held] = {}
        self._ranks: dict[str, tuple[int, bool]] = {}  # entity -> (priority, accepted)
        self._operators: dict[str, int] = {}  # peer operator name -> operator id
        self.tokens = TokenVerifier(settings)
        """Checks the peers' access tokens."""
        self.ovn_of: Callable[[str], str | None] = _no_ovn
        """The OVN a DSS gave an intent of ours (by entity id), if one did."""
        self.shown_of: Callable[[str], OperationRow | None] = _not_shown
        """The version of an intent of ours a DSS shows and storage not yet, if any."""
        self._restore()
        if self._held:
            logger.info("%d intents of peer USSs back in force", len(self._held))

    # -- our intents -------------------------------------------------------------------
    def _operation(self, entity: str) -> OperationRow:
        """The live operation whose intent is ``entity`` (``NotFoundError`` otherwise)."""
        entity = _entity(entity)
        with self._ids_lock:
            op = self._ids.get(entity)
        uss = self._uss
        if op is None:  # (operations approved since the last look)
            with uss.session() as s:
                q = select(OperationRow.id).where(OperationRow.state.in_(crud.ACTIVE_STATES))
                ids = list(s.scalars(q))
            manager = self.config.manager
            with self._ids_lock:
                for i in ids:
                    if i not in self._known:
                        self._known.add(i)
                        self._ids[entity_id(i, manager)] = i
                op = self._ids.get(entity)
        row = None
        if op is not None:
            with uss.session() as s:
                row = crud.get_operation(s, operation_id=op)
        if row is None or row.state not in crud.ACTIVE_STATES:
            msg = f"no operational intent {entity} is managed here (or it has ended)"
            raise NotFoundError(msg)
        return row

    def details(self, entity: str) -> bytes:
        """The ``GetOperationalIntentDetailsResponse`` of intent ``entity``, as JSON.

        Raises
        ------
        InvalidRequestError
            ``entity`` is not a UUID.
        NotFoundError
            No live operation of this USS has this intent, or the map has no geographic
            reference (no intent can be placed on the globe).
        """
        shown = self.shown_of(_entity(entity))  # (in the DSS, about to be stored)
        return self.details_of(shown if shown is not None else self._operation(entity))

    def details_of(self, row: OperationRow) -> bytes:
        """The ``GetOperationalIntentDetailsResponse`` of a live operation, as JSON.

        Raises
        ------
        NotFoundError
            The operation has ended (F3548 keeps no intent of it), or the map has no
            geographic reference (no intent can be placed on the globe).
        """
        if row.state not in crud.ACTIVE_STATES:
            msg = f"operation {row.id} has ended: F3548 keeps no intent of it"
            raise NotFoundError(msg)
        eid = entity_id(row.id, self.config.manager)
        ovn = self.ovn_of(eid)
        # (the trajectory's own digest too: a request decided again before it is stored
        # keeps its id and version 1 with another trajectory)
        shape = hashlib.blake2b(
            json.dumps([row.t0, row.vertices, row.ground]).encode(), digest_size=16
        ).hexdigest()
        key = (row.id, int(row.trajectory_version or 1), row.state, ovn or "", shape)
        with self._cache_lock:
            body = self._cache.get(key)
            if body is not None:
                self._cache.move_to_end(key)
                return body
        if self._uss.unit.crs is None:
            msg = f"{self._uss.unit.source} has no CRS: this USS places no intents on the globe"
            raise NotFoundError(msg)
        status = intent_status(eid, key[1] - 1, row.state, ovn=ovn)
        plan = Plan(row.id, Trajectory(row.t0, row.vertices, row.ground))
        intent = operational_intent(
            plan, self._uss.unit, self.config, status=status, priority=int(row.priority or 0)
        )
        response = api.GetOperationalIntentDetailsResponse(operational_intent=intent)
        body = json.dumps(response, separators=(",", ":")).encode()
        with self._cache_lock:
            self._cache[key] = body
            while len(self._cache) > DETAILS_CACHE:
                self._cache.popitem(last=False)
        return body

    def telemetry(self, entity: str) -> dict[str, Any]:
        """The ``GetOperationalIntentTelemetryResponse`` of an off-nominal intent.

        Raises
        ------
        InvalidRequestError
            ``entity`` is not a UUID.
        NotFoundError
            No live operation of this USS has this intent.
        RefusalError
            The intent is not Nonconforming or Contingent (409), or nothing has been
            heard from its drone yet (412, ``reason`` ``no_telemetry``).
        """
        row = self._operation(entity)
        eid = entity_id(row.id, self.config.manager)
        if row.state not in _OFF_NOMINAL:
            msg = f"operational intent {eid} is {row.state}, not Nonconforming or Contingent"
            raise RefusalError(msg)
        with self._uss.session() as s:
            last = crud.last_telemetry(s, operation_id=row.id)
        if last is None:
            msg = f"no position of operational intent {eid} has been received yet"
            raise NoTelemetryError(msg)
        when = last.time if last.time.tzinfo is not None else last.time.replace(tzinfo=dt.UTC)
        altitude = api.Altitude(value=float(last.altitude_m) + self.config.altitude_offset_m)
        position = api.Position(
            longitude=float(last.lon), latitude=float(last.lat), altitude=altitude
        )
        telemetry = api.VehicleTelemetry(
            time_measured=api.Time(value=StringBasedDateTime(when)), position=position
        )
        response = api.GetOperationalIntentTelemetryResponse(
            operational_intent_id=eid, telemetry=telemetry
        )
        out: dict[str, Any] = json.loads(json.dumps(response))
        return out

    # -- peers' intents ----------------------------------------------------------------
    def _restore(self) -> None:
        """Find the peers' intents among the zones in force (after a restart)."""
        placed = {z.id for z, _ in self._uss.zones.placed() if z.id.startswith(ZONE_PREFIX)}
        if not placed:
            return
        with self._uss.session() as s:
            rows = s.execute(
                select(ZoneRow.id, OperatorRow.name)
                .join(OperatorRow, OperatorRow.id == ZoneRow.created_by)
                .where(ZoneRow.id.in_(placed))
            ).all()
        found: dict[str, tuple[str, str, list[str]]] = {}
        for zone_id, operator in rows:
            parts = str(zone_id).split(".")
            if len(parts) != 4:
                continue
            _, entity, tag, _n = parts
            peer = str(operator)
            found.setdefault(entity, (peer, tag, []))[2].append(str(zone_id))
        for entity, (peer, tag, zones) in found.items():
            self._held[entity] = _Held(peer, tag, tuple(sorted(zones)))
        logger.debug("%d intents of peer USSs in force", len(found))

    def _refresh(self) -> None:
        """With several servers, the peers' intents as the zones in force say now.

        A peer may notify any of the servers: what another one took in is in the shared
        log (its zones), not in this server's memory.
        """
        if self._uss.replica is None:
            return
        self._uss.sync()
        self._held.clear()
        self._restore()

    @contextlib.contextmanager
    def _peers(self) -> Iterator[None]:
        """Hold the peers' lock, which is taken before the airspace's, never inside it.

        A notification holds it while its zones are placed (which takes the airspace
        alone); a thread holding the airspace alone that then waited for it could wait
        for ever. That order is checked here, so that an inversion fails at once.
        """
        if self._uss.lock.held_alone_here:
            msg = "the peers' lock is taken before the airspace's, never while it is held"
            raise AssertionError(msg)
        with self._peers_lock:
            yield

    def held(self) -> dict[str, tuple[str, ...]]:
        """The peers' intents in force: entity id -> the ids of the zones holding it."""
        with self._peers():
            self._refresh()
            return {e: h.zones for e, h in self._held.items()}

    def passable(self, priority: int) -> tuple[str, ...]:
        """The zones of peers' intents that a request of ``priority`` may plan through.

        Those of intents of a strictly lower priority (their details' ``priority``) that
        are Accepted, not yet Activated (no drone of theirs is flying in them), as this
        USS's own operations of a lower priority are preempted
        (:mod:`skylanes.planners.preempt`). An intent whose priority is not known here
        (found again after a restart, or taken in by another server) blocks every
        request, as every intent of an equal or higher priority does.

        Asked before the airspace is held (:meth:`_peers`). A version that replaces one
        of these intents meanwhile comes with zones of other ids, placed before the old
        ones are lifted: what it holds blocks whatever was answered here.
        """
        with self._peers():
            return tuple(
                z
                for entity, held in self._held.items()
                if (rank := self._ranks.get(entity)) is not None and rank[1] and rank[0] < priority
                for z in held.zones
            )

    def _peer_operator(self, subject: str) -> tuple[int, str]:
        """The id and name of the operator row of peer ``subject`` (made on first use)."""
        name = peer_operator_name(subject)
        known = self._operators.get(name)
        if known is not None:
            return known, name
        try:
            with self._uss.session() as s:
                row = s.scalars(select(OperatorRow).where(OperatorRow.name == name)).first()
                if row is None:
                    row, _key = crud.create_operator(s, name=name, role="operator")
                    row.disabled = True  # (the peer calls with tokens; its key is never shown)
                    s.commit()
                found = int(row.id)
        except SQLAlchemyError as exc:  # (the peer tries again; a row that landed is found)
            msg = f"the operator of peer {subject!r} could not be stored: {type(exc).__name__}"
            raise StorageError(msg) from exc
        self._operators[name] = found
        return found, name

    def notify(self, subject: str, body: object) -> dict[str, int]:
        """Take a peer's notification (``PutOperationalIntentDetailsParameters``).

        Returns what became of our approved operations that the intent crosses (the
        outcome counts of :meth:`~skylanes.service._zones.ZoneBook.add`; empty for a
        deletion or a version already known).

        Raises
        ------
        InvalidRequestError
            The body is not such parameters, or its volumes cannot be read.
        ForbiddenError
            The intent is held by another peer.
        StorageError, BusyError
            As :meth:`~skylanes.service._zones.ZoneBook.add` and ``remove`` raise them.
        """
        try:
            params = ImplicitDict.parse(body, api.PutOperationalIntentDetailsParameters)
            entity = _entity(params.operational_intent_id)
            intent = params.get("operational_intent")
        except (ValueError, TypeError, KeyError, AttributeError) as exc:
            msg = f"not a PutOperationalIntentDetailsParameters: {exc}"
            raise InvalidRequestError(msg) from exc
        with self._peers():
            self._refresh()
            operator_id, peer = self._peer_operator(subject)
            held = self._held.get(entity)
            if held is not None and held.peer != peer:
                msg = f"operational intent {entity} is held by another USS"
                raise ForbiddenError(msg)
            if intent is None:  # deleted
                self._ranks.pop(entity, None)
                if held is not None:
                    self._lift(held.zones)
                    del self._held[entity]
                    logger.info("peer %s deleted intent %s", subject, entity)
                return {}
            ovn, zones = self._zones_of(entity, intent, subject)
            rank = _rank(intent)
            self._ranks.pop(entity, None)  # (blocking every request until it is in force)
            tag = _tag(ovn)
            if held is not None:
                mine = tuple(
                    z for z in held.zones if z.startswith(f"{ZONE_PREFIX}{entity}.{tag}.")
                )
                if held.tag == tag or mine:  # (this version is in force)
                    # (with zones of an older version that could not be lifted, or were
                    # both found after a restart: the peer's retry lifts those now)
                    self._held[entity] = _Held(peer, tag, held.zones)
                    self._lift(tuple(z for z in held.zones if z not in mine))
                    self._held[entity] = _Held(peer, tag, mine)
                    self._ranks[entity] = rank
                    return {}
            try:
                placed, counts = self._place(operator_id, f"{ZONE_PREFIX}{entity}.{tag}", zones)
            except BaseException:
                # (zones in force whatever was raised, a commit of unknown outcome say, stay
                # held by the peer, with the old ones, until it replaces or deletes them)
                prefix = f"{ZONE_PREFIX}{entity}.{tag}."
                stuck = tuple(z.id for z, _ in self._uss.zones.placed() if z.id.startswith(prefix))
                if stuck:
                    old = () if held is None else held.zones
                    self._held[entity] = _Held(peer, tag, (*old, *stuck))
                raise
            old = () if held is None else held.zones
            self._held[entity] = _Held(peer, tag, (*placed, *old))  # (until the old are lifted)
            self._lift(old)
            self._held[entity] = _Held(peer, tag, placed)
            self._ranks[entity] = rank
        logger.info("peer %s: intent %s in force as %d zones", subject, entity, len(placed))
        return counts

    def _place(
        self, operator_id: int, prefix: str, zones: list[Zone]
    ) -> tuple[tuple[str, ...], dict[str, int]]:
        """Put ``zones`` in force as ``<prefix>.<n>``, those whose windows are not over.

        A window beyond what any request may reach (``max_lead_steps`` and
        ``max_horizon_steps`` from now) is cut there: a start is moved to that step, and
        an end beyond it becomes none (permanent, until the peer lifts the intent).
        """
        settings = self._uss.settings
        for attempt in range(2):  # (a step may end between the check and the lock)
            now = self._uss.now_step()
            far = now + settings.max_lead_steps + settings.max_horizon_steps
            named = []
            for i, z in enumerate(zones):
                if z.end is not None and z.end <= now:
                    continue
                start = None if z.start is None else min(z.start, far)
                end = None if z.end is None or z.end > far else z.end
                named.append(dataclasses.replace(z, id=f"{prefix}.{i}", start=start, end=end))
            if not named:
                break
            doc = {"type": "FeatureCollection", "features": [z.to_geojson() for z in named]}
            try:
                _, counts = self._uss.zones.add(operator_id, doc)
            except InvalidZoneError:
                if attempt:
                    raise
                continue
            return tuple(z.id for z in named), counts
        return (), {}

    def _lift(self, zones: tuple[str, ...]) -> None:
        for zone_id in zones:
            try:
                self._uss.zones.remove(zone_id)
            except NotFoundError:  # (lifted already, by an authority)
                continue

    def _zones_of(self, entity: str, intent: Any, subject: str) -> tuple[str, list[Zone]]:  # noqa: ANN401
        """The OVN of a peer's intent and its volumes as zones (ids given later)."""
        try:
            reference, details = intent.reference, intent.details
            if _entity(reference.id) != entity:
                msg = f"the intent's id {reference.id} is not {entity}"
                raise InvalidRequestError(msg)
            ovn = reference.get("ovn")
            if not isinstance(ovn, str) or not 16 <= len(ovn) <= 128:
                msg = "a notified intent's reference carries its OVN (16 to 128 characters)"
                raise InvalidRequestError(msg)
            volumes = [
                *(details.get("volumes") or []),
                *(details.get("off_nominal_volumes") or []),
            ]
            reason = f"operational intent {entity} of {reference.get('manager') or subject}"
            return ovn, [self._zone(v, reason) for v in volumes]
        except (ValueError, TypeError, KeyError, AttributeError, OverflowError) as exc:
            if isinstance(exc, InvalidRequestError | InvalidZoneError):
                raise
            msg = f"the intent's volumes cannot be read: {exc}"
            raise InvalidRequestError(msg) from exc

    def _zone(self, volume: Any, reason: str) -> Zone:  # noqa: ANN401
        """A volume of a peer's intent as a zone, rounded outwards (id ``"_"``)."""
        uss, config = self._uss, self.config
        margin = uss.unit.d / 2
        space = volume.volume
        fields: dict[str, Any] = {"margin_m": margin, "reason": reason}
        for name, sign in (("altitude_lower", -1), ("altitude_upper", 1)):
            alt = space.get(name)
            if alt is None:
                continue
            if alt.get("reference", "W84") != "W84" or alt.get("units", "M") != "M":
                msg = "altitudes must be WGS84 heights in metres (W84, M)"
                raise InvalidRequestError(msg)
            value = float(alt.value) - config.altitude_offset_m + sign * margin
            if not math.isfinite(value):
                msg = f"an altitude is not a finite number: {alt.value!r}"
                raise InvalidRequestError(msg)
            fields["lower_m" if sign < 0 else "upper_m"] = value
        steps: list[float | None] = []
        for name in ("time_start", "time_end"):
            t = volume.get(name)
            if t is None:
                steps.append(None)
                continue
            seconds = (_instant(t.value, name) - uss.epoch).total_seconds()
            steps.append(seconds / config.step_s)
        fields["start"], fields["end"] = zone_window(*steps)
        if fields["end"] is not None and fields["start"] is not None:
            fields["end"] = max(fields["end"], fields["start"] + 1)
        return _outline(space, fields)


def _outline(space: Any, fields: dict[str, Any]) -> Zone:  # noqa: ANN401
    """The zone of a volume's outline (polygon or circle) with ``fields``."""
    circle, polygon = space.get("outline_circle"), space.get("outline_polygon")
    if polygon is not None:
        ring = [(float(p.lng), float(p.lat)) for p in polygon.vertices]
        if len(ring) <= MAX_VERTICES:
            try:
                return Zone.from_polygon("_", [ring], **fields)
            except InvalidZoneError:  # (self-crossing, say): its hull contains it
                pass
        return Zone.from_polygon("_", [_hull(ring)], **fields)
    if circle is not None:
        radius = circle.radius
        if radius.get("units", "M") != "M":
            msg = "a circle's radius must be in metres (M)"
            raise InvalidRequestError(msg)
        center = (float(circle.center.lng), float(circle.center.lat))
        return Zone.circle("_", center, float(radius.value), **fields)
    msg = "a volume has neither an outline polygon nor an outline circle"
    raise InvalidRequestError(msg)


def _rank(intent: Any) -> tuple[int, bool]:  # noqa: ANN401
    """A peer intent's priority (0 when not given) and whether it is Accepted."""
    details = intent.get("details") or {}
    priority = details.get("priority")
    try:
        value = int(priority) if priority is not None else 0
    except (TypeError, ValueError) as exc:
        msg = f"an intent's priority is not a whole number: {priority!r}"
        raise InvalidRequestError(msg) from exc
    return value, intent.reference.get("state") == api.OperationalIntentState.Accepted.value


def _not_shown(_entity: str) -> OperationRow | None:
    return None


def _no_ovn(_entity: str) -> str | None:
    return None


def _entity(value: object) -> str:
    """``value`` as an entity id (a UUID, in its canonical form)."""
    try:
        return str(uuid.UUID(str(value)))
    except ValueError as exc:
        msg = f"an entity id is a UUID, not {str(value)[:64]!r}"
        raise InvalidRequestError(msg) from exc


def _hull(ring: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """A ring of at most :data:`MAX_VERTICES` vertices that contains ``ring``'s points."""
    from shapely.geometry import MultiPoint, Polygon

    hull = MultiPoint(ring).convex_hull
    if not isinstance(hull, Polygon):
        msg = "a volume's outline polygon encloses no area"
        raise InvalidRequestError(msg)
    if len(hull.exterior.coords) - 1 > MAX_VERTICES:
        hull = hull.minimum_rotated_rectangle
    return [(float(x), float(y)) for x, y in list(hull.exterior.coords)[:-1]]
