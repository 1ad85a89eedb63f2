"""The USS core: one airspace, one lock, durable storage; no HTTP here.

Allocation is serialized, so two requests can never both win the same space-time
resource. Waypoint-group requests are planned beside each other (``planning_threads`` at
once, holding the airspace's lock shared: the planner only reads). Each plan is then
*decided* alone, under a commit lock: it wins if it fits both the airspace and the
allocations decided but not yet applied to it, which are kept in a small second airspace
(the *overlay*) and go into the airspace as soon as nobody is reading it. So deciding
never waits for a long search to end, and a search never sees the arrays change under it.
A plan that meets an allocation decided meanwhile is drafted again once that allocation is
in the airspace (waiting for it does not hold up new searches), and after two such tries
planned alone, with everything applied. A plan that still fits is as early as one made
now, since the airspace only gained traffic meanwhile (or, after a cancellation, the
request is served as if it came first). Paths, deliveries, cancellations and state
changes take the lock alone, with everything applied first.

The approved operation is then committed to storage (outside the lock, so the next
request plans while this one is written) and only then answered: an operation is durable
before anyone is told it was approved. If the commit fails, the allocation is released
and the request fails with a 5xx; until then, other requests see its resources as taken
(a rejection in that window is against an allocation that did not last).

On start-up the airspace is rebuilt from storage: every accepted or activated operation
that has not landed is allocated again, in approval order, then the airspace advances to
the present step.

Time: step ``t`` covers ``[epoch + t * step_seconds, epoch + (t + 1) * step_seconds)``.
The epoch is fixed when the database is created.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import logging
import threading
import time
import uuid
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from skylanes.airspace import CompiledAirspace
from skylanes.delivery import DeliveryRequest, plan_delivery
from skylanes.errors import (
    InvalidRequestError,
    ServiceStateError,
    SkylanesError,
    StorageError,
    TransitionError,
    UnknownOperationError,
)
from skylanes.planners.fast import fast_plan, hop_table_of
from skylanes.planners.validate import validate_path
from skylanes.plans import Plan
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.service import crud
from skylanes.service._locks import SharedLock
from skylanes.service._writer import WriterLock
from skylanes.service.metrics import ServiceMetrics
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from sqlalchemy.engine import Engine
    from sqlalchemy.orm import Session, sessionmaker

    from skylanes.graph.unit import UnitGraph
    from skylanes.plans import Rejection
    from skylanes.service.db import OperationRow
    from skylanes.service.settings import ServiceSettings

__all__ = [
    "Actor",
    "KeyRecord",
    "ServiceStateError",
    "TransitionError",
    "Uss",
    "UssRejection",
]

logger = logging.getLogger(__name__)


@dataclass(eq=False)
class _Queued:
    """A row waiting for the group commit."""

    values: dict[str, Any]
    done: bool = False
    row: OperationRow | None = None
    error: BaseException | None = None


TRANSITIONS: dict[str, tuple[str, ...]] = {
    "accepted": ("activated", "ended"),
    "activated": ("ended",),
    "ended": (),
}


@dataclass(frozen=True)
class Actor:
    """Who is calling: the authenticated operator."""

    id: int
    name: str
    role: str

    @property
    def is_admin(self) -> bool:
        """Whether the operator manages operators."""
        return self.role == "admin"


@dataclass(frozen=True)
class KeyRecord:
    """What authentication needs of an operator."""

    id: int
    name: str
    role: str
    key_hash: str
    disabled: bool


KEY_CACHE_SECONDS = 5.0
MAX_UNAPPLIED = 256
"""Decided allocations past which a request waits to apply them (see ``Uss._apply_if_free``)."""
REDRAFTS = 2
"""Drafts made again, each once the allocations it met are applied, before planning alone."""
FITS, MEETS_OVERLAY, MEETS_AIRSPACE = 0, 1, 2


@dataclass(frozen=True)
class UssRejection:
    """A rejected request, ready to be told to its operator."""

    kind: str
    reason: str
    message: str
    conflict: dict[str, Any] | None = None


def _utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _iso(t: dt.datetime) -> str:
    return t.astimezone(dt.UTC).isoformat().replace("+00:00", "Z")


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
        self.clock = clock or _utcnow
        self.metrics = ServiceMetrics()
        self.lock = SharedLock()
        self._decide = threading.Lock()  # decides allocations of drafts, one at a time
        self._applied = 0  # how many times the overlay went into the airspace
        self._applied_cond = threading.Condition()
        # one writer at a time: SQLite takes one anyway, and a writer that finds it taken
        # sleeps (1, 2, 5, 10 ms, ...) before trying again. New operations wait in a queue
        # and whoever holds this lock commits all of them in one transaction
        self._writes = threading.Lock()
        self._queue: list[_Queued] = []
        self._queue_lock = threading.Lock()
        self._planners = threading.BoundedSemaphore(settings.planning_threads)
        self._keys: dict[str, tuple[float, KeyRecord]] = {}
        self._key_generation = 0
        self._pending: dict[str, int] = {}  # approved, not yet committed: operation -> operator
        self._step_us = round(settings.step_seconds * 1_000_000)
        self.writer = WriterLock(engine)  # one server per database, taken before anything
        try:
            self.epoch = self._check_meta()
            hop_table_of(unit)  # the planner's lower bounds, built before the first request
            self._warm_up()
            self.airspace = self._rebuild()
            self._overlay = self._new_overlay()
        except BaseException:
            self.writer.release()
            raise

    # -- time ------------------------------------------------------------------------------
    def _micros(self, when: dt.datetime) -> int:
        """Microseconds from the epoch to ``when`` (exact integer arithmetic)."""
        when = when if when.tzinfo is not None else when.replace(tzinfo=dt.UTC)
        return (when - self.epoch) // dt.timedelta(microseconds=1)

    def now_step(self) -> int:
        """The step the present instant falls in."""
        return self._micros(self.clock()) // self._step_us

    def step_time(self, step: int) -> str:
        """ISO 8601 UTC start of ``step``."""
        return _iso(self.epoch + dt.timedelta(microseconds=step * self._step_us))

    def to_step(self, value: int | dt.datetime, *, round_up: bool) -> int:
        """A step from a step number or an instant (up for departures, down for deadlines)."""
        if isinstance(value, int):
            return value
        us = self._micros(value)
        return -(-us // self._step_us) if round_up else us // self._step_us

    def stamp(self, step: int) -> dict[str, Any]:
        """``{"step": ..., "time": ...}`` for responses."""
        return {"step": step, "time": self.step_time(step)}

    # -- start-up --------------------------------------------------------------------------
    def _fingerprint(self) -> dict[str, str]:
        u = self.unit
        digest = hashlib.sha256()
        for arr in (u.xyz, u.edge_src, u.edge_dst, np.array([u.d])):
            digest.update(np.ascontiguousarray(arr).tobytes())
        return {
            "graph": (
                f"{u.n_vertices} vertices, {u.n_edges} unit edges, d = {u.d:g} m, "
                f"sha256 {digest.hexdigest()[:16]}"
            ),
            "hover": self.settings.hover,
            "step_seconds": repr(self.settings.step_seconds),
        }

    def _check_meta(self) -> dt.datetime:
        with self.sessions() as s:
            epoch_text = crud.get_meta(s, key="epoch")
            wanted = self._fingerprint()
            if epoch_text is None:
                now = self.clock().astimezone(dt.UTC).replace(second=0, microsecond=0)
                crud.set_meta(s, key="epoch", value=now.isoformat())
                for k, v in wanted.items():
                    crud.set_meta(s, key=k, value=v)
                s.commit()
                logger.info("new USS database, epoch %s", now.isoformat())
                return now
            for k, v in wanted.items():
                stored = crud.get_meta(s, key=k)
                if stored is not None and stored != v:
                    msg = (
                        f"this database was created with {k} = {stored!r}, "
                        f"not {v!r}; serve it with the same map and options or use another --db"
                    )
                    raise ServiceStateError(msg)
            return dt.datetime.fromisoformat(epoch_text)

    def _rebuild(self) -> CompiledAirspace:
        now = self.now_step()
        with self.sessions() as s:
            rows = crud.live_operations(s, now=now)
        start = min([now, *(r.t0 for r in rows)])
        air = CompiledAirspace(self.unit, hover=self.settings.hover, now=start)
        for r in rows:
            try:
                air.allocate(r.id, Trajectory(r.t0, r.vertices, r.ground))
            except SkylanesError as exc:
                msg = f"stored operation {r.id} cannot be allocated again: {exc}"
                raise ServiceStateError(msg) from exc
        air.advance(max(now, start))
        # the planners' bitmap, made now: its pages are written before the first request
        # (fresh pages are dear on a VM: see skylanes.airspace._bitmap._zeroed_words)
        air.bitmap()
        self.metrics.in_airspace.set(air.n_operations)
        logger.info("airspace rebuilt from storage: %d operations in flight", len(rows))
        return air

    def _warm_up(self) -> None:
        """Plan, allocate and release one flight on a scratch airspace, before serving.

        The first call of each compiled kernel loads it from numba's cache (tens of
        milliseconds each); made here, it does not fall on the first requests. Nothing of
        it reaches the airspace or storage.
        """
        u = self.unit
        if u.n_edges == 0:
            return
        a, b = int(u.edge_src[0]), int(u.edge_dst[0])
        request = GroupRequest(((a,), (b,)), 1, (MaxFlight(0, 1, 8),), operation_id="warm-up")
        for merge in (False, True):  # both ways of allocating (see BlockStore.merge)
            scratch = CompiledAirspace(u, hover=self.settings.hover, merge=merge)
            plan = fast_plan(
                scratch,
                request,
                semantics=self.settings.semantics,
                clocks=self.settings.clocks,
                allocate=True,
            )
            if isinstance(plan, Plan):
                scratch.fits(plan.trajectory)
                scratch.release(request.operation_id)
        logger.debug("compiled kernels loaded")

    def _new_overlay(self) -> CompiledAirspace:
        return CompiledAirspace(self.unit, hover=self.settings.hover, now=self.airspace.now)

    @property
    def operations_in_airspace(self) -> int:
        """Operations holding resources, decided ones not yet applied included."""
        return self.airspace.n_operations + self._overlay.n_operations

    def _advance(self) -> int:
        """Apply the decided allocations, drop the past (under the lock alone); the present."""
        decided = self._overlay.trajectories()
        if decided:
            # emptied in place, not made anew: a fresh store's first allocation pays for
            # its pages, a reused one does not (benchmarks/bench_service.py shows it)
            self._overlay.clear()
            for op, trajectory in decided.items():
                # checked against the airspace and the overlay when it was decided, and
                # the airspace has changed since only by applying the overlay
                self.airspace.allocate(op, trajectory)
            with self._applied_cond:
                self._applied += 1
                self._applied_cond.notify_all()
        now = max(self.now_step(), self.airspace.now)
        if now > self.airspace.now:
            self.airspace.advance(now)
            self._overlay.advance(now)
        self.metrics.in_airspace.set(self.operations_in_airspace)
        return now

    @contextlib.contextmanager
    def _alone(self) -> Iterator[int]:
        """Hold the airspace alone, with everything decided applied; yields the present."""
        with self.lock:
            yield self._advance()

    def _apply_if_free(self) -> None:
        """Apply what is decided now if nobody reads the airspace; else leave it for later.

        Whoever leaves the airspace last applies it. Past :data:`MAX_UNAPPLIED` decided
        allocations, the lock is awaited instead (a long search then holds it up).
        """
        if not self._overlay.n_operations and self.now_step() <= self.airspace.now:
            return
        with self.lock.exclusive_if_free() as got:
            if got:
                self._advance()
                return
        if self._overlay.n_operations >= MAX_UNAPPLIED:
            with self._alone():
                pass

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

        return self._submit(actor, "path", op, run, request, departure=departure)

    def submit_groups(
        self, actor: Actor, *, build: Callable[[str, int], GroupRequest], request: dict[str, Any]
    ) -> OperationRow | UssRejection:
        """UTM_COMPUTE_PATH with the fast planner; ``build(op_id, now)`` makes the request."""
        op = str(uuid.uuid4())
        semantics = self.settings.semantics
        horizon = self.settings.default_horizon_steps

        def plan(*, allocate: bool) -> Plan | Rejection:
            now = max(self.now_step(), self.airspace.now)  # (the airspace may lag a little)
            group_request = build(op, now)
            self._check_lead(group_request.earliest_departure, now, "earliest departure")
            cap = self.settings.max_horizon_steps
            if group_request.horizon is not None and group_request.horizon > cap:
                msg = f"horizon_steps {group_request.horizon} is over this USS's limit of {cap}"
                raise InvalidRequestError(msg)
            return fast_plan(
                self.airspace,
                group_request,
                semantics=semantics,
                default_horizon=horizon,
                allocate=allocate,
                clocks=self.settings.clocks,
            )

        return self._submit(
            actor,
            "groups",
            op,
            lambda: plan(allocate=True),
            request,
            draft=lambda: plan(allocate=False),
        )

    def submit_delivery(
        self,
        actor: Actor,
        *,
        build: Callable[[str, int], DeliveryRequest],
        request: dict[str, Any],
    ) -> OperationRow | UssRejection:
        """The UAS-ECDS delivery: the paper's four cases in order, planned with ``fast``."""
        op = str(uuid.uuid4())
        semantics = self.settings.semantics
        horizon = self.settings.default_horizon_steps
        case: list[int | None] = [None]

        def planner(a: CompiledAirspace, r: GroupRequest) -> Plan | Rejection:
            return fast_plan(
                a, r, semantics=semantics, default_horizon=horizon, clocks=self.settings.clocks
            )

        def run() -> Plan | Rejection:
            delivery = build(op, self.airspace.now)
            self._check_lead(delivery.earliest_departure, self.airspace.now, "earliest departure")
            result = plan_delivery(self.airspace, delivery, planner, allocate=True)
            case[0] = result.case
            return result.answer

        return self._submit(actor, "delivery", op, run, request, case=case)

    def _submit(
        self,
        actor: Actor,
        kind: str,
        op: str,
        run: Callable[[], Plan | Rejection],
        request: dict[str, Any],
        *,
        departure: int | None = None,
        case: list[int | None] | None = None,
        draft: Callable[[], Plan | Rejection] | None = None,
    ) -> OperationRow | UssRejection:
        """Answer a request: ``run()`` plans and allocates, alone.

        With ``draft`` (plans without allocating), the request is first planned beside
        others, holding the lock shared; then, alone, the plan is allocated if it still
        fits, or made again with ``run()`` if it does not. A rejection made on the shared
        airspace stands.
        """
        answer: Plan | Rejection | None = None
        spent = 0.0
        for _ in range(REDRAFTS + 1 if draft is not None else 0):
            applied = self._applied
            with self._planner_slot() as free_slot, self.lock.shared():
                t0 = time.perf_counter()
                try:
                    answer = draft()  # type: ignore[misc]
                finally:  # planned: the next request may plan while this one is decided
                    free_slot()
                verdict = self._decide_draft(op, answer) if answer.approved else FITS
                if verdict == FITS and answer.approved:
                    self._pending[op] = actor.id
                spent += time.perf_counter() - t0
            self._apply_if_free()
            if verdict == FITS:
                break
            self.metrics.replans.inc()
            answer = None  # it met an allocation made meanwhile: plan again
            # one decided but not applied yet: draft again once it is applied (without
            # holding up the searches in progress, as waiting for the lock alone would)
            if verdict != MEETS_OVERLAY or not self._await_applied(applied):
                break
        if answer is None:
            with self._alone() as now:  # plan and allocate alone, everything applied
                if departure is not None:
                    self._check_lead(departure, now, "departure")
                t0 = time.perf_counter()
                answer = run()
                spent += time.perf_counter() - t0
                if answer.approved:
                    self._pending[op] = actor.id
        self.metrics.planning.labels(kind).observe(spent)
        if not answer.approved:
            rejection = self._rejection(actor, kind, answer)  # type: ignore[arg-type]
            self.metrics.rejections.labels(kind, rejection.reason).inc()
            return rejection
        plan: Plan = answer  # type: ignore[assignment]
        tr = plan.trajectory
        visits = [
            {"group": v.group, "vertex": v.vertex, "arrival": v.arrival, "departure": v.departure}
            for v in plan.visits
        ]
        # The commit runs outside the lock, so the next request plans while this one is
        # written; nobody hears of the approval before the commit returns.
        values = crud.operation_values(
            operation_id=op,
            operator_id=actor.id,
            kind=kind,
            t0=tr.t0,
            vertices=tr.vertices.tolist(),
            ground=tr.ground_flags.astype(int).tolist(),
            visits=visits,
            request=request,
            delivery_case=None if case is None else case[0],
        )
        try:
            row = self._store(values)
        except BaseException:
            # a commit can succeed and still raise (a connection lost during COMMIT): only
            # an operation that is really not stored gives its resources back
            stored = self._lookup(op)
            if stored is not None:
                logger.warning("operation %s was stored although its commit raised", op)
                row = stored
            else:
                with self._alone(), contextlib.suppress(UnknownOperationError):
                    self.airspace.release(op)
                self._pending.pop(op, None)
                raise
        finally:
            self._pending.pop(op, None)
        self.metrics.approvals.labels(kind).inc()
        self.metrics.in_airspace.set(self.operations_in_airspace)
        return row

    def _store(self, values: dict[str, Any]) -> OperationRow:
        """Commit a new operation's row (group commit); durable when this returns.

        The row joins a queue; whoever then holds the write lock commits every queued row
        in one transaction, so under load one commit (one ``fsync`` with SQLite) serves
        several requests. A failed commit fails every request of its batch.
        """
        queued = _Queued(values)
        with self._queue_lock:
            self._queue.append(queued)
        with self._writes:
            if not queued.done:  # nobody took it yet: commit the whole queue
                with self._queue_lock:
                    batch, self._queue = self._queue, []
                try:
                    with self.sessions() as s:
                        rows = crud.insert_operations(s, rows=[q.values for q in batch])
                except BaseException as exc:
                    for q in batch:
                        q.error, q.done = exc, True
                    raise  # (this request's own row was in the batch)
                for q, row in zip(batch, rows, strict=True):
                    q.row, q.done = row, True
        if queued.error is not None:  # committed, and failed, by another request
            msg = f"storing operation {values['id']} failed: {queued.error}"
            raise StorageError(msg) from queued.error
        assert queued.row is not None
        return queued.row

    @contextlib.contextmanager
    def _planner_slot(self) -> Iterator[Callable[[], None]]:
        """Hold one of the ``planning_threads`` slots; the yielded ``free()`` ends it early."""
        self._planners.acquire()
        held = [True]

        def free() -> None:
            if held[0]:
                held[0] = False
                self._planners.release()

        try:
            yield free
        finally:
            free()

    def _decide_draft(self, op: str, plan: Plan | Rejection) -> int:
        """Allocate a drafted plan in the overlay if it still fits (lock held shared).

        It fits if every resource is available in the airspace (which nobody changes while
        the lock is held shared, so this is checked beside other requests) and in the
        overlay (which only the commit lock changes, so this is checked under it).
        Returns :data:`FITS`, :data:`MEETS_OVERLAY` or :data:`MEETS_AIRSPACE`.
        """
        trajectory = plan.trajectory  # type: ignore[union-attr]
        try:
            # (planned on this airspace under the same hold of the lock, the plan fits it
            # by construction: checked all the same, independently of the planner)
            if not self.airspace.fits(trajectory):
                return MEETS_AIRSPACE
            with self._decide:
                return FITS if self._overlay.try_allocate(op, trajectory) else MEETS_OVERLAY
        except InvalidRequestError:  # it takes off before the present step now
            return MEETS_AIRSPACE

    def _await_applied(self, applied: int, timeout: float = 1.0) -> bool:
        """Wait until the overlay of count ``applied`` is in the airspace; ``False`` on timeout.

        Applies it itself when nobody reads the airspace.
        """
        deadline = time.monotonic() + timeout
        while self._applied == applied:
            if time.monotonic() > deadline:
                return False
            self._apply_if_free()
            with self._applied_cond:
                self._applied_cond.wait_for(lambda: self._applied != applied, timeout=0.005)
        return True

    def _lookup(self, op: str) -> OperationRow | None:
        """The stored row of ``op``; ``None`` if absent or if storage cannot tell."""
        try:
            with self.sessions() as s:
                return crud.get_operation(s, operation_id=op)
        except Exception:
            logger.exception("cannot tell whether operation %s was stored", op)
            return None

    def _rejection(self, actor: Actor, kind: str, answer: Rejection) -> UssRejection:
        conflict = None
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
    def get(self, actor: Actor, operation_id: str) -> OperationRow | None:
        """The operation if ``actor`` may see it (its own; an admin sees all)."""
        with self.sessions() as s:
            row = crud.get_operation(s, operation_id=operation_id)
        if row is None or (row.operator_id != actor.id and not actor.is_admin):
            return None
        return row

    def transition(
        self, actor: Actor, operation_id: str, state: str, *, reason: str | None = None
    ) -> OperationRow | None:
        """Move an own operation to ``state``; ending it releases what it still holds.

        Returns ``None`` when the operation is not the actor's (or does not exist).

        Raises
        ------
        TransitionError
            The life cycle does not allow the change.
        """
        with self._alone() as now, self._writes, self.sessions() as s:
            row = crud.get_operation(s, operation_id=operation_id)
            if row is None or row.operator_id != actor.id:
                return None
            if state not in TRANSITIONS[row.state]:
                msg = f"operation {operation_id} is {row.state}; it cannot become {state}"
                raise TransitionError(msg)
            if state == "activated" and row.t_end <= now:
                msg = f"operation {operation_id} landed at step {row.t_end} (now is step {now})"
                raise TransitionError(msg)
            row = crud.update_operation_state(
                s, row=row, state=state, end_reason=reason if state == "ended" else None
            )
            if state == "ended":
                # the present step has begun and the drone may be flying it: keep it
                with contextlib.suppress(UnknownOperationError):  # landed: nothing to free
                    self.airspace.release(operation_id, since=now + 1)
                self.metrics.in_airspace.set(self.operations_in_airspace)
            return row

    def list_operations(self, actor: Actor, **filters: Any) -> list[OperationRow]:  # noqa: ANN401
        """The actor's operations (filters as :func:`crud.list_operations`)."""
        with self.sessions() as s:
            return list(crud.list_operations(s, operator_id=actor.id, **filters))

    # -- situational awareness -------------------------------------------------------------
    def occupancy(self, start: int, stop: int) -> tuple[int, list[tuple[int, list[int]]]]:
        """Resources in use at each step of ``[start, stop]`` (clipped to the present)."""
        with self._alone() as now:
            first = max(start, now)
            uses = self.airspace.in_use_between(first, stop)
            steps = [(t, sorted(uses.get(t, {}))) for t in range(first, stop + 1)]
        return now, steps

    # -- auth ------------------------------------------------------------------------------
    def operator_for_key(self, key_id: str) -> KeyRecord | None:
        """The operator with key id ``key_id``, if any.

        Found keys are cached for :data:`KEY_CACHE_SECONDS`; changes made through the API
        drop the cache at once, changes made by another process count within that time.
        """
        hit = self._keys.get(key_id)
        if hit is not None and time.monotonic() - hit[0] < KEY_CACHE_SECONDS:
            return hit[1]
        generation = self._key_generation
        with self.sessions() as s:
            row = crud.get_operator_by_key_id(s, key_id=key_id)
        if row is None:
            return None
        record = KeyRecord(row.id, row.name, row.role, row.key_hash, row.disabled)
        if len(self._keys) > 10_000:
            self._keys.clear()
        if generation == self._key_generation:  # no change of operators since the read
            self._keys[key_id] = (time.monotonic(), record)
        return record

    def forget_keys(self) -> None:
        """Drop the key cache (after a change of operators)."""
        self._key_generation += 1
        self._keys.clear()

    def session(self) -> Session:
        """A new storage session."""
        return self.sessions()  # type: ignore[no-any-return]
