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

from skylanes.errors import StorageError
from skylanes.service import crud

if TYPE_CHECKING:
    from collections.abc import Iterator

    from sqlalchemy.orm import Session, sessionmaker

    from skylanes.service.db import OperationRow

__all__ = ["GroupCommit"]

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
    """

    def __init__(self, sessions: sessionmaker[Any]) -> None:
        self.sessions = sessions
        self._writes = threading.Lock()  # one writer at a time
        self._queue: list[_Queued] = []
        self._queue_lock = threading.Lock()

    @contextlib.contextmanager
    def writing(self) -> Iterator[Session]:
        """A session, holding the write lock (for writes other than new operations)."""
        with self._writes, self.sessions() as s:
            yield s

    def store(self, values: dict[str, Any]) -> OperationRow:
        """Commit a new operation's row (``crud.operation_values``); durable on return.

        Raises
        ------
        StorageError
            The batch this row was committed in (by another request) failed; the
            request that committed it gets the storage's own exception.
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

    def lookup(self, op: str) -> OperationRow | None:
        """The stored row of ``op``; ``None`` if absent or if storage cannot tell."""
        try:
            with self.sessions() as s:
                return crud.get_operation(s, operation_id=op)
        except Exception:
            logger.exception("cannot tell whether operation %s was stored", op)
            return None
