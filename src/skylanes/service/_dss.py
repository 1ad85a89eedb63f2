"""Strategic coordination through a DSS (ASTM F3548-21), when ``dss_base_url`` is set.

Before a request is planned, :meth:`Coordinator.learn` asks the DSS for the operational
intent references over the map (``POST /dss/v1/operational_intent_references/query``),
fetches the details of every peer intent not known at its version from the USS that
manages it (``GET {uss_base_url}/uss/v1/operational_intents/{id}``) and puts them in
force as the peer's zones (:meth:`~skylanes.service._f3548.F3548Desk.notify`), so the
plan avoids them. Once planned and decided, and before it is stored,
:meth:`Coordinator.register` creates the reference (``PUT
/dss/v1/operational_intent_references/{id}``) with the OVNs of the peers' intents and of
our other references as its key. A 409 names the intents not yet known: the peers' are
fetched and put in force (ours are never taken as a peer's), and the
request is planned again (:class:`~skylanes.errors.MissingIntentsError`). A DSS that
cannot be reached refuses the approval (503, :class:`~skylanes.errors.DssUnavailableError`) unless
``dss_local_only``. Once stored, the subscribers the DSS named are notified
(``POST /uss/v1/operational_intents``); a commit that fails deletes the reference again.

:meth:`Coordinator.sync` makes the DSS agree with storage: a reference for every live
operation at its trajectory version and state (created or updated), none for an operation
that has ended. It runs at start-up (after the references this USS manages are read from
the DSS: those of operations that were never stored, a crash between the DSS and the
commit, are deleted), after every change of one of our operations (a replan, a reroute,
a state change, an end: :meth:`skylanes.service.core.Uss.announce`, before the change is
answered), after a peer's notification (our operations it rerouted), at each pass of the
monitor and before every approval. No call to the DSS or a peer is made
with the airspace held.
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import httpx
from implicitdict import ImplicitDict, StringBasedDateTime
from sqlalchemy import select
from sqlalchemy.exc import SQLAlchemyError
from uas_standards.astm.f3548.v21 import api
from uas_standards.astm.f3548.v21.constants import Scope

from skylanes.errors import (
    DssConflictError,
    DssUnavailableError,
    MissingIntentsError,
    SkylanesError,
)
from skylanes.intents import entity_id
from skylanes.service import crud
from skylanes.service._oauth import TokenSource
from skylanes.service.db import OperationRow

if TYPE_CHECKING:
    import datetime as dt
    from collections.abc import Callable, Iterator, Mapping

    from sqlalchemy.orm import Session

    from skylanes.graph.unit import UnitGraph
    from skylanes.intents import IntentConfig
    from skylanes.service.settings import ServiceSettings

__all__ = ["REGISTER_ATTEMPTS", "Coordinator", "refused"]

logger = logging.getLogger(__name__)

REGISTER_ATTEMPTS = 3
"""How many times a request is planned again after the DSS named intents it lacked."""

_SC = Scope.StrategicCoordination.value
_STATE = {
    "accepted": api.OperationalIntentState.Accepted,
    "activated": api.OperationalIntentState.Activated,
    "nonconforming": api.OperationalIntentState.Nonconforming,
    "contingent": api.OperationalIntentState.Contingent,
}


class _Uss(Protocol):
    """What coordination reads of the server (:class:`skylanes.service.core.Uss`)."""

    settings: ServiceSettings
    unit: UnitGraph
    epoch: dt.datetime

    def session(self) -> Session: ...

    def now_step(self) -> int: ...


class _Desk(Protocol):
    """What coordination uses of the F3548 desk (:class:`~._f3548.F3548Desk`)."""

    config: IntentConfig
    ovn_of: Callable[[str], str | None]
    shown_of: Callable[[str], OperationRow | None]

    def notify(self, subject: str, body: object) -> dict[str, int]: ...

    def details_of(self, row: OperationRow) -> bytes: ...


@dataclass
class _Mine:
    """A reference of ours in the DSS: its OVN, and what of the operation it shows."""

    operation: str
    ovn: str
    version: int  # (the operation's trajectory_version; -1: not known, update it)
    state: str


@dataclass
class _Peer:
    """A peer's intent in force here: its manager, DSS version, OVN and priority."""

    manager: str
    version: int
    ovn: str
    priority: int
    base_url: str


_Letter = tuple[int, "Mapping[str, Any]", dict[str, Any]]


@dataclass
class _Outbox:
    """Subscribers to notify of a change of ours, once it is stored."""

    subscribers: list[Any] = field(default_factory=list)


class Coordinator:
    """The side of this USS in F3548 strategic coordination with one DSS.

    Parameters
    ----------
    uss
        The server.
    desk
        Its F3548 desk (our intents' details, peers' intents as zones).
    http
        The HTTP client (one is made with ``dss_timeout_seconds``; tests pass one that
        reaches their own DSS and peers).
    """

    def __init__(self, uss: _Uss, desk: _Desk, http: httpx.Client | None = None) -> None:
        settings = uss.settings
        assert settings.dss_base_url is not None
        self._uss, self._desk = uss, desk
        self.base = settings.dss_base_url.rstrip("/")
        self._http = http or httpx.Client(timeout=settings.dss_timeout_seconds)
        self.tokens = TokenSource(settings, self._http)
        self.manager = self.tokens.subject
        self.local_only = settings.dss_local_only
        self._lock = threading.Lock()  # (the maps below; never held during a call)
        self._sync_lock = threading.Lock()
        self._mine: dict[str, _Mine] = {}
        # (ours being registered: created, or being created, and not yet stored; never
        # deleted by sync as an orphan, nor adopted from the DSS)
        self._registering: set[str] = set()
        # (the rows the DSS shows of those, not stored yet: their details are served from
        # these, so that a peer never reads another trajectory under the OVN it is told)
        self._shown: dict[str, OperationRow] = {}
        self._peers: dict[str, _Peer] = {}
        self._outbox: dict[str, _Outbox] = {}
        # (to send, unlocked; each numbered in the order queued)
        self._letters: list[tuple[int, list[Any], dict[str, Any]]] = []
        self._queued = 0
        # (subscriber's base URL, intent) -> (number, subscriber, body): not taken yet,
        # sent again; and the number of the newest letter being sent or kept for each
        self._undelivered: dict[tuple[str, str], _Letter] = {}
        self._newest: dict[tuple[str, str], int] = {}
        self._sending = threading.Lock()  # (held by the one flush that sends)
        desk.ovn_of = self.ovn_of
        desk.shown_of = self.shown_of

    # -- reading -----------------------------------------------------------------------
    def ovn_of(self, entity: str) -> str | None:
        """The OVN the DSS gave our intent ``entity`` (``None``: not registered)."""
        with self._lock:
            mine = self._mine.get(entity)
        return None if mine is None else mine.ovn

    def shown_of(self, entity: str) -> OperationRow | None:
        """The version of our intent ``entity`` the DSS shows and storage not yet.

        Between :meth:`register` (or :meth:`update`) and the commit, the DSS holds the
        new extents under a new OVN while storage holds the old version (or nothing):
        the details a peer reads then are those of this row (``None``: those stored).
        """
        with self._lock:
            return self._shown.get(entity)

    def peer_priority(self, entity: str) -> int | None:
        """The priority of a peer's intent in force, from its details."""
        with self._lock:
            peer = self._peers.get(entity)
        return None if peer is None else peer.priority

    def key(self, entity: str | None = None) -> list[str]:
        """The key of our reference ``entity``: the OVNs of every intent known here.

        Those of the peers' intents in force and of our own other references (F3548's
        key holds every intent whose extents meet, whoever manages it).
        """
        with self._lock:
            peers = {p.ovn for p in self._peers.values()}
            ours = {m.ovn for e, m in self._mine.items() if e != entity}
        return sorted(peers | ours)

    # -- HTTP ----------------------------------------------------------------------------
    def _call(self, method: str, url: str, body: object = None) -> httpx.Response:
        """One call; a transport failure or a 5xx is :class:`DssUnavailableError`."""
        try:
            headers = self.tokens.header(url, _SC)
            content = None if body is None else json.dumps(body).encode()
            if content is not None:
                headers["Content-Type"] = "application/json"
            answer = self._http.request(method, url, content=content, headers=headers)
        except httpx.HTTPError as exc:
            msg = f"{method} {url} failed: {type(exc).__name__}: {str(exc)[:200]}"
            raise DssUnavailableError(msg) from exc
        if answer.status_code >= 500 or answer.status_code in (401, 403):
            msg = f"{method} {url} answered {answer.status_code}: {answer.text[:200]}"
            raise DssUnavailableError(msg)
        return answer

    def _parse(self, answer: httpx.Response, kind: type) -> Any:  # noqa: ANN401
        try:
            return ImplicitDict.parse(answer.json(), kind)
        except (ValueError, KeyError, TypeError) as exc:
            msg = f"{answer.request.url} answered a body that is no {kind.__name__}: {exc}"
            raise DssUnavailableError(msg) from exc

    def _references(self, path: str) -> str:
        return f"{self.base}/dss/v1/operational_intent_references{path}"

    # -- the area ------------------------------------------------------------------------
    def area(self) -> dict[str, Any]:
        """The ``Volume4D`` of everything a request may reach: the map, now to far."""
        from pyproj import Transformer

        uss = self._uss
        unit, settings, config = uss.unit, uss.settings, self._desk.config
        xyz = unit.xyz
        pad = 2 * unit.d
        x0, y0 = float(xyz[:, 0].min()) - pad, float(xyz[:, 1].min()) - pad
        x1, y1 = float(xyz[:, 0].max()) + pad, float(xyz[:, 1].max()) + pad
        crs = config.crs if config.crs is not None else unit.crs
        to = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
        ring = [to.transform(x, y) for x, y in ((x0, y0), (x1, y0), (x1, y1), (x0, y1))]
        z0 = float(xyz[:, 2].min()) - pad + config.altitude_offset_m
        z1 = float(xyz[:, 2].max()) + pad + config.altitude_offset_m
        now = uss.now_step()
        far = now + settings.max_lead_steps + settings.max_horizon_steps
        return {
            "volume": {
                "outline_polygon": {
                    "vertices": [{"lng": float(lon), "lat": float(lat)} for lon, lat in ring]
                },
                "altitude_lower": {"value": z0, "reference": "W84", "units": "M"},
                "altitude_upper": {"value": z1, "reference": "W84", "units": "M"},
            },
            "time_start": _time(config.instant(now, round_up=False)),
            "time_end": _time(config.instant(far, round_up=True)),
        }

    def query(self) -> list[Any]:
        """The references the DSS holds over the map (:meth:`area`)."""
        body = api.QueryOperationalIntentReferenceParameters(area_of_interest=self.area())
        answer = self._call("POST", self._references("/query"), body)
        if answer.status_code != 200:
            msg = f"the DSS refused the query: {answer.status_code} {answer.text[:200]}"
            raise DssUnavailableError(msg)
        found = self._parse(answer, api.QueryOperationalIntentReferenceResponse)
        return list(found.operational_intent_references or [])

    # -- peers ---------------------------------------------------------------------------
    def learn(self) -> None:
        """Put in force every peer intent over the map not known at its DSS version.

        Peer intents learned from the DSS that it no longer holds are lifted.

        Raises
        ------
        DssUnavailableError
            The DSS or a peer could not be reached (nothing is approved on half a view;
            the intents of the peers that could be reached are in force all the same).
        """
        references = self.query()
        self._adopt([r for r in references if r.manager == self.manager])
        seen = set()
        failure: DssUnavailableError | None = None
        for ref in references:
            if ref.manager == self.manager:
                continue
            seen.add(str(ref.id))
            with self._lock:
                known = self._peers.get(str(ref.id))
            if known is None or known.version != int(ref.version):
                try:  # (a peer that cannot be reached does not keep the others out)
                    self.fetch(
                        str(ref.id), str(ref.uss_base_url), str(ref.manager), int(ref.version)
                    )
                except DssUnavailableError as exc:
                    failure = failure or exc
        with self._lock:
            gone = [(e, p.manager) for e, p in self._peers.items() if e not in seen]
        for entity, manager in gone:
            self._desk.notify(manager, {"operational_intent_id": entity, "subscriptions": []})
            with self._lock:
                self._peers.pop(entity, None)
        if failure is not None:
            raise failure

    def fetch(self, entity: str, base_url: str, manager: str, version: int | None = None) -> None:
        """Fetch a peer's intent from the USS that manages it and put it in force.

        ``version``: that of the DSS's reference read, kept as the one known here (the
        details may number their versions otherwise: one known at the DSS's version is
        not fetched again by :meth:`learn`).
        """
        url = f"{base_url.rstrip('/')}/uss/v1/operational_intents/{entity}"
        answer = self._call("GET", url)
        if answer.status_code == 404:  # (ended meanwhile: the DSS will say so too)
            return
        if answer.status_code != 200:
            msg = f"peer {manager} answered {answer.status_code} for intent {entity}"
            raise DssUnavailableError(msg)
        details = self._parse(answer, api.GetOperationalIntentDetailsResponse)
        body = {"operational_intent_id": entity, **details, "subscriptions": []}
        self.took(manager, body, version)

    def took(self, manager: str, body: dict[str, Any], version: int | None = None) -> None:
        """Put a peer's intent (a notification's body) in force and keep its OVN.

        ``version``: the DSS's version of its reference, when read from the DSS (else
        that of the details' reference).
        """
        intent = body.get("operational_intent")
        self._desk.notify(manager, body)
        entity = str(body["operational_intent_id"])
        with self._lock:
            if intent is None:
                self._peers.pop(entity, None)
                return
            ref, details = intent["reference"], intent.get("details") or {}
            self._peers[entity] = _Peer(
                manager,
                int(ref.get("version", 0)) if version is None else version,
                str(ref["ovn"]),
                int(details.get("priority") or 0),
                str(ref.get("uss_base_url", "")),
            )

    def take_missing(self, missing: list[Any]) -> list[str]:
        """Fetch and put in force the intents a 409 of the DSS named; their ids."""
        self._adopt([r for r in missing if r.manager == self.manager])
        ids = []
        for ref in missing:
            if ref.manager == self.manager:  # (ours: adopted, never held as a peer's)
                continue
            self.fetch(str(ref.id), str(ref.uss_base_url), str(ref.manager), int(ref.version))
            ids.append(str(ref.id))
        return ids

    # -- ours ----------------------------------------------------------------------------
    def _adopt(self, references: list[Any]) -> None:
        """Take the OVNs of references of ours the DSS holds and we did not know.

        A PUT whose answer was lost leaves one in the DSS that this USS never heard of:
        adopted here (its version unknown), :meth:`sync` then deletes it if no live
        operation is behind it, or updates it to the stored one. The references being
        registered now are left alone.
        """
        with self._lock:
            for ref in references:
                entity, ovn = str(ref.id), str(ref.get("ovn") or "")
                if not ovn or entity in self._registering:
                    continue
                # (one known here keeps its OVN: the query may predate our last update; an
                # OVN the DSS no longer has is forgotten by its next PUT, then adopted)
                if entity not in self._mine:
                    self._mine[entity] = _Mine("", ovn, -1, "")
                    logger.info("reference %s of ours found in the DSS: adopted", entity)

    def _put(
        self, row: OperationRow, *, shown: bool = False
    ) -> api.ChangeOperationalIntentReferenceResponse:
        """Create or update the reference of live operation ``row`` at its version.

        Raises
        ------
        MissingIntentsError
            409: the DSS named intents not known here (fetch them with
            :meth:`take_missing` once the plan's allocation is given back).
        DssUnavailableError
            The DSS could not be reached, or refused for another reason.

        With ``shown``, ``row`` is not stored yet: its details are served under the new
        OVN (:meth:`shown_of`) from the moment the OVN is known here.
        """
        config = self._desk.config
        eid = entity_id(row.id, config.manager)
        intent = json.loads(self._desk.details_of(row))["operational_intent"]
        details = intent["details"]
        extents = [*(details.get("volumes") or []), *(details.get("off_nominal_volumes") or [])]
        params: dict[str, Any] = {
            "extents": extents,
            "key": self.key(eid),
            "state": _STATE[row.state].value,
            "uss_base_url": config.uss_base_url,
            "new_subscription": {"uss_base_url": config.uss_base_url},
        }
        for attempt in range(2):
            with self._lock:
                mine = self._mine.get(eid)
            path = f"/{eid}" if mine is None else f"/{eid}/{mine.ovn}"
            answer = self._call("PUT", self._references(path), params)
            if answer.status_code != 409:
                break
            conflict = _conflict(answer)
            if conflict is not None:
                msg = f"the DSS refused reference {eid}: intents unknown here"
                raise MissingIntentsError(msg, conflict)
            # (an OVN of ours that the DSS no longer has, or none where it holds one: a
            # change whose answer was lost; read what it holds, and put it again)
            if attempt == 0 and self._reread_own(eid):
                continue
            self._forget_own(eid)
            msg = f"the DSS refused reference {eid}: {answer.text[:200]}"
            raise DssUnavailableError(msg)
        if answer.status_code not in (200, 201):
            msg = f"the DSS refused reference {eid}: {answer.status_code} {answer.text[:200]}"
            raise DssUnavailableError(msg)
        change = self._parse(answer, api.ChangeOperationalIntentReferenceResponse)
        ref = change.operational_intent_reference
        with self._lock:
            self._mine[eid] = _Mine(row.id, str(ref.ovn), int(row.trajectory_version), row.state)
            if shown:
                self._shown[eid] = row
            self._outbox.setdefault(eid, _Outbox()).subscribers = list(change.subscribers)
        return change

    def register(self, values: dict[str, Any]) -> bool:
        """Create the reference of an approved operation, before it is stored.

        Returns whether it was registered (``False``: the DSS is down and
        ``dss_local_only`` approves without it, to be registered by :meth:`sync`).

        Raises
        ------
        MissingIntentsError
            Plan again, once :meth:`take_missing` put the intents it names in force.
        DssUnavailableError
            The DSS could not be reached (and ``dss_local_only`` is off).
        """
        row = OperationRow(**{**values, "state": "accepted", "trajectory_version": 1})
        entity = entity_id(row.id, self._desk.config.manager)
        with self._lock:
            self._registering.add(entity)
        try:
            self._put(row, shown=True)
        except BaseException as exc:
            with self._lock:
                self._registering.discard(entity)
            if not isinstance(exc, DssUnavailableError) or not self.local_only:
                raise
            logger.warning("DSS unreachable: operation %s approved locally only", row.id)
            return False
        return True

    def update(self, row: OperationRow) -> None:
        """Update our reference to a new version of an operation, before it is stored.

        ``row`` is what storage will hold (its new trajectory, version and state). Until
        :meth:`updated`, :meth:`sync` leaves the reference alone (it would put the stored
        version back).

        Raises
        ------
        MissingIntentsError
            Decide again, once :meth:`take_missing` put the intents it names in force.
        DssUnavailableError
            The DSS could not be reached, or refused for another reason.
        """
        entity = entity_id(row.id, self._desk.config.manager)
        with self._lock:
            self._registering.add(entity)
        try:
            self._put(row, shown=True)
        except BaseException:
            with self._lock:
                self._registering.discard(entity)
                mine = self._mine.get(entity)
                if mine is not None:  # (the DSS may hold the new version: an answer lost;
                    mine.version = -1  # the next agreement puts the stored one back)
            raise

    def updated(self, operation: str, *, stored: bool) -> None:
        """The new version :meth:`update` showed is ``stored``, or is not to be.

        Stored: its subscribers are told. Not stored: the stored version's reference is
        put back (a failure is logged; the next agreement does it).
        """
        if stored:
            self.stored(operation)
            return
        entity = entity_id(operation, self._desk.config.manager)
        with self._lock:
            mine = self._mine.get(entity)
            if mine is not None:  # (what it shows is not stored: another change may hold
                mine.version = -1  # the same version number with another trajectory)
        self._registered(operation)
        try:
            self.sync()
        except (SkylanesError, SQLAlchemyError) as exc:
            logger.warning("reference of %s not put back yet: %s", operation, exc)

    def _registered(self, operation: str) -> None:
        """The registration of ``operation`` is over (stored, or not to be)."""
        entity = entity_id(operation, self._desk.config.manager)
        with self._lock:
            self._registering.discard(entity)
            self._shown.pop(entity, None)

    def stored(self, operation: str) -> None:
        """Notify the subscribers of a change of ours, now that it is stored."""
        self._registered(operation)
        self._tell(operation)
        self.flush()

    def _tell(self, operation: str) -> None:
        """Queue the notification of a change of ours to the subscribers the DSS named."""
        eid = entity_id(operation, self._desk.config.manager)
        with self._lock:
            outbox = self._outbox.pop(eid, None)
            mine = self._mine.get(eid)
        if outbox is None:
            return
        body: dict[str, Any] = {"operational_intent_id": eid}
        if mine is not None:
            with self._uss.session() as s:
                row = crud.get_operation(s, operation_id=operation)
            if row is not None and row.state in crud.ACTIVE_STATES:
                body["operational_intent"] = json.loads(self._desk.details_of(row))[
                    "operational_intent"
                ]
        self._post(outbox.subscribers, body)

    def _post(self, subscribers: list[Any], body: dict[str, Any]) -> None:
        """Queue a notification; :meth:`flush` sends it."""
        with self._lock:
            self._queued += 1
            self._letters.append((self._queued, subscribers, body))

    def flush(self) -> None:
        """Send the notifications queued, and those a subscriber has not taken yet.

        Never with a lock held: a subscriber that is told may sync its own references,
        which notifies this USS in turn. A notification that does not reach its
        subscriber (a transport failure or a 5xx) is kept, the newest one per
        subscriber and intent, and sent again by each flush (every :meth:`sync`: each
        pass of the monitor, every approval, every peer's notification) until the
        subscriber answers, unless a newer one of the same intent to the same subscriber
        was taken to be sent meanwhile (by another flush: a change, or the intent's
        deletion, sent since is never overtaken by the older one sent again). A
        subscriber that fails one call is not called again in the same flush: one that
        cannot be reached costs each flush one timeout, not one per notification kept
        for it.

        One flush sends at a time, in the order the letters were queued: a flush called
        while another one sends leaves its letters to that one, which sends them once
        its own are sent (two flushes sending at once could deliver an older version of
        an intent after a newer one). It does not wait for it: the flush sending may be
        waiting on a subscriber that is notifying this USS.
        """
        while True:
            if not self._sending.acquire(blocking=False):
                return  # (the flush sending now sends these too)
            try:
                self._send()
            finally:
                self._sending.release()
            with self._lock:
                if not self._letters:
                    return

    def _send(self) -> None:
        """One round of :meth:`flush` (with ``_sending`` held)."""
        with self._lock:
            letters, self._letters = self._letters, []
            again, self._undelivered = self._undelivered, {}
            # (a newer letter of one intent to one subscriber replaces the one kept)
            pending = dict(again)
            for number, subscribers, body in letters:
                for sub in subscribers:
                    base = str(sub.get("uss_base_url", "")).rstrip("/")
                    key = (base, str(body["operational_intent_id"]))
                    pending[key] = (number, sub, body)
                    self._newest[key] = number
        down: set[str] = set()  # (one failed call per subscriber and flush, not one each)
        for key, (number, sub, body) in pending.items():
            if key[0] not in down and self._notify(sub, body):
                with self._lock:
                    if self._newest.get(key) == number:
                        del self._newest[key]
                continue
            down.add(key[0])
            with self._lock:  # (kept unless a newer one was taken meanwhile: sent by
                if self._newest.get(key) == number:  # another flush, or queued)
                    self._undelivered[key] = (number, sub, body)

    def undelivered(self) -> int:
        """How many notifications a subscriber has not taken yet (sent again by flush)."""
        with self._lock:
            return len(self._undelivered)

    def _notify(self, sub: Mapping[str, Any], body: dict[str, Any]) -> bool:
        """``POST /uss/v1/operational_intents`` to subscriber ``sub`` (not this USS).

        Returns whether it was taken (or needs no sending): ``False`` when the
        subscriber could not be reached or answered a 5xx.
        """
        own = self._desk.config.uss_base_url.rstrip("/")
        base = str(sub.get("uss_base_url", "")).rstrip("/")
        if not base or base == own:
            return True
        states = [dict(s) for s in sub.get("subscriptions") or []]
        try:
            answer = self._call(
                "POST", f"{base}/uss/v1/operational_intents", {**body, "subscriptions": states}
            )
        except DssUnavailableError as exc:  # (kept: sent again by the next flush)
            logger.warning("subscriber %s not notified yet: %s", base, exc)
            return False
        if answer.status_code >= 400:  # (a refusal: sending it again would not help)
            logger.warning("subscriber %s answered %d", base, answer.status_code)
        return True

    def withdraw(self, entity: str) -> bool:
        """Delete our reference ``entity`` and notify its subscribers; whether it went."""
        with self._lock:
            mine = self._mine.get(entity)
        if mine is None:
            return True
        try:
            answer = self._call("DELETE", self._references(f"/{entity}/{mine.ovn}"))
        except DssUnavailableError as exc:
            logger.warning("reference %s not deleted yet: %s", entity, exc)
            return False
        with self._lock:
            self._mine.pop(entity, None)
            self._outbox.pop(entity, None)
        if answer.status_code in (200, 201):
            change = self._parse(answer, api.ChangeOperationalIntentReferenceResponse)
            self._post(list(change.subscribers), {"operational_intent_id": entity})
        elif answer.status_code != 404:
            logger.warning("the DSS refused to delete %s: %d", entity, answer.status_code)
        return True

    def unstored(self, operation: str) -> None:
        """An operation registered whose commit failed: delete its reference again.

        What cannot be deleted now is deleted by the next :meth:`sync` (and at the next
        start-up), which finds no live operation behind it.
        """
        self._registered(operation)
        try:
            with self._uss.session() as s:
                stored = crud.get_operation(s, operation_id=operation) is not None
        except SQLAlchemyError:
            return  # (storage cannot tell: sync decides once it can)
        if not stored:
            self.withdraw(entity_id(operation, self._desk.config.manager))
            self.flush()

    def _reread_own(self, entity: str) -> bool:
        """Read our reference ``entity`` from the DSS, its OVN kept; whether it could be.

        One the DSS does not hold is forgotten here (created again by the next PUT).
        """
        answer = self._call("GET", self._references(f"/{entity}"))
        if answer.status_code == 404:
            self._forget_own(entity)
            return True
        if answer.status_code != 200:
            return False
        found = self._parse(answer, api.GetOperationalIntentReferenceResponse)
        ref = found.operational_intent_reference
        ovn = str(ref.get("ovn") or "")
        if ref.manager != self.manager or not ovn:
            return False
        with self._lock:
            mine = self._mine.get(entity)
            if mine is None:
                self._mine[entity] = _Mine("", ovn, -1, "")
            else:
                mine.ovn, mine.version = ovn, -1
        return True

    def _forget_own(self, entity: str) -> None:
        with self._lock:
            self._mine.pop(entity, None)

    # -- agreement -----------------------------------------------------------------------
    def reconcile(self) -> None:
        """At start-up: read our references from the DSS, :meth:`sync`, then :meth:`learn`.

        A reference without a live operation behind it (a crash between the DSS and the
        commit, or an end not yet told) is deleted; a live operation's is updated. Each
        step is tried whatever the one before raised (a peer that cannot be reached
        keeps no orphan of ours alive), and the first failure is raised at the end.

        Raises
        ------
        DssUnavailableError
            The DSS or a peer could not be reached (what could be done is done).
        """
        failure: DssUnavailableError | None = None
        steps: list[Callable[[], None]] = [
            lambda: self._adopt([r for r in self.query() if r.manager == self.manager]),
            self.sync,
            self.learn,
        ]
        for step in steps:
            try:
                step()
            except DssUnavailableError as exc:
                failure = failure or exc
        if failure is not None:
            raise failure

    def sync(self) -> None:
        """Make the DSS's references of ours agree with storage (see the module).

        Raises
        ------
        DssUnavailableError
            The DSS could not be reached (what is done stays done; the rest next time).
        """
        try:
            self._sync()
        finally:
            self.flush()

    def _sync(self) -> None:
        with self._sync_lock:
            manager = self._desk.config.manager
            with self._uss.session() as s:
                q = select(OperationRow).where(OperationRow.state.in_(crud.ACTIVE_STATES))
                live = {entity_id(r.id, manager): r for r in s.scalars(q)}
                for r in live.values():
                    s.expunge(r)
            with self._lock:
                mine = dict(self._mine)
                registering = set(self._registering)
            for eid in sorted(set(mine) - set(live) - registering):
                self.withdraw(eid)
            for eid, row in sorted(live.items()):
                if eid in registering:  # (a new version in the DSS, being stored)
                    continue
                held = mine.get(eid)
                if held is not None and (held.version, held.state) == (
                    int(row.trajectory_version),
                    row.state,
                ):
                    continue
                for _ in range(REGISTER_ATTEMPTS):
                    try:
                        self._put(row)
                    except MissingIntentsError as exc:  # (stored already: rerouted if need be)
                        self.take_missing(exc.missing)
                        continue
                    self._tell(row.id)
                    break
                else:
                    logger.warning("reference %s: the DSS kept naming intents unknown", eid)

    def sync_quietly(self) -> None:
        """:meth:`sync`, logging what fails (for calls whose caller cannot act on it)."""
        try:
            self.sync()
        except SkylanesError as exc:
            logger.warning("the DSS is not in agreement yet: %s", exc)

    def iter_peers(self) -> Iterator[tuple[str, int]]:
        """The peers' intents in force, with their priorities."""
        with self._lock:
            items = [(e, p.priority) for e, p in self._peers.items()]
        yield from items


def _conflict(answer: httpx.Response) -> list[Any] | None:
    """The intents a 409 names as missing from the key (``None``: not such a 409)."""
    try:
        body = ImplicitDict.parse(answer.json(), api.AirspaceConflictResponse)
    except (ValueError, KeyError, TypeError):
        return None
    missing = list(body.get("missing_operational_intents") or [])
    return missing or None


def _time(when: dt.datetime) -> dict[str, Any]:
    return {"value": str(StringBasedDateTime(when)), "format": "RFC3339"}


def refused(exc: MissingIntentsError) -> DssConflictError:
    """The refusal of a request whose reference the DSS kept refusing."""
    msg = (
        "the DSS kept naming operational intents unknown here "
        f"({', '.join(str(r.id) for r in exc.missing)}); they are in force now: "
        "send the request again"
    )
    return DssConflictError(msg)
