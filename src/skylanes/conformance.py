"""Conformance monitoring: telemetry against the plan, and what a drone's state becomes.

A drone reports its position (time, longitude, latitude, altitude) while it flies. Each
report is compared with the position its plan gives at the same instant: the drone flies
the straight segment of each step at constant speed, so the planned position at time
``s`` (seconds) lies ``frac(s / step_s)`` of the way along the segment of step
``floor(s / step_s)``; before the take-off and after the landing it is the first and
last vertex. The states follow ASTM F3548's:

``conforming``
    within ``conformance_m`` of the plan, heard from within ``comm_loss_s``;
``nonconforming``
    a report farther than ``conformance_m`` from the plan (it is replanned from where
    it is, :func:`skylanes.planners.replan.replan` with ``position``), or no report for
    more than ``comm_loss_s`` while it flies (the plan stays reserved up to the
    threshold; then the drone hovers where it is by itself, and the hover point is
    reserved, :func:`skylanes.planners.replan.hold_at`);
``replanned``
    after a replan that gave it a new route or landing (``rerouted``, ``diverted``); the
    next report within ``conformance_m`` of the new plan makes it ``conforming``;
``contingent``
    holding, or landed where it was, until a replan gives it a route.

Why the defaults are safe for separation ``d``. Two approved plans keep their drones at
least ``d`` apart at every instant (docs/model.md). Two drones each within
``conformance_m`` of their plans are at least ``d - 2 * conformance_m`` apart: the
default ``d / 4`` keeps every pair of conforming drones at least ``d / 2`` apart, room
for the onboard collision avoidance the paper relies on in the short term, while the
paper's drones navigate to a few centimetres, far inside it (so an honest report never
trips it). A larger error is the paper's "deviates to a degree that demands a new
trajectory". A drone that goes silent is still flying its plan, whose resources stay
reserved: for a "brief interruption" the paper lets it "continue its planned trajectory
and rely on its onboard collision avoidance"; past a threshold it "may switch to a
safely hover state". The default ``comm_loss_s`` of 5 s is the time ASTM F3548 gives a
USS to update an intent that no longer conforms, and a few missed reports at the usual
one per second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import numpy as np
import numpy.typing as npt

from skylanes.errors import InvalidRequestError, ParameterError

if TYPE_CHECKING:
    from skylanes.graph.unit import UnitGraph
    from skylanes.planners.replan import Replanned
    from skylanes.trajectory import Trajectory

__all__ = [
    "DEFAULT_COMM_LOSS_S",
    "DEFAULT_CONFORMANCE_FRACTION",
    "ConformanceSettings",
    "ConformanceState",
    "FlightState",
    "deviations",
    "graph_position",
    "planned_positions",
]

FloatArray = npt.NDArray[np.float64]

ConformanceState = Literal["conforming", "nonconforming", "replanned", "contingent"]
"""The states of a monitored drone (ASTM F3548's names)."""

DEFAULT_CONFORMANCE_FRACTION = 0.25
"""The default ``conformance_m`` as a fraction of ``d`` (see the module's notes)."""
DEFAULT_COMM_LOSS_S = 5.0
"""The default ``comm_loss_s``, in seconds."""


@dataclass(frozen=True)
class ConformanceSettings:
    """The thresholds of conformance monitoring.

    Parameters
    ----------
    conformance_m
        How far, in metres, a report may lie from the planned position at its instant;
        ``None``: ``d / 4`` of the graph (:data:`DEFAULT_CONFORMANCE_FRACTION`), which
        keeps two conforming drones at least ``d / 2`` apart.
    comm_loss_s
        How long, in seconds, a flying drone may go unheard before it is nonconforming.
    step_s
        The length of one step in seconds (``d / v_max``).

    Raises
    ------
    ParameterError
        A threshold that is not a finite number > 0.

    Examples
    --------
    >>> ConformanceSettings().threshold_m(10.0)
    2.5
    """

    conformance_m: float | None = None
    comm_loss_s: float = DEFAULT_COMM_LOSS_S
    step_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("conformance_m", "comm_loss_s", "step_s"):
            value = getattr(self, name)
            if value is None and name == "conformance_m":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                msg = f"{name} must be a number > 0, got {value!r}"
                raise ParameterError(msg)
            if not (math.isfinite(value) and value > 0):
                msg = f"{name} must be a finite number > 0, got {value!r}"
                raise ParameterError(msg)

    def threshold_m(self, d: float) -> float:
        """``conformance_m``, or its default for separation ``d``."""
        if self.conformance_m is not None:
            return float(self.conformance_m)
        return DEFAULT_CONFORMANCE_FRACTION * float(d)


def graph_position(
    unit: UnitGraph, lon: npt.ArrayLike, lat: npt.ArrayLike, alt: npt.ArrayLike
) -> FloatArray:
    """Graph coordinates ``(n, 3)`` of WGS84 positions (altitude in the graph's datum).

    Raises
    ------
    InvalidRequestError
        The graph has no CRS (positions are then given in its own ``x, y, z``).
    """
    from pyproj import Transformer

    if unit.crs is None:
        msg = "the flight graph has no CRS: give positions in its own x, y, z"
        raise InvalidRequestError(msg)
    lon_a = np.atleast_1d(np.asarray(lon, dtype=np.float64))
    lat_a = np.atleast_1d(np.asarray(lat, dtype=np.float64))
    alt_a = np.atleast_1d(np.asarray(alt, dtype=np.float64))
    to_graph = Transformer.from_crs("EPSG:4326", unit.crs, always_xy=True)
    x, y = to_graph.transform(lon_a, lat_a)
    return np.column_stack([np.asarray(x), np.asarray(y), alt_a]).astype(np.float64)


def planned_positions(
    unit: UnitGraph, trajectory: Trajectory, times_s: npt.ArrayLike, *, step_s: float = 1.0
) -> FloatArray:
    """The positions ``(n, 3)`` the plan gives at ``times_s`` (seconds), interpolated."""
    s = np.atleast_1d(np.asarray(times_s, dtype=np.float64)) / step_s
    xyz = np.asarray(unit.xyz, dtype=np.float64)[trajectory.vertices]
    k = np.clip(np.floor(s).astype(np.int64) - trajectory.t0, 0, trajectory.n_steps)
    frac = np.clip(s - (k + trajectory.t0), 0.0, 1.0)
    nxt = np.minimum(k + 1, trajectory.n_steps)
    out: FloatArray = xyz[k] + frac[:, None] * (xyz[nxt] - xyz[k])
    return out


def deviations(
    unit: UnitGraph,
    trajectory: Trajectory,
    times_s: npt.ArrayLike,
    positions: npt.ArrayLike,
    *,
    step_s: float = 1.0,
) -> FloatArray:
    """The distances in metres between reported ``positions`` and the plan's at their times."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    plan = planned_positions(unit, trajectory, times_s, step_s=step_s)
    if plan.shape[0] != pos.shape[0]:
        msg = f"{plan.shape[0]} times but {pos.shape[0]} positions"
        raise InvalidRequestError(msg)
    out: FloatArray = np.linalg.norm(pos - plan, axis=1)
    return out


@dataclass(frozen=True)
class FlightState:
    """The monitored state of one drone.

    Attributes
    ----------
    state
        ``conforming``, ``nonconforming``, ``replanned`` or ``contingent``.
    since_s
        When it entered that state (seconds).
    last_report_s
        The time of its last report (``None``: none yet).
    deviation_m
        The deviation of its last report.
    reason
        Why it is nonconforming (``"deviation"`` or ``"comm_loss"``), else ``None``.
    position
        The last reported position (graph coordinates), if any.
    """

    state: ConformanceState = "conforming"
    since_s: float = 0.0
    last_report_s: float | None = None
    deviation_m: float = 0.0
    reason: str | None = None
    position: tuple[float, float, float] | None = None

    def report(
        self,
        settings: ConformanceSettings,
        unit: UnitGraph,
        trajectory: Trajectory,
        time_s: float,
        position: npt.ArrayLike,
    ) -> FlightState:
        """The state after a report at ``time_s`` (graph coordinates).

        Far from the plan: ``nonconforming``. Near it: a replanned drone becomes
        ``conforming``; a nonconforming one stays so, and a contingent one contingent,
        until it is replanned (a lost link that comes back is replanned from the hover).
        """
        pos = np.asarray(position, dtype=np.float64).reshape(3)
        dev = float(
            deviations(unit, trajectory, [time_s], pos[None, :], step_s=settings.step_s)[0]
        )
        moved = replace(
            self, last_report_s=time_s, deviation_m=dev, position=(pos[0], pos[1], pos[2])
        )
        if dev > settings.threshold_m(unit.d):
            if self.state == "nonconforming":
                return moved
            return replace(moved, state="nonconforming", since_s=time_s, reason="deviation")
        if self.state == "replanned":
            return replace(moved, state="conforming", since_s=time_s, reason=None)
        return moved

    def silence(
        self, settings: ConformanceSettings, trajectory: Trajectory, now_s: float
    ) -> FlightState:
        """The state at ``now_s`` without a report: nonconforming past ``comm_loss_s``.

        Counted from the last report, or from the take-off when there is none; only
        while the plan flies (between take-off and landing).
        """
        heard = self.last_report_s
        take_off = trajectory.t0 * settings.step_s
        landing = trajectory.t_end * settings.step_s
        start = take_off if heard is None else max(heard, take_off)
        if self.state in ("nonconforming", "contingent") or not take_off <= now_s < landing:
            return self
        if now_s - start > settings.comm_loss_s:
            return replace(self, state="nonconforming", since_s=now_s, reason="comm_loss")
        return self

    def replanned(self, answer: Replanned, time_s: float) -> FlightState:
        """The state after a replan: ``replanned``, or ``contingent`` when holding or landed."""
        if not answer.changed:
            return self
        state: ConformanceState = (
            "contingent" if answer.outcome in ("holding", "landed") else "replanned"
        )
        return replace(self, state=state, since_s=time_s, reason=None)
