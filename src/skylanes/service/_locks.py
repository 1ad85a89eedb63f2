"""The airspace's lock: many planners read at once, one writer changes it alone.

The fast planner only reads the airspace's arrays, so several requests can plan at once
(the compiled search releases the GIL). Every change (allocation, release, dropping the
past) takes the lock alone and waits until no planner is reading; a waiting writer goes
before new readers, so changes are never starved by a stream of plans.
"""

from __future__ import annotations

import contextlib
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Iterator
    from types import TracebackType

__all__ = ["SharedLock"]


class SharedLock:
    """A readers-writer lock; ``with lock:`` is exclusive, ``with lock.shared():`` is not.

    Examples
    --------
    >>> lock = SharedLock()
    >>> with lock.shared(), lock.shared():  # readers share it
    ...     lock.readers
    2
    >>> with lock:
    ...     lock.readers
    0
    """

    def __init__(self) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._readers = 0
        self._writer = False
        self._writers_waiting = 0
        self._owner: int | None = None  # (the thread holding it alone)

    @property
    def held_alone_here(self) -> bool:
        """Whether the calling thread holds the lock alone now.

        Lets a lock that must be taken before this one (never while it is held) check
        that order, as :class:`skylanes.service._f3548.F3548Desk`'s peers' lock does.
        """
        return self._owner == threading.get_ident()

    @property
    def readers(self) -> int:
        """How many hold the lock shared now."""
        return self._readers

    @contextlib.contextmanager
    def shared(self) -> Iterator[None]:
        """Hold the lock with other readers (no writer at the same time)."""
        with self._cond:
            while self._writer or self._writers_waiting:
                self._cond.wait()
            self._readers += 1
        try:
            yield
        finally:
            with self._cond:
                self._readers -= 1
                if not self._readers:
                    self._cond.notify_all()

    @contextlib.contextmanager
    def exclusive_if_free(self) -> Iterator[bool]:
        """Hold the lock alone if nobody holds or awaits it now; yields whether it did.

        Never waits: a caller with work that can be put off (such as applying allocations
        that are already decided) does it now if the lock is free, or leaves it for later.

        >>> lock = SharedLock()
        >>> with lock.shared(), lock.exclusive_if_free() as got:
        ...     got
        False
        >>> with lock.exclusive_if_free() as got:
        ...     got, lock.readers
        (True, 0)
        """
        with self._cond:
            got = not (self._writer or self._readers or self._writers_waiting)
            if got:
                self._writer = True
                self._owner = threading.get_ident()
        try:
            yield got
        finally:
            if got:
                with self._cond:
                    self._writer, self._owner = False, None
                    self._cond.notify_all()

    def __enter__(self) -> SharedLock:
        with self._cond:
            self._writers_waiting += 1
            try:
                while self._writer or self._readers:
                    self._cond.wait()
            finally:
                self._writers_waiting -= 1
            self._writer = True
            self._owner = threading.get_ident()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        with self._cond:
            self._writer, self._owner = False, None
            self._cond.notify_all()
