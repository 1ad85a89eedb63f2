"""The group commit: new operations' rows, many requests to one transaction.

One writer at a time: SQLite takes one anyway, and a writer that finds it taken sleeps
(1, 2, 5, 10 ms, ...) before trying again. So new rows wait in a queue, and whoever
holds the write lock commits every queued row in one transaction: under load one commit
(one ``fsync`` with SQLite) serves several requests. A failed commit fails every request
of its batch. Other writers (state changes) take the same lock.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from sqlalchemy.exc import IntegrityError

from skylanes.errors import AllocationError, DatabaseInUseError, StorageError
from skylanes.service import crud
from skylanes.service.db import OperationRow

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from sqlalchemy.orm import Session, sessionmaker

    from skylanes.plans import Conflict


__all__ = ["ABSENT", "STORED", "UNKNOWN", "GroupCommit"]

STORED, ABSENT, UNKNOWN = "stored", "absent", "unknown"
"""Outcomes of :meth:`GroupCommit.settle`."""

logger = logging.getLogger(__name__)


@dataclass(eq=False)
class _Queued:
    """A row waiting for the group commit."""

    values: dict[str, Any]
    done: bool = False
    row: OperationRow | None = None
    error: BaseException | None = None


class GroupCommit:
    """Commits new operations' rows in batches; owns the storage's write lock.

    Parameters
    ----------
    sessions
        Makes storage sessions.
    read_proves_absence
        Whether a row found absent after its commit raised was never stored (true of
        SQLite, the only writer being this process; see :meth:`settle`).
    guard
        Called in each batch's transaction with its rows before they are written; raises
        to stop the batch (the writer lock's check: :meth:`WriterLock.check`), or returns
        the rows to refuse, by operation id, each with the conflict it meets (several
        servers on one database: :meth:`skylanes.service._replica.Replica.guard`).
    record
        Called in each batch's transaction with the ids of the rows written (the log of
        changes of several servers: :meth:`skylanes.service._replica.Replica.record`).
    """

    def __init__(
        self,
        sessions: sessionmaker[Any],
        *,
        read_proves_absence: bool,
        guard: Callable[[Session, list[dict[str, Any]]], dict[str, Conflict]] | None = None,
        record: Callable[[Session, list[str]], None] | None = None,
    ) -> None:
        self.sessions = sessions
        self._guard = guard
        self._record = record
        self._writes = threading.Lock()  # one writer at a time
        self._queue: list[_Queued] = []
        self._queue_lock = threading.Lock()
        self._read_proves_absence = read_proves_absence
        self.unsettled: dict[str, dict[str, Any]] = {}
        """Rows whose commit raised and whose outcome storage could not tell yet."""

    @contextlib.contextmanager
    def writing(self) -> Iterator[Session]:
        """A session, holding the write lock (for writes other than new operations)."""
        with self._writes, self.sessions() as s:
            yield s

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the write lock (for a writer that makes its own sessions)."""
        with self._writes:
            yield

    def store(self, values: dict[str, Any]) -> OperationRow:
        """Commit a new operation's row (``crud.operation_values``); durable on return.

        Raises
        ------
        StorageError
            The batch this row was committed in (by another request) failed; the
            request that committed it gets the storage's own exception.
        DatabaseInUseError
            The guard stopped the batch: nothing of it was written.
        AllocationError
            The guard refused this row (another server's change meets it); it was not
            written, the rest of the batch was.
        """
        queued = _Queued(values)
        with self._queue_lock:
            self._queue.append(queued)
        with self._writes:
            if not queued.done:  # nobody took it yet: commit the whole queue
                with self._queue_lock:
                    batch, self._queue = self._queue, []
                try:
                    self._write(batch)
                except BaseException as exc:
                    for q in batch:
                        if not q.done:
                            q.error, q.done = exc, True
                    raise  # (this request's own row was in the batch)
        if isinstance(queued.error, AllocationError):  # (refused, the rest written)
            raise AllocationError(queued.error.conflict)
        if queued.error is not None:  # committed, and failed, by another request
            msg = f"storing operation {values['id']} failed: {queued.error}"
            if isinstance(queued.error, DatabaseInUseError):  # (stopped before writing)
                raise DatabaseInUseError(msg) from queued.error
            raise StorageError(msg) from queued.error
        assert queued.row is not None
        return queued.row

    def _write(self, batch: list[_Queued]) -> None:
        """Commit ``batch`` in one transaction; those the guard refuses are not written."""
        with self.sessions() as s:
            lost = {} if self._guard is None else self._guard(s, [q.values for q in batch])
            for q in batch:
                if q.values["id"] in lost:
                    q.error, q.done = AllocationError(lost[q.values["id"]]), True
            kept = [q for q in batch if not q.done]
            if not kept:
                return
            if self._record is not None:
                self._record(s, [q.values["id"] for q in kept])
            rows = crud.insert_operations(s, rows=[q.values for q in kept])
        for q, row in zip(kept, rows, strict=True):
            q.row, q.done = row, True

    def settle(self, values: dict[str, Any]) -> tuple[str, OperationRow | None]:
        """Whether the row ``values`` is stored, after a commit of it raised.

        Returns ``(STORED, row)``, ``(ABSENT, None)`` or ``(UNKNOWN, None)``. A commit can
        succeed and still raise (a connection lost during ``COMMIT``), so "absent" must be
        proved: with SQLite (in this process, the only writer) a read after the failed
        commit proves it; elsewhere, a server may still commit a transaction whose client
        is gone, so the proof is a row of the same id written as ``ended`` with the end
        reason ``not_stored``: once it is in, the lost commit can never land. When
        storage cannot tell, the answer is :data:`UNKNOWN`, and the row joins
        :attr:`unsettled`, to be settled again later (:meth:`settle_unsettled`).
        """
        op = values["id"]
        try:
            with self._writes, self.sessions() as s:
                row = crud.get_operation(s, operation_id=op)
                if row is not None:
                    found: tuple[str, OperationRow | None] = (STORED, row)
                elif self._read_proves_absence:
                    found = (ABSENT, None)
                else:
                    crud.insert_unstored(s, values=values)
                    found = (ABSENT, None)
        except IntegrityError:  # the lost commit landed before the proof
            found = (STORED, OperationRow(**values))
        except Exception:
            logger.exception("cannot tell whether operation %s was stored", op)
            self.unsettled[op] = values
            return UNKNOWN, None
        self.unsettled.pop(op, None)
        return found

    def settle_unsettled(self) -> list[str]:
        """Settle the rows whose outcome was unknown; returns those found not stored."""
        absent = []
        for values in list(self.unsettled.values()):
            outcome, _ = self.settle(values)
            if outcome == ABSENT:
                absent.append(values["id"])
            elif outcome == STORED:
                logger.warning("operation %s was stored although its commit raised", values["id"])
        return absent
