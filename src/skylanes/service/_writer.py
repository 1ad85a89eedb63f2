"""One USS per SQLite database: an exclusive lock held for the life of the server.

Each server keeps its airspace in memory, so two servers on one database would each
approve flights the other cannot see. The lock makes the second one refuse to start:
``flock`` on ``<database file>.lock`` for SQLite, a session-level advisory lock for
PostgreSQL. Both are released by the operating system or the database when the process
dies, even by SIGKILL.

PostgreSQL's lock lives on one idle connection, which can die while the server runs
(an idle timeout, a proxy, a killed backend), freeing the lock for a second server.
So every commit of new operations first checks, inside its own transaction, that the
lock's backend still holds it (:meth:`WriterLock.check`); once it does not, this server
approves nothing more (503) until it is restarted.

Several servers may share a PostgreSQL database instead (``shared=True``, what the
service does): they order their changes through a shared log
(:mod:`~skylanes.service._replica`), and no lock is taken here.
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from sqlalchemy import text

from skylanes.errors import DatabaseInUseError
from skylanes.service.db import PRIVATE_MODE

if TYPE_CHECKING:
    from sqlalchemy.engine import Engine
    from sqlalchemy.orm import Session

__all__ = ["DatabaseInUseError", "WriterLock"]

logger = logging.getLogger(__name__)

_PG_KEY = 0x5C_71_A9_E5  # pg advisory lock key of skylanes
# a bigint key below 2**32 shows in pg_locks as classid 0, objid the key, objsubid 1
_HELD = text(
    "SELECT count(*) FROM pg_locks WHERE locktype = 'advisory' AND classid = 0 "
    "AND objid = :k AND objsubid = 1 AND pid = :pid AND granted"
)


class WriterLock:
    """Take the database's writer lock, or raise :class:`DatabaseInUseError`.

    With ``shared``, a PostgreSQL database is not locked (several servers share it).
    """

    def __init__(self, engine: Engine, *, shared: bool = False) -> None:
        self._file: IO[str] | None = None
        self._conn: Any = None
        self._pid: int | None = None  # PostgreSQL: the backend holding the lock
        self.lost = False
        """Whether the lock was found lost (this server then approves nothing more)."""
        url = engine.url
        where = url.render_as_string(hide_password=True)
        backend = url.get_backend_name()
        if backend == "sqlite":
            if url.database in (None, "", ":memory:"):
                return  # private to this process
            self._lock_file(Path(url.database).with_name(Path(url.database).name + ".lock"), where)
        elif backend == "postgresql" and shared:
            return
        elif backend == "postgresql":
            conn = engine.connect()
            got = conn.execute(text("SELECT pg_try_advisory_lock(:k)"), {"k": _PG_KEY}).scalar()
            self._pid = conn.execute(text("SELECT pg_backend_pid()")).scalar()
            conn.commit()
            if not got:
                conn.close()
                msg = f"another skylanes server is using {where}"
                raise DatabaseInUseError(msg)
            self._conn = conn
        else:
            logger.warning("no writer lock for %s: serve it from one process only", backend)

    def check(self, session: Session) -> None:
        """Raise :class:`DatabaseInUseError` if the lock is lost (in ``session``'s transaction).

        With PostgreSQL, the lock's backend must still hold it: checked in the transaction
        that is about to commit, so a row is never committed after a loss seen before.
        """
        if self.lost:
            msg = "this server lost the database's writer lock; restart it"
            raise DatabaseInUseError(msg)
        if self._pid is None:
            return
        held = session.execute(_HELD, {"k": _PG_KEY, "pid": self._pid}).scalar()
        if not held:
            self.lost = True
            logger.error("the writer lock's connection is gone: approving nothing more")
            msg = "this server lost the database's writer lock; restart it"
            raise DatabaseInUseError(msg)

    def _lock_file(self, path: Path, where: str) -> None:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX
            logger.warning("no writer lock on this platform: serve %s from one process", where)
            return
        handle = os.fdopen(os.open(path, os.O_RDWR | os.O_CREAT, PRIVATE_MODE), "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as exc:
            handle.close()
            msg = f"another skylanes server is using {where} (lock {path})"
            raise DatabaseInUseError(msg) from exc
        self._file = handle

    def release(self) -> None:
        """Let another server take the database."""
        if self._file is not None:
            self._file.close()  # closing drops the flock
            self._file = None
        if self._conn is not None:
            with contextlib.suppress(Exception):
                self._conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _PG_KEY})
                self._conn.commit()
            self._conn.close()
            self._conn = None
