"""Planner slots: awaited in the event loop, with a bounded queue.

A waypoint-group request or a delivery waits for one of the ``planning_threads`` slots
*before* it is given a worker thread: the wait is an awaited future in the event loop,
so requests queued behind long searches hold no thread, and the other requests (paths,
reads) keep the server's threads. At most ``planning_queue`` requests wait; one more is
refused at once with :class:`~skylanes.errors.BusyError` (503 with ``Retry-After``).

A slot is handed from thread to waiter directly: :meth:`PlannerSlots.release`, called
from any thread, gives it to the first waiter in line (an awaiting request, or a thread
that drafts again and waits for a slot in :meth:`PlannerSlots.acquire`).

Examples
--------
>>> import asyncio
>>> slots = PlannerSlots(1, queue=0)
>>> async def two() -> str:
...     first = await slots.wait()
...     try:
...         await slots.wait()
...     except BusyError as exc:
...         return f"{exc.reason}, retry after {exc.retry_after} s"
...     finally:
...         first.free()
>>> asyncio.run(two())
'busy, retry after 1 s'
>>> slots.free
1
"""

from __future__ import annotations

import asyncio
import threading
from collections import deque

from skylanes.errors import BusyError

__all__ = ["PlannerSlots", "Ticket"]


class Ticket:
    """A slot held; :meth:`free` gives it back (once, from any thread)."""

    __slots__ = ("_held", "_lock", "_slots")

    def __init__(self, slots: PlannerSlots) -> None:
        self._slots = slots
        self._held = True
        self._lock = threading.Lock()

    @property
    def held(self) -> bool:
        """Whether the slot is still held."""
        return self._held

    def free(self) -> None:
        """Give the slot back (a no-op after the first call)."""
        with self._lock:
            if not self._held:
                return
            self._held = False
        self._slots.release()


class _ThreadWaiter:
    __slots__ = ("event",)

    def __init__(self) -> None:
        self.event = threading.Event()


_Waiter = tuple[asyncio.AbstractEventLoop, "asyncio.Future[None]"] | _ThreadWaiter


class PlannerSlots:
    """``slots`` planner slots, with at most ``queue`` requests waiting for one.

    Parameters
    ----------
    slots
        How many may plan at once.
    queue
        How many may wait (in the event loop) for a slot; more are refused.
    retry_after
        Seconds a refused request is told to wait (``Retry-After``).
    """

    def __init__(self, slots: int, *, queue: int, retry_after: int = 1) -> None:
        self._lock = threading.Lock()
        self._free = slots
        self._queue = queue
        self._retry_after = retry_after
        self._waiters: deque[_Waiter] = deque()

    @property
    def free(self) -> int:
        """Slots free now."""
        return self._free

    @property
    def waiting(self) -> int:
        """Requests and threads waiting for a slot now."""
        return len(self._waiters)

    async def wait(self) -> Ticket:
        """A slot, awaited without holding a thread.

        Raises
        ------
        BusyError
            ``queue`` requests wait already.
        """
        loop = asyncio.get_running_loop()
        with self._lock:
            if self._free and not self._waiters:
                self._free -= 1
                return Ticket(self)
            if len(self._waiters) >= self._queue:
                msg = (
                    f"the planners are busy ({len(self._waiters)} requests wait for one): "
                    f"try again in {self._retry_after} s"
                )
                raise BusyError(msg, retry_after=self._retry_after)
            future: asyncio.Future[None] = loop.create_future()
            waiter = (loop, future)
            self._waiters.append(waiter)
        try:
            await future
        except BaseException:
            with self._lock:
                queued = waiter in self._waiters
                if queued:
                    self._waiters.remove(waiter)
            if not queued and future.done() and not future.cancelled():
                self.release()  # handed over just as the wait ended: pass it on
            raise
        return Ticket(self)

    def acquire(self) -> Ticket:
        """A slot, waited for in this thread (for a thread that plans again)."""
        with self._lock:
            if self._free and not self._waiters:
                self._free -= 1
                return Ticket(self)
            waiter = _ThreadWaiter()
            self._waiters.append(waiter)
        waiter.event.wait()
        return Ticket(self)

    def release(self) -> None:
        """Give a slot back: to the first waiter in line, or to the free ones."""
        with self._lock:
            if not self._waiters:
                self._free += 1
                return
            waiter = self._waiters.popleft()
        if isinstance(waiter, _ThreadWaiter):
            waiter.event.set()
            return
        loop, future = waiter
        try:
            loop.call_soon_threadsafe(self._grant, future)
        except RuntimeError:  # its loop is closed: nobody awaits it any more
            self.release()

    def _grant(self, future: asyncio.Future[None]) -> None:
        if future.cancelled():
            self.release()  # it stopped waiting: the next in line gets the slot
        else:
            future.set_result(None)
