"""Per-operator quotas: live operations held, and requests per second.

One operator's runaway client must not fill the airspace or take the server's time from
the others. Each operator may hold at most ``max_live`` operations at once (accepted or
activated, not landed; an approval in progress counts), and send requests at a sustained
``rate`` per second with bursts of ``burst`` (a token bucket). Past either limit it gets a
:class:`~skylanes.errors.QuotaError` (HTTP 429) saying when to try again.
"""

from __future__ import annotations

import contextlib
import heapq
import math
import threading
import time
from typing import TYPE_CHECKING

from skylanes.errors import QuotaError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Iterator

__all__ = ["Quotas", "RateLimit", "Ticket"]


class Ticket:
    """A live-operation slot taken for one request (kept if it is approved)."""

    def __init__(self, operator: int) -> None:
        self.operator = operator
        self.kept = False


class Quotas:
    """The quotas of every operator of one USS.

    Parameters
    ----------
    max_live
        Operations an operator may hold at once.
    rate, burst
        Requests per second an operator may send, sustained, and at once.
    step_seconds
        The length of a step (to tell when a live operation lands).
    clock
        Monotonic seconds (tests pass a fake one).

    Examples
    --------
    >>> q = Quotas(max_live=1, rate=1.0, burst=2, step_seconds=1.0, clock=lambda: 0.0)
    >>> q.take(7); q.take(7)
    >>> try:
    ...     q.take(7)
    ... except QuotaError as exc:
    ...     print(exc.retry_after)
    1.0
    """

    def __init__(
        self,
        *,
        max_live: int,
        rate: float,
        burst: int,
        step_seconds: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.max_live = max_live
        self.rate = rate
        self.burst = burst
        self.step_seconds = step_seconds
        self._clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[int, tuple[float, float]] = {}  # operator -> (tokens, when)
        self._landings: dict[int, list[tuple[int, str]]] = {}  # operator -> heap of (t_end, op)
        self._live: dict[str, int] = {}  # live operation -> its operator
        self._ends: dict[str, int] = {}  # live operation -> its landing step
        self._count: dict[int, int] = {}  # operator -> its live operations
        self._reserved: dict[int, int] = {}  # operator -> slots taken by requests in progress

    # -- requests per second ---------------------------------------------------------------
    def take(self, operator: int) -> None:
        """Count one request of ``operator``.

        Raises
        ------
        QuotaError
            Its bucket is empty; ``retry_after`` is when the next token comes.
        """
        now = self._clock()
        with self._lock:
            tokens, then = self._buckets.get(operator, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - then) * self.rate)
            if tokens < 1.0:
                self._buckets[operator] = (tokens, now)
                wait = (1.0 - tokens) / self.rate
                msg = (
                    f"over this operator's limit of {self.rate:g} requests per second "
                    f"(bursts of {self.burst}); retry in {wait:.2f} s"
                )
                raise QuotaError(msg, retry_after=wait)
            self._buckets[operator] = (tokens - 1.0, now)

    # -- live operations -------------------------------------------------------------------
    def load(self, operations: Iterable[tuple[int, str, int]]) -> None:
        """Count the operations held at start-up: ``(operator, operation, landing step)``."""
        with self._lock:
            for operator, op, t_end in operations:
                self._add(operator, op, t_end)

    def _add(self, operator: int, op: str, t_end: int) -> None:
        if op not in self._live:
            self._live[op] = operator
            self._ends[op] = t_end
            self._count[operator] = self._count.get(operator, 0) + 1
            heapq.heappush(self._landings.setdefault(operator, []), (t_end, op))

    def _current(self, entry: tuple[int, str]) -> bool:
        """Whether a landing entry is its live operation's present landing step."""
        t_end, op = entry
        return op in self._live and self._ends.get(op) == t_end

    def _held(self, operator: int, now: int) -> int:
        """Live operations of ``operator`` at step ``now`` (landed ones forgotten)."""
        heap = self._landings.get(operator, [])
        while heap and (heap[0][0] <= now or not self._current(heap[0])):
            entry = heapq.heappop(heap)
            if self._current(entry):  # landed (an ended one was counted off, a moved one kept)
                self._live.pop(entry[1])
                self._ends.pop(entry[1])
                self._count[operator] -= 1
        return self._count.get(operator, 0)

    def held(self, operator: int, now: int) -> int:
        """How many operations ``operator`` holds at step ``now``."""
        with self._lock:
            return self._held(operator, now)

    @contextlib.contextmanager
    def slot(self, operator: int, now: int) -> Iterator[Ticket]:
        """Hold a live-operation slot of ``operator`` while its request is answered.

        Approved, the request calls :meth:`keep`; otherwise the slot is given back.

        Raises
        ------
        QuotaError
            The operator holds ``max_live`` operations (those in progress included);
            ``retry_after`` is when the first of them lands.
        """
        with self._lock:
            held = self._held(operator, now) + self._reserved.get(operator, 0)
            if held >= self.max_live:
                heap = self._landings.get(operator)
                steps = heap[0][0] - now if heap else 1
                wait = max(1.0, math.ceil(steps * self.step_seconds))
                msg = (
                    f"this operator holds {held} operations, its limit; the next lands in "
                    f"{wait:g} s"
                )
                raise QuotaError(msg, retry_after=wait)
            self._reserved[operator] = self._reserved.get(operator, 0) + 1
        ticket = Ticket(operator)
        try:
            yield ticket
        finally:
            with self._lock:
                self._reserved[operator] -= 1

    def keep(self, ticket: Ticket, op: str, t_end: int) -> None:
        """The request of ``ticket`` was approved: ``op`` is live until ``t_end``."""
        with self._lock:
            self._add(ticket.operator, op, t_end)
            ticket.kept = True

    def hold(self, operator: int, op: str, t_end: int) -> None:
        """``op`` of ``operator`` holds airspace until ``t_end`` though its request failed.

        An operation whose storage could not tell whether it was stored stays held: it
        counts until it lands, or until it is found never stored (:meth:`ended`).
        """
        with self._lock:
            self._add(operator, op, t_end)

    def moved(self, op: str, t_end: int) -> None:
        """``op`` was replanned: it is live until ``t_end`` now (earlier or later)."""
        with self._lock:
            operator = self._live.get(op)
            if operator is None or self._ends[op] == t_end:
                return
            self._ends[op] = t_end
            heapq.heappush(self._landings.setdefault(operator, []), (t_end, op))

    def ended(self, op: str) -> None:
        """``op`` ended (cancelled, completed, or never stored): it no longer counts."""
        with self._lock:
            operator = self._live.pop(op, None)
            self._ends.pop(op, None)
            if operator is not None:
                self._count[operator] -= 1


class RateLimit:
    """Requests per second per key (a token bucket each), for one kind of request.

    Parameters
    ----------
    what
        What is counted, for the error message (``"telemetry posts"``).
    per
        What a key is (``"operation"``).
    rate, burst
        Requests per second, sustained, and at once.
    clock
        Monotonic seconds (tests pass a fake one).

    Examples
    --------
    >>> r = RateLimit("telemetry posts", "operation", rate=2.0, burst=1, clock=lambda: 0.0)
    >>> r.take("a"); r.take("b")
    >>> try:
    ...     r.take("a")
    ... except QuotaError as exc:
    ...     print(exc.retry_after)
    0.5
    """

    def __init__(
        self,
        what: str,
        per: str,
        *,
        rate: float,
        burst: int,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.what, self.per = what, per
        self.rate, self.burst = rate, burst
        self._clock = clock
        self._lock = threading.Lock()
        self._buckets: dict[object, tuple[float, float]] = {}

    def take(self, key: object) -> None:
        """Count one request of ``key``.

        Raises
        ------
        QuotaError
            Its bucket is empty; ``retry_after`` is when the next token comes.
        """
        now = self._clock()
        with self._lock:
            if len(self._buckets) > 100_000:  # (full buckets only: the rest are refilled)
                self._buckets = {
                    k: (t, w)
                    for k, (t, w) in self._buckets.items()
                    if t + (now - w) * self.rate < self.burst
                }
            tokens, then = self._buckets.get(key, (float(self.burst), now))
            tokens = min(float(self.burst), tokens + (now - then) * self.rate)
            if tokens < 1.0:
                self._buckets[key] = (tokens, now)
                wait = (1.0 - tokens) / self.rate
                msg = (
                    f"over the limit of {self.rate:g} {self.what} per second per {self.per} "
                    f"(bursts of {self.burst}); retry in {wait:.2f} s"
                )
                raise QuotaError(msg, retry_after=wait)
            self._buckets[key] = (tokens - 1.0, now)
