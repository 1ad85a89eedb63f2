"""What happens to approved flights while the simulation runs: zones, deviations, lost links.

The runner calls :meth:`InFlight.approved` for every plan it allocates and
:meth:`InFlight.run_until` before it plans the next request: every event up to that step
is handled in step order, on the airspace advanced to the event's step.

* **A zone announced at step T** is added, and every flight it crosses after ``T +
  lead`` is replanned in one batch (:func:`skylanes.planners.reroute.reroute`).
* **A deviation** (probability ``deviations`` per flight, at a random step of it): the
  drone's telemetry shows it off its plan by a navigation error of a random size in
  ``(conformance_m, 2 * conformance_m]``, in a random horizontal direction; the
  conformance monitor finds it nonconforming and it is replanned from that position
  (unless it lands before an answer can reach it).
* **A lost link** (probability ``comm_loss``, at a random step, for a random time from
  half to twice ``comm_loss_s``): past ``comm_loss_s`` the drone is nonconforming and
  hovers where its plan has it, its hover point reserved (:func:`hold_at`); when the
  link is back it is replanned from the hover.
* **Holding** flights (and only those whose link works) are replanned each step.
"""

from __future__ import annotations

import heapq
import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from skylanes.conformance import ConformanceSettings, FlightState, planned_positions
from skylanes.errors import ParameterError
from skylanes.planners.replan import MAX_LEAD, hold_at, replan
from skylanes.planners.reroute import OUTCOMES, Flight, reroute, retry_holding
from skylanes.versions import History

if TYPE_CHECKING:
    import pandas as pd

    from skylanes.airspace import CompiledAirspace
    from skylanes.planners.fast import Clocks
    from skylanes.planners.replan import Replanned
    from skylanes.plans import Plan
    from skylanes.requests import GroupRequest, Semantics
    from skylanes.trajectory import Trajectory

__all__ = ["InFlight", "InFlightOptions"]

logger = logging.getLogger(__name__)

AFTER_HOLDING = ("rerouted", "diverted", "holding", "landed")
"""What a flight a zone's batch left holding became once retried (its latest version)."""


@dataclass(frozen=True)
class InFlightOptions:
    """How :func:`skylanes.sim.simulate` treats flights once they are approved.

    Parameters
    ----------
    lead
        The steps an answer needs to reach a drone (``1 .. 10``).
    hold
        The most steps a holding drone hovers before it must be replanned.
    deviations
        The probability that a flight deviates once (a navigation error).
    comm_loss
        The probability that a flight loses its link once.
    seed
        Seed of the random draws (one :class:`numpy.random.Generator`).
    conformance
        The thresholds of conformance monitoring (one step lasts one second here).

    Raises
    ------
    ParameterError
        A ``lead`` outside ``1 .. 10``, a negative ``hold``, or a probability outside
        ``[0, 1]``.
    """

    lead: int = 3
    hold: int = 30
    deviations: float = 0.0
    comm_loss: float = 0.0
    seed: int = 0
    conformance: ConformanceSettings = field(default_factory=ConformanceSettings)

    def __post_init__(self) -> None:
        if isinstance(self.lead, bool) or not isinstance(self.lead, int):
            msg = f"lead must be a whole number of steps, got {self.lead!r}"
            raise ParameterError(msg)
        if not 1 <= self.lead <= MAX_LEAD:
            msg = f"lead must be in [1, {MAX_LEAD}], got {self.lead}"
            raise ParameterError(msg)
        if isinstance(self.hold, bool) or not isinstance(self.hold, int) or self.hold < 0:
            msg = f"hold must be a whole number of steps >= 0, got {self.hold!r}"
            raise ParameterError(msg)
        for name in ("deviations", "comm_loss"):
            p = getattr(self, name)
            if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 <= p <= 1.0:
                msg = f"{name} must be a probability in [0, 1], got {p!r}"
                raise ParameterError(msg)


_DEVIATE, _SILENT, _HEARD = 1, 2, 3


class ZoneFeed(Protocol):
    """The zones of a run, added to the airspace as their announcement comes."""

    @property
    def next_announce(self) -> float:
        """The announcement step of the next zone (``inf`` when none is left)."""
        ...  # pragma: no cover - a protocol

    def __call__(self, air: CompiledAirspace) -> None:
        """Add the zones announced at or before the airspace's ``now``."""
        ...  # pragma: no cover - a protocol


@dataclass
class _Counts:
    affected: int = 0
    outcomes: dict[str, int] = field(default_factory=lambda: dict.fromkeys(OUTCOMES, 0))

    def add(self, answer: Replanned) -> None:
        self.affected += 1
        if answer.outcome in self.outcomes:
            self.outcomes[answer.outcome] += 1

    def to_dict(self) -> dict[str, int]:
        return {"affected": self.affected, **self.outcomes}


class InFlight:
    """The flights of a run after their approval, and the events that change them."""

    def __init__(
        self,
        air: CompiledAirspace,
        opts: InFlightOptions,
        *,
        semantics: Semantics,
        clocks: Clocks,
        feed: ZoneFeed,
    ) -> None:
        self.air, self.opts, self.feed = air, opts, feed
        self.semantics, self.clocks = semantics, clocks
        self.rng = np.random.default_rng(opts.seed)
        self.flights: dict[str, Flight] = {}
        self.states: dict[str, FlightState] = {}
        self.silent: set[str] = set()
        self.holding: set[str] = set()
        self._events: list[tuple[int, int, int, str, Any]] = []
        self._seq = 0
        self.zone_counts = _Counts()
        self.deviation_counts = _Counts()
        self.inside = 0
        self.batch_seconds = 0.0
        self.replan_ms_max = 0.0
        self.zone_affected: set[str] = set()
        self.zone_held: set[str] = set()  # left holding by a zone's batch
        self._made: dict[tuple[str, int], tuple[int, str]] = {}

    # -- approvals and draws ----------------------------------------------------------
    def approved(self, request: GroupRequest, plan: Plan) -> None:
        """Follow an allocated plan; draw its deviation and its lost link."""
        op, tr = request.operation_id, plan.trajectory
        self.flights[op] = Flight(request, History.approved(op, tr, plan.visits))
        self.states[op] = FlightState()
        if tr.n_steps < 1:
            return
        if self.rng.random() < self.opts.deviations:
            at = int(self.rng.integers(tr.t0, tr.t_end))
            c = self.opts.conformance.threshold_m(self.air.unit.d)
            size = c * (2.0 - self.rng.random())  # in (c, 2c]
            angle = float(self.rng.uniform(0.0, 2.0 * math.pi))
            self._push(at, _DEVIATE, op, (size * math.cos(angle), size * math.sin(angle)))
        if self.rng.random() < self.opts.comm_loss:
            at = int(self.rng.integers(tr.t0, tr.t_end))
            lost_s = self.opts.conformance.comm_loss_s * float(self.rng.uniform(0.5, 2.0))
            # the step at which the silence has lasted more than comm_loss_s
            past = at + math.floor(self.opts.conformance.comm_loss_s) + 1
            back = at + math.ceil(lost_s)
            if back >= past:
                self._push(past, _SILENT, op, back)

    def _push(self, step: int, kind: int, op: str, payload: object) -> None:
        self._seq += 1
        heapq.heappush(self._events, (step, kind, self._seq, op, payload))

    # -- the run -------------------------------------------------------------------------
    def run_until(self, now: int) -> None:
        """Handle every event and holding retry up to step ``now``, in step order."""
        t = self.air.now
        while True:
            nxt = min(
                self._events[0][0] if self._events else math.inf,
                self.feed.next_announce,
                t + 1 if self._holding() else math.inf,
            )
            nxt = max(nxt, self.air.now)
            if nxt > now:
                return
            step = int(nxt)
            if step > self.air.now:
                self.air.advance(step)
            self._zones(step)
            while self._events and self._events[0][0] <= step:
                _, kind, _, op, payload = heapq.heappop(self._events)
                self._event(kind, op, payload, step)
            if self._holding():
                self._retry(step)
            t = step

    def _holding(self) -> bool:
        return bool(self.holding - self.silent)

    def _zones(self, step: int) -> None:
        before = {h.zone_id for h in self.air.zones}
        self.feed(self.air)
        ids = [h.zone_id for h in self.air.zones if h.zone_id not in before]
        if not ids:
            return
        flying = self._flying()
        t0 = time.perf_counter()
        out = reroute(
            self.air,
            flying,
            ids,
            step,
            lead=self.opts.lead,
            semantics=self.semantics,
            clocks=self.clocks,
            hold=self.opts.hold,
        )
        self.batch_seconds += time.perf_counter() - t0
        self.replan_ms_max = max([self.replan_ms_max, *out.replan_ms.values()])
        self.inside += len(out.inside)
        for op in out.order:
            self.zone_counts.add(out.answers[op])
            self.zone_affected.add(op)
            if out.answers[op].outcome == "holding":
                self.zone_held.add(op)
            self._record(op, out.histories[op], out.answers[op], step, "zone")
        logger.info("zones %s at step %d: %s", ids, step, out.counts())

    def _flying(self) -> dict[str, Flight]:
        held = self.air.trajectories()
        return {op: f for op, f in self.flights.items() if op in held}

    def _record(self, op: str, history: History, answer: Replanned, step: int, cause: str) -> None:
        if history.number != self.flights[op].history.number:
            self._made[op, history.number] = (step, cause)
        self.flights[op] = replace(self.flights[op], history=history)
        if history.status == "holding":
            self.holding.add(op)
        else:
            self.holding.discard(op)
        self.states[op] = self.states[op].replanned(answer, float(step))

    def _retry(self, step: int) -> None:
        held = self.air.trajectories()
        self.holding = {op for op in self.holding if op in held and held[op].t_end > step}
        flying = {op: self.flights[op] for op in self.holding - self.silent}
        out = retry_holding(
            self.air,
            flying,
            step,
            lead=self.opts.lead,
            semantics=self.semantics,
            clocks=self.clocks,
            hold=self.opts.hold,
        )
        for op in out.order:
            self._record(op, out.histories[op], out.answers[op], step, "hold")

    def _event(self, kind: int, op: str, payload: Any, step: int) -> None:  # noqa: ANN401
        flight = self.flights.get(op)
        tr = self.air.trajectories().get(op)
        if flight is None or tr is None or not tr.t0 <= step < tr.t_end:
            if kind == _HEARD:
                self.silent.discard(op)
            return  # landed, cancelled or not yet flying by then
        if kind == _DEVIATE:
            self._deviate(op, flight, tr, payload, step)
        elif kind == _SILENT:
            self._silent(op, flight, tr, payload, step)
        else:
            self.silent.discard(op)  # replanned from its hover at the next retry

    def _deviate(
        self, op: str, flight: Flight, tr: Trajectory, error: tuple[float, float], step: int
    ) -> None:
        unit = self.air.unit
        planned = planned_positions(unit, tr, [float(step)])[0]
        q = planned + np.array([error[0], error[1], 0.0])
        state = self.states[op].report(self.opts.conformance, unit, tr, float(step), q)
        self.states[op] = state
        if state.state != "nonconforming" or op in self.silent:
            return
        if step + self.opts.lead > tr.t_end:  # the answer would come after its landing
            return
        answer = replan(
            self.air,
            flight.request,
            tr,
            step,
            lead=self.opts.lead,
            semantics=self.semantics,
            clocks=self.clocks,
            hold=self.opts.hold,
            position=q,
            **flight.history.replan_args(),
        )
        self.deviation_counts.add(answer)
        self._record(op, flight.history.record(answer), answer, step, "telemetry")

    def _silent(self, op: str, flight: Flight, tr: Trajectory, back: int, step: int) -> None:
        state = self.states[op].silence(self.opts.conformance, tr, float(step))
        self.states[op] = state
        if state.state != "nonconforming":
            return
        args = flight.history.replan_args()
        args.pop("diverted_to", None)
        hold = self.opts.hold + (back - step) + self.opts.lead
        answer = hold_at(self.air, flight.request, tr, step, hold=hold, **args)
        self.deviation_counts.add(answer)
        self._record(op, flight.history.record(answer), answer, step, "comm_loss")
        if answer.outcome == "holding":
            self.silent.add(op)
            self._push(back, _HEARD, op, None)

    # -- results -------------------------------------------------------------------------
    def flown(self) -> dict[str, Trajectory]:
        """What every flight flies, every version's flown part (see ``History``)."""
        out: dict[str, Trajectory] = {}
        for f in self.flights.values():
            out.update(f.history.flown_trajectories())
        return out

    def disruption(self) -> dict[str, Any]:
        """The summary's ``disruption`` block: zones announced during the run."""
        delays = []
        for op in sorted(self.zone_affected):
            h = self.flights[op].history
            if h.current.outcome != "cancelled":
                delays.append(h.current.trajectory.t_end - h.versions[0].trajectory.t_end)
        later = Counter[str](self.flights[op].history.current.outcome for op in self.zone_held)
        return {
            **self.zone_counts.to_dict(),
            "after_holding": {k: later.get(k, 0) for k in AFTER_HOLDING},
            "inside_at_announce": self.inside,
            "extra_delay_s_mean": round(float(np.mean(delays)), 4) if delays else None,
            "replan_batch_seconds": round(self.batch_seconds, 6),
            "replan_ms_max": round(self.replan_ms_max, 4),
        }

    def deviations(self) -> dict[str, int]:
        """The summary's ``deviations`` block: navigation errors and lost links."""
        return self.deviation_counts.to_dict()

    def versions_table(self) -> pd.DataFrame:
        """One row per version of every flight (``versions.parquet``).

        Columns: ``operation_id``, ``version`` (0: as approved), ``outcome``, ``since``,
        ``take_off``, ``landing``, ``landing_vertex``, ``rejoined``, ``reason``, ``step``
        (the step it was planned at; ``None`` for version 0), ``cause`` (what asked for
        it: ``zone``, ``telemetry`` (a deviation), ``comm_loss`` or ``hold`` (a holding
        flight replanned again)), and the version's whole trajectory: ``vertices`` (one
        per step from ``take_off`` to ``landing``) and ``ground`` (one flag per step).
        """
        import pandas as pd

        rows = []
        for f in self.flights.values():
            op = f.history.operation_id
            for v in f.history.versions:
                step, cause = self._made.get((op, v.number), (None, None))
                rows.append(
                    {
                        "operation_id": op,
                        "version": v.number,
                        "outcome": v.outcome,
                        "since": v.since,
                        "take_off": v.trajectory.t0,
                        "landing": v.trajectory.t_end,
                        "landing_vertex": v.landing,
                        "rejoined": v.rejoined,
                        "reason": v.reason,
                        "step": step,
                        "cause": cause,
                        "vertices": v.trajectory.vertices.tolist(),
                        "ground": v.trajectory.ground_flags.tolist(),
                    }
                )
        table = pd.DataFrame(rows)
        if len(table):
            table = table.astype({"landing_vertex": "Int64", "step": "Int64", "cause": "string"})
        return table
