"""Durable storage: operators, operations and the service's metadata (SQLAlchemy 2).

SQLite is the embedded default; any SQLAlchemy URL works (PostgreSQL is tested). SQLite
runs in WAL mode with ``synchronous=FULL``, so a committed operation survives a crash of
the process and of the machine.
"""

from __future__ import annotations

import datetime as dt
import threading
from typing import TYPE_CHECKING, Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    ForeignKey,
    Index,
    Integer,
    String,
    create_engine,
    event,
)
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError, SQLAlchemyError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker
from sqlalchemy.pool import StaticPool

from skylanes.errors import ParameterError, StorageError

if TYPE_CHECKING:
    from typing import Self

    from sqlalchemy.engine import URL

__all__ = [
    "Base",
    "Meta",
    "OperationRow",
    "OperatorRow",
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


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:  # noqa: ANN401
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.close()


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
        event.listen(engine, "connect", _sqlite_pragmas)
    try:
        Base.metadata.create_all(engine)
    except SQLAlchemyError as exc:
        engine.dispose()
        first = str(exc).splitlines()[0]
        msg = f"cannot open database {parsed.render_as_string(hide_password=True)}: {first}"
        raise StorageError(msg) from exc
    return engine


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
