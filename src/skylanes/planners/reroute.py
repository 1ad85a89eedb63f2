"""Rerouting every operation a zone announced in flight crosses, in one batch.

When zones are announced at step ``T``, :func:`reroute` finds every approved operation
whose remaining trajectory from ``T + lead`` on uses a resource they block while they
are active, and replans each with :func:`~skylanes.planners.replan.replan`, one after
the other on the airspace the previous ones left: the highest priority first, then the
earliest incursion, then by operation id. Until ``T + lead`` every drone keeps flying
its reserved trajectory (the safe reading of the paper's "detached hover": it reserves
nothing that others hold); a drone inside a zone at ``T + lead`` leaves it by the
fastest way out, or lands. Each new plan is checked against everything allocated, the
batch's earlier answers included, so the separation promise holds, and from
``T + lead`` on no drone enters an active zone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from skylanes.errors import InvalidRequestError
from skylanes.planners.replan import MAX_LEAD, InStep, Replanned, _replan

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from skylanes.airspace import CompiledAirspace
    from skylanes.planners.fast import Clocks
    from skylanes.requests import GroupRequest, Semantics
    from skylanes.versions import History

__all__ = ["OUTCOMES", "Flight", "Rerouted", "affected_operations", "reroute", "retry_holding"]

OUTCOMES: tuple[str, ...] = ("rerouted", "diverted", "holding", "landed", "cancelled")
"""The outcomes a batch counts (an ``unchanged`` answer changes nothing)."""


@dataclass(frozen=True)
class Flight:
    """What the batch needs to know of one approved operation.

    Attributes
    ----------
    request
        Its original request.
    history
        Its versions (:class:`~skylanes.versions.History`); the last is the one the
        airspace holds.
    landing_sites
        Where it may divert to (``None``: back to its first group).
    """

    request: GroupRequest
    history: History
    landing_sites: tuple[int, ...] | None = None


@dataclass(frozen=True)
class Rerouted:
    """The answer of :func:`reroute` (or :func:`retry_holding`).

    Attributes
    ----------
    order
        The operations replanned, in the order they were (highest priority first, then
        earliest incursion).
    answers
        Each one's :class:`~skylanes.planners.replan.Replanned`.
    histories
        Each one's history with its new version recorded.
    first_incursion
        Each one's first step in a zone from ``T + lead`` on.
    inside
        The operations inside a zone at the step their replan starts from (they leave it
        by the fastest way out, or land).
    replan_ms
        Each one's replanning time, in milliseconds.
    """

    order: tuple[str, ...] = ()
    answers: dict[str, Replanned] = field(default_factory=dict)
    histories: dict[str, History] = field(default_factory=dict)
    first_incursion: dict[str, int] = field(default_factory=dict)
    inside: tuple[str, ...] = ()
    replan_ms: dict[str, float] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        """How many answers had each outcome of :data:`OUTCOMES`, and how many changed."""
        out = dict.fromkeys(OUTCOMES, 0)
        for a in self.answers.values():
            if a.outcome in out:
                out[a.outcome] += 1
        return out


def affected_operations(
    airspace: CompiledAirspace, zone_ids: Sequence[str], first: int
) -> dict[str, int]:
    """Operations holding a resource of one of the zones at a step it blocks, from ``first``.

    Returns
    -------
    dict
        Operation id to its first such step.

    Raises
    ------
    UnknownZoneError
        A zone is not in the airspace.
    """
    out: dict[str, int] = {}
    for zid in zone_ids:
        hold = airspace.zone(zid)
        lo = max(first, -(2**62) if hold.start is None else hold.start)
        hi = 2**62 if hold.end is None else hold.end
        for op, times, res in airspace.held_arrays():
            hit = (times >= lo) & (times < hi) & np.isin(res, hold.resources)
            if hit.any():
                step = int(times[hit].min())
                out[op] = min(step, out.get(op, step))
    return out


def reroute(  # noqa: PLR0913 - replan's keywords
    airspace: CompiledAirspace,
    flights: Mapping[str, Flight],
    zone_ids: Sequence[str],
    announce: int,
    *,
    lead: int = 3,
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
    hold: int = 30,
    priorities: Mapping[str, int] | None = None,
) -> Rerouted:
    """Replan every operation that zones announced at step ``announce`` cross.

    Parameters
    ----------
    airspace
        The airspace, the zones ``zone_ids`` already in it (``add_zone``), its ``now`` at
        most ``announce``. Changed as the answers say.
    flights
        The approved operations, by id (those the airspace holds); operations of the
        airspace missing here are left as they are, and refused if a zone crosses them.
    zone_ids
        The zones announced.
    announce
        The step ``T`` at which they are announced.
    lead
        The steps an answer needs to reach a drone (``1 .. MAX_LEAD``): what each
        operation flies up to ``T + lead`` is kept.
    semantics, clocks, hold
        As for :func:`~skylanes.planners.replan.replan`.
    priorities
        Each operation's priority (missing: 0): the batch replans the highest first.

    Returns
    -------
    Rerouted

    Raises
    ------
    InvalidRequestError
        A zone crosses an operation ``flights`` does not have, a bad ``lead``, or as
        for :func:`~skylanes.planners.replan.replan`.
    UnknownZoneError
        A zone is not in the airspace.
    """
    if isinstance(lead, bool) or not isinstance(lead, int) or not 1 <= lead <= MAX_LEAD:
        msg = f"lead must be a whole number of steps in [1, {MAX_LEAD}], got {lead!r}"
        raise InvalidRequestError(msg)
    first = affected_operations(airspace, zone_ids, announce + lead)
    missing = sorted(op for op in first if op not in flights)
    if missing:
        msg = f"zones {list(zone_ids)} cross operations not given: {missing[:5]}"
        raise InvalidRequestError(msg)
    rank = priorities or {}
    order = sorted(first, key=lambda op: (-rank.get(op, 0), first[op], op))
    return _replan_each(
        airspace, flights, order, announce, lead, semantics, clocks, hold, first=first
    )


def retry_holding(  # noqa: PLR0913 - replan's keywords
    airspace: CompiledAirspace,
    flights: Mapping[str, Flight],
    now: int,
    *,
    lead: int = 3,
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
    hold: int = 30,
) -> Rerouted:
    """Replan again every holding operation of ``flights`` (by operation id).

    A holding operation hovers for a bounded time and is tried again each step: towards
    its remaining groups, then a landing site, then it holds again (or lands).
    """
    order = sorted(
        op
        for op, f in flights.items()
        if f.history.status == "holding" and op in airspace.trajectories()
    )
    return _replan_each(airspace, flights, order, now, lead, semantics, clocks, hold)


def _replan_each(  # noqa: PLR0913, PLR0917 - the batch's arguments
    airspace: CompiledAirspace,
    flights: Mapping[str, Flight],
    order: Sequence[str],
    now: int,
    lead: int,
    semantics: Semantics,
    clocks: Clocks,
    hold: int,
    *,
    first: dict[str, int] | None = None,
) -> Rerouted:
    answers: dict[str, Replanned] = {}
    histories: dict[str, History] = {}
    inside: list[str] = []
    ms: dict[str, float] = {}
    held = airspace.trajectories()
    n_edges = airspace.unit.n_edges
    scratch = InStep()  # one copy to plan on for the whole batch, kept in step
    for op in order:
        flight = flights[op]
        tr = held[op]
        at = now + lead
        if tr.t0 < at <= tr.t_end and airspace.zones_at(
            n_edges + int(tr.vertices[at - tr.t0]), at
        ):
            inside.append(op)
        t0 = time.perf_counter()
        answer = _replan(
            airspace,
            flight.request,
            tr,
            now,
            lead=lead,
            landing_sites=flight.landing_sites,
            semantics=semantics,
            clocks=clocks,
            hold=hold,
            in_step=scratch,
            **flight.history.replan_args(),
        )
        ms[op] = (time.perf_counter() - t0) * 1000.0
        answers[op] = answer
        histories[op] = flight.history.record(answer)
    return Rerouted(tuple(order), answers, histories, dict(first or {}), tuple(inside), ms)
