"""Steps and instants: the service's clock, fixed to the epoch of its database.

Step ``t`` covers ``[epoch + t * step_seconds, epoch + (t + 1) * step_seconds)``. The
epoch is fixed when the database is created (see :mod:`skylanes.service._startup`); the
arithmetic is done in integer microseconds, so a step never depends on float rounding.
"""

from __future__ import annotations

import datetime as dt
from typing import TYPE_CHECKING, Any

from skylanes.errors import InvalidRequestError

if TYPE_CHECKING:
    from collections.abc import Callable

__all__ = ["StepClock", "iso", "utcnow"]


def utcnow() -> dt.datetime:
    """The present instant, aware, in UTC."""
    return dt.datetime.now(dt.UTC)


def iso(t: dt.datetime) -> str:
    """ISO 8601 in UTC with a ``Z``."""
    return t.astimezone(dt.UTC).isoformat().replace("+00:00", "Z")


class StepClock:
    """Converts between steps and instants for one epoch and one step length.

    Parameters
    ----------
    epoch
        The start of step 0 (aware).
    step_seconds
        The length of a step.
    clock
        Returns the current time (aware, UTC).

    Examples
    --------
    >>> epoch = dt.datetime(2026, 1, 1, tzinfo=dt.UTC)
    >>> steps = StepClock(epoch, 2.0, lambda: epoch + dt.timedelta(seconds=5))
    >>> steps.now_step(), steps.step_time(3)
    (2, '2026-01-01T00:00:06Z')
    >>> steps.to_step(epoch + dt.timedelta(seconds=3), round_up=True)
    2
    """

    def __init__(
        self, epoch: dt.datetime, step_seconds: float, clock: Callable[[], dt.datetime]
    ) -> None:
        self.epoch = epoch
        self.clock = clock
        self.step_us = round(step_seconds * 1_000_000)

    def micros(self, when: dt.datetime) -> int:
        """Microseconds from the epoch to ``when`` (exact integer arithmetic)."""
        when = when if when.tzinfo is not None else when.replace(tzinfo=dt.UTC)
        return (when - self.epoch) // dt.timedelta(microseconds=1)

    def now_step(self) -> int:
        """The step the present instant falls in."""
        return self.micros(self.clock()) // self.step_us

    def step_time(self, step: int) -> str:
        """ISO 8601 UTC start of ``step``."""
        return iso(self.epoch + dt.timedelta(microseconds=step * self.step_us))

    def instant(self, step: int) -> dt.datetime:
        """The start of ``step`` (aware, UTC).

        Raises
        ------
        InvalidRequestError
            The step is beyond the dates Python can hold.
        """
        try:
            return self.epoch + dt.timedelta(microseconds=step * self.step_us)
        except OverflowError as exc:
            msg = f"step {step} is out of the range of dates"
            raise InvalidRequestError(msg) from exc

    def to_step(self, value: int | dt.datetime, *, round_up: bool) -> int:
        """A step from a step number or an instant (up for departures, down for deadlines)."""
        if isinstance(value, int):
            return value
        us = self.micros(value)
        return -(-us // self.step_us) if round_up else us // self.step_us

    def stamp(self, step: int) -> dict[str, Any]:
        """``{"step": ..., "time": ...}`` for responses."""
        return {"step": step, "time": self.step_time(step)}
