"""The simulation runner: feed a request stream to a planner on one airspace.

Requests are planned in arrival order. Before each, the airspace drops the steps that have
passed (``advance`` to the request's arrival step), so it only holds traffic in flight. The
planning time of each request is measured with a monotonic clock around the planner call
alone (no I/O); the fast planner's kernels are compiled or loaded before the first one
(:func:`skylanes.planners.warmup.warm_up`), so that is not planning time either.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from skylanes.airspace import Airspace, CompiledAirspace, HoverPolicy
from skylanes.delivery import DeliveryRequest, plan_delivery
from skylanes.errors import InvalidRequestError, ParameterError
from skylanes.planners.baseline import baseline_plan
from skylanes.planners.fast import CLOCKS, fast_plan
from skylanes.planners.reference import utm_compute_path
from skylanes.planners.warmup import warm_up
from skylanes.plans import Plan, Rejection, RejectionReason
from skylanes.requests import GroupRequest
from skylanes.sim._inflight import InFlight, InFlightOptions

if TYPE_CHECKING:
    from collections.abc import Callable, Iterable, Sequence

    import pandas as pd

    from skylanes.graph.unit import UnitGraph
    from skylanes.planners.fast import Clocks
    from skylanes.plans import Visit
    from skylanes.requests import Semantics
    from skylanes.sim.workload import StreamRequest
    from skylanes.trajectory import Trajectory
    from skylanes.versions import History
    from skylanes.zones import Blocked, Zone

__all__ = [
    "PLANNERS",
    "InFlightOptions",
    "PlannerOptions",
    "SimulationResult",
    "make_planner",
    "simulate",
]

logger = logging.getLogger(__name__)

PLANNERS: tuple[str, ...] = ("fast", "paper", "baseline")


def make_planner(
    name: str,
    unit: UnitGraph,
    *,
    hover: HoverPolicy,
    semantics: Semantics,
    clocks: Clocks = "greedy",
) -> tuple[Airspace, Callable[[Airspace, GroupRequest], Plan | Rejection]]:
    """A fresh airspace and the planning function for planner ``name``.

    The function plans without allocating, as every planner does by default.
    ``clocks``: how the fast planner treats the ``max_flight`` clocks (see
    :mod:`skylanes.planners`); the simulator's default is the paper's greedy clocks, the
    only ones the other planners have.
    """
    if clocks not in CLOCKS:
        msg = f"clocks must be one of {', '.join(CLOCKS)}, got {clocks!r}"
        raise ParameterError(msg)
    if clocks != "greedy" and name != "fast":
        msg = f"clocks {clocks!r} needs the fast planner: the others have greedy clocks only"
        raise ParameterError(msg)
    if name == "fast":
        air: Airspace = CompiledAirspace(unit, hover=hover)

        def plan_fast(a: Airspace, r: GroupRequest) -> Plan | Rejection:
            if not isinstance(a, CompiledAirspace):
                msg = "the fast planner needs a CompiledAirspace"
                raise InvalidRequestError(msg)
            return fast_plan(a, r, semantics=semantics, clocks=clocks)

        return air, plan_fast
    if name == "baseline":

        def plan_baseline(a: Airspace, r: GroupRequest) -> Plan | Rejection:
            return baseline_plan(a, r, semantics=semantics)

        return Airspace(unit, hover=hover), plan_baseline
    if name == "paper":
        if semantics != "paper":
            msg = "the paper's reference planner implements the paper's semantics only"
            raise ParameterError(msg)
        return Airspace(unit, hover=hover), utm_compute_path
    msg = f"unknown planner {name!r}: choose one of {', '.join(PLANNERS)}"
    raise ParameterError(msg)


@dataclass
class SimulationResult:
    """Per-request records, every approved trajectory, and the summary figures."""

    records: pd.DataFrame
    trajectories: dict[str, Trajectory]
    wall_seconds: float
    settings: dict[str, Any] = field(default_factory=dict)
    visits: dict[str, tuple[Visit, ...]] = field(default_factory=dict)
    zones: tuple[Zone, ...] = ()
    """The zones of the run (each in the airspace from its ``announce`` step on)."""
    zone_crs: str | None = None
    """The CRS the zones were placed in (the graph's, unless it has none)."""
    lead: int | None = None
    """The in-flight replanning lead (``None``: no in-flight replanning)."""
    versions: pd.DataFrame | None = None
    """Every version of every flight, with in-flight replanning."""
    inflight: dict[str, Any] = field(default_factory=dict)
    """The summary's ``disruption`` and ``deviations`` blocks, with in-flight replanning."""
    histories: dict[str, History] = field(default_factory=dict)
    """Every flight's versions, with in-flight replanning."""

    def summary(self) -> dict[str, Any]:
        """The figures of the run (without the separation check)."""
        rec = self.records
        n = len(rec)
        admitted = rec[rec["admitted"]]
        plan_ms = rec["plan_ms"].to_numpy(dtype=float)
        reasons = rec.loc[~rec["admitted"], "reason"].value_counts().to_dict()
        return {
            **self.settings,
            "requests": n,
            "admitted": len(admitted),
            "admission_ratio": round(len(admitted) / n, 6) if n else 0.0,
            "mean_tour_delay_s": round(float(admitted["tour_delay_s"].mean()), 4)
            if len(admitted)
            else None,
            "plan_seconds_total": round(float(plan_ms.sum()) / 1000, 4),
            "plan_ms_median": round(float(np.median(plan_ms)), 4) if n else None,
            "plan_ms_p99": round(float(np.percentile(plan_ms, 99)), 4) if n else None,
            "wall_seconds": round(self.wall_seconds, 3),
            "peak_in_flight": peak_in_flight(self.trajectories.values()),
            "rejections": {str(k): int(v) for k, v in reasons.items()},
            **self._zone_summary(),
            **self._delivery_summary(),
            **self.inflight,
        }

    def _zone_summary(self) -> dict[str, Any]:
        """``zone_rejections``: per zone, the rejections with reason ``zone`` that name it."""
        if not self.zones or "rejection_zones" not in self.records:
            return {}
        named = self.records["rejection_zones"].dropna()
        counts: dict[str, int] = {}
        for ids in named.tolist():
            for z in str(ids).split(","):
                counts[z] = counts.get(z, 0) + 1
        return {"zone_rejections": dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))}

    def _delivery_summary(self) -> dict[str, Any]:
        rec = self.records
        if "case" not in rec or (
            rec["case"].isna().all() and rec["delay_to_client_s"].isna().all()
        ):
            return {}
        admitted = rec[rec["admitted"]]
        cases = admitted["case"].dropna().astype(int).value_counts().sort_index()
        return {
            "mean_delay_to_client_s": round(float(admitted["delay_to_client_s"].mean()), 4)
            if len(admitted)
            else None,
            "cases": {f"case_{k}": int(v) for k, v in cases.items()},
        }


def peak_in_flight(trajectories: Iterable[Trajectory]) -> int:
    """Largest number of operations between take-off and landing at one step."""
    events: list[tuple[int, int]] = []
    for tr in trajectories:
        events.append((tr.t0, 1))
        events.append((tr.t_end, -1))
    events.sort()
    cur = best = 0
    for _, delta in events:
        cur += delta
        best = max(best, cur)
    return best


@dataclass(frozen=True)
class PlannerOptions:
    """How :func:`simulate` plans: the planner, the airspace's hover policy and its options.

    Parameters
    ----------
    planner
        ``"fast"``, ``"paper"`` or ``"baseline"``.
    hover, semantics
        Hover policy of the airspace and semantics of the requests.
    clocks
        How the fast planner treats the ``max_flight`` clocks: ``"greedy"`` (the paper's,
        the default here), ``"certified"`` or ``"pareto"`` (exact; see
        :mod:`skylanes.planners` for why each entry point has its default).
    workers
        Threads that plan at once (``fast`` planner and group requests only). With more
        than one, rounds of requests are planned side by side on the same airspace and
        then committed in arrival order; a plan that meets one committed before it in its
        round is planned again (see :func:`_speculative_rounds`). Every request is still
        answered on everything admitted before it, first come, first served.

    Examples
    --------
    >>> PlannerOptions(planner="paper", hover="free")
    PlannerOptions(planner='paper', hover='free', semantics='paper', clocks='greedy', workers=1)
    """

    planner: str = "fast"
    hover: HoverPolicy = "reserved"
    semantics: Semantics = "paper"
    clocks: Clocks = "greedy"
    workers: int = 1


def simulate(  # noqa: PLR0913 - the run's parts
    unit: UnitGraph,
    requests: Sequence[StreamRequest],
    options: PlannerOptions | None = None,
    *,
    progress: Callable[[int, int], None] | None = None,
    zones: Sequence[Zone] = (),
    zone_crs: str | None = None,
    inflight: InFlightOptions | None = None,
) -> SimulationResult:
    """Plan ``requests`` in arrival order on one fresh airspace.

    Each zone of ``zones`` goes into the airspace at its ``announce`` step (at the start
    when it has none), before the first request planned from then on. Without
    ``inflight``, flights approved before keep their plans
    (:func:`skylanes.sim.outputs.verify_result` counts their zone incursions); with it,
    the flights a zone crosses after ``announce + lead`` are rerouted at its
    announcement, and flights deviate and lose their links as it says (see
    :mod:`skylanes.sim._inflight`): the result's trajectories are then what each flight
    flies (every version's flown part) and its ``versions`` table lists every version.

    Parameters
    ----------
    unit
        The flight graph.
    requests
        The stream (sorted by arrival here).
    options
        The planner and its options (:class:`PlannerOptions`; its defaults when ``None``:
        the fast planner, hover ``reserved``, the paper's semantics and greedy clocks, one
        worker).
    progress
        Called as ``progress(done, total)`` after each request.
    zones
        Airspace constraints (:func:`skylanes.zones.load_zones`).
    zone_crs
        The CRS to place the zones in when the graph has none (a ``grid:`` map).
    inflight
        In-flight replanning (:class:`~skylanes.sim._inflight.InFlightOptions`): the fast
        planner, one worker and group requests only.

    Raises
    ------
    ParameterError
        An unknown planner or clocks, ``workers`` not a positive integer, more than one
        worker with another planner than ``fast`` or with deliveries, a combination the
        planner does not have (see :func:`make_planner`), or ``inflight`` with another
        planner, more than one worker or deliveries.
    """
    import pandas as pd

    opts = options if options is not None else PlannerOptions()
    planner, hover, semantics = opts.planner, opts.hover, opts.semantics
    workers, clocks = opts.workers, opts.clocks
    if not isinstance(workers, int) or workers < 1:
        msg = f"workers must be a positive integer, got {workers!r}"
        raise ParameterError(msg)
    air, plan = make_planner(planner, unit, hover=hover, semantics=semantics, clocks=clocks)
    feed = ZoneFeed(unit, zones, crs=zone_crs)
    feed(air)
    ordered = sorted(requests, key=lambda r: (r.arrival_s, r.request_id))
    tracker = _tracker(air, opts, ordered, inflight, feed)
    if planner == "fast" and ordered:
        # compile (first run) or load the kernels now: neither is planning time
        warm_up(unit, hover=hover, semantics=semantics, clocks=clocks)
    rows = []
    trajectories: dict[str, Trajectory] = {}
    visits: dict[str, tuple[Visit, ...]] = {}
    wall0 = time.perf_counter()
    if workers > 1:
        if planner != "fast" or any(isinstance(r.request, DeliveryRequest) for r in ordered):
            msg = "more than one worker needs the fast planner and group requests"
            raise ParameterError(msg)
        assert isinstance(air, CompiledAirspace)  # the fast planner's
        answers = _speculative_rounds(air, ordered, opts, progress, feed=feed)
    else:
        answers = _sequential(air, plan, ordered, progress, feed=feed, tracker=tracker)
    for item, answer, plan_ms, case in answers:
        rows.append(_row(item, answer, plan_ms, case))
        if answer.approved:
            op = item.request.operation_id
            trajectories[op] = answer.trajectory  # type: ignore[union-attr]
            visits[op] = answer.visits  # type: ignore[union-attr]
    wall = time.perf_counter() - wall0
    records = pd.DataFrame(rows)
    if len(records):
        records = records.astype({"take_off": "Int64", "landing": "Int64"})
        records["tour_delay_s"] = records["tour_delay_s"].astype(float)
        records["delay_to_client_s"] = records["delay_to_client_s"].astype(float)
        records["case"] = records["case"].astype("Int64")
    settings: dict[str, Any] = {"planner": planner, "hover": hover, "semantics": semantics}
    if clocks != "greedy":
        settings["clocks"] = clocks
    if zones:
        settings["zones"] = len(zones)
    crs = zone_crs if zone_crs is not None else unit.crs
    result = SimulationResult(records, trajectories, wall, settings, visits, tuple(zones), crs)
    if tracker is not None:
        _finish(air, tracker, result)
    return result


def _finish(air: Airspace, tracker: InFlight, result: SimulationResult) -> None:
    """The flights flown to their landings; the result gets what they flew."""
    tracker.run_until(max([air.now, *(tr.t_end for tr in air.trajectories().values())]))
    result.trajectories = tracker.flown()
    result.lead = tracker.opts.lead
    result.versions = tracker.versions_table()
    result.histories = {op: f.history for op, f in tracker.flights.items()}
    result.inflight = {"disruption": tracker.disruption(), "deviations": tracker.deviations()}
    result.settings["lead"] = result.lead


def _tracker(
    air: Airspace,
    opts: PlannerOptions,
    ordered: Sequence[StreamRequest],
    inflight: InFlightOptions | None,
    feed: ZoneFeed,
) -> InFlight | None:
    """The in-flight part of a run, or ``None`` without ``inflight``.

    Raises
    ------
    ParameterError
        Another planner than ``fast``, more than one worker, or deliveries.
    """
    if inflight is None:
        return None
    if opts.planner != "fast" or opts.workers != 1:
        msg = "in-flight replanning needs the fast planner and one worker"
        raise ParameterError(msg)
    if any(isinstance(r.request, DeliveryRequest) for r in ordered):
        msg = "in-flight replanning plans group requests only, not deliveries"
        raise ParameterError(msg)
    assert isinstance(air, CompiledAirspace)
    return InFlight(air, inflight, semantics=opts.semantics, clocks=opts.clocks, feed=feed)


def _row(
    item: StreamRequest, answer: Plan | Rejection, plan_ms: float, case: int | None
) -> dict[str, Any]:
    """The record of one request: what was asked, the answer, and the planning time."""
    req = item.request
    if isinstance(req, DeliveryRequest):
        visits_of = answer.visits if isinstance(answer, Plan) else ()
        groups, size = len(visits_of), len(req.start_warehouses)
    else:
        groups, size = req.n_groups, max(len(g) for g in req.groups)
    row: dict[str, Any] = {
        "request_id": item.request_id,
        "operation_id": req.operation_id,
        "arrival_s": item.arrival_s,
        "groups": groups,
        "group_size": size,
        "admitted": answer.approved,
        "reason": None,
        "rejection_zones": None,
        "take_off": None,
        "landing": None,
        "tour_delay_s": None,
        "case": case,
        "delay_to_client_s": None,
        "plan_ms": plan_ms,
    }
    if answer.approved:
        tr = answer.trajectory  # type: ignore[union-attr]
        row.update(take_off=tr.t0, landing=tr.t_end, tour_delay_s=tr.t_end - item.arrival_s)
        if isinstance(req, DeliveryRequest):
            client_group = 1 if case in (1, 2) else 2  # the client's place in its case
            at_client = answer.visits[client_group].arrival  # type: ignore[union-attr]
            row["delay_to_client_s"] = at_client - item.arrival_s
    else:
        assert isinstance(answer, Rejection)
        row["reason"] = answer.reason.value
        if answer.zones:  # (reason zone: the zones named, comma-separated)
            row["rejection_zones"] = ",".join(answer.zones)
    return row


SHRINK_EVERY = 100
"""Simulated seconds between two compactions of a compiled airspace's block pool."""


class _Tidy:
    """Compact the block pool of a compiled airspace now and then (by simulated time).

    See :meth:`~skylanes.airspace.CompiledAirspace.compact`: the counts do not change, so
    neither do the plans; the next searches read less memory.
    """

    def __init__(self, air: Airspace) -> None:
        self.air = air if isinstance(air, CompiledAirspace) else None
        self.next: float = SHRINK_EVERY

    def __call__(self, arrival_s: float) -> None:
        if self.air is not None and arrival_s >= self.next:
            self.air.compact()
            self.next = arrival_s + SHRINK_EVERY


class ZoneFeed:
    """The zones of a run, put into the airspace as their ``announce`` step comes.

    Each zone is placed on the graph once, at the start; calling the feed with the
    airspace adds those announced at or before its ``now``.
    """

    def __init__(self, unit: UnitGraph, zones: Sequence[Zone], *, crs: str | None = None) -> None:
        from skylanes.zones import blocked_resources

        placed = [(z, blocked_resources(unit, z, crs=crs)) for z in zones]
        placed.sort(key=lambda p: -math.inf if p[0].announce is None else p[0].announce)
        self._pending: list[tuple[Zone, Blocked]] = placed

    @property
    def next_announce(self) -> float:
        """The announcement step of the next zone to come (``inf`` when none is left)."""
        if not self._pending:
            return math.inf
        a = self._pending[0][0].announce
        return -math.inf if a is None else a

    def __call__(self, air: Airspace) -> None:
        while self._pending and self.next_announce <= air.now:
            zone, blocked = self._pending.pop(0)
            air.add_zone(blocked, start=zone.start, end=zone.end)
            logger.info("zone %s announced at step %d", zone.id, air.now)


Answer = tuple["StreamRequest", "Plan | Rejection", float, "int | None"]
"""``(request, answer, planning milliseconds, delivery case)``."""


def _sequential(
    air: Airspace,
    plan: Callable[[Airspace, GroupRequest], Plan | Rejection],
    ordered: Sequence[StreamRequest],
    progress: Callable[[int, int], None] | None,
    *,
    feed: ZoneFeed | None = None,
    tracker: InFlight | None = None,
) -> list[Answer]:
    out: list[Answer] = []
    tidy = _Tidy(air)
    for i, item in enumerate(ordered):
        now = math.floor(item.arrival_s)
        if tracker is not None:
            tracker.run_until(now)  # (zones announced by then, with their reroutes)
        if now > air.now:
            air.advance(now)
            tidy(item.arrival_s)
        if feed is not None:
            feed(air)
        req = item.request
        case = None
        t0 = time.perf_counter()
        if isinstance(req, DeliveryRequest):
            result = plan_delivery(air, req, plan, allocate=True)
            answer, case = result.answer, result.case
        else:
            answer = plan(air, req)
            if isinstance(answer, Plan):
                air.allocate(answer.operation_id, answer.trajectory)
                if tracker is not None:
                    tracker.approved(req, answer)
        out.append((item, answer, (time.perf_counter() - t0) * 1000.0, case))
        if progress is not None:
            progress(i + 1, len(ordered))
    return out


def _for_zones(answer: Rejection) -> bool:
    """Whether a rejection names zones (reason ``zone``)."""
    return answer.reason is RejectionReason.ZONE and answer.conflict is None


ROUND_PER_WORKER = 2
"""Requests per worker in one round of :func:`_speculative_rounds`."""


def _speculative_rounds(
    air: CompiledAirspace,
    ordered: Sequence[StreamRequest],
    opts: PlannerOptions,
    progress: Callable[[int, int], None] | None,
    *,
    feed: ZoneFeed | None = None,
) -> list[Answer]:
    """Plan rounds of requests in parallel threads, commit them in arrival order.

    ``opts`` gives the workers, the semantics and the clocks.

    A round is the next ``ROUND_PER_WORKER * workers`` requests not yet answered. The
    airspace advances to the first one's arrival; every request of the round is planned
    (without allocating) on that same state by the threads (the numba search releases the
    GIL). Then, in order: a rejection stands (on more traffic there is no more room); a
    plan that is still conflict-free after the commits before it is allocated (it is as
    good as a plan made on them: the same search would find no earlier arrival); at the
    first plan that is not (or the first rejection for zones after a commit of the round:
    told apart with the zones lifted on fewer flights, it might not be on more), the round
    stops, and that request and the rest are planned again in the next round, on the
    committed state (keeping older plans longer does not
    pay: they meet more commits and are planned again more often). So every request is answered on
    everything admitted before it, in arrival order, as in the sequential run; the
    trajectories may differ from it where equally early ones tie. A round ends before the
    first request that arrives after a zone's announcement. Planning time counts
    every attempt of a request. Deterministic: it depends on the stream only.
    """
    from concurrent.futures import ThreadPoolExecutor

    workers, semantics, clocks = opts.workers, opts.semantics, opts.clocks

    def attempt(req: GroupRequest | DeliveryRequest) -> tuple[Plan | Rejection, float]:
        assert isinstance(req, GroupRequest)
        t0 = time.perf_counter()
        answer = fast_plan(air, req, semantics=semantics, clocks=clocks)
        return answer, (time.perf_counter() - t0) * 1000.0

    out: list[Answer] = []
    spent: dict[int, float] = {}  # planning time of earlier attempts, by request index
    size = ROUND_PER_WORKER * workers
    i = 0
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="skylanes-plan") as pool:
        tidy = _Tidy(air)
        while i < len(ordered):
            now = math.floor(ordered[i].arrival_s)
            if now > air.now:
                air.advance(now)
                tidy(ordered[i].arrival_s)
            batch = ordered[i : i + size]
            if feed is not None:
                feed(air)
                # (the first arrives before the next announcement: fed above)
                batch = [b for b in batch if math.floor(b.arrival_s) < feed.next_announce]
            results = list(pool.map(attempt, [item.request for item in batch]))
            first = i
            committed = False  # whether a plan of this round went in before
            for k, (item, (answer, ms)) in enumerate(zip(batch, results, strict=True)):
                total = spent.pop(i, 0.0) + ms
                if isinstance(answer, Plan):
                    again = not air.try_allocate(answer.operation_id, answer.trajectory)
                    committed = committed or not again
                else:
                    # a rejection for zones was told apart on fewer flights: the flights
                    # committed since may leave no room even without the zones
                    again = committed and _for_zones(answer)
                if again:
                    if k == 0:  # pragma: no cover - planned on this very state
                        msg = f"the planner returned a conflicting plan for {item}"
                        raise AssertionError(msg)
                    spent[i] = total  # met a plan committed in this round: again
                    for j in range(k + 1, len(batch)):  # and the rest of the round
                        spent[first + j] = spent.get(first + j, 0.0) + results[j][1]
                    break
                out.append((item, answer, total, None))
                i += 1
                if progress is not None:
                    progress(i, len(ordered))
    return out
