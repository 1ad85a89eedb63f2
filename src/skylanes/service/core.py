"""The facade the routers call: one USS over one airspace and one database; no HTTP here.

How it stays correct (one allocation at a time, decided beside the searches, durable
before it is answered) is told in :mod:`skylanes.service`. The parts live beside this
module, each with its own locks: :mod:`~skylanes.service._overlay` (the airspace, its
lock, and the allocations decided but not yet applied), :mod:`~skylanes.service._commit`
(the group commit of new operations), :mod:`~skylanes.service._startup` (fingerprint,
rebuild, warm-up) and :mod:`~skylanes.service._time` (steps and instants).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import uuid
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sqlalchemy import select
from sqlalchemy.exc import OperationalError, SQLAlchemyError

from skylanes.delivery import DeliveryRequest, plan_delivery
from skylanes.errors import (
    AllocationError,
    DatabaseInUseError,
    DssUnavailableError,
    ForbiddenError,
    InvalidRequestError,
    LaggingError,
    MissingIntentsError,
    ServiceStateError,
    StorageError,
    TransitionError,
    UnknownOperationError,
)
from skylanes.planners.fast import WorkBudget, fast_plan
from skylanes.planners.validate import validate_path
from skylanes.plans import Rejection, RejectionReason
from skylanes.service import crud
from skylanes.service._actor import Actor
from skylanes.service._commit import UNKNOWN, GroupCommit
from skylanes.service._dss import REGISTER_ATTEMPTS, Coordinator, refused
from skylanes.service._inflight import InFlight
from skylanes.service._occupancy import Uses, uses_between
from skylanes.service._overlay import FITS, MAX_UNAPPLIED, MEETS_AIRSPACE, MEETS_OVERLAY, Overlay
from skylanes.service._preempt import allowed_priority, answer_preempting
from skylanes.service._quota import Quotas
from skylanes.service._rejection import UssRejection
from skylanes.service._replica import Replica
from skylanes.service._slots import PlannerSlots, Ticket
from skylanes.service._startup import check_meta, rebuild, warm_up
from skylanes.service._time import StepClock, utcnow
from skylanes.service._writer import WriterLock
from skylanes.service._zones import ZoneBook
from skylanes.service.db import OperationRow
from skylanes.service.metrics import ServiceMetrics
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    import datetime as dt
    from collections.abc import Callable, Iterator, Sequence

    from sqlalchemy.engine import Engine
    from sqlalchemy.orm import Session, sessionmaker

    from skylanes.airspace import CompiledAirspace
    from skylanes.graph.unit import UnitGraph
    from skylanes.plans import Conflict, Plan
    from skylanes.requests import GroupRequest
    from skylanes.service._locks import SharedLock
    from skylanes.service.settings import ServiceSettings

__all__ = [
    "FITS",
    "MAX_UNAPPLIED",
    "MEETS_AIRSPACE",
    "MEETS_OVERLAY",
    "REDRAFTS",
    "Actor",
    "KeyRecord",
    "ServiceStateError",
    "StorageError",
    "TransitionError",
    "Uss",
    "UssRejection",
]

logger = logging.getLogger(__name__)

TRANSITIONS: dict[str, tuple[str, ...]] = {
    "accepted": ("activated", "ended"),
    "activated": ("ended",),
    "nonconforming": ("ended",),
    "contingent": ("ended",),
    "ended": (),
}


def _nothing_passable(_priority: int) -> tuple[str, ...]:
    return ()


def _ending(t0: int, t_end: int, now: int, actor_id: int) -> crud.Change:
    """Ending an operation that departs at ``t0`` and arrives at ``t_end`` in step ``now``.

    Examples
    --------
    >>> [(c.end_reason, c.held_until) for c in (_ending(20, 30, n, 1) for n in (10, 25, 30))]
    [('cancelled', 20), ('ended_early', 26), ('completed', 30)]
    """
    if now < t0:
        return crud.Change("ended", now, actor_id, "cancelled", held_until=t0)
    if now >= t_end:
        return crud.Change("ended", t_end, actor_id, "completed", held_until=t_end)
    return crud.Change("ended", now, actor_id, "ended_early", held_until=now + 1)


@dataclass(frozen=True)
class KeyRecord:
    """What authentication needs of an operator."""

    id: int
    name: str
    role: str
    key_hash: str
    disabled: bool


KEY_CACHE_SECONDS = 5.0
REPLANS_AFTER_LOST = 2
"""Plans made again of a request refused for meeting an approval that was then refused."""
LOST_WAIT_S = 2.0
"""How long a refusal waits for the outcome of the approval it met (see ``_met_a_lost``)."""
REDRAFTS = 2
"""Drafts made again, each once the allocations it met are applied, before planning alone."""


@contextlib.contextmanager
def _start_failures() -> Iterator[None]:
    """A connection to the database lost while the server starts: a storage error."""
    try:
        yield
    except OperationalError as exc:
        one_line = " ".join(str(exc.orig).split())
        msg = f"the database failed while the server started ({one_line}); start it again"
        raise StorageError(msg) from exc


@dataclass
class _Job:
    """One request to answer: how to plan it, and what to store with it."""

    kind: str
    op: str
    run: Callable[[], Plan | Rejection]
    """Plans and allocates (holding the airspace alone)."""
    request: dict[str, Any]
    departure: int | None = None
    case: list[int | None] | None = None
    draft: Callable[[], Plan | Rejection] | None = None
    """Plans without allocating (beside other searches), if the kind allows it."""
    ticket: Ticket | None = None
    """A planner slot awaited already (else the first draft waits for one here)."""
    priority: int = 0
    plan_on: Callable[[CompiledAirspace], Plan | Rejection] | None = None
    """Plans without allocating on the airspace given (a request that may preempt)."""


class Uss:
    """The airspace of one USS over one flight graph, kept in step with storage.

    Parameters
    ----------
    settings
        The service settings.
    unit
        The flight graph.
    engine, sessions
        Storage (see :func:`skylanes.service.db.make_engine`).
    clock
        Returns the current time (aware, UTC); tests pass a fake one.
    """

    def __init__(
        self,
        settings: ServiceSettings,
        unit: UnitGraph,
        engine: Engine,
        sessions: sessionmaker[Any],
        *,
        clock: Callable[[], dt.datetime] | None = None,
    ) -> None:
        self.settings = settings
        self.unit = unit
        self.engine = engine
        self.sessions = sessions
        self.clock = clock or utcnow
        self.metrics = ServiceMetrics()
        sqlite = engine.url.get_backend_name() == "sqlite"
        self.planners = PlannerSlots(
            settings.planning_threads,
            queue=settings.planning_queue,
            retry_after=settings.retry_after_seconds,
        )
        """The planner slots (routes await one before they take a thread)."""
        self._keys: dict[str, tuple[float, KeyRecord]] = {}
        self._key_generation = 0
        self._keys_lock = threading.Lock()
        self._pending: dict[str, int] = {}  # approved, not yet committed: operation -> operator
        self._landings = threading.Lock()
        self._next_landing: int | None = None  # the next arrival to record (None: none)
        self._landings_known = False  # whether _next_landing was looked up
        # coordination through a DSS (dss_base_url), and the zones of peers' intents a
        # priority may plan through: both set by the app
        self.dss: Coordinator | None = None
        self.passable: Callable[[int], tuple[str, ...]] = _nothing_passable
        self.quotas = Quotas(
            max_live=settings.max_live_operations_per_operator,
            rate=settings.operator_requests_per_second,
            burst=settings.operator_burst,
            step_seconds=settings.step_seconds,
        )
        shared = engine.url.get_backend_name() == "postgresql"
        self.replica: Replica | None = Replica(self) if shared else None
        """The shared log of changes, with PostgreSQL (several servers on one database)."""
        if self.replica is not None:
            self.metrics.log_behind.set_function(lambda: self.lag()[0])
            self.metrics.log_lag.set_function(lambda: self.lag()[1])
        # one server per SQLite database, taken before anything
        self.writer = WriterLock(engine, shared=shared)
        self._commit = GroupCommit(
            sessions,
            read_proves_absence=sqlite,
            guard=self._guard,
            record=None if self.replica is None else self._record_new,
        )
        try:
            with _start_failures():
                with self._phase("storage"):
                    self.epoch: dt.datetime = check_meta(sessions, unit, settings, self.clock)
                self.steps = StepClock(self.epoch, settings.step_seconds, self.clock)
                with self._phase("rebuild"):
                    if self.replica is not None:
                        self.replica.position()
                    air = rebuild(sessions, unit, settings, self.now_step())
                    with sessions() as s:
                        self.quotas.load(crud.live_owners(s, now=air.now))
                self._overlay = Overlay(air, self.now_step, self.metrics)
                self.inflight = InFlight(self)
                """Replans, their versions and their events."""
                self.zones = ZoneBook(self)
                """The zones in force (stored, in the airspace after the operations)."""
                self.zones.restore()
                with self._phase("warm_up"):
                    self.warm_up()
        except BaseException:
            self.writer.release()
            raise

    def warm_up(self) -> None:
        """Load the compiled kernels and make the planners' bitmap, before serving.

        The first call of each kernel in a process loads it from numba's cache (and the
        first of all loads numba's own machinery), made here on a scratch airspace, so
        that it does not fall on the first requests; nothing of it reaches the airspace
        or storage. The bitmap is made now so that its pages are written before the
        planners read it (fresh pages are slow to fault in on a VM, and a large map's
        bitmap is many MB).
        """
        warm_up(self.unit, self.settings)
        with self.lock.shared():
            self.airspace.bitmap()

    @contextlib.contextmanager
    def _phase(self, name: str) -> Iterator[None]:
        """Time a phase of the start-up (the ``skylanes_startup_seconds`` metric, logged)."""
        t0 = time.perf_counter()
        yield
        took = time.perf_counter() - t0
        self.metrics.startup.labels(name).set(took)
        logger.info("start-up: %s took %.3f s", name, took)

    # -- the parts -------------------------------------------------------------------------
    @property
    def airspace(self) -> CompiledAirspace:
        """The airspace (read it holding :attr:`lock` shared, change it holding it alone)."""
        return self._overlay.airspace

    @property
    def lock(self) -> SharedLock:
        """The airspace's lock."""
        return self._overlay.lock

    @property
    def _decide(self) -> threading.Lock:
        """The overlay's decision lock."""
        return self._overlay.decide_lock

    @property
    def operations_in_airspace(self) -> int:
        """Operations holding resources, decided ones not yet applied included."""
        return self._overlay.operations_held

    @contextlib.contextmanager
    def _alone(self) -> Iterator[int]:
        """Hold the airspace alone, everything decided applied (yields the present).

        With several servers on one database, the changes the others committed are
        applied first.
        """
        if self.replica is None:
            with self._overlay.alone() as now:
                yield now
            return
        with self.replica.catching_up():
            changes = self.replica.read()  # (the database is asked before, not alone)
            with self._overlay.alone() as now:
                self.replica.catch_up(changes)
                yield now

    def sync(self) -> None:
        """Apply the changes other servers committed (several servers on one database).

        The airspace is taken alone only if another server changed it: the log is read
        first, the searches in progress going on meanwhile.
        """
        if self.replica is None:
            with self._alone():
                pass
            return
        with self.replica.catching_up():
            changes = self.replica.read()
            if changes is None:  # (not read, logged: not read again outside the airspace)
                return
            if not changes.need_airspace:
                self.replica.catch_up(changes)  # (this server's own changes: nothing to apply)
                return
            with self._overlay.alone():
                self.replica.catch_up(changes)

    def _guard(self, session: Session, rows: list[dict[str, Any]]) -> dict[str, Conflict]:
        """The group commit's guard: the writer lock held, and the rows that still fit."""
        self.writer.check(session)
        if self.replica is None:
            return {}
        claims = [(v["id"], Trajectory(v["t0"], v["vertices"], v["ground"])) for v in rows]
        return self.replica.guard(session, claims)

    def _record_new(self, session: Session, ids: list[str]) -> None:
        assert self.replica is not None
        self.replica.record(session, "op", ids)

    def log_guard(
        self,
        session: Session,
        kind: str,
        ids: list[str],
        claims: list[tuple[str, Trajectory]] | None = None,
        *,
        strict: bool = False,
        replanned: Sequence[str] = (),
    ) -> None:
        """Order a change of the airspace after the others' and log it (several servers).

        Called in the change's transaction before it writes. Does nothing with SQLite.
        ``replanned``: operations given new trajectories in the same transaction as a
        change of another ``kind`` (a zone's reroutes), logged as a ``replan`` change
        beside it, so that the other servers check their commits against them too.

        Raises
        ------
        StaleAirspaceError
            A new trajectory of ``claims`` meets another server's change committed
            meanwhile, or (``strict``) another server changed the airspace at all.
        """
        if self.replica is None:
            return
        lost = self.replica.guard(session, claims or [], strict=strict)
        if lost:
            from skylanes.errors import StaleAirspaceError

            op, conflict = next(iter(lost.items()))
            msg = (
                f"another server's change meets the new trajectory of {op} "
                f"({conflict.describe()}); try again"
            )
            raise StaleAirspaceError(msg)
        self.replica.record(session, kind, ids)
        if replanned:
            self.replica.record(session, "replan", list(replanned))

    def log_settled(self, session: Session) -> None:
        """Wait in ``session`` until no transaction holds the log's lock (several servers).

        Called before storage is read to tell whether a change whose commit raised was
        stored: such a commit may still be in flight on the database server, its client
        gone, and it holds the lock until it ends. Once the lock is taken here it has
        ended, committed or not, so the read that follows tells. Does nothing with
        SQLite (this process is its only writer).
        """
        if self.replica is not None:
            self.replica.wait_for_writers(session)

    def lag(self) -> tuple[int, float]:
        """How far behind the shared log this server is: ``(changes, seconds)``."""
        if self.replica is None:
            return 0, 0.0
        return self.replica.behind, self.replica.lag_seconds()

    @property
    def lagging(self) -> bool:
        """Whether it is too far behind the shared log to approve (``max_lag_s``)."""
        return self.lag()[1] > self.settings.max_lag_s

    def _store(self, values: dict[str, Any]) -> OperationRow:
        """Commit a new operation's row (the group commit); durable on return."""
        return self._commit.store(values)

    # -- time ------------------------------------------------------------------------------
    def now_step(self) -> int:
        """The step the present instant falls in."""
        return self.steps.now_step()

    def step_time(self, step: int) -> str:
        """ISO 8601 UTC start of ``step``."""
        return self.steps.step_time(step)

    def to_step(self, value: int | dt.datetime, *, round_up: bool) -> int:
        """A step from a step number or an instant (up for departures, down for deadlines)."""
        return self.steps.to_step(value, round_up=round_up)

    def stamp(self, step: int) -> dict[str, Any]:
        """``{"step": ..., "time": ...}`` for responses."""
        return self.steps.stamp(step)

    def _check_lead(self, step: int, now: int, what: str) -> None:
        if step <= now:  # the present step has begun: it is not free to plan any more
            msg = f"{what} (step {step}) is not in the future (now is step {now})"
            raise InvalidRequestError(msg)
        if step > now + self.settings.max_lead_steps:
            msg = (
                f"{what} (step {step}) is more than {self.settings.max_lead_steps} steps "
                f"ahead (now is step {now})"
            )
            raise InvalidRequestError(msg)

    # -- planning --------------------------------------------------------------------------
    def work_budget(self) -> WorkBudget:
        """A new request's work budget (``max_search_labels``, ``max_search_mib``)."""
        return WorkBudget(self.settings.max_search_labels, self.settings.max_search_mib << 20)

    def submit_path(
        self,
        actor: Actor,
        *,
        departure: int,
        vertices: list[int],
        ground: list[bool] | None,
        request: dict[str, Any],
    ) -> OperationRow | UssRejection:
        """VALIDATE_PATH: approve and store an operator's trajectory, or reject it."""
        trajectory = Trajectory(departure, vertices, ground)
        if trajectory.ground_flags.all():  # (a single vertex has no step at all)
            msg = "a path must fly at least one step: this one holds no airspace"
            raise InvalidRequestError(msg)
        op = str(uuid.uuid4())

        def run() -> Plan | Rejection:
            return validate_path(self.airspace, op, trajectory, allocate=True)

        return self._submit(actor, _Job("path", op, run, request, departure=departure))

    def submit_groups(
        self,
        actor: Actor,
        *,
        build: Callable[[str, int], GroupRequest],
        request: dict[str, Any],
        ticket: Ticket | None = None,
    ) -> OperationRow | UssRejection:
        """UTM_COMPUTE_PATH with the fast planner; ``build(op_id, now)`` makes the request.

        ``ticket``: a planner slot awaited already, used by the first draft (and given
        back after it); without one, the first draft waits for a slot in this thread.
        Every search of the request spends one :meth:`work_budget`. A ``priority`` in
        ``request`` above 0 (at most the operator's ``max_priority``, else
        :class:`ForbiddenError`) may preempt (:mod:`skylanes.service._preempt`).
        """
        priority = int(request.get("priority") or 0)
        allowed_priority(self, actor, priority)
        op = str(uuid.uuid4())
        semantics = self.settings.semantics
        horizon = self.settings.default_horizon_steps
        budget = self.work_budget()

        def plan(*, allocate: bool, on: CompiledAirspace | None = None) -> Plan | Rejection:
            now = max(self.now_step(), self.airspace.now)  # (the airspace may lag a little)
            group_request = build(op, now)
            self._check_lead(group_request.earliest_departure, now, "earliest departure")
            cap = self.settings.max_horizon_steps
            if group_request.horizon is not None and group_request.horizon > cap:
                msg = f"horizon_steps {group_request.horizon} is over this USS's limit of {cap}"
                raise InvalidRequestError(msg)
            return fast_plan(
                self.airspace if on is None else on,
                group_request,
                semantics=semantics,
                default_horizon=horizon,
                allocate=allocate,
                clocks=self.settings.clocks,
                budget=budget,
            )

        job = _Job("groups", op, lambda: plan(allocate=True), request, ticket=ticket)
        job.draft = lambda: plan(allocate=False)
        if priority:
            job.priority = priority
            job.plan_on = lambda air: plan(allocate=False, on=air)
        return self._submit(actor, job)

    def submit_delivery(
        self,
        actor: Actor,
        *,
        build: Callable[[str, int], DeliveryRequest],
        request: dict[str, Any],
    ) -> OperationRow | UssRejection:
        """The UAS-ECDS delivery: the paper's four cases in order, planned with ``fast``.

        Its searches share one :meth:`work_budget` (the route holds a planner slot for
        the whole of it).
        """
        op = str(uuid.uuid4())
        semantics = self.settings.semantics
        horizon = self.settings.default_horizon_steps
        case: list[int | None] = [None]
        budget = self.work_budget()

        def planner(a: CompiledAirspace, r: GroupRequest) -> Plan | Rejection:
            return fast_plan(
                a,
                r,
                semantics=semantics,
                default_horizon=horizon,
                clocks=self.settings.clocks,
                budget=budget,
            )

        def run() -> Plan | Rejection:
            delivery = build(op, self.airspace.now)
            self._check_lead(delivery.earliest_departure, self.airspace.now, "earliest departure")
            result = plan_delivery(self.airspace, delivery, planner, allocate=True)
            case[0] = result.case
            return result.answer

        return self._submit(actor, _Job("delivery", op, run, request, case=case))

    def _submit(self, actor: Actor, job: _Job) -> OperationRow | UssRejection:
        """Answer a request: ``job.run()`` plans and allocates, alone.

        With ``job.draft`` (plans without allocating), the request is first planned beside
        others, holding the lock shared; then the plan is decided (allocated in the overlay
        if it still fits), or made again with ``run()``, alone, if it does not. A rejection
        made on the shared airspace stands.
        """
        if self.writer.lost:
            msg = "this server lost the database's writer lock: it approves nothing more"
            raise DatabaseInUseError(msg)
        if self.lagging:
            behind, seconds = self.lag()
            msg = (
                f"this server is {seconds:.1f} s behind the shared log of changes "
                f"({behind} not applied): it approves nothing until it catches up"
            )
            raise LaggingError(msg)
        self.inflight.check_not_stuck()
        with self.quotas.slot(actor.id, self.now_step()) as ticket:  # (429 past the limit)
            row = self._answer(actor, job)
            if not isinstance(row, UssRejection):
                self.quotas.keep(ticket, job.op, row.t_end)
            return row

    def _answer(self, actor: Actor, job: _Job) -> OperationRow | UssRejection:
        """:meth:`_submit` within the operator's quota.

        With several servers on one database, an approval that another server's change
        beat at its commit is planned again on the airspace with that change (twice at
        most), as one server would have planned around it; then it is refused, naming
        the conflict. A request above priority 0 may preempt (:mod:`._preempt`).
        """
        if job.plan_on is not None:
            return self._answer_preempting(actor, job)
        attempt, missing = 0, 0
        beaten: AllocationError | None = None  # (the change that beat the last commit)
        while True:
            if self.dss is not None:
                self._learn()  # (the peers' intents in force before planning)
            answer = self._plan_again(actor, job, beaten)
            if isinstance(answer, UssRejection):
                return answer
            if not answer.approved:
                rejection = self._rejection(actor, job.kind, answer)  # type: ignore[arg-type]
                self.metrics.rejections.labels(job.kind, rejection.reason).inc()
                return rejection
            try:
                values, registered = self._registered(actor, job, answer)  # type: ignore[arg-type]
            except MissingIntentsError as exc:  # (put in force, then planned again around them)
                assert self.dss is not None
                self.dss.take_missing(exc.missing)
                missing += 1
                if missing >= REGISTER_ATTEMPTS:
                    raise refused(exc) from exc
                continue
            try:
                row = self._stored_registered(values, registered=registered)
            except AllocationError as lost:  # another server's change took its space first
                self.sync()  # (planned again, and the next requests, with it)
                beaten = lost
                if attempt < REPLANS_AFTER_LOST:
                    attempt += 1
                    continue
                rejection = self._met(actor, job.kind, job.op, lost.conflict)  # type: ignore[arg-type]
                self.metrics.rejections.labels(job.kind, rejection.reason).inc()
                return rejection
            break
        if registered and self.dss is not None:
            self.dss.stored(row.id)  # (its subscribers hear of it)
        with self._landings:
            if self._next_landing is None or row.t_end < self._next_landing:
                self._next_landing = row.t_end  # (still to be looked up, if not known)
        self.metrics.approvals.labels(job.kind).inc()
        self.metrics.in_airspace.set(self.operations_in_airspace)
        return row

    def _learn(self) -> None:
        """With a DSS: the peers' intents over the map in force, ours in agreement.

        Raises
        ------
        DssUnavailableError
            The DSS or a peer could not be reached (unless ``dss_local_only``).
        """
        assert self.dss is not None
        try:
            self.dss.learn()
        except DssUnavailableError:
            if not self.dss.local_only:
                raise
            logger.warning("the DSS cannot be reached: planning on what is known here")
        self.dss.sync_quietly()  # (our operations that the peers' intents rerouted)

    def _answer_preempting(self, actor: Actor, job: _Job) -> OperationRow | UssRejection:
        """A request that may preempt (:mod:`._preempt`), registered before it is stored.

        With a DSS, the new operation's reference is created once it is decided and
        before anything is stored: a 409 naming intents not known here puts them in
        force and the request is decided again around them (what is answered is what is
        stored and registered); a DSS that refuses leaves what it would have preempted
        as it was. The preempted operations' references follow once stored
        (:meth:`announce`).
        """
        assert job.plan_on is not None
        missing = 0
        while True:
            if self.dss is not None:
                self._learn()
            try:
                with self._planner_slot(job):
                    t0 = time.perf_counter()
                    preempting = answer_preempting(self, actor, job, job.plan_on, job.priority)
                    self.metrics.planning.labels(job.kind).observe(time.perf_counter() - t0)
            except MissingIntentsError as exc:  # (put in force, then decided again)
                assert self.dss is not None
                self.dss.take_missing(exc.missing)
                missing += 1
                if missing >= REGISTER_ATTEMPTS:
                    raise refused(exc) from exc
                continue
            break
        if self.dss is not None and not isinstance(preempting, UssRejection):
            self.dss.stored(preempting.id)  # (its subscribers hear of it)
            self.announce()  # (the references of those it preempted)
        return preempting

    def _registered(self, actor: Actor, job: _Job, plan: Plan) -> tuple[dict[str, Any], bool]:
        """The row of an approved plan, and whether the DSS took its reference.

        Whatever is raised (:class:`~skylanes.errors.MissingIntentsError` too), the plan's
        allocation is given back: it will never be stored.
        """
        try:
            values = self._values(actor, job, plan)
            return values, self._register(values)
        except BaseException:
            self._pending.pop(job.op, None)
            self._overlay.release(job.op)  # allocated, never to be stored
            raise

    def _stored_registered(self, values: dict[str, Any], *, registered: bool) -> OperationRow:
        """:meth:`_stored`; a registered reference whose commit failed is deleted again."""
        try:
            return self._stored(values)
        except BaseException:
            if registered and self.dss is not None:  # (no reference without operation)
                self.dss.unstored(values["id"])
            raise

    def announce(self) -> None:
        """With a DSS: our references brought up to what storage holds, subscribers told.

        Every change of one of our operations' trajectory or state calls it once stored,
        with no lock held and before the change is answered, so that a peer plans
        against the extents we fly (docs/f3548.md). A DSS that cannot be reached is
        logged; the references are brought up again by the next call (the monitor's
        each step, every approval, every peer notification).
        """
        if self.dss is not None:
            self.dss.sync_quietly()

    def peer_zones_below(self, priority: int) -> tuple[str, ...]:
        """The zones of peers' intents a request of ``priority`` may be planned through.

        Those of Accepted intents of a lower priority (``F3548Desk.passable``).
        """
        return self.passable(priority)

    def _register(self, values: dict[str, Any]) -> bool:
        """With a DSS: the reference of an approved operation, created before it is stored."""
        return self.dss is not None and self.dss.register(values)

    def _plan_again(
        self, actor: Actor, job: _Job, beaten: AllocationError | None
    ) -> Plan | Rejection | UssRejection:
        """:meth:`_plan`, after a commit that ``beaten`` (another server's change) beat.

        A request valid when asked whose departure passed while it was stored is then
        refused, naming the conflict its commit met.
        """
        try:
            return self._plan(actor, job)
        except InvalidRequestError:
            if beaten is None:
                raise
            rejection = self._met(actor, job.kind, job.op, beaten.conflict)  # type: ignore[arg-type]
            self.metrics.rejections.labels(job.kind, rejection.reason).inc()
            return rejection

    def _plan(self, actor: Actor, job: _Job) -> Plan | Rejection:
        """Plan ``job`` (drafted beside others, else alone), allocated if approved."""
        spent = 0.0
        for _ in range(REPLANS_AFTER_LOST + 1):
            drafted, took = self._drafted(actor, job) if job.draft is not None else (None, 0.0)
            spent += took
            if drafted is None:
                answer, alone = self._planned_alone(actor, job)
                spent += alone
            else:
                answer = drafted
            if answer.approved or not self._met_a_lost(answer):  # type: ignore[arg-type]
                break
        self.metrics.planning.labels(job.kind).observe(spent)
        return answer

    def _drafted(self, actor: Actor, job: _Job) -> tuple[Plan | Rejection | None, float]:
        """Draft beside other searches and decide; ``None`` if it must be planned alone."""
        assert job.draft is not None
        spent = 0.0
        for _ in range(REDRAFTS + 1):
            applied = self._overlay.applied
            try:
                answer, verdict, took = self._draft_once(actor, job)
            finally:  # whatever the draft did (a 422 too), the overlay may go in now
                self._overlay.apply_if_free()
            spent += took
            if verdict == FITS:
                return answer, spent
            self.metrics.replans.inc()
            # it met an allocation made meanwhile: plan again. One decided but not applied
            # yet: draft again once it is applied (without holding up the searches in
            # progress, as waiting for the lock alone would)
            if verdict != MEETS_OVERLAY or not self._overlay.await_applied(applied):
                break
        return None, spent

    def _draft_once(self, actor: Actor, job: _Job) -> tuple[Plan | Rejection, int, float]:
        """Draft holding the airspace shared, then decide: ``(answer, verdict, seconds)``."""
        assert job.draft is not None
        with self._planner_slot(job) as free_slot, self.lock.shared():
            t0 = time.perf_counter()
            try:
                answer = job.draft()
            finally:  # planned: the next request may plan while this one is decided
                free_slot()
            verdict = FITS
            if answer.approved:
                verdict = self._overlay.decide(job.op, answer.trajectory)  # type: ignore[union-attr]
                if verdict == FITS:
                    self._pending[job.op] = actor.id
            return answer, verdict, time.perf_counter() - t0

    def _planned_alone(self, actor: Actor, job: _Job) -> tuple[Plan | Rejection, float]:
        """Plan and allocate holding the airspace alone, with everything decided applied."""
        with self._alone() as now:
            if job.departure is not None:
                self._check_lead(job.departure, now, "departure")
            t0 = time.perf_counter()
            answer = job.run()
            spent = time.perf_counter() - t0
            if answer.approved:
                self._pending[job.op] = actor.id
        return answer, spent

    @staticmethod
    def _values(actor: Actor, job: _Job, plan: Plan) -> dict[str, Any]:
        """The row of an approved plan."""
        tr = plan.trajectory
        visits = [
            {"group": v.group, "vertex": v.vertex, "arrival": v.arrival, "departure": v.departure}
            for v in plan.visits
        ]
        return crud.operation_values(
            operation_id=job.op,
            operator_id=actor.id,
            kind=job.kind,
            route=crud.Route(
                tr.t0, tr.vertices.tolist(), tr.ground_flags.astype(int).tolist(), visits
            ),
            request=job.request,
            delivery_case=None if job.case is None else job.case[0],
        )

    def _stored(self, values: dict[str, Any]) -> OperationRow:
        """Commit an approved operation (allocated already); release it if not stored.

        The commit runs outside the lock, so the next request plans while this one is
        written; nobody hears of the approval before the commit returns. A commit can
        succeed and still raise (a connection lost during ``COMMIT``): only an operation
        proved not stored gives its resources back. When storage cannot tell, they stay
        held until it can (settled before a later commit), and the request fails.
        """
        op = values["id"]
        for absent in self._commit.settle_unsettled() if self._commit.unsettled else ():
            self._overlay.release(absent)
            self.quotas.ended(absent)
        try:
            return self._commit.store(values)
        except (DatabaseInUseError, AllocationError):  # refused before anything was written
            self._overlay.release(op)
            if self.replica is not None:
                self.replica.forget(op)
            raise
        except BaseException as exc:
            outcome, stored = self._commit.settle(values)
            if stored is not None:
                logger.warning("operation %s was stored although its commit raised", op)
                return stored
            if outcome == UNKNOWN:  # held, so it counts against its operator's quota
                self.quotas.hold(values["operator_id"], op, values["t_end"])
                msg = (
                    f"storing operation {op} failed, and storage cannot tell yet whether it "
                    "was stored: its airspace stays held until it can"
                )
                raise StorageError(msg) from exc
            self._overlay.release(op)
            raise
        finally:
            self._pending.pop(op, None)

    @contextlib.contextmanager
    def _planner_slot(self, job: _Job) -> Iterator[Callable[[], None]]:
        """Hold one of the ``planning_threads`` slots; the yielded ``free()`` ends it early.

        The job's ticket, if it still holds one (awaited by the route), is that slot;
        otherwise this thread waits for one.
        """
        ticket = job.ticket if job.ticket is not None and job.ticket.held else None
        if ticket is None:
            ticket = self.planners.acquire()
        try:
            yield ticket.free
        finally:
            ticket.free()

    def _met_a_lost(self, answer: Rejection) -> bool:
        """Whether ``answer`` met an approval of this server that another's change then beat.

        With several servers on one database, an approval decided here may still be
        refused at its commit; a request refused for meeting it waits for that outcome,
        and is planned again if it was refused (its conflict was never real).
        """
        holder = None if answer.conflict is None else answer.conflict.holder
        if self.replica is None or not holder or holder not in self._pending:
            return False
        deadline = time.monotonic() + LOST_WAIT_S
        while holder in self._pending and time.monotonic() < deadline:
            time.sleep(0.002)
        if holder in self._pending:
            return False
        return (
            holder not in self.airspace.trajectories() and holder not in self._overlay.operations
        )

    def _met(self, actor: Actor, kind: str, op: str, c: Conflict) -> UssRejection:
        """The rejection of an approval that met another server's change at its commit."""
        if c.zone is not None:
            return UssRejection(
                kind, RejectionReason.ZONE.value, c.describe(), None, c.zone, (c.zone,)
            )
        reason = RejectionReason.CONFLICT
        return self._rejection(actor, kind, Rejection(op, reason, c.describe(), conflict=c))

    def _rejection(self, actor: Actor, kind: str, answer: Rejection) -> UssRejection:
        conflict = None
        if answer.zone is not None:  # (a zone is held by no operation: nobody to name)
            return UssRejection(
                kind, str(answer.reason.value), answer.message, None, answer.zone, answer.zones
            )
        if answer.conflict is not None:
            c = answer.conflict
            owner = self._pending.get(c.holder)
            if owner is None:
                with self.sessions() as s:
                    holder = crud.get_operation(s, operation_id=c.holder)
                owner = None if holder is None else holder.operator_id
            own = owner == actor.id
            conflict = {
                **self.stamp(c.step),
                "resource": c.resource,
                "blocking_resource": c.blocking_resource,
                "held_by_same_operator": own,
                "holder_operation": c.holder if own else None,
            }
            whose = "one of yours" if own else "another operator's"
            message = (
                f"rejected: resource {c.resource} at step {c.step} conflicts with resource "
                f"{c.blocking_resource}, held by an operation of {whose}"
            )
            return UssRejection(kind, str(answer.reason.value), message, conflict)
        return UssRejection(kind, str(answer.reason.value), answer.message, conflict)

    # -- life cycle ------------------------------------------------------------------------
    def complete_landed(self) -> None:
        """Record as ended (``completed``, at its arrival step) every operation that landed.

        An operation moves to ``ended`` by itself at its arrival step; it is recorded
        lazily, before anything reads or changes operations, so that every reader sees
        it. A check costs nothing until the next arrival is due.
        """
        with self._landings:
            now = self.now_step()
            due = self._next_landing
            if self._landings_known and (due is None or now < due):
                return
            with self._commit.writing() as s:
                self._next_landing = crud.complete_landed(s, now=now)
            self._landings_known = True

    def forget_landing(self) -> None:
        """Look the next arrival up again (a replan moved one)."""
        with self._landings:
            self._landings_known = False

    def may_read(self, actor: Actor, operator_id: int) -> bool:
        """Whether ``actor`` may read an operation of ``operator_id``: its own; an admin all."""
        return operator_id == actor.id or actor.is_admin

    def get(self, actor: Actor, operation_id: str) -> OperationRow | None:
        """The operation if ``actor`` may read it (its own; an admin reads all)."""
        self.complete_landed()
        with self.sessions() as s:
            row = crud.get_operation(s, operation_id=operation_id)
        if row is None or not self.may_read(actor, row.operator_id):
            return None
        return row

    def transition(self, actor: Actor, operation_id: str, state: str) -> OperationRow | None:
        """Move an own operation to ``state``; ending it releases what it still holds.

        Ending records when (the present step), why (``cancelled`` before its departure,
        ``ended_early`` in flight; an operation that arrived is ``completed`` already)
        and which part of the trajectory it held (the steps up to the present one).
        Returns ``None`` when the operation is not one ``actor`` may read.

        Raises
        ------
        TransitionError
            The life cycle does not allow the change.
        ForbiddenError
            The operation is another operator's (an admin reads it, but changes only its
            own).
        """
        self.complete_landed()
        with self._commit.writing() as s:  # (the airspace stays free meanwhile)
            if state == "ended":  # (ordered first: the row is read after the others' changes)
                self.log_guard(s, "end", [operation_id])
            now = max(self.now_step(), self.airspace.now)
            row = crud.get_operation(s, operation_id=operation_id)
            if row is None or not self.may_read(actor, row.operator_id):
                return None
            if row.operator_id != actor.id:
                msg = f"operation {operation_id} is another operator's: an admin only reads it"
                raise ForbiddenError(msg)
            if state not in TRANSITIONS[row.state]:
                msg = f"operation {operation_id} is {row.state}; it cannot become {state}"
                raise TransitionError(msg)
            if state == "activated" and row.t_end <= now:
                msg = f"operation {operation_id} landed at step {row.t_end} (now is step {now})"
                raise TransitionError(msg)
            change = crud.Change(state, now, actor.id)
            if state == "ended":
                change = _ending(row.t0, row.t_end, now, actor.id)
            try:
                row = crud.update_operation_state(s, row=row, change=change)
            except SQLAlchemyError:
                s.rollback()
                if state != "ended" or (stored := self._ended(operation_id)) is None:
                    raise
                logger.warning("operation %s was ended although its commit raised", operation_id)
                row = stored
        if state == "ended":
            self.quotas.ended(operation_id)
            # stored as ended: only now are its resources given back (until then others
            # see them taken). The present step has begun and the drone may be flying it:
            # keep it
            with self._alone() as present, contextlib.suppress(UnknownOperationError):
                self.airspace.release(operation_id, since=present + 1)  # (landed: no-op)
            self.metrics.in_airspace.set(self.operations_in_airspace)
        self.announce()  # (its reference deleted, or its new state told)
        return row

    def _ended(self, operation_id: str) -> OperationRow | None:
        """The row of ``operation_id`` if storage holds it ended, after its commit raised.

        Read with its lock taken, so that a transaction still holding it (a commit whose
        client is gone) ends first; ``None`` when it is not ended or storage cannot tell
        (its airspace then stays held: the safe side).
        """
        try:
            with self.sessions() as s:
                q = select(OperationRow).where(OperationRow.id == operation_id)
                row: OperationRow | None = s.scalars(q.with_for_update()).first()
                if row is None or row.state != "ended":
                    return None
                s.expunge(row)  # (read: kept as it is when the lock is given back)
                s.rollback()
        except SQLAlchemyError:
            logger.exception("cannot tell whether operation %s was ended", operation_id)
            return None
        return row

    def list_operations(self, actor: Actor, where: crud.OperationFilter) -> list[OperationRow]:
        """The operations ``actor`` may read that ``where`` selects (an admin reads all)."""
        self.complete_landed()
        with self.sessions() as s:
            mine = None if actor.is_admin else actor.id
            return list(crud.list_operations(s, operator_id=mine, where=where))

    def events(
        self, actor: Actor, *, operation_id: str | None = None, limit: int = 100, offset: int = 0
    ) -> list[Any] | None:
        """Audit-log events ``actor`` may read: of one operation, or all (admins).

        Returns ``None`` when the operation is not one ``actor`` may read.
        """
        self.complete_landed()
        with self.sessions() as s:
            if operation_id is not None:
                row = crud.get_operation(s, operation_id=operation_id)
                if row is None or not self.may_read(actor, row.operator_id):
                    return None
            mine = None if actor.is_admin else actor.id
            return list(
                crud.list_events(
                    s, operation_id=operation_id, operator_id=mine, limit=limit, offset=offset
                )
            )

    def operator_names(self) -> dict[int, str]:
        """Every operator's name by id."""
        with self.sessions() as s:
            return {r.id: r.name for r in crud.list_operators(s)}

    # -- situational awareness -------------------------------------------------------------
    def occupancy(self, start: int, stop: int) -> tuple[int, Uses]:
        """Resource uses at the steps of ``[start, stop]`` (clipped to the present).

        Only a snapshot is taken holding the airspace's lock shared (planning goes on);
        the uses are gathered after it is let go. Returns ``(now, uses)``.
        """
        with self.lock.shared():
            now = max(self.now_step(), self.airspace.now)
            holdings = self._overlay.holdings()
        return now, uses_between(holdings, max(start, now), stop)

    # -- auth ------------------------------------------------------------------------------
    def operator_for_key(self, key_id: str) -> KeyRecord | None:
        """The operator with key id ``key_id``, if any.

        Found keys are cached for :data:`KEY_CACHE_SECONDS`; changes made through the API
        drop the cache at once, changes made by another process count within that time.
        """
        found, record = self.cached_operator_for_key(key_id)
        if found:
            return record
        generation = self._key_generation
        with self.sessions() as s:
            row = crud.get_operator_by_key_id(s, key_id=key_id)
        if row is None:
            return None
        record = KeyRecord(row.id, row.name, row.role, row.key_hash, row.disabled)
        with self._keys_lock:  # (a change of operators drops the cache under it too)
            if len(self._keys) > 10_000:
                self._keys.clear()
            if generation == self._key_generation:  # no change of operators since the read
                self._keys[key_id] = (time.monotonic(), record)
        return record

    def cached_operator_for_key(self, key_id: str) -> tuple[bool, KeyRecord | None]:
        """``(True, record)`` if key ``key_id`` is in the cache and fresh, else ``(False, None)``.

        Reads no storage (the event loop calls it).
        """
        hit = self._keys.get(key_id)
        if hit is not None and time.monotonic() - hit[0] < KEY_CACHE_SECONDS:
            return True, hit[1]
        return False, None

    def forget_keys(self) -> None:
        """Drop the key cache (after a change of operators)."""
        with self._keys_lock:
            self._key_generation += 1
            self._keys.clear()

    def session(self) -> Session:
        """A new storage session."""
        return self.sessions()  # type: ignore[no-any-return]
