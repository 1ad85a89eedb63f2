"""A request of a priority above 0: planned with preemption, stored in one transaction.

Held with the airspace alone, everything decided applied: the request is planned with
:func:`skylanes.planners.preempt.plan_preempting` on a copy of the airspace, where
what is held only by accepted (not activated) operations of a lower priority counts as
free. The new operation, the new versions of the preempted operations planned again, the
ends of those that could not be (``end_reason: preempted``) and a ``preempted`` event for
each, are committed in one transaction; only then does the airspace take the answer, and
only then does anyone hear of it. Operations approved but not yet stored are never
preempted (they are not known to be accepted yet).

With a DSS, the decision is registered (its reference created) between two holds of the
airspace, with no lock held: the first decides, the second stores and applies it if the
airspace still takes it. A DSS that refuses leaves everything as it was.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from sqlalchemy import select

from skylanes.errors import (
    AllocationError,
    BusyError,
    DatabaseInUseError,
    ForbiddenError,
    StorageError,
    UnknownOperationError,
)
from skylanes.planners.preempt import Holder, plan_preempting
from skylanes.plans import Plan
from skylanes.service import crud
from skylanes.service._inflight import _holds
from skylanes.service._server import Server
from skylanes.service.db import OperationRow, OperatorRow

if TYPE_CHECKING:
    from collections.abc import Callable

    from sqlalchemy.orm import Session, sessionmaker

    from skylanes.airspace import CompiledAirspace
    from skylanes.planners.fast import WorkBudget
    from skylanes.plans import Rejection
    from skylanes.service._actor import Actor
    from skylanes.service._commit import GroupCommit
    from skylanes.service._dss import Coordinator
    from skylanes.service._inflight import InFlight
    from skylanes.service._quota import Quotas
    from skylanes.service._rejection import UssRejection
    from skylanes.service._writer import WriterLock
    from skylanes.service.metrics import ServiceMetrics
    from skylanes.service.settings import ServiceSettings
    from skylanes.trajectory import Trajectory

__all__ = ["allowed_priority", "answer_preempting"]

logger = logging.getLogger(__name__)


class Uss(Server, Protocol):
    """What preempting needs of the server (:class:`skylanes.service.core.Uss`)."""

    settings: ServiceSettings
    sessions: sessionmaker[Any]
    inflight: InFlight
    quotas: Quotas
    writer: WriterLock
    metrics: ServiceMetrics
    _commit: GroupCommit
    dss: Coordinator | None

    @property
    def operations_in_airspace(self) -> int: ...

    def _rejection(self, actor: Actor, kind: str, answer: Rejection) -> UssRejection: ...

    def _values(self, actor: Actor, job: Any, plan: Plan) -> dict[str, Any]: ...  # noqa: ANN401

    def work_budget(self) -> WorkBudget: ...

    def forget_landing(self) -> None: ...

    def peer_zones_below(self, priority: int) -> tuple[str, ...]: ...

    def _register(self, values: dict[str, Any]) -> bool: ...


def allowed_priority(uss: Uss, actor: Actor, priority: int) -> None:
    """Refuse a ``priority`` above what an admin allowed ``actor``.

    Raises
    ------
    ForbiddenError
        It is above the operator's ``max_priority``.
    """
    if priority == 0:
        return
    with uss.sessions() as s:
        row = s.get(OperatorRow, actor.id)
        allowed = 0 if row is None else int(row.max_priority or 0)
    if priority > allowed:
        msg = (
            f"priority {priority} is above what operator {actor.name!r} may ask for "
            f"({allowed}); an admin sets it (max_priority)"
        )
        raise ForbiddenError(msg)


PREEMPT_ATTEMPTS = 3
"""How many times a preempting request registered with a DSS is decided again when the
airspace changed while the DSS was asked."""


@dataclass(frozen=True)
class _Decision:
    """A preempting request planned on a copy of the airspace, not yet stored."""

    answer: Any  # (plan_preempting's answer)
    values: dict[str, Any]
    batch: _Batch
    now: int


def answer_preempting(
    uss: Uss,
    actor: Actor,
    job: Any,  # noqa: ANN401 - core's _Job
    plan_on: Callable[[CompiledAirspace], Plan | Rejection],
    priority: int,
) -> OperationRow | UssRejection:
    """Plan ``job`` at ``priority``, preempting if need be, and store it all in one act.

    With a DSS (``uss.dss``), the decision is made holding the airspace, the new
    operation's reference is created with no lock held, and then, holding the airspace
    again, the decision is stored and applied if the airspace still takes it (else its
    reference is deleted again and it is decided anew). Whatever registering raises
    (the DSS refusing, or naming intents not known here:
    :class:`~skylanes.errors.MissingIntentsError`) leaves everything as it was: nothing
    is preempted for a request that is not answered with its operation.

    Raises
    ------
    BusyError
        The airspace kept changing while the DSS was asked, or an operation it would
        preempt changed while it was planned: nothing was stored.
    """
    for _ in range(PREEMPT_ATTEMPTS):
        # asked before the airspace is held: the peers' lock is never taken inside it (a
        # peer's notification holds that lock while it places zones, taking the airspace)
        passable = uss.peer_zones_below(priority)
        with uss._alone() as now:
            decided = _decide(uss, actor, job, (plan_on, priority, passable), now)
            if not isinstance(decided, _Decision):
                return decided
            if uss.dss is None:
                _commit(uss, decided)
                break
        values = decided.values
        registered = uss._register(values)  # (no lock held: a call to the DSS)
        try:
            with uss._alone() as now:
                if _still_fits(uss, decided, now):
                    _commit(uss, decided)
                    break
        except BaseException:
            if registered:
                uss.dss.unstored(values["id"])  # (no reference without its operation)
            raise
        if registered:
            uss.dss.unstored(values["id"])
        logger.info("the airspace changed while %s was registered: decided again", values["id"])
    else:
        msg = "the airspace kept changing while the request was registered: send it again"
        raise BusyError(msg)
    if decided.answer.preempted:
        uss.forget_landing()
    uss.inflight._notify()
    uss.metrics.approvals.labels(job.kind).inc()
    uss.metrics.in_airspace.set(uss.operations_in_airspace)
    return OperationRow(**decided.values)


def _decide(
    uss: Uss,
    actor: Actor,
    job: Any,  # noqa: ANN401 - core's _Job
    how: tuple[Callable[[CompiledAirspace], Plan | Rejection], int, tuple[str, ...]],
    now: int,
) -> _Decision | UssRejection:
    """Plan the request on a copy of the airspace (held alone); nothing is changed.

    ``how`` is the planner, the request's priority and the peers' zones it may plan
    through.
    """
    plan_on, priority, passable = how
    settings = uss.settings
    air = uss.airspace
    held = air.trajectories()
    with uss.sessions() as s:
        rows = list(
            s.scalars(
                select(OperationRow).where(
                    OperationRow.state == "accepted", OperationRow.priority < priority
                )
            )
        )
    flights = {r.id: uss.inflight.flight(r) for r in rows if r.id in held}
    holders = {
        op: Holder(int(f.row.priority), activated=False, request=f.request)
        for op, f in flights.items()
        if _holds(air, op, f.trajectory)  # (as stored: the one the airspace holds)
    }
    scratch = air.copy()
    placed = {z.zone_id for z in air.zones}
    through = tuple(z for z in passable if z in placed)
    answer = plan_preempting(
        scratch,  # type: ignore[arg-type]
        plan_on,
        priority,
        holders,
        earliest=now + settings.replan_lead_steps,
        semantics=settings.semantics,
        clocks=settings.clocks,
        default_horizon=settings.default_horizon_steps,
        budget=uss.work_budget(),
        through=through,
    )
    if not isinstance(answer.plan, Plan):
        return uss._rejection(actor, job.kind, answer.plan)
    values = uss._values(actor, job, answer.plan)
    values["priority"] = priority
    replans, notes = [], []
    for op in answer.preempted:
        f = flights[op]
        detail: dict[str, Any] = {"by_priority": priority, "own_priority": f.row.priority}
        if op in answer.replanned:
            plan = answer.replanned[op]
            tr = plan.trajectory
            visits = [
                {
                    "group": v.group,
                    "vertex": v.vertex,
                    "arrival": v.arrival,
                    "departure": v.departure,
                }
                for v in plan.visits
            ]
            route = crud.Route(
                tr.t0, tr.vertices.tolist(), tr.ground_flags.astype(int).tolist(), visits
            )
            since = min(tr.t0, f.trajectory.t0)
            replans.append(
                crud.Replan(
                    op,
                    f.row.trajectory_version,
                    route,
                    "rerouted",
                    since,
                    now,
                    "preempted",
                    None,
                )
            )
            detail |= {"outcome": "rerouted", "version": f.row.trajectory_version + 1}
            notes.append(crud.Note(op, "preempted", now, None, detail))
        else:
            detail["outcome"] = "ended"
            notes.append(crud.Note(op, "preempted", now, None, detail, to_state="ended"))
    versions = {op: flights[op].row.trajectory_version for op in answer.preempted}
    claims = [(values["id"], answer.plan.trajectory)]
    claims += [(op, p.trajectory) for op, p in answer.replanned.items()]
    return _Decision(
        answer, values, _Batch(replans, notes, versions, answer.ended, now, claims), now
    )


def _still_fits(uss: Uss, decided: _Decision, now: int) -> bool:
    """Whether the airspace (held alone) still takes ``decided`` as it was made.

    Its new trajectories must still start where a request may (``replan_lead_steps``
    from now), and the answer must replay on a copy of the airspace as it is now: what
    was approved or placed since it was decided may have taken its resources.
    """
    if now != decided.now:
        earliest = now + uss.settings.replan_lead_steps
        if any(tr.t0 < earliest for _, tr in decided.batch.claims):
            return False
    try:
        decided.answer.apply(uss.airspace.copy())
    except (AllocationError, UnknownOperationError):
        return False
    return True


def _commit(uss: Uss, decided: _Decision) -> None:
    """Store ``decided`` in one transaction, then apply it (the airspace held alone)."""
    answer, values = decided.answer, decided.values
    _store(uss, values, decided.batch)
    try:
        answer.apply(uss.airspace)
    except BaseException:  # (stored, and not in the airspace: it disagrees with storage)
        uss.inflight.stuck = f"operation {values['id']}'s stored preemption did not go in"
        logger.exception(uss.inflight.stuck)
        raise
    for op in answer.ended:
        uss.quotas.ended(op)
    for op, p in answer.replanned.items():  # (live until its new landing)
        uss.quotas.moved(op, p.trajectory.t_end)


@dataclass(frozen=True)
class _Batch:
    """What a preempting request stores beside its new operation."""

    replans: list[crud.Replan]
    notes: list[crud.Note]
    versions: dict[str, int]
    """The version each preempted operation held when it was read."""
    ended: tuple[str, ...]
    now: int
    claims: list[tuple[str, Trajectory]]
    """The new trajectories: the request's, and the preempted operations' planned again."""


def _check_unchanged(s: Session, versions: dict[str, int]) -> None:
    """Raise :class:`BusyError` unless each operation is accepted with its version."""
    q = (
        select(OperationRow.id, OperationRow.state, OperationRow.trajectory_version)
        .where(OperationRow.id.in_(sorted(versions)))
        .with_for_update()
    )
    found = {str(i): (st, int(v)) for i, st, v in s.execute(q)}
    changed = sorted(op for op, v in versions.items() if found.get(op) != ("accepted", v))
    if changed:
        msg = (
            f"operation {changed[0]}, which this request would preempt, changed while it "
            "was planned: send it again"
        )
        raise BusyError(msg)


def _store(uss: Uss, values: dict[str, Any], batch: _Batch) -> None:
    """Commit the new operation and what it preempted in one transaction.

    Each preempted operation must still be accepted with the version it was read with
    (read locked, in the same transaction: an activation, an end or a replan of it
    meanwhile refuses the batch).

    Raises
    ------
    BusyError
        A preempted operation changed meanwhile (nothing was stored; send it again).
    StorageError
        Nothing was stored; or it cannot be told whether it was (then the server
        approves nothing more until restarted, as after a zone's batch).
    """
    try:
        with uss._commit.locked(), uss.session() as s:
            uss.writer.check(s)
            # ordered after the other servers' changes, and logged (several servers); the
            # log's lock first, the rows' then, as every writer of the log takes them
            uss.log_guard(s, "preempt", [values["id"], *batch.versions], batch.claims)
            _check_unchanged(s, batch.versions)
            crud.insert_operations(s, rows=[values], commit=False)
            crud.store_replans(s, replans=batch.replans, notes=batch.notes, commit=False)
            ended = select(OperationRow).where(OperationRow.id.in_(batch.ended))
            for row in s.scalars(ended):
                row.end_reason, row.ended_step = "preempted", batch.now
                row.held_until = row.t0 if batch.now < row.t0 else min(batch.now + 1, row.t_end)
            s.commit()
    except (DatabaseInUseError, BusyError):
        raise
    except BaseException as exc:
        try:
            with uss.sessions() as s:
                uss.log_settled(s)  # (a commit still in flight, its client gone, ends first)
                # (by its id, a unique column: the row's primary key is another)
                found = select(OperationRow.id).where(OperationRow.id == values["id"])
                stored = s.scalar(found) is not None
        except Exception:
            logger.exception("cannot tell whether a preempting request was stored")
            stored = None
        if stored is False:
            msg = f"the request could not be stored: {exc.__class__.__name__}"
            raise StorageError(msg) from exc
        if stored is None:
            uss.inflight.stuck = "storage cannot tell whether a preempting request was stored"
            msg = f"{uss.inflight.stuck}; the airspace keeps the old plans"
            raise StorageError(msg) from exc
        logger.warning("a preempting request was stored although its commit raised: %s", exc)
