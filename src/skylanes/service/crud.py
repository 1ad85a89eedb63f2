"""Persistence functions (keyword-only), one transaction each unless a session is passed.

These know nothing of HTTP or of the airspace: they read and write rows.
"""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import Table, Text, cast, func, insert, select
from sqlalchemy.exc import IntegrityError

from skylanes.errors import NameTakenError, ParameterError, UnknownOperatorError
from skylanes.service.db import (
    EventRow,
    Meta,
    OperationRow,
    OperatorRow,
    TelemetryRow,
    VersionRow,
)
from skylanes.service.security import new_key

if TYPE_CHECKING:
    from collections.abc import Sequence

    from sqlalchemy.orm import Session

__all__ = [
    "ACTIVE_STATES",
    "OPERATOR_NAME_PATTERN",
    "Change",
    "Note",
    "OperationFilter",
    "Replan",
    "Route",
    "add_notes",
    "add_telemetry",
    "check_operator_name",
    "complete_landed",
    "create_operator",
    "events_after",
    "flying",
    "flying_between",
    "get_meta",
    "get_operation",
    "get_operator_by_key_id",
    "insert_operation",
    "insert_operations",
    "insert_unstored",
    "last_telemetry",
    "list_events",
    "list_operations",
    "list_operators",
    "list_telemetry",
    "list_versions",
    "live_operations",
    "live_owners",
    "live_routes",
    "newest_causes",
    "operation_values",
    "rejoined_versions",
    "rotate_operator_key",
    "set_meta",
    "set_operator_disabled",
    "set_operator_disabled_by_name",
    "store_replans",
    "update_operation_state",
    "versions_of",
]

ACTIVE_STATES = ("accepted", "activated", "nonconforming", "contingent")
"""States of an operation that holds airspace (until it lands)."""
_OPERATIONS: Table = OperationRow.__table__  # type: ignore[assignment]
_EVENTS: Table = EventRow.__table__  # type: ignore[assignment]
_VERSIONS: Table = VersionRow.__table__  # type: ignore[assignment]
ROLES = ("operator", "authority", "admin")
OPERATOR_NAME_PATTERN = r"^[A-Za-z0-9_.@-]{1,128}$"
"""What an operator's name may be, through the API and the command line alike: 1 to 128
letters, digits and ``_ . @ -`` (no spaces, no control characters)."""
_OPERATOR_NAME = re.compile(OPERATOR_NAME_PATTERN)


def check_operator_name(name: str) -> str:
    """``name`` if it follows :data:`OPERATOR_NAME_PATTERN`.

    Raises
    ------
    ParameterError
        It does not.

    Examples
    --------
    >>> check_operator_name("acme-drones")
    'acme-drones'
    >>> check_operator_name("acme" + chr(27) + "[2J")
    Traceback (most recent call last):
    ...
    skylanes.errors.ParameterError: an operator name must have 1 to 128 characters ...
    """
    if not _OPERATOR_NAME.fullmatch(name):
        msg = (
            "an operator name must have 1 to 128 characters among A-Z a-z 0-9 _ . @ - "
            f"(got {name!r})"
        )
        raise ParameterError(msg)
    return name


def get_meta(session: Session, *, key: str) -> str | None:
    """The metadata value of ``key``, if set."""
    row = session.get(Meta, key)
    return None if row is None else row.value


def set_meta(session: Session, *, key: str, value: str) -> None:
    """Set a metadata value (committed by the caller)."""
    row = session.get(Meta, key)
    if row is None:
        session.add(Meta(key=key, value=value))
    else:
        row.value = value


def create_operator(
    session: Session, *, name: str, role: str = "operator"
) -> tuple[OperatorRow, str]:
    """Create an operator; returns the row and its API key (shown once, never stored).

    Raises
    ------
    ParameterError
        A bad name or role.
    NameTakenError
        The name is taken.
    """
    check_operator_name(name)
    if role not in ROLES:
        msg = f"role must be one of {', '.join(ROLES)}, got {role!r}"
        raise ParameterError(msg)
    key, key_id, digest = new_key()
    row = OperatorRow(name=name, role=role, key_id=key_id, key_hash=digest, disabled=False)
    session.add(row)
    try:
        session.commit()
    except IntegrityError as exc:
        session.rollback()
        msg = f"an operator named {name!r} already exists"
        raise NameTakenError(msg) from exc
    return row, key


def get_operator_by_key_id(session: Session, *, key_id: str) -> OperatorRow | None:
    """The operator owning key id ``key_id``."""
    return session.scalars(select(OperatorRow).where(OperatorRow.key_id == key_id)).first()


def list_operators(session: Session) -> Sequence[OperatorRow]:
    """Every operator, by id."""
    return session.scalars(select(OperatorRow).order_by(OperatorRow.id)).all()


def set_operator_disabled(
    session: Session, *, operator_id: int, disabled: bool
) -> OperatorRow | None:
    """Disable or enable an operator; ``None`` if there is no such operator."""
    row = session.get(OperatorRow, operator_id)
    if row is None:
        return None
    row.disabled = disabled
    session.commit()
    return row


def set_operator_max_priority(
    session: Session, *, operator_id: int, max_priority: int
) -> OperatorRow | None:
    """Set the highest priority an operator may ask for; ``None`` if there is no such one."""
    row = session.get(OperatorRow, operator_id)
    if row is None:
        return None
    row.max_priority = max_priority
    session.commit()
    return row


def _operator_named(session: Session, name: str) -> OperatorRow:
    row = session.scalars(select(OperatorRow).where(OperatorRow.name == name)).first()
    if row is None:
        msg = f"no operator named {name!r}"
        raise UnknownOperatorError(msg)
    return row


def rotate_operator_key(session: Session, *, name: str) -> tuple[OperatorRow, str]:
    """Give operator ``name`` a new API key; the old one is refused from now on.

    Returns the row and the new key (shown once, never stored).

    Raises
    ------
    UnknownOperatorError
        There is no such operator.
    """
    row = _operator_named(session, name)
    key, key_id, digest = new_key()
    row.key_id, row.key_hash = key_id, digest
    session.commit()
    return row, key


def set_operator_max_priority_by_name(
    session: Session, *, name: str, max_priority: int
) -> OperatorRow:
    """Set the highest priority operator ``name`` may ask for.

    Raises
    ------
    UnknownOperatorError
        There is no such operator.
    """
    row = _operator_named(session, name)
    row.max_priority = max_priority
    session.commit()
    return row


def set_operator_disabled_by_name(session: Session, *, name: str, disabled: bool) -> OperatorRow:
    """Disable or enable operator ``name`` (its operations stay).

    Raises
    ------
    UnknownOperatorError
        There is no such operator.
    """
    row = _operator_named(session, name)
    row.disabled = disabled
    session.commit()
    return row


@dataclass(frozen=True)
class Route:
    """Where and when a new operation flies, as stored."""

    t0: int
    vertices: list[int]
    ground: list[int]
    """``1`` for a step on the ground (no airspace held), ``0`` for a step flown."""
    visits: list[dict[str, int]] = field(default_factory=list)
    """The waypoint groups' visits (``group``, ``vertex``, ``arrival``, ``departure``)."""


@dataclass(frozen=True)
class OperationFilter:
    """Which operations a listing returns (see :func:`list_operations`)."""

    state: str | None = None
    from_step: int | None = None
    """Flying at or after this step."""
    to_step: int | None = None
    """Flying at or before this step."""
    limit: int = 100
    offset: int = 0


def operation_values(
    *,
    operation_id: str,
    operator_id: int,
    kind: str,
    route: Route,
    request: dict[str, Any],
    delivery_case: int | None = None,
) -> dict[str, Any]:
    """The row of a newly accepted operation, for :func:`insert_operations`."""
    now = dt.datetime.now(dt.UTC)
    values: dict[str, Any] = {
        "id": operation_id,
        "operator_id": operator_id,
        "kind": kind,
        "state": "accepted",
        "end_reason": None,
        "ended_step": None,
        "held_until": None,
        "trajectory_version": 1,
        "t0": route.t0,
        "t_end": route.t0 + len(route.vertices) - 1,
        "vertices": route.vertices,
        "ground": route.ground,
        "visits": route.visits,
        "request": request,
        "delivery_case": delivery_case,
        "created_at": now,
        "updated_at": now,
    }
    return values


def insert_operations(
    session: Session, *, rows: list[dict[str, Any]], commit: bool = True
) -> list[OperationRow]:
    """Insert accepted operations and commit them in one transaction (durable on return).

    ``rows`` come from :func:`operation_values`. Returns detached rows holding them. With
    ``commit=False`` the caller commits (other rows go into the same transaction).
    """
    # a plain Core insert on the session's connection: the ORM's bulk-insert machinery
    # costs more than the write itself here. Each approval is the first event of its
    # operation's audit log, in the same transaction
    connection = session.connection()
    connection.execute(insert(_OPERATIONS), rows)
    events = [
        {
            "operation_id": v["id"],
            "operator_id": v["operator_id"],
            "actor_id": v["operator_id"],
            "from_state": None,
            "to_state": "accepted",
            "reason": None,
            "step": None,
            "trajectory_version": v["trajectory_version"],
            "at": v["created_at"],
        }
        for v in rows
    ]
    connection.execute(insert(_EVENTS), events)
    if commit:
        session.commit()
    return [OperationRow(**values) for values in rows]


def insert_unstored(session: Session, *, values: dict[str, Any]) -> None:
    """Write the row ``values`` as ``ended`` (``not_stored``), proving it was never stored.

    For a row whose commit raised: if that commit landed after all, this one fails on
    the row's unique id (:class:`sqlalchemy.exc.IntegrityError`); once this one is in,
    that commit never lands.
    """
    row = {**values, "state": "ended", "end_reason": "not_stored", "held_until": values["t0"]}
    session.connection().execute(insert(_OPERATIONS), [row])
    session.commit()


def insert_operation(session: Session, **fields: Any) -> OperationRow:  # noqa: ANN401
    """Insert one accepted operation (the fields of :func:`operation_values`) and commit it."""
    return insert_operations(session, rows=[operation_values(**fields)])[0]


def get_operation(session: Session, *, operation_id: str) -> OperationRow | None:
    """The operation ``operation_id``, whoever owns it."""
    return session.scalars(select(OperationRow).where(OperationRow.id == operation_id)).first()


def list_operations(
    session: Session, *, operator_id: int | None, where: OperationFilter | None = None
) -> Sequence[OperationRow]:
    """Operations of ``operator_id`` (all when ``None``) that ``where`` selects."""
    where = where or OperationFilter()
    q = select(OperationRow)
    if operator_id is not None:
        q = q.where(OperationRow.operator_id == operator_id)
    if where.state is not None:
        q = q.where(OperationRow.state == where.state)
    if where.from_step is not None:
        q = q.where(OperationRow.t_end >= where.from_step)
    if where.to_step is not None:
        q = q.where(OperationRow.t0 <= where.to_step)
    q = q.order_by(OperationRow.seq).limit(where.limit).offset(where.offset)
    return session.scalars(q).all()


@dataclass(frozen=True)
class Change:
    """A state change of an operation, as the audit log records it."""

    state: str
    step: int
    """The step it takes effect in."""
    actor_id: int | None
    """Who makes it (``None``: the USS itself)."""
    end_reason: str | None = None
    held_until: int | None = None
    """When ending: the operation held its resources of the steps before this one."""


def update_operation_state(session: Session, *, row: OperationRow, change: Change) -> OperationRow:
    """Change the state of ``row``, log the change, and commit both."""
    before = row.state
    row.state = change.state
    if change.state == "ended":
        row.end_reason = change.end_reason
        row.ended_step = change.step
        row.held_until = change.held_until
    row.updated_at = dt.datetime.now(dt.UTC)
    session.add(row)
    session.add(_event(row, before, change))
    session.commit()
    return row


def _event(row: OperationRow, before: str | None, change: Change) -> EventRow:
    return EventRow(
        operation_id=row.id,
        operator_id=row.operator_id,
        actor_id=change.actor_id,
        from_state=before,
        to_state=change.state,
        reason=change.end_reason,
        step=change.step,
        trajectory_version=row.trajectory_version,
        at=dt.datetime.now(dt.UTC),
    )


def complete_landed(session: Session, *, now: int) -> int | None:
    """End every accepted or activated operation that arrived by step ``now``.

    Each is ended at its arrival step, by the USS itself, and logged: ``completed``, or
    ``diverted`` when the version it flew last was a diversion (or a landing where it
    was). Returns the next arrival still to come (``None`` if none is).
    """
    landed = session.scalars(
        select(OperationRow)
        .where(OperationRow.state.in_(ACTIVE_STATES), OperationRow.t_end <= now)
        .order_by(OperationRow.seq)
    ).all()
    outcomes = _newest_outcomes(session, [r.id for r in landed if r.trajectory_version > 1])
    for row in landed:
        before = row.state
        why = "diverted" if outcomes.get(row.id) in ("diverted", "landed") else "completed"
        change = Change("ended", row.t_end, None, why, held_until=row.t_end)
        row.state, row.end_reason = "ended", why
        row.ended_step, row.held_until = row.t_end, row.t_end
        row.updated_at = dt.datetime.now(dt.UTC)
        session.add(_event(row, before, change))
    session.commit()
    return session.scalars(
        select(func.min(OperationRow.t_end)).where(OperationRow.state.in_(ACTIVE_STATES))
    ).first()


def list_events(
    session: Session,
    *,
    operation_id: str | None = None,
    operator_id: int | None = None,
    limit: int = 100,
    offset: int = 0,
) -> Sequence[EventRow]:
    """Audit-log events in the order they were recorded, of one operation or operator."""
    q = select(EventRow)
    if operation_id is not None:
        q = q.where(EventRow.operation_id == operation_id)
    if operator_id is not None:
        q = q.where(EventRow.operator_id == operator_id)
    return session.scalars(q.order_by(EventRow.id).limit(limit).offset(offset)).all()


def live_operations(session: Session, *, now: int) -> Sequence[OperationRow]:
    """Accepted or activated operations still flying at or after ``now``, by approval order."""
    q = (
        select(OperationRow)
        .where(OperationRow.state.in_(ACTIVE_STATES), OperationRow.t_end > now)
        .order_by(OperationRow.seq)
    )
    return session.scalars(q).all()


def flying_between(
    session: Session, *, operator_id: int | None, first: int, last: int, limit: int
) -> Sequence[OperationRow]:
    """Accepted or activated operations in the air at some step of ``[first, last]``.

    Those of ``operator_id`` (all when ``None``), by approval order, at most ``limit``.
    """
    q = select(OperationRow).where(
        OperationRow.state.in_(ACTIVE_STATES),
        OperationRow.t_end > first,
        OperationRow.t0 <= last,
    )
    if operator_id is not None:
        q = q.where(OperationRow.operator_id == operator_id)
    return session.scalars(q.order_by(OperationRow.seq).limit(limit)).all()


def live_routes(session: Session, *, now: int) -> list[tuple[str, int, int, str, str]]:
    """``(id, t0, t_end, vertices, ground)`` of :func:`live_operations`, in the same order.

    Only the columns the airspace needs, read without making ORM objects, the two
    lists as the JSON text stored (a rebuild reads every operation held, and decodes
    them all at once).
    """
    ops = _OPERATIONS.c
    q = (
        select(ops.id, ops.t0, ops.t_end, cast(ops.vertices, Text), cast(ops.ground, Text))
        .where(ops.state.in_(ACTIVE_STATES), ops.t_end > now)
        .order_by(ops.seq)
    )
    return [tuple(row) for row in session.connection().execute(q)]


def rejoined_versions(
    session: Session, *, now: int, operation_ids: Sequence[str] | None = None
) -> dict[str, list[VersionRow]]:
    """Every version of each live operation that rejoined the graph off its plan once.

    Such an operation holds, beside its trajectory, the steps before each rejoin of the
    versions before it (see :attr:`VersionRow.rejoined`). Oldest first, by operation.
    ``operation_ids``: only these operations (default: every one).
    """
    live = select(OperationRow.id).where(
        OperationRow.state.in_(ACTIVE_STATES), OperationRow.t_end > now
    )
    if operation_ids is not None:
        live = live.where(OperationRow.id.in_(list(operation_ids)))
    rejoined = select(VersionRow.operation_id).where(VersionRow.rejoined.is_(True))
    q = (
        select(VersionRow)
        .where(VersionRow.operation_id.in_(live), VersionRow.operation_id.in_(rejoined))
        .order_by(VersionRow.operation_id, VersionRow.version)
    )
    out: dict[str, list[VersionRow]] = {}
    for v in session.scalars(q):
        out.setdefault(v.operation_id, []).append(v)
    return out


def live_owners(session: Session, *, now: int) -> list[tuple[int, str, int]]:
    """``(operator_id, id, t_end)`` of :func:`live_operations` (for the quotas)."""
    ops = _OPERATIONS.c
    q = select(ops.operator_id, ops.id, ops.t_end).where(
        ops.state.in_(ACTIVE_STATES), ops.t_end > now
    )
    return [(int(o), str(i), int(t)) for o, i, t in session.connection().execute(q)]


# -- in flight ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Note:
    """An in-flight event of an operation for its audit log (and its operator's stream).

    ``kind`` is the event's ``reason``: ``affected_by_zone``, ``nonconforming``,
    ``replanned``, ``diverted``, ``contingent`` or ``unchanged``.
    """

    operation_id: str
    kind: str
    step: int
    actor_id: int | None
    detail: dict[str, Any] = field(default_factory=dict)
    to_state: str | None = None
    """The state it moves to (``None``: it stays in its state)."""


@dataclass(frozen=True)
class Replan:
    """A new trajectory version of an operation, to be stored in one act with its notes."""

    operation_id: str
    old_version: int
    """The version the operation holds now (the change applies to it only)."""
    route: Route
    outcome: str
    since: int
    step: int
    cause: str
    reason: str | None
    landing: int | None = None
    rejoined: bool = False


def _version_values(
    operation_id: str, version: int, route: Route, **more: object
) -> dict[str, Any]:
    return {
        "since": None,
        "step": None,
        "cause": None,
        "reason": None,
        "landing": None,
        "rejoined": False,
        "operation_id": operation_id,
        "version": version,
        "t0": route.t0,
        "t_end": route.t0 + len(route.vertices) - 1,
        "vertices": route.vertices,
        "ground": route.ground,
        "visits": route.visits,
        "created_at": dt.datetime.now(dt.UTC),
        **more,
    }


def store_replans(
    session: Session, *, replans: list[Replan], notes: list[Note], commit: bool = True
) -> None:
    """Store new trajectory versions and in-flight events in one transaction.

    Each operation's row is updated to its new version (the row is read locked, and
    must still hold ``old_version``); the old version is kept in ``trajectory_versions``
    (version 1 is copied there by the first change). The notes are then logged in
    order, each moving its operation to its ``to_state``, and record the version the
    operation holds once the replans are in. With ``commit=False`` the caller commits
    (other rows go into the same transaction).

    Raises
    ------
    ServiceStateError
        An operation does not hold the version the change was made against.
    """
    from skylanes.errors import ServiceStateError, TransitionError

    ops = [r.operation_id for r in replans] + [n.operation_id for n in notes]
    rows = {
        r.id: r
        for r in session.scalars(
            select(OperationRow).where(OperationRow.id.in_(sorted(set(ops)))).with_for_update()
        )
    }
    if replans:
        have = set(
            session.scalars(
                select(VersionRow.operation_id).where(
                    VersionRow.operation_id.in_([r.operation_id for r in replans]),
                    VersionRow.version == 1,
                )
            )
        )
    now = dt.datetime.now(dt.UTC)
    states = {op: row.state for op, row in rows.items()}  # (as the notes find them)
    versions: list[dict[str, Any]] = []
    for change in replans:
        row = rows.get(change.operation_id)
        if row is None or row.trajectory_version != change.old_version:
            held = None if row is None else row.trajectory_version
            msg = (
                f"operation {change.operation_id} holds version {held}, not "
                f"{change.old_version}: the change was made against another"
            )
            raise ServiceStateError(msg)
        if row.state not in ACTIVE_STATES:
            msg = f"operation {row.id} is {row.state}: it flies no plan to change"
            raise TransitionError(msg)
        if change.operation_id not in have:
            first = Route(row.t0, list(row.vertices), list(row.ground), list(row.visits))
            if row.trajectory_version == 1:
                versions.append(_version_values(row.id, 1, first, outcome="approved"))
        new = change.old_version + 1
        versions.append(
            _version_values(
                row.id,
                new,
                change.route,
                outcome=change.outcome,
                since=change.since,
                step=change.step,
                cause=change.cause,
                reason=None if change.reason is None else change.reason[:1024],
                landing=change.landing,
                rejoined=change.rejoined,
            )
        )
        row.t0, row.t_end = change.route.t0, change.route.t0 + len(change.route.vertices) - 1
        row.vertices, row.ground = change.route.vertices, change.route.ground
        row.visits, row.trajectory_version = change.route.visits, new
        row.updated_at = now
        if change.outcome == "cancelled":  # it does not take off: it held nothing
            row.state, row.end_reason = "ended", "cancelled"
            row.ended_step, row.held_until = change.step, row.t0
    if versions:
        session.connection().execute(insert(_VERSIONS), versions)
    for note in notes:
        row = rows[note.operation_id]
        before = states[row.id]
        if note.to_state is not None:
            states[row.id] = row.state = note.to_state
            row.updated_at = now
        session.add(
            EventRow(
                operation_id=row.id,
                operator_id=row.operator_id,
                actor_id=note.actor_id,
                from_state=before,
                to_state=row.state,
                reason=note.kind,
                step=note.step,
                trajectory_version=row.trajectory_version,
                at=now,
                detail=note.detail or None,
            )
        )
    if commit:
        session.commit()


def add_notes(session: Session, *, notes: list[Note]) -> None:
    """Record in-flight events (no new version) and commit them."""
    store_replans(session, replans=[], notes=notes)


def versions_of(session: Session, *, operation_ids: list[str]) -> dict[str, int]:
    """The trajectory version each of ``operation_ids`` holds now (those that exist)."""
    q = select(OperationRow.id, OperationRow.trajectory_version).where(
        OperationRow.id.in_(operation_ids)
    )
    return {str(i): int(v) for i, v in session.connection().execute(q)}


def list_versions(session: Session, *, operation_id: str) -> Sequence[VersionRow]:
    """The stored trajectory versions of an operation, oldest first (none if it has one)."""
    q = select(VersionRow).where(VersionRow.operation_id == operation_id)
    return session.scalars(q.order_by(VersionRow.version)).all()


def stored_versions(session: Session, *, operation_ids: Sequence[str]) -> Sequence[VersionRow]:
    """The stored trajectory versions of several operations, by operation then version."""
    if not operation_ids:
        return []
    q = select(VersionRow).where(VersionRow.operation_id.in_(list(operation_ids)))
    return session.scalars(q.order_by(VersionRow.operation_id, VersionRow.version)).all()


def add_telemetry(
    session: Session, *, operation_id: str, operator_id: int, positions: list[dict[str, Any]]
) -> list[TelemetryRow]:
    """Store reported positions (``time``, ``lon``, ``lat``, ``altitude_m``) and commit."""
    now = dt.datetime.now(dt.UTC)
    rows = [
        TelemetryRow(operation_id=operation_id, operator_id=operator_id, received_at=now, **p)
        for p in positions
    ]
    session.add_all(rows)
    session.commit()
    return rows


def list_telemetry(
    session: Session, *, operation_id: str, limit: int = 100, offset: int = 0
) -> Sequence[TelemetryRow]:
    """Reported positions of an operation, in the order received."""
    q = select(TelemetryRow).where(TelemetryRow.operation_id == operation_id)
    return session.scalars(q.order_by(TelemetryRow.id).limit(limit).offset(offset)).all()


def newest_causes(session: Session, *, operation_ids: list[str]) -> dict[str, str | None]:
    """What asked for the version each operation holds (those replanned at least once)."""
    return {op: c for op, (c, _) in _newest(session, operation_ids).items()}


def _newest_outcomes(session: Session, operation_ids: list[str]) -> dict[str, str]:
    """The outcome of the version each operation holds (those replanned at least once)."""
    return {op: o for op, (_, o) in _newest(session, operation_ids).items()}


def _newest(session: Session, operation_ids: list[str]) -> dict[str, tuple[str | None, str]]:
    """``(cause, outcome)`` of the version each operation holds (replanned at least once)."""
    if not operation_ids:
        return {}
    newest = (
        select(VersionRow.operation_id, func.max(VersionRow.version).label("v"))
        .where(VersionRow.operation_id.in_(operation_ids))
        .group_by(VersionRow.operation_id)
        .subquery()
    )
    q = select(VersionRow.operation_id, VersionRow.cause, VersionRow.outcome).join(
        newest,
        (VersionRow.operation_id == newest.c.operation_id) & (VersionRow.version == newest.c.v),
    )
    return {str(op): (cause, str(o)) for op, cause, o in session.connection().execute(q)}


def last_telemetry(session: Session, *, operation_id: str) -> TelemetryRow | None:
    """The last position received for an operation, if any."""
    q = select(TelemetryRow).where(TelemetryRow.operation_id == operation_id)
    return session.scalars(q.order_by(TelemetryRow.id.desc()).limit(1)).first()


def flying(
    session: Session, *, now: int, states: Sequence[str] = ACTIVE_STATES
) -> Sequence[OperationRow]:
    """Operations in ``states`` whose plan has begun by step ``now`` and not ended."""
    q = select(OperationRow).where(
        OperationRow.state.in_(states), OperationRow.t0 <= now, OperationRow.t_end > now
    )
    return session.scalars(q.order_by(OperationRow.seq)).all()


def events_after(
    session: Session, *, operator_id: int | None, after: int, limit: int = 100
) -> Sequence[EventRow]:
    """Audit-log events of ``operator_id`` (every operator's: ``None``) after id ``after``."""
    q = select(EventRow).where(EventRow.id > after)
    if operator_id is not None:
        q = q.where(EventRow.operator_id == operator_id)
    return session.scalars(q.order_by(EventRow.id).limit(limit)).all()
