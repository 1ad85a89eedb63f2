"""Durable storage: operators, operations and the service's metadata (SQLAlchemy 2).

SQLite is the embedded default; any SQLAlchemy URL works (PostgreSQL is tested). SQLite
runs in WAL mode with ``synchronous=FULL``, so a committed operation survives a crash of
the process and of the machine.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Table,
    create_engine,
    event,
    insert,
    inspect,
    select,
    text,
    update,
)
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError, SQLAlchemyError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker
from sqlalchemy.pool import StaticPool

from skylanes.errors import ParameterError, StorageError

logger = logging.getLogger(__name__)

if TYPE_CHECKING:
    from typing import Self

    from sqlalchemy.engine import URL

__all__ = [
    "END_REASONS",
    "PRIVATE_MODE",
    "SCHEMA_VERSION",
    "Base",
    "ChangeRow",
    "EventRow",
    "Meta",
    "OperationRow",
    "OperatorRow",
    "TelemetryRow",
    "VersionRow",
    "make_engine",
    "make_sessionmaker",
]


def _utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Base(DeclarativeBase):
    """Declarative base of the service's tables."""


class Meta(Base):
    """Key-value facts fixed when the database is created (epoch, map, hover, step)."""

    __tablename__ = "skylanes_meta"

    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(String(1024))


class OperatorRow(Base):
    """An operator (or an admin) and the hash of its API key."""

    __tablename__ = "operators"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    role: Mapped[str] = mapped_column(String(16), default="operator")
    key_id: Mapped[str] = mapped_column(String(32), unique=True)
    key_hash: Mapped[str] = mapped_column(String(64))
    disabled: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_utcnow)
    max_priority: Mapped[int] = mapped_column(Integer, default=0)
    """The highest priority its requests may carry (set by an admin)."""


class ZoneRow(Base):
    """An airspace constraint in force: its GeoJSON Feature (times in steps)."""

    __tablename__ = "zones"

    id: Mapped[str] = mapped_column(String(128), primary_key=True)
    feature: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_by: Mapped[int] = mapped_column(ForeignKey("operators.id"))
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_utcnow)


class OperationRow(Base):
    """An approved operation and its trajectory. ``seq`` is the order of approval."""

    __tablename__ = "operations"

    seq: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    id: Mapped[str] = mapped_column(String(36), unique=True)
    operator_id: Mapped[int] = mapped_column(ForeignKey("operators.id"))
    kind: Mapped[str] = mapped_column(String(16))
    state: Mapped[str] = mapped_column(String(16))
    end_reason: Mapped[str | None] = mapped_column(String(16), nullable=True)
    """One of :data:`END_REASONS` once ended."""
    ended_step: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    """The step in which it ended."""
    held_until: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    """Once ended: it held its trajectory's resources of the steps before this one."""
    trajectory_version: Mapped[int] = mapped_column(Integer, default=1)
    priority: Mapped[int] = mapped_column(Integer, default=0)
    """Its priority: it may be preempted by a request of a higher one until activated."""
    t0: Mapped[int] = mapped_column(BigInteger)
    t_end: Mapped[int] = mapped_column(BigInteger)
    vertices: Mapped[list[int]] = mapped_column(JSON)
    ground: Mapped[list[int]] = mapped_column(JSON)
    visits: Mapped[list[dict[str, int]]] = mapped_column(JSON, default=list)
    delivery_case: Mapped[int | None] = mapped_column(Integer, nullable=True)
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_utcnow)
    updated_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_utcnow)

    __table_args__ = (
        Index("ix_operations_operator_state", "operator_id", "state"),
        Index("ix_operations_t_end", "t_end"),
    )


END_REASONS = ("completed", "ended_early", "cancelled", "preempted", "diverted", "not_stored")
"""Why an operation ended: it arrived (``completed``); its operator ended it in flight
(``ended_early``) or before its departure (``cancelled``, also a replan that found no
way before the take-off); it landed on a diversion (``diverted``: its last version was
one, or a landing where it was); the USS took its airspace for another (``preempted``;
not made yet); or its commit failed and this row proves it was never stored
(``not_stored``)."""


class EventRow(Base):
    """One state change of one operation: the audit log (rows are only ever added)."""

    __tablename__ = "operation_events"

    id: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    operation_id: Mapped[str] = mapped_column(String(36))
    operator_id: Mapped[int] = mapped_column(ForeignKey("operators.id"))
    """The operation's operator."""
    actor_id: Mapped[int | None] = mapped_column(ForeignKey("operators.id"), nullable=True)
    """Who made the change; ``None`` for the USS itself (an arrival)."""
    from_state: Mapped[str | None] = mapped_column(String(16), nullable=True)
    to_state: Mapped[str] = mapped_column(String(16))
    reason: Mapped[str | None] = mapped_column(String(24), nullable=True)
    step: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    """The step the change took effect in (``None``: not known, see ``at``)."""
    trajectory_version: Mapped[int] = mapped_column(Integer, default=1)
    at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_utcnow)
    """When it was recorded."""
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True, default=None)
    """What an in-flight event says besides its kind (the zones, the outcome, ...)."""

    __table_args__ = (
        Index("ix_operation_events_operation", "operation_id", "id"),
        Index("ix_operation_events_operator", "operator_id", "id"),
    )


class VersionRow(Base):
    """One numbered trajectory of an operation (rows are only ever added).

    An operation's first trajectory is version 1; each replan that changes it adds the
    next. The operation's row holds the newest; this table keeps them all once there is
    more than one (version 1 is copied here by the first change, in its transaction).
    """

    __tablename__ = "trajectory_versions"

    id: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    operation_id: Mapped[str] = mapped_column(String(36))
    version: Mapped[int] = mapped_column(Integer)
    outcome: Mapped[str] = mapped_column(String(16))
    """``approved`` (version 1), ``rerouted``, ``diverted``, ``holding``, ``landed`` or
    ``cancelled``."""
    since: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    """The first step planned again (``None`` for version 1)."""
    step: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    """The present step when it was planned (``None`` for version 1)."""
    t0: Mapped[int] = mapped_column(BigInteger)
    t_end: Mapped[int] = mapped_column(BigInteger)
    vertices: Mapped[list[int]] = mapped_column(JSON)
    ground: Mapped[list[int]] = mapped_column(JSON)
    visits: Mapped[list[dict[str, int]]] = mapped_column(JSON, default=list)
    cause: Mapped[str | None] = mapped_column(String(24), nullable=True)
    """What asked for it: ``operator``, ``zone``, ``telemetry``, ``comm_loss``, ``hold``."""
    reason: Mapped[str | None] = mapped_column(String(1024), nullable=True)
    """Why the groups (then the landing sites) could not be reached, if they could not."""
    landing: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    """The landing site of a diverted or landed version."""
    rejoined: Mapped[bool] = mapped_column(Boolean, default=False)
    """Whether the drone was off its plan and rejoins the graph at ``since``: the
    trajectory starts there, and the previous version's steps before ``since`` stay
    held (the airspace is rebuilt with both)."""
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_utcnow)

    __table_args__ = (
        Index("ix_trajectory_versions_operation", "operation_id", "version", unique=True),
    )


class ChangeRow(Base):
    """One committed change of the airspace, in the order of commit (rows are only added).

    Written only with PostgreSQL, where several servers share one database: each
    server's airspace is a replica that applies the changes of the others in this order
    (:mod:`skylanes.service._replica`). ``kind`` is ``op`` (new operations), ``end``
    (ended operations), ``replan`` (new trajectories), ``preempt`` (a new operation and
    those it preempted) or ``zone`` (zones posted or lifted; the operations a posted zone
    rerouted are a ``replan`` change of the same transaction); ``ids`` names what
    changed, whose stored rows say how.
    """

    __tablename__ = "skylanes_changes"

    seq: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    instance: Mapped[str] = mapped_column(String(32))
    """The server that made the change (a new id each time a server starts)."""
    kind: Mapped[str] = mapped_column(String(16))
    ids: Mapped[list[str]] = mapped_column(JSON)
    at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_utcnow)


class TelemetryRow(Base):
    """One reported position of an operation's drone (rows are only ever added)."""

    __tablename__ = "telemetry"

    id: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    operation_id: Mapped[str] = mapped_column(String(36))
    operator_id: Mapped[int] = mapped_column(ForeignKey("operators.id"))
    time: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    """When the drone was there (as it reports)."""
    lon: Mapped[float] = mapped_column(Float)
    lat: Mapped[float] = mapped_column(Float)
    altitude_m: Mapped[float] = mapped_column(Float)
    received_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=_utcnow)

    __table_args__ = (Index("ix_telemetry_operation", "operation_id", "id"),)


SCHEMA_VERSION = 4
"""The version of the tables; a database of an earlier version is upgraded on opening,
one of a later version is refused. Version 1 had no audit log and no end step; version
2 no trajectory versions, telemetry, or event details; version 3 no priorities."""

_ADDED: dict[str, dict[str, str]] = {  # table -> column -> its SQL type, added on upgrade
    "operations": {  # (in version 2)
        "ended_step": "BIGINT",
        "held_until": "BIGINT",
        "trajectory_version": "INTEGER NOT NULL DEFAULT 1",
        "priority": "INTEGER NOT NULL DEFAULT 0",  # (in version 4)
    },
    "operation_events": {"detail": "JSON"},  # (in version 3)
    "operators": {"max_priority": "INTEGER NOT NULL DEFAULT 0"},  # (in version 4)
}


def _upgrade(engine: Engine) -> None:
    """Bring the tables of an existing database up to :data:`SCHEMA_VERSION`.

    Version 1 lacked the end step, the held part and the trajectory version of an
    operation, and the audit log: the columns are added (unknown, hence empty, for
    operations ended before), and every operation gets one event recording its state at
    the upgrade (reason ``recorded_at_upgrade``). Version 2 lacked the events' details
    (added, empty) and the tables of trajectory versions and telemetry (made new by
    ``create_all``, empty: every operation then has its one trajectory, version 1).
    Version 3 lacked priorities: every operation and operator gets priority 0.

    Raises
    ------
    StorageError
        The database was made by a later version of skylanes.
    """
    meta: Table = Meta.__table__  # type: ignore[assignment]
    with engine.begin() as conn:
        stored = conn.execute(select(meta.c.value).where(meta.c.key == "schema")).scalar()
        if stored is not None and int(stored) > SCHEMA_VERSION:
            msg = (
                f"this database has schema version {stored}, made by a later skylanes; "
                f"this one knows versions up to {SCHEMA_VERSION}: upgrade skylanes"
            )
            raise StorageError(msg)
        missing: dict[str, list[str]] = {}
        for table, added in _ADDED.items():
            columns = {c["name"] for c in inspect(conn).get_columns(table)}
            missing[table] = [c for c in added if c not in columns]
            for column in missing[table]:
                conn.execute(text(f"ALTER TABLE {table} ADD COLUMN {column} {added[column]}"))
        if "trajectory_version" in missing["operations"]:  # (from version 1)
            conn.execute(
                text(
                    "INSERT INTO operation_events (operation_id, operator_id, actor_id, "
                    "from_state, to_state, reason, step, trajectory_version, at) "
                    "SELECT id, operator_id, NULL, NULL, state, 'recorded_at_upgrade', NULL, "
                    "1, :at FROM operations ORDER BY seq"
                ),
                {"at": _utcnow()},
            )
        if any(missing.values()):
            logger.warning("database upgraded to schema version %d", SCHEMA_VERSION)
        if stored is None:
            conn.execute(insert(meta).values(key="schema", value=str(SCHEMA_VERSION)))
        elif int(stored) < SCHEMA_VERSION:
            conn.execute(
                update(meta).where(meta.c.key == "schema").values(value=str(SCHEMA_VERSION))
            )


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:  # noqa: ANN401
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.close()


_CREATE_KEY = 0x5C_71_A9_E8  # PostgreSQL: one server at a time makes the tables


def make_engine(url: str) -> Engine:
    """An engine for ``url`` with the service's tables created.

    Raises
    ------
    ParameterError
        The URL is malformed or names an unknown driver.
    StorageError
        The database cannot be reached or its tables cannot be made.
    """
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        msg = f"bad database URL: {exc}"
        raise ParameterError(msg) from exc
    if parsed.get_backend_name() == "postgresql" and parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    kwargs: dict[str, Any] = {}
    if parsed.get_backend_name() == "sqlite":
        kwargs["connect_args"] = {"check_same_thread": False}
        if _in_memory(parsed):  # one database per connection: every thread uses the one
            kwargs["poolclass"] = StaticPool
    else:
        kwargs.update(pool_size=8, max_overflow=8, pool_pre_ping=True)
    try:
        engine = create_engine(parsed, **kwargs)
    except (ArgumentError, NoSuchModuleError, ImportError) as exc:
        shown = parsed.render_as_string(hide_password=True)
        msg = f"cannot use database URL {shown!r}: {exc}"
        raise ParameterError(msg) from exc
    if parsed.get_backend_name() == "sqlite":
        if not _in_memory(parsed):
            _private_file(Path(parsed.database or ""))
        event.listen(engine, "connect", _sqlite_pragmas)
    try:
        if parsed.get_backend_name() == "postgresql":  # (servers starting at once on it)
            with engine.begin() as conn:
                conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _CREATE_KEY})
                Base.metadata.create_all(conn)
        else:
            Base.metadata.create_all(engine)
        _upgrade(engine)
    except StorageError:
        engine.dispose()
        raise
    except SQLAlchemyError as exc:
        engine.dispose()
        first = str(exc).splitlines()[0]
        msg = f"cannot open database {parsed.render_as_string(hide_password=True)}: {first}"
        raise StorageError(msg) from exc
    return engine


PRIVATE_MODE = 0o600
"""Mode of the files the service creates (the database, its WAL, shared memory, lock)."""


def _private_file(path: Path) -> None:
    """Create ``path`` readable by its owner only, if it does not exist.

    SQLite gives the WAL and shared-memory files it makes the database file's mode, so
    they are private too.

    Raises
    ------
    StorageError
        The file cannot be created.
    """
    if path.name.startswith("file:") or path.exists():  # (a URI, or a database made before)
        return
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, PRIVATE_MODE))
    except FileExistsError:
        return
    except OSError as exc:
        msg = f"cannot create database file {path}: {exc.strerror}"
        raise StorageError(msg) from exc


def _in_memory(url: URL) -> bool:
    return url.get_backend_name() == "sqlite" and url.database in (None, "", ":memory:")


class _SerialSession(Session):
    """A session on an in-memory SQLite database: one connection for every thread.

    Its transaction is the connection's, so sessions take turns (a lock held from
    ``with`` to its end; sessions are only used that way here).
    """

    def __enter__(self) -> Self:
        self.info["turn"].acquire()
        try:
            return super().__enter__()
        except BaseException:
            self.info["turn"].release()
            raise

    def __exit__(self, *exc: object) -> None:
        try:
            super().__exit__(*exc)
        finally:
            self.info["turn"].release()


def make_sessionmaker(engine: Engine) -> sessionmaker[Any]:
    """Sessions that keep loaded rows usable after commit.

    On an in-memory SQLite database (``sqlite://``), which lives in its one connection,
    sessions take turns.
    """
    if _in_memory(engine.url):
        return sessionmaker(
            engine,
            expire_on_commit=False,
            class_=_SerialSession,
            info={"turn": threading.RLock()},
        )
    return sessionmaker(engine, expire_on_commit=False)
