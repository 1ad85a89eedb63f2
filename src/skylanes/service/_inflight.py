"""Flights that change after approval: replans, their versions, and their durable events.

A replan moves what an approved operation flies after ``now + lead``
(:func:`skylanes.planners.replan.replan`). In the service it is made in three acts,
holding the airspace alone throughout:

1. **planned on a copy** of the airspace, which the replans of a batch change one after
   another (each sees the ones before it), the real airspace untouched;
2. **stored** in one transaction: each operation's row moves to its new version (only
   if it still holds the version the change was made against), the old version is kept
   in ``trajectory_versions``, and the events go into the audit log. Nothing is told to
   anyone before this commit returns;
3. **applied** to the airspace: the same swaps (``Airspace.replace``), in the same order,
   on an airspace equal to the copy before them, so each fits as it did there.

With a DSS, the replan of one operation (:meth:`InFlight.replan_one`) is shown to the DSS
between 1 and 2, with no lock held: 1 and 2 are then two holds of the airspace, and the
second stores and applies the answer only if the airspace still takes it.

A commit that raises is settled as for new operations: the rows are read again (with
their locks taken, so a transaction still in flight ends first); if the new versions are
there, the swaps are applied; if the old ones are, nothing changed. If storage cannot
tell, or a swap fails after the commit, the airspace may disagree with storage: the
service then approves nothing more (503) until it is restarted, and the restart rebuilds
the airspace from storage.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import itertools
import logging
import math
import threading
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from pyproj.exceptions import ProjError
from sqlalchemy import select

from skylanes.airspace import CompiledAirspace
from skylanes.conformance import ConformanceSettings, ConformanceState, FlightState, graph_position
from skylanes.delivery import DeliveryRequest, delivery_cases
from skylanes.errors import (
    AllocationError,
    BusyError,
    DatabaseInUseError,
    DssConflictError,
    DssUnavailableError,
    ForbiddenError,
    InvalidRequestError,
    MissingIntentsError,
    ServiceStateError,
    StaleAirspaceError,
    StorageError,
    TransitionError,
    UnknownOperationError,
)
from skylanes.planners import reroute as reroute_lib
from skylanes.planners.replan import Replanned, hold_at, replan
from skylanes.plans import Visit
from skylanes.requests import Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.service import crud
from skylanes.service._dss import REGISTER_ATTEMPTS, refused
from skylanes.service._quota import RateLimit
from skylanes.service._server import Server
from skylanes.service.db import OperationRow
from skylanes.service.schemas import DeadlineIn, DeliveryIn, DwellIn, GroupOperationIn, MaxFlightIn
from skylanes.trajectory import Trajectory
from skylanes.versions import History, Version

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable

    from sqlalchemy.orm import Session, sessionmaker

    from skylanes.graph.unit import UnitGraph
    from skylanes.service._actor import Actor
    from skylanes.service._commit import GroupCommit
    from skylanes.service._dss import Coordinator
    from skylanes.service._quota import Quotas
    from skylanes.service._time import StepClock
    from skylanes.service._writer import WriterLock
    from skylanes.service.settings import ServiceSettings

__all__ = ["NOTE_OF_OUTCOME", "Change", "InFlight", "constraints_of", "state_after"]

logger = logging.getLogger(__name__)


class _Leader(Protocol):
    """Which of several servers on one database runs the monitor (``service._replica``)."""

    def leads_monitor(self) -> bool: ...


class _Uss(Server, Protocol):
    """What in-flight replanning needs of :class:`skylanes.service.core.Uss`."""

    unit: UnitGraph
    settings: ServiceSettings
    sessions: sessionmaker[Any]
    clock: Callable[[], dt.datetime]
    steps: StepClock
    writer: WriterLock
    _commit: GroupCommit
    quotas: Quotas
    dss: Coordinator | None

    @property
    def replica(self) -> _Leader | None: ...

    def now_step(self) -> int: ...

    def to_step(self, value: int | dt.datetime, *, round_up: bool) -> int: ...

    def complete_landed(self) -> None: ...

    def forget_landing(self) -> None: ...

    def may_read(self, actor: Actor, operator_id: int) -> bool: ...

    def announce(self) -> None: ...


NOTE_OF_OUTCOME = {
    "rerouted": "replanned",
    "diverted": "diverted",
    "holding": "contingent",
    "landed": "landed",
    "cancelled": "cancelled",
    "unchanged": "unchanged",
}
"""The event each outcome of a replan is recorded (and announced) as."""

_FLYING = ("activated", "nonconforming", "contingent")
PENDING_WAIT_SECONDS = 2.0
"""How long a zone's batch waits for approvals of operations it crosses to be stored."""


def state_after(state: str, outcome: str) -> str:
    """The state of an operation in ``state`` once a replan ended in ``outcome``.

    A holding operation is ``contingent`` (ASTM F3548: it cannot keep to an intent); a
    rerouted, diverted or landed one flies its new plan (``activated``, or still
    ``accepted`` before its take-off); a cancelled one has ended; ``unchanged`` changes
    nothing.

    Examples
    --------
    >>> [state_after("nonconforming", o) for o in ("rerouted", "holding", "unchanged")]
    ['activated', 'contingent', 'nonconforming']
    >>> state_after("accepted", "diverted"), state_after("accepted", "cancelled")
    ('accepted', 'ended')
    """
    if outcome == "holding":
        return "contingent"
    if outcome == "cancelled":
        return "ended"
    if outcome == "unchanged":
        return state
    return "activated" if state in _FLYING else state


def constraints_of(
    body: GroupOperationIn, to_step: Callable[..., int]
) -> list[MaxFlight | Deadline | Dwell]:
    """The constraints of a waypoint-group request (deadlines read with ``to_step``)."""
    out: list[MaxFlight | Deadline | Dwell] = []
    for c in body.constraints:
        if isinstance(c, MaxFlightIn):
            out.append(MaxFlight(c.start, c.end, c.steps))
        elif isinstance(c, DeadlineIn):
            out.append(Deadline(c.group, to_step(c.at, round_up=False)))
        elif isinstance(c, DwellIn):
            out.append(Dwell(c.group, c.steps, c.ground))
    return out


@dataclass(frozen=True)
class Flight:
    """What a replan needs of a stored operation."""

    row: OperationRow
    request: GroupRequest
    trajectory: Trajectory
    landing_sites: tuple[int, ...]
    history: History
    """Its versions (numbered from 0 in the library, from 1 in the service)."""

    def batch(self) -> reroute_lib.Flight:
        """What the library's batch needs of it."""
        return reroute_lib.Flight(self.request, self.history, self.landing_sites)


@dataclass
class Change:
    """One replanned operation of a batch: its flight, the answer, and why it was asked."""

    flight: Flight
    answer: Replanned
    cause: str
    notes: list[crud.Note] = field(default_factory=list)


class InFlight:
    """The in-flight side of a USS: replans and their storage.

    Parameters
    ----------
    uss
        The USS (its airspace, storage and settings).
    """

    def __init__(self, uss: _Uss) -> None:
        self._uss = uss
        self.stuck: str | None = None
        """Why the airspace may disagree with storage (then nothing more is approved)."""
        self.changed = threading.Condition()
        """Notified after every commit of events (the event streams wait on it)."""
        self.generation = 0
        """Bumped after every commit of events."""
        self._states: dict[str, FlightState] = {}  # monitored drones (in memory)
        self._states_lock = threading.RLock()
        self._recent: set[str] = set()  # reported since the monitor last looked
        self._retried_at = -1  # the step holding operations were last tried again at
        self._monitor: threading.Thread | None = None
        self._stop = threading.Event()
        self.telemetry_rate = RateLimit(
            "telemetry posts",
            "operation",
            rate=uss.settings.telemetry_per_second,
            burst=uss.settings.telemetry_burst,
        )

    # -- reading operations ------------------------------------------------------------
    def flight(self, row: OperationRow) -> Flight:
        """The request, trajectory, visits and landing sites of a stored operation.

        A waypoint-group operation replans its own request; a path, the way from its
        first vertex to its last (landing back at the first or at the last); a delivery,
        the case that was approved (landing at one of its warehouses).
        """
        uss = self._uss
        trajectory = Trajectory(row.t0, row.vertices, row.ground)
        visits: tuple[Visit, ...] | None = tuple(
            Visit(v["group"], v["vertex"], v["arrival"], v["departure"]) for v in row.visits
        )
        first, last = int(row.vertices[0]), int(row.vertices[-1])  # (a path's as proposed)
        if row.kind == "groups":
            body = GroupOperationIn.model_validate(row.request)
            when = body.earliest_departure
            t_s = row.t0 if when is None else uss.to_step(when, round_up=True)
            request = GroupRequest(
                tuple(tuple(g) for g in body.waypoint_groups),
                min(t_s, row.t0),
                tuple(constraints_of(body, uss.to_step)),
                operation_id=row.id,
                horizon=body.horizon_steps,
            )
            sites = (*request.groups[0], *request.groups[-1])
        elif row.kind == "delivery":
            d = DeliveryIn.model_validate(row.request)
            delivery = DeliveryRequest(
                client=d.client,
                start_warehouses=tuple(d.start_warehouses),
                final_warehouses=tuple(d.final_warehouses),
                chargers=tuple(d.chargers),
                earliest_departure=row.t0,
                max_time_client=d.max_time_client,
                max_time_wf=d.max_time_wf,
                battery=d.battery,
                charge_time=d.charge_time,
                operation_id=row.id,
            )
            found = [r for case, r in delivery_cases(delivery) if case == row.delivery_case]
            if not found:
                msg = f"operation {row.id} has no delivery case {row.delivery_case}"
                raise ServiceStateError(msg)
            request = found[0]
            sites = (*d.start_warehouses, *d.final_warehouses)
        else:  # a path: from its first vertex to its last, as proposed
            verts = row.request.get("path", {}).get("vertices") or [first, last]
            origin, goal = int(verts[0]), int(verts[-1])
            request = GroupRequest(((origin,), (goal,)), row.t0, operation_id=row.id)
            sites = (origin, goal)
        if not visits:  # (a path's, as approved: its take-off and its landing)
            visits = (
                Visit(0, first, row.t0, row.t0),
                Visit(request.n_groups - 1, last, row.t_end, row.t_end),
            )
        if row.trajectory_version > 1:
            with uss.sessions() as s:
                history = history_of(row.id, list(crud.list_versions(s, operation_id=row.id)))
        else:
            history = History.approved(row.id, trajectory, visits)
        return Flight(row, request, trajectory, tuple(dict.fromkeys(sites)), history)

    def _own_live(self, s: Session, actor: Actor, operation_id: str) -> OperationRow | None:
        """The operation if ``actor`` may read it; raises unless it may change it now."""
        row = crud.get_operation(s, operation_id=operation_id)
        if row is None or not self._uss.may_read(actor, row.operator_id):
            return None
        if row.operator_id != actor.id:
            msg = f"operation {operation_id} is another operator's: an admin only reads it"
            raise ForbiddenError(msg)
        if row.state not in crud.ACTIVE_STATES:
            msg = f"operation {operation_id} is {row.state}: it flies no plan to change"
            raise TransitionError(msg)
        return row

    # -- telemetry ---------------------------------------------------------------------
    def report(
        self, actor: Actor, operation_id: str, positions: list[dict[str, Any]]
    ) -> OperationRow | None:
        """Store positions of an operation of ``actor``'s (durable on return).

        ``positions`` hold ``time`` (aware), ``lon``, ``lat`` and ``altitude_m``, oldest
        first. Returns the operation (``None``: no such operation of ``actor``'s).

        Raises
        ------
        QuotaError
            More than ``telemetry_per_second`` posts for this operation (429).
        InvalidRequestError
            Times out of order, or later than the present step's end.
        ForbiddenError, TransitionError
            Another operator's operation; one that has ended.
        """
        uss = self._uss
        uss.complete_landed()
        with uss.sessions() as s:
            row = self._own_live(s, actor, operation_id)
        if row is None:
            return None
        self.telemetry_rate.take(operation_id)
        times = [p["time"] for p in positions]
        if any(b < a for a, b in itertools.pairwise(times)):
            msg = "positions must be given oldest first"
            raise InvalidRequestError(msg)
        latest = uss.clock() + dt.timedelta(seconds=uss.settings.step_seconds)
        if times[-1] > latest:
            msg = f"a position at {times[-1].isoformat()} is in the future"
            raise InvalidRequestError(msg)
        with uss._commit.writing() as s:
            crud.add_telemetry(
                s, operation_id=operation_id, operator_id=actor.id, positions=positions
            )
        if uss.unit.crs is None:  # (no map coordinates: positions are only stored)
            return row
        return self._conform(actor, row, positions)

    # -- conformance -------------------------------------------------------------------
    def conformance(self) -> ConformanceSettings:
        """The thresholds of conformance monitoring (from the settings)."""
        settings = self._uss.settings
        return ConformanceSettings(
            conformance_m=settings.conformance_m,
            comm_loss_s=settings.comm_loss_s,
            step_s=settings.step_seconds,
        )

    def _seconds(self, when: dt.datetime) -> float:
        """Seconds from the epoch to ``when``."""
        return self._uss.steps.micros(when) / 1e6

    def _state_of(self, row: OperationRow) -> FlightState:
        """The monitored state of ``row``'s drone (its last report read from storage)."""
        known = self._states.get(row.id)
        if known is not None and self._uss.replica is None:
            return known
        with self._uss.sessions() as s:
            last = crud.last_telemetry(s, operation_id=row.id)
        state: ConformanceState = "conforming"
        if row.state in ("nonconforming", "contingent"):
            state = row.state  # type: ignore[assignment]
        heard = None if last is None else self._seconds(last.time)
        if known is not None:  # (another server on the database may have heard it since)
            if heard is not None and heard > (known.last_report_s or -math.inf):
                return dataclasses.replace(known, last_report_s=heard)
            return known
        return FlightState(state=state, last_report_s=heard)

    def _conform(
        self, actor: Actor, row: OperationRow, positions: list[dict[str, Any]]
    ) -> OperationRow:
        """Compare reports with the plan; a drone off it is nonconforming and replanned.

        A drone found farther than ``conformance_m`` from its plan becomes
        ``nonconforming`` (recorded and announced), then is replanned from where it last
        was (it rejoins the graph at the nearest unit vertex it can reach). A contingent
        drone that is heard again (its link back) is replanned from where it is too.
        """
        uss = self._uss
        try:
            xyz = graph_position(
                uss.unit,
                [p["lon"] for p in positions],
                [p["lat"] for p in positions],
                [p["altitude_m"] for p in positions],
            )
        except ProjError:
            xyz = np.full((len(positions), 3), np.inf)
        if not np.isfinite(xyz).all():  # (outside the map's projection: nowhere near it)
            xyz = np.where(np.isfinite(xyz), xyz, 1e12)
        settings = self.conformance()
        trajectory = Trajectory(row.t0, row.vertices, row.ground)
        with self._states_lock:
            state = before = self._state_of(row)
            for p, at in zip(positions, xyz, strict=True):
                state = state.report(settings, uss.unit, trajectory, self._seconds(p["time"]), at)
            self._states[row.id] = state
            self._recent.add(row.id)  # (kept until the next look, even before take-off)
        # off its plan: newly, or still (a replan that found no way is tried again)
        off = state.state == "nonconforming" and (
            before.state != "nonconforming" or row.state == "nonconforming"
        )
        back = False
        if row.state == "contingent":  # held for a lost link, and heard again
            with uss.sessions() as s:
                causes = crud.newest_causes(s, operation_ids=[row.id])
            back = causes.get(row.id) == "comm_loss"
        if not (off or back) or state.position is None:
            return row
        now = uss.now_step()
        if off and row.state != "nonconforming":
            detail = {"reason": "deviation", "deviation_m": round(state.deviation_m, 3)}
            note = crud.Note(row.id, "nonconforming", now, None, detail, "nonconforming")
            self.note([note])
        try:
            done = self.replan_one(actor, row.id, cause="telemetry", position=state.position)
        except (  # (it stays nonconforming, on its old plan: tried again at its next report)
            InvalidRequestError,
            TransitionError,
            DssConflictError,
            DssUnavailableError,
            BusyError,
        ) as exc:
            logger.warning("operation %s cannot be replanned from its position: %s", row.id, exc)
            done = None
            uss.announce()  # (its reference Nonconforming before the report is answered)
        with uss.sessions() as s:
            stored = crud.get_operation(s, operation_id=row.id)
        assert stored is not None
        if done is not None:
            when = self._seconds(uss.clock())
            after = state.replanned(done[1], when)
            if done[0].state == "activated" and not done[1].changed:  # back on its plan
                after = dataclasses.replace(state, state="conforming", since_s=when, reason=None)
            with self._states_lock:
                self._states[row.id] = after
        return stored

    def start(self) -> None:
        """Start looking for silent drones and retrying holding ones (a daemon thread)."""
        every = self._uss.settings.monitor_seconds
        if every <= 0 or self._monitor is not None:
            return

        def run() -> None:
            while not self._stop.wait(every):
                try:
                    self.tick()
                except Exception:
                    logger.exception("the in-flight monitor failed; it goes on")

        self._monitor = threading.Thread(target=run, name="skylanes-monitor", daemon=True)
        self._monitor.start()

    def stop(self) -> None:
        """Stop the monitor thread."""
        self._stop.set()
        if self._monitor is not None:
            self._monitor.join(5)
            self._monitor = None

    def tick(self) -> dict[str, int]:
        """One look at the flights: silent drones hold, holding ones are tried again.

        A drone flying (between take-off and landing) unheard for more than
        ``comm_loss_s`` is ``nonconforming``: its plan stayed reserved until then, and
        it now hovers where its plan is at the next step, its hover point reserved
        (:func:`~skylanes.planners.replan.hold_at`; the operation is ``contingent``).
        Every holding operation is then replanned again, towards its groups, then a
        landing site (:func:`~skylanes.planners.reroute.retry_holding`). Returns how
        many went silent and how many were retried.
        """
        uss = self._uss
        if self.stuck is not None or uss.writer.lost:
            return {"silent": 0, "retried": 0}
        if uss.replica is not None and not uss.replica.leads_monitor():
            return {"silent": 0, "retried": 0}  # (another server on the database runs it)
        uss.complete_landed()
        settings = self.conformance()
        now_s = self._seconds(uss.clock())
        with uss.sessions() as s:  # (the activated, and the contingent: silent ones known)
            flying = list(crud.flying(s, now=uss.now_step(), states=("activated", "contingent")))
        silent: list[tuple[str, float]] = []
        with self._states_lock:
            live = {row.id for row in flying}
            for op in [op for op in self._states if op not in live]:  # (landed, ended)
                if op not in self._recent:
                    del self._states[op]
            self._recent = set()
            for row in flying:
                if row.state != "activated":
                    continue
                trajectory = Trajectory(row.t0, row.vertices, row.ground)
                state = self._state_of(row)
                # looked at one step ahead: the hover is reserved before it begins
                after = state.silence(settings, trajectory, now_s + settings.step_s)
                self._states[row.id] = after
                if after.state == "nonconforming" and state.state != "nonconforming":
                    take_off = row.t0 * settings.step_s
                    silent.append((row.id, max(state.last_report_s or take_off, take_off)))
        held = self._hold_silent(silent) if silent else 0
        retried = self._retry_holding()
        uss.announce()  # (and a DSS update that failed before is tried again)
        return {"silent": held, "retried": retried}

    def _hold_silent(self, silent: list[tuple[str, float]]) -> int:
        """Make the silent drones hold, in one transaction (``(operation, last heard s)``).

        A drone unheard for ``comm_loss_s`` flies its plan to the next step boundary,
        then hovers at the vertex its plan holds there: that step is
        ``ceil((heard + comm_loss_s) / step_s)``, the rule the drone follows by itself.
        The monitor looks one step ahead, so the hover is reserved before it begins.
        """
        uss = self._uss
        operations = [op for op, _ in silent]
        heard = dict(silent)
        step_s, loss = uss.settings.step_seconds, uss.settings.comm_loss_s
        with uss._alone() as now:
            rows = self._stored_rows(operations)
            scratch = uss.airspace.copy()
            assert isinstance(scratch, CompiledAirspace)
            changes = []
            for op in operations:
                row = rows[op]
                if row.state not in crud.ACTIVE_STATES or not _holds(
                    uss.airspace, op, Trajectory(row.t0, row.vertices, row.ground)
                ):
                    continue
                flight = self.flight(row)
                args = flight.history.replan_args()
                answer = hold_at(
                    scratch,
                    flight.request,
                    flight.trajectory,
                    max(now + 1, math.ceil((heard[op] + loss) / step_s - 1e-9)),
                    visits=args["visits"],
                    hold=uss.settings.replan_hold_steps,
                    version=args["version"],
                )
                change = Change(flight, answer, "comm_loss")
                change.notes.append(
                    crud.Note(
                        op,
                        "nonconforming",
                        now,
                        None,
                        {"reason": "comm_loss", "comm_loss_s": uss.settings.comm_loss_s},
                        "nonconforming",
                    )
                )
                change.notes.append(self._outcome_note(change, now, None, state="nonconforming"))
                changes.append(change)
            if changes:
                self._commit(changes, now)
        if changes:
            uss.forget_landing()
            uss.announce()
        return len(changes)

    def _retry_holding(self) -> int:
        """Replan again every holding operation (towards its groups, then a landing site).

        Once a step; not a drone held for a lost link (it cannot be told a new plan: it
        is replanned once heard again). An answer that holds again is kept only when the
        hover ends within ``2 * replan_lead_steps + 1`` steps (it then hovers longer):
        until then the operation keeps the hover it holds, not a new version each step.
        The answers left out hold no more than they did, so the others still fit.
        """
        uss = self._uss
        step = uss.now_step()
        if step <= self._retried_at:
            return 0
        self._retried_at = step
        with uss.sessions() as s:
            flying = crud.flying(s, now=uss.now_step(), states=("contingent",))
        contingent = [r.id for r in flying]
        with uss.sessions() as s:  # (a drone held for a lost link cannot be told a new plan)
            causes = crud.newest_causes(s, operation_ids=contingent)
        holding = [op for op in contingent if causes.get(op) != "comm_loss"]
        if not holding:
            return 0
        settings = uss.settings
        with uss._alone() as now:
            rows = self._stored_rows(holding)
            flights = {
                op: self.flight(r)
                for op, r in rows.items()
                if r.state == "contingent"
                and _holds(uss.airspace, op, Trajectory(r.t0, r.vertices, r.ground))
            }
            scratch = uss.airspace.copy()
            assert isinstance(scratch, CompiledAirspace)
            done = reroute_lib.retry_holding(
                scratch,
                {op: f.batch() for op, f in flights.items()},
                now,
                lead=settings.replan_lead_steps,
                semantics=settings.semantics,
                clocks=settings.clocks,
                hold=settings.replan_hold_steps,
            )
            changes = []
            soon = 2 * settings.replan_lead_steps + 1
            for op in done.order:
                change = Change(flights[op], done.answers[op], "hold")
                again = change.answer.outcome == "holding"
                if again and flights[op].row.t_end - now > soon:
                    continue
                if change.answer.changed:
                    change.notes.append(self._outcome_note(change, now, None))
                    changes.append(change)
            if changes:
                self._commit(changes, now)
        if changes:
            uss.forget_landing()
            uss.announce()
        return len(changes)

    def positions(
        self, actor: Actor, operation_id: str, *, limit: int, offset: int
    ) -> list[Any] | None:
        """Reported positions of an operation ``actor`` may read (``None``: none such)."""
        with self._uss.sessions() as s:
            row = crud.get_operation(s, operation_id=operation_id)
            if row is None or not self._uss.may_read(actor, row.operator_id):
                return None
            return list(
                crud.list_telemetry(s, operation_id=operation_id, limit=limit, offset=offset)
            )

    def versions(self, actor: Actor, operation_id: str) -> list[dict[str, Any]] | None:
        """Every trajectory version of an operation ``actor`` may read, oldest first."""
        with self._uss.sessions() as s:
            row = crud.get_operation(s, operation_id=operation_id)
            if row is None or not self._uss.may_read(actor, row.operator_id):
                return None
            stored = list(crud.list_versions(s, operation_id=operation_id))
        out = [
            {
                "version": v.version,
                "outcome": v.outcome,
                "cause": v.cause,
                "since": v.since,
                "step": v.step,
                "reason": v.reason,
                "rejoined": bool(v.rejoined),
                "landing": v.landing,
                "t0": v.t0,
                "t_end": v.t_end,
                "vertices": v.vertices,
                "ground": v.ground,
                "visits": v.visits,
            }
            for v in stored
        ]
        if not out:  # one version: the row's own
            out = [
                {
                    "version": row.trajectory_version,
                    "outcome": "approved",
                    "cause": None,
                    "since": None,
                    "step": None,
                    "reason": None,
                    "rejoined": False,
                    "landing": None,
                    "t0": row.t0,
                    "t_end": row.t_end,
                    "vertices": row.vertices,
                    "ground": row.ground,
                    "visits": row.visits,
                }
            ]
        return out

    def events_after(self, actor: Actor, after: int, limit: int = 100) -> list[Any]:
        """The audit-log events of ``actor``'s operations after id ``after`` (admin: all)."""
        with self._uss.sessions() as s:
            mine = None if actor.is_admin else actor.id
            return list(crud.events_after(s, operator_id=mine, after=after, limit=limit))

    def check_not_stuck(self) -> None:
        """Raise :class:`ServiceStateError` if the airspace may disagree with storage."""
        if self.stuck is not None:
            msg = f"{self.stuck}: this server approves nothing more; restart it"
            raise ServiceStateError(msg)

    # -- replanning one operation ------------------------------------------------------
    def replan_one(
        self,
        actor: Actor,
        operation_id: str,
        *,
        cause: str = "operator",
        position: tuple[float, float, float] | None = None,
    ) -> tuple[OperationRow, Replanned] | None:
        """Replan an operation of ``actor`` from its plan at the present step.

        ``position``: where the drone is now, in graph coordinates, when it is off its
        plan (it rejoins the graph at the nearest unit vertex it can reach).

        Returns the stored row and the answer (``None``: no such operation of
        ``actor``'s). The outcome is recorded in the audit log; a changed trajectory is
        a new version, stored before this returns.

        With a DSS (``dss_base_url``), a new trajectory is in the DSS before it is
        stored: decided holding the airspace (on a copy), its reference updated with the
        new extents and state with no lock held, then stored and applied, holding the
        airspace again, if the airspace still takes it (else the stored version's
        reference is put back and it is decided again). A 409 naming intents not known
        here puts them in force and it is decided again around them. A DSS that refuses
        or cannot be reached leaves the old plan in force, unless ``dss_local_only`` or
        the replan follows a report of a drone off its plan (``cause="telemetry"``: then
        the new version is stored and its reference follows at the next agreement). A
        cancellation (a flight that does not take off) gives space back: it is stored
        first, its reference deleted after.

        Raises
        ------
        ForbiddenError
            Another operator's operation (an admin reads it, but changes only its own).
        TransitionError
            The operation has ended or landed.
        StorageError, ServiceStateError
            The change could not be stored (nothing changed), or it is not known whether
            it was (then nothing more is approved until a restart).
        DssUnavailableError
            The DSS could not be reached, or refused the new extents (the old plan stays).
        DssConflictError
            The DSS kept naming intents not known here (they are in force now).
        BusyError
            The airspace kept changing while the DSS was asked (the old plan stays).
        """
        uss = self._uss
        self.check_not_stuck()
        uss.complete_landed()
        for attempt in itertools.count(1):
            with uss._alone() as decided:
                change = self._decide_one(actor, operation_id, decided, cause, position)
                if change is None:
                    return None
                answer = change.answer
                if uss.dss is None or not answer.changed or answer.outcome == "cancelled":
                    self._commit([change], decided)
                    break
            try:  # (no lock held: a call to the DSS)
                uss.dss.update(_proposed(change))
                registered = True
            except MissingIntentsError as exc:  # (put in force, then decided again)
                if attempt >= REGISTER_ATTEMPTS:
                    raise refused(exc) from exc
                uss.dss.take_missing(exc.missing)
                continue
            except DssUnavailableError:
                if not (uss.dss.local_only or cause == "telemetry"):
                    raise
                logger.warning(
                    "DSS unreachable: operation %s replanned locally only", operation_id
                )
                registered = False
            stored = False
            try:
                with uss._alone() as now:
                    if self._still_takes(change, decided, now):
                        self._commit([change], now)
                        stored = True
            finally:
                if registered:
                    uss.dss.updated(change.flight.row.id, stored=stored)
            if stored:
                break
            if attempt >= REGISTER_ATTEMPTS:
                msg = "the airspace kept changing while the replan was registered: send it again"
                raise BusyError(msg)
            logger.info(
                "the airspace changed while %s was registered: decided again", operation_id
            )
        uss.forget_landing()
        uss.announce()  # (the DSS shows the new version before it is answered)
        with uss.sessions() as s:
            stored_row = crud.get_operation(s, operation_id=operation_id)
        assert stored_row is not None
        return stored_row, answer

    def _decide_one(
        self,
        actor: Actor,
        operation_id: str,
        now: int,
        cause: str,
        position: tuple[float, float, float] | None,
    ) -> Change | None:
        """The replan of one operation, made on a copy of the airspace (held alone)."""
        with self._uss.sessions() as s:
            row = self._own_live(s, actor, operation_id)
        if row is None:
            return None
        flight = self.flight(row)
        air = self._uss.airspace
        if row.t_end <= now or not _holds(air, row.id, flight.trajectory):
            msg = f"operation {operation_id} landed at step {row.t_end} (now is step {now})"
            raise TransitionError(msg)
        scratch = air.copy()
        assert isinstance(scratch, CompiledAirspace)
        answer = self._replan(scratch, flight, now, position)
        change = Change(flight, answer, cause)
        change.notes.append(self._outcome_note(change, now, actor.id))
        return change

    def _still_takes(self, change: Change, decided: int, now: int) -> bool:
        """Whether the airspace (held alone) still takes ``change``, decided at ``decided``.

        The operation must still hold the trajectory it was replanned from, the new steps
        must still start where a replan may (``replan_lead_steps`` from now), and the
        swap must fit an airspace as it is now (what was approved or placed meanwhile
        may have taken its resources): tried on a copy.
        """
        uss, a = self._uss, change.answer
        op = change.flight.row.id
        if now != decided and a.since < now + uss.settings.replan_lead_steps:
            return False
        if not _holds(uss.airspace, op, change.flight.trajectory):
            return False
        scratch = uss.airspace.copy()
        try:
            scratch.replace(
                op, a.trajectory, since=a.since, rejoin=a.rejoined, through=a.left_zones
            )
        except (AllocationError, InvalidRequestError, UnknownOperationError):
            return False
        return True

    # -- a batch: the operations a new zone crosses -------------------------------------
    def reroute(
        self,
        affected: list[str],
        zones: list[str],
        now: int,
        *,
        extra: Callable[[Session], None],
        extra_settle: Callable[[], str],
    ) -> tuple[dict[str, int], str]:
        """Replan every operation in ``affected`` (crossing new ``zones``), in one batch.

        Held with the airspace alone, the zones in it already. The new versions, the
        events (``affected_by_zone``, then each outcome) and ``extra``'s rows (the zones)
        are stored in one transaction, then the airspace takes the new versions. Returns
        the outcome counts and ``"stored"`` (or ``"unknown"``: see :meth:`_commit`).

        Raises
        ------
        BusyError
            An affected operation's approval is still being stored (try again).
        StorageError
            Nothing was stored (nothing changed, the zones aside, which the caller takes
            out again), or it is not known (then nothing more is approved).
        """
        uss = self._uss
        self.check_not_stuck()
        rows = self._stored_rows(affected)
        flights = {op: self.flight(rows[op]) for op in affected}
        scratch = uss.airspace.copy()
        assert isinstance(scratch, CompiledAirspace)
        settings = uss.settings
        done = reroute_lib.reroute(
            scratch,
            {op: f.batch() for op, f in flights.items()},
            zones,
            now,
            lead=settings.replan_lead_steps,
            semantics=settings.semantics,
            clocks=settings.clocks,
            hold=settings.replan_hold_steps,
            priorities={op: int(r.priority or 0) for op, r in rows.items()},
        )
        changes: list[Change] = []
        for op in done.order:  # (priority, then earliest incursion: as they were planned)
            change = Change(flights[op], done.answers[op], "zone")
            change.notes.append(crud.Note(op, "affected_by_zone", now, None, {"zones": zones}))
            change.notes.append(self._outcome_note(change, now, None))
            changes.append(change)
        outcome = self._commit(changes, now, extra=extra, extra_settle=extra_settle, zones=zones)
        if changes:
            uss.forget_landing()
        counts = {"affected": len(changes), **dict.fromkeys(NOTE_OF_OUTCOME, 0)}
        for c in changes:
            counts[c.answer.outcome] += 1
        counts["unchanged"] += len(affected) - len(changes)  # (crossing within the lead)
        return counts, outcome

    def _stored_rows(self, operations: list[str]) -> dict[str, OperationRow]:
        """The stored rows of ``operations``, waiting a little for approvals being stored.

        Raises
        ------
        BusyError
            One is still not stored after :data:`PENDING_WAIT_SECONDS`.
        """
        uss = self._uss
        deadline = time.monotonic() + PENDING_WAIT_SECONDS
        while True:
            with uss.sessions() as s:
                found = {
                    r.id: r
                    for r in s.scalars(select(OperationRow).where(OperationRow.id.in_(operations)))
                }
            missing = [op for op in operations if op not in found]
            if not missing:
                return found
            if time.monotonic() > deadline:
                msg = (
                    f"{len(missing)} operations the zone crosses are still being stored: "
                    "post it again"
                )
                raise BusyError(msg, retry_after=1)
            time.sleep(0.01)

    def _replan(
        self,
        scratch: CompiledAirspace,
        flight: Flight,
        now: int,
        position: tuple[float, float, float] | None = None,
    ) -> Replanned:
        """The library replan of ``flight`` at ``now`` on ``scratch`` (changed if it moves)."""
        settings = self._uss.settings
        return replan(
            scratch,
            flight.request,
            flight.trajectory,
            now,
            lead=settings.replan_lead_steps,
            landing_sites=flight.landing_sites,
            semantics=settings.semantics,
            clocks=settings.clocks,
            hold=settings.replan_hold_steps,
            default_horizon=settings.default_horizon_steps,
            position=position,
            **flight.history.replan_args(),
        )

    @staticmethod
    def _outcome_note(
        change: Change, now: int, actor_id: int | None, *, state: str | None = None
    ) -> crud.Note:
        """The event of a replan's outcome (``state``: the one it is in by then)."""
        answer, row = change.answer, change.flight.row
        detail: dict[str, Any] = {
            "outcome": answer.outcome,
            "cause": change.cause,
            "version": row.trajectory_version + int(answer.changed),
            "since": answer.since,
        }
        if answer.landing is not None:
            detail["landing"] = answer.landing
        if answer.reason is not None:
            detail["reason"] = answer.reason[:1024]
        before = row.state if state is None else state
        after = state_after(before, answer.outcome)
        if (
            answer.outcome == "unchanged"
            and before == "nonconforming"
            and change.cause == "telemetry"
        ):
            after = "activated"  # (reported back on its plan, which nothing blocks)
        return crud.Note(
            row.id,
            NOTE_OF_OUTCOME[answer.outcome],
            now,
            actor_id,
            detail,
            to_state=after if after != before else None,
        )

    # -- storing and applying ----------------------------------------------------------
    def _commit(
        self,
        changes: list[Change],
        now: int,
        *,
        extra: Callable[[Session], None] | None = None,
        extra_settle: Callable[[], str] | None = None,
        zones: list[str] | None = None,
    ) -> str:
        """Store ``changes`` (and ``extra``'s rows) in one transaction, then apply them.

        Held with the airspace alone; the changes' answers were made on a copy of it.
        ``zones``: the zones posted with them. With several servers on one database the
        change is logged; zones are posted only on an airspace holding every change
        committed, and new trajectories only if no change of another server met them.
        Returns ``"stored"``, or ``"unknown"`` when the commit raised, nothing is
        replanned, and ``extra_settle`` (which settles ``extra``'s rows) cannot tell.

        Raises
        ------
        StorageError
            Not stored (nothing changed), or not known (then :attr:`stuck` is set).
        TransitionError, ServiceStateError
            An operation ended, or changed version, meanwhile (nothing was stored).
        """
        uss = self._uss
        replans = [_replan_row(c, now) for c in changes if c.answer.changed]
        notes = [n for c in changes for n in c.notes]
        claims = [
            (c.flight.row.id, c.answer.trajectory)
            for c in changes
            if c.answer.changed and c.answer.outcome != "cancelled"
        ]
        try:
            with uss._commit.locked(), uss.session() as s:
                uss.writer.check(s)
                if zones:
                    uss.log_guard(
                        s,
                        "zone",
                        zones,
                        claims,
                        strict=True,
                        replanned=[r.operation_id for r in replans],
                    )
                elif replans:
                    uss.log_guard(s, "replan", [r.operation_id for r in replans], claims)
                if extra is not None:
                    extra(s)
                crud.store_replans(s, replans=replans, notes=notes, commit=False)
                s.commit()
        except (DatabaseInUseError, TransitionError, ServiceStateError, StaleAirspaceError):
            raise  # (refused before anything was written)
        except BaseException as exc:
            if replans or extra_settle is None:
                outcome = self._settle(replans)
            else:  # (only the extra rows: they say)
                outcome = extra_settle()
                if outcome == "unknown":
                    return outcome
            if outcome == "absent":
                msg = f"the changes could not be stored: {exc.__class__.__name__}"
                raise StorageError(msg) from exc
            if outcome == "unknown":
                self.stuck = "storage cannot tell whether replans were stored"
                msg = f"{self.stuck}; the airspace keeps the old plans"
                raise StorageError(msg) from exc
            logger.warning("replans stored although their commit raised: %s", exc)
        self._apply(changes)
        self._notify()
        return "stored"

    def _settle(self, replans: list[crud.Replan]) -> str:
        """Whether ``replans`` were stored after their commit raised.

        The rows are read with their locks taken: a transaction still holding them (a
        commit whose client is gone) ends first. Without replans nothing of the airspace
        depends on it (``"absent"``).
        """
        if not replans:
            return "absent"
        ids = [r.operation_id for r in replans]
        try:
            with self._uss._commit.locked(), self._uss.session() as s:
                q = (
                    select(OperationRow.id, OperationRow.trajectory_version)
                    .where(OperationRow.id.in_(ids))
                    .with_for_update()
                )
                held = {str(i): int(v) for i, v in s.execute(q)}
                s.rollback()
        except Exception:
            logger.exception("cannot tell whether replans were stored")
            return "unknown"
        if all(held.get(r.operation_id) == r.old_version + 1 for r in replans):
            return "stored"
        if all(held.get(r.operation_id) == r.old_version for r in replans):
            return "absent"
        return "unknown"

    def _apply(self, changes: Iterable[Change]) -> None:
        """Swap the stored changes into the airspace, in the order they were planned."""
        air = self._uss.airspace
        for c in changes:
            if not c.answer.changed:
                continue
            a, op = c.answer, c.flight.row.id
            try:
                if a.outcome == "cancelled":  # (it does not take off: forgotten)
                    air.release(op)
                    self._uss.quotas.ended(op)
                else:
                    air.replace(
                        op, a.trajectory, since=a.since, rejoin=a.rejoined, through=a.left_zones
                    )
                    self._uss.quotas.moved(op, a.trajectory.t_end)
            except BaseException:
                self.stuck = f"operation {c.flight.row.id}'s stored replan did not go in"
                logger.exception(self.stuck)
                raise

    def _notify(self) -> None:
        with self.changed:
            self.generation += 1
            self.changed.notify_all()

    def note(self, notes: list[crud.Note]) -> None:
        """Record in-flight events that change no trajectory (durable on return)."""
        with self._uss._commit.writing() as s:
            crud.add_notes(s, notes=notes)
        self._notify()

    def wait(self, generation: int, timeout: float) -> int:
        """Wait until events newer than ``generation`` are stored (or ``timeout`` s)."""
        with self.changed:
            if self.generation == generation:
                self.changed.wait(timeout)
            return self.generation


def _holds(air: CompiledAirspace, op: str, trajectory: Trajectory) -> bool:
    """Whether ``air`` holds ``op`` with ``trajectory``."""
    held = air.trajectories().get(op)
    return (
        held is not None
        and held.t0 == trajectory.t0
        and np.array_equal(held.vertices, trajectory.vertices)
        and np.array_equal(held.ground_flags, trajectory.ground_flags)
    )


def _proposed(change: Change) -> OperationRow:
    """The row ``change`` would store (not stored): what the DSS is shown before it is."""
    row, tr = change.flight.row, change.answer.trajectory
    to_state = change.notes[-1].to_state if change.notes else None
    return OperationRow(
        id=row.id,
        operator_id=row.operator_id,
        priority=row.priority,
        state=to_state or row.state,
        trajectory_version=row.trajectory_version + 1,
        t0=tr.t0,
        t_end=tr.t_end,
        vertices=tr.vertices.tolist(),
        ground=tr.ground_flags.astype(int).tolist(),
    )


def _replan_row(change: Change, now: int) -> crud.Replan:
    answer = change.answer
    tr = answer.trajectory
    visits = [
        {"group": v.group, "vertex": v.vertex, "arrival": v.arrival, "departure": v.departure}
        for v in answer.visits
    ]
    route = crud.Route(tr.t0, tr.vertices.tolist(), tr.ground_flags.astype(int).tolist(), visits)
    return crud.Replan(
        change.flight.row.id,
        change.flight.row.trajectory_version,
        route,
        answer.outcome,
        answer.since,
        now,
        change.cause,
        answer.reason,
        answer.landing,
        answer.rejoined,
    )


def history_of(operation_id: str, versions: list[Any]) -> History:
    """The library's history of an operation from its stored versions (rows, oldest first).

    Stored versions count from 1, the library's from 0.
    """
    return History(
        operation_id,
        tuple(
            Version(
                v.version - 1,
                v.outcome,
                Trajectory(v.t0, v.vertices, v.ground),
                tuple(
                    Visit(x["group"], x["vertex"], x["arrival"], x["departure"]) for x in v.visits
                ),
                v.t0 if v.since is None else v.since,
                v.landing,
                v.reason,
                bool(v.rejoined),
            )
            for v in versions
        ),
    )
