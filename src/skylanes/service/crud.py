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
from skylanes.service.db import EventRow, Meta, OperationRow, OperatorRow
from skylanes.service.security import new_key

if TYPE_CHECKING:
    from collections.abc import Sequence

    from sqlalchemy.orm import Session

__all__ = [
    "ACTIVE_STATES",
    "OPERATOR_NAME_PATTERN",
    "Change",
    "OperationFilter",
    "Route",
    "check_operator_name",
    "complete_landed",
    "create_operator",
    "flying_between",
    "get_meta",
    "get_operation",
    "get_operator_by_key_id",
    "insert_operation",
    "insert_operations",
    "insert_unstored",
    "list_events",
    "list_operations",
    "list_operators",
    "live_operations",
    "live_owners",
    "live_routes",
    "operation_values",
    "rotate_operator_key",
    "set_meta",
    "set_operator_disabled",
    "set_operator_disabled_by_name",
    "update_operation_state",
]

ACTIVE_STATES = ("accepted", "activated")
_OPERATIONS: Table = OperationRow.__table__  # type: ignore[assignment]
_EVENTS: Table = EventRow.__table__  # type: ignore[assignment]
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


def insert_operations(session: Session, *, rows: list[dict[str, Any]]) -> list[OperationRow]:
    """Insert accepted operations and commit them in one transaction (durable on return).

    ``rows`` come from :func:`operation_values`. Returns detached rows holding them.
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

    Each is ended ``completed`` at its arrival step, by the USS itself, and logged.
    Returns the next arrival still to come (``None`` if none is).
    """
    landed = session.scalars(
        select(OperationRow)
        .where(OperationRow.state.in_(ACTIVE_STATES), OperationRow.t_end <= now)
        .order_by(OperationRow.seq)
    ).all()
    for row in landed:
        before = row.state
        change = Change("ended", row.t_end, None, "completed", held_until=row.t_end)
        row.state, row.end_reason = "ended", "completed"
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


def live_owners(session: Session, *, now: int) -> list[tuple[int, str, int]]:
    """``(operator_id, id, t_end)`` of :func:`live_operations` (for the quotas)."""
    ops = _OPERATIONS.c
    q = select(ops.operator_id, ops.id, ops.t_end).where(
        ops.state.in_(ACTIVE_STATES), ops.t_end > now
    )
    return [(int(o), str(i), int(t)) for o, i, t in session.connection().execute(q)]
