"""Persistence functions (keyword-only), one transaction each unless a session is passed.

These know nothing of HTTP or of the airspace: they read and write rows.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from sqlalchemy import Table, insert, select
from sqlalchemy.exc import IntegrityError

from skylanes.errors import NameTakenError, ParameterError
from skylanes.service.db import Meta, OperationRow, OperatorRow
from skylanes.service.security import new_key

if TYPE_CHECKING:
    from collections.abc import Sequence

    from sqlalchemy.orm import Session

__all__ = [
    "ACTIVE_STATES",
    "OperationFilter",
    "Route",
    "create_operator",
    "get_meta",
    "get_operation",
    "get_operator_by_key_id",
    "insert_operation",
    "insert_operations",
    "insert_unstored",
    "list_operations",
    "list_operators",
    "live_operations",
    "operation_values",
    "set_meta",
    "set_operator_disabled",
    "update_operation_state",
]

ACTIVE_STATES = ("accepted", "activated")
_OPERATIONS: Table = OperationRow.__table__  # type: ignore[assignment]
ROLES = ("operator", "admin", "authority")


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
    name = name.strip()
    if not name or len(name) > 128:
        msg = "an operator name must have 1 to 128 characters"
        raise ParameterError(msg)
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
    # costs more than the write itself here
    session.connection().execute(insert(_OPERATIONS), rows)
    session.commit()
    return [OperationRow(**values) for values in rows]


def insert_unstored(session: Session, *, values: dict[str, Any]) -> None:
    """Write the row ``values`` as ``ended`` (``not_stored``), proving it was never stored.

    For a row whose commit raised: if that commit landed after all, this one fails on
    the row's unique id (:class:`sqlalchemy.exc.IntegrityError`); once this one is in,
    that commit never lands.
    """
    row = {**values, "state": "ended", "end_reason": "not_stored"}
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


def update_operation_state(
    session: Session, *, row: OperationRow, state: str, end_reason: str | None = None
) -> OperationRow:
    """Change the state of ``row`` and commit."""
    row.state = state
    row.end_reason = end_reason
    row.updated_at = dt.datetime.now(dt.UTC)
    session.add(row)
    session.commit()
    return row


def live_operations(session: Session, *, now: int) -> Sequence[OperationRow]:
    """Accepted or activated operations still flying at or after ``now``, by approval order."""
    q = (
        select(OperationRow)
        .where(OperationRow.state.in_(ACTIVE_STATES), OperationRow.t_end > now)
        .order_by(OperationRow.seq)
    )
    return session.scalars(q).all()
