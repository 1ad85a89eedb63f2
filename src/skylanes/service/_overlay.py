"""The overlay: allocations decided beside the searches, applied when nobody reads.

The airspace is read by many searches at once (holding its :class:`SharedLock` shared)
and changed only alone. A drafted plan is *decided* under this module's decision lock,
one at a time: it wins if it fits both the airspace (which nobody changes while the
lock is held shared) and the allocations decided but not yet applied, kept in a small
second airspace (the *overlay*). The overlay goes into the airspace as soon as nobody
is reading it (:meth:`Overlay.apply_if_free`, called by each request as it leaves), or
when a request needs the airspace alone (:meth:`Overlay.alone`). So deciding never
waits for a long search to end, and a search never sees the arrays change under it.

A decided operation has been answered 201 (once stored), so applying it must not fail,
and nothing decided may be dropped:

- Room is checked when deciding: the airspace's block pool must have room for
  everything decided (an upper bound, counted once per list each allocation changes),
  or the decision is refused (503) and nothing is kept.
- Applying moves each operation from the overlay into the airspace; if it fails
  part-way (no memory left to grow), those not applied stay in the overlay, still
  held, and are applied next time. The request that happened to apply it is not told
  (it is not the one that failed).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import TYPE_CHECKING

import numpy as np

from skylanes.airspace import CompiledAirspace
from skylanes.errors import AirspaceFullError, InvalidRequestError, UnknownOperationError
from skylanes.service._locks import SharedLock

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    from skylanes.service.metrics import ServiceMetrics
    from skylanes.trajectory import Trajectory

__all__ = ["FITS", "MAX_UNAPPLIED", "MEETS_AIRSPACE", "MEETS_OVERLAY", "Overlay"]

logger = logging.getLogger(__name__)

MAX_UNAPPLIED = 256
"""Decided allocations past which a request waits to apply them (see ``Overlay.apply_if_free``)."""
FITS, MEETS_OVERLAY, MEETS_AIRSPACE = 0, 1, 2
"""Verdicts of :meth:`Overlay.decide`."""


class Overlay:
    """The airspace, its lock, and the allocations decided but not yet applied to it.

    Parameters
    ----------
    airspace
        The airspace (rebuilt from storage).
    now_step
        The step the present instant falls in.
    metrics
        Its ``in_airspace`` gauge follows the operations held.
    """

    def __init__(
        self,
        airspace: CompiledAirspace,
        now_step: Callable[[], int],
        metrics: ServiceMetrics,
    ) -> None:
        self.airspace = airspace
        self.lock = SharedLock()
        """Held shared to read ``airspace``, alone to change it."""
        self.decide_lock = threading.Lock()
        """Decides the drafts' allocations, one at a time (changes the overlay)."""
        self._now_step = now_step
        self._metrics = metrics
        self._decided = CompiledAirspace(airspace.unit, hover=airspace.hover, now=airspace.now)
        self._room = 0  # pool room the airspace may need to apply what is decided
        self._applied = 0  # how many times the overlay went into the airspace
        self._applied_cond = threading.Condition()
        metrics.in_airspace.set(airspace.n_operations)

    @property
    def operations(self) -> list[str]:
        """Ids of the decided operations not yet applied, in order of decision."""
        return self._decided.operations

    @property
    def n_operations(self) -> int:
        """How many decided operations are not yet applied."""
        return self._decided.n_operations

    @property
    def operations_held(self) -> int:
        """Operations holding resources, decided ones not yet applied included."""
        return self.airspace.n_operations + self._decided.n_operations

    @property
    def applied(self) -> int:
        """How many times the overlay went into the airspace so far."""
        return self._applied

    def decide(self, op: str, trajectory: Trajectory) -> int:
        """Allocate a drafted plan in the overlay if it still fits (lock held shared).

        It fits if every resource is available in the airspace (which nobody changes while
        the lock is held shared, so this is checked beside other requests) and in the
        overlay (which only the decision lock changes, so this is checked under it).
        Returns :data:`FITS`, :data:`MEETS_OVERLAY` or :data:`MEETS_AIRSPACE`.

        Raises
        ------
        AirspaceFullError
            The airspace might have no room for it when it is applied (nothing is kept):
            a decision never passes when its application could fail for want of room.
        """
        try:
            # (planned on this airspace under the same hold of the lock, the plan fits it
            # by construction: checked all the same, independently of the planner)
            if not self.airspace.fits(trajectory):
                return MEETS_AIRSPACE
            with self.decide_lock:
                return self._decide_alone(op, trajectory)
        except InvalidRequestError:  # it takes off before the present step now
            return MEETS_AIRSPACE

    def _decide_alone(self, op: str, trajectory: Trajectory) -> int:
        air = self.airspace
        lists = air.lists_of(trajectory)
        before = self._decided.list_lengths(lists)
        if not self._decided.try_allocate(op, trajectory):
            return MEETS_OVERLAY
        after = self._decided.list_lengths(lists)
        # the room the airspace's lists may take for everything decided, this one too
        # (the overlay's lists hold, once each, the steps they will gain)
        room = self._room + air.growth_bound(lists, after) - air.growth_bound(lists, before)
        if 2 * room > air.room_left():  # (twice: see CompiledAirspace.room_left)
            self._decided.release(op)
            msg = "the airspace is full: it has no room for this operation"
            raise AirspaceFullError(msg)
        self._room = room
        return FITS

    def holdings(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """What the airspace and the overlay hold, as a snapshot (hold the lock shared)."""
        with self.decide_lock:
            return self.airspace.held_arrays() + self._decided.held_arrays()

    def release(self, op: str) -> None:
        """Give back what ``op`` holds, decided or applied (lock taken alone)."""
        with self.lock:
            if op in self._decided.operations:
                self._decided.release(op)
                self._room = self._room_of_decided()
            else:
                with contextlib.suppress(UnknownOperationError):
                    self.airspace.release(op)
            self._metrics.in_airspace.set(self.operations_held)

    def _room_of_decided(self) -> int:
        """The room of everything decided, counted again from the lists."""
        lengths = self._decided.list_lengths(np.arange(self.airspace.unit.n_resources))
        lists = np.flatnonzero(lengths)
        return self.airspace.growth_bound(lists, lengths[lists])

    def advance(self) -> int:
        """Apply the decided allocations, drop the past (under the lock alone); the present.

        Raises
        ------
        AirspaceFullError
            An allocation could not be applied (no memory left to grow): those not yet
            applied stay in the overlay, held, and are applied next time.
        """
        if self._decided.n_operations:
            self._apply()
        now = max(self._now_step(), self.airspace.now)
        if now > self.airspace.now:
            self.airspace.advance(now)
            self._decided.advance(now)
        self._metrics.in_airspace.set(self.operations_held)
        return now

    def _apply(self) -> None:
        decided = self._decided.trajectories()
        done: list[str] = []
        try:
            for op, trajectory in decided.items():
                # checked against the airspace and the overlay when it was decided, and
                # the airspace has changed since only by applying the overlay
                self.airspace.allocate(op, trajectory)
                done.append(op)
        except BaseException as exc:
            # those applied leave the overlay, the others stay in it: every decided
            # operation is held in exactly one of the two
            for op in done:
                self._decided.release(op)
            self._room = self._room_of_decided()
            self._metrics.in_airspace.set(self.operations_held)
            if isinstance(exc, MemoryError):
                msg = f"no memory to apply {len(decided) - len(done)} decided operations"
                raise AirspaceFullError(msg) from exc
            raise
        # emptied in place, not made anew: a fresh store's first allocation pays for its
        # pages, a reused one does not
        self._decided.clear()
        self._room = 0
        with self._applied_cond:
            self._applied += 1
            self._applied_cond.notify_all()

    @contextlib.contextmanager
    def alone(self) -> Iterator[int]:
        """Hold the airspace alone, with everything decided applied; yields the present."""
        with self.lock:
            yield self.advance()

    def apply_if_free(self) -> None:
        """Apply what is decided now if nobody reads the airspace; else leave it for later.

        Whoever leaves the airspace last applies it. Past :data:`MAX_UNAPPLIED` decided
        allocations, the lock is awaited instead (a long search then holds it up). A
        failure to apply is logged, not raised: the caller's own request is not the one
        that failed, and what is not applied stays held in the overlay.
        """
        if not self._decided.n_operations and self._now_step() <= self.airspace.now:
            return
        with self.lock.exclusive_if_free() as got:
            if got:
                self._advance_or_log()
                return
        if self._decided.n_operations >= MAX_UNAPPLIED:
            with self.lock:
                self._advance_or_log()

    def _advance_or_log(self) -> None:
        try:
            self.advance()
        except Exception:
            logger.exception("decided operations not applied yet (kept, held)")

    def await_applied(self, applied: int, timeout: float = 1.0) -> bool:
        """Wait until the overlay of count ``applied`` is in the airspace; ``False`` on timeout.

        Applies it itself when nobody reads the airspace.
        """
        deadline = time.monotonic() + timeout
        while self._applied == applied:
            if time.monotonic() > deadline:
                return False
            self.apply_if_free()
            with self._applied_cond:
                self._applied_cond.wait_for(lambda: self._applied != applied, timeout=0.005)
        return True
