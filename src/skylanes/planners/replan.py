"""In-flight replanning: move an approved operation's remaining route, or land it, or hold.

:func:`replan` is called for an operation that is flying (or about to) when the airspace
has changed under it, typically when a zone is announced across its route
(``Airspace.operations_in_zone``). The answer needs ``lead`` steps to reach the drone, so
the operation keeps everything up to ``now + lead`` and only what follows is planned
again, with the fast planner, from the vertex the drone holds then:

1. **unchanged**: nothing the operation holds from ``now + lead`` on is blocked by
   anything but itself (a zone that does not cross it): nothing is changed;
2. **rerouted**: its remaining waypoint groups under its original time constraints;
3. **diverted**: the nearest reachable landing site (the earliest arrival);
4. **holding**: it hovers at that vertex for as long as the hover point is free (up to
   ``hold`` steps) and must be replanned again before that ends.

Every outcome but the first releases the old steps from ``now + lead`` on and allocates
the new ones in one act (:meth:`~skylanes.airspace.Airspace.replace`); a plan that is not
found changes nothing. docs/inflight.md describes the contract.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np
import numpy.typing as npt

from skylanes.airspace import CompiledAirspace
from skylanes.errors import InvalidRequestError
from skylanes.planners.fast import DEFAULT_HORIZON, _check_options, _require_compiled, fast_plan
from skylanes.plans import Plan, Visit
from skylanes.requests import Constraint, Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from skylanes.graph.unit import UnitGraph
    from skylanes.planners.fast import Clocks
    from skylanes.requests import Semantics

__all__ = ["MAX_LEAD", "REACH_TOLERANCE_M", "Outcome", "Replanned", "hold_at", "replan"]

logger = logging.getLogger(__name__)

Outcome = Literal["unchanged", "rerouted", "diverted", "holding", "landed", "cancelled"]
"""What :func:`replan` did."""

MAX_LEAD = 10
"""The largest ``lead`` :func:`replan` takes, in steps."""

REACH_TOLERANCE_M = 1e-6
"""Metres a drone off its plan may lie beyond ``lead * d`` of a vertex it rejoins at."""


@dataclass(frozen=True)
class Replanned:
    """The answer of :func:`replan`.

    Attributes
    ----------
    outcome
        ``"unchanged"``, ``"rerouted"``, ``"diverted"`` or ``"holding"``.
    trajectory
        The operation's trajectory now allocated, from its original take-off: its steps
        before ``since`` are the old ones.
    version
        The ``version`` given to :func:`replan`, plus one when the trajectory changed.
    visits
        The group visits of a rerouted trajectory (the old ones before ``since``); the
        visits kept from the old plan otherwise.
    since
        The first step that was planned again (``now + lead``, or the end of a dwell in
        progress then).
    landing
        The landing site of a diverted operation, else ``None``.
    reason
        Why the remaining groups (and, when holding, the landing sites) could not be
        reached, else ``None``.
    left_zones
        The zones the drone was inside at ``since`` and leaves by the fastest way out
        (out of several, by a way that enters none of them again: docs/inflight.md)
        (its new steps may use their resources: pass them on as ``through`` to replay
        the swap with :meth:`~skylanes.airspace.Airspace.replace`).
    rejoined
        Whether the drone was off its plan and rejoins the graph at ``since`` (replay
        with ``rejoin=True``).
    """

    outcome: Outcome
    trajectory: Trajectory
    version: int
    visits: tuple[Visit, ...] = ()
    since: int = 0
    landing: int | None = None
    reason: str | None = None
    left_zones: tuple[str, ...] = ()
    rejoined: bool = False

    @property
    def changed(self) -> bool:
        """Whether the airspace now holds another trajectory for the operation."""
        return self.outcome != "unchanged"


def replan(  # noqa: PLR0913 - the planners' shared keywords and the fallbacks'
    airspace: CompiledAirspace,
    request: GroupRequest,
    trajectory: Trajectory,
    now: int,
    *,
    lead: int = 3,
    visits: Sequence[Visit] | None = None,
    landing_sites: Sequence[int] | None = None,
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
    hold: int = 30,
    version: int = 0,
    default_horizon: int = DEFAULT_HORIZON,
    diverted_to: int | None = None,
    position: npt.ArrayLike | None = None,
) -> Replanned:
    """Plan again what an approved operation flies after ``now + lead``.

    Parameters
    ----------
    airspace
        The airspace that holds the operation (``request.operation_id``), with whatever
        changed since it was approved (a zone added, say). Changed only as the outcome
        says.
    request
        The operation's original request: its groups, earliest departure, constraints
        and horizon.
    trajectory
        Its approved trajectory, the one the airspace holds.
    now
        The present step (at least the airspace's ``now``).
    lead
        The steps the answer needs to reach the drone, ``1 .. MAX_LEAD``: everything up
        to ``now + lead`` is kept as it is. A dwell in progress at ``now + lead`` is kept
        to its end, and an operation that has not taken off by then is planned again from
        its take-off step (the first step planned again is :attr:`Replanned.since`; the
        new plan may take off later, waiting on the ground).
    visits
        The plan's group visits (:attr:`~skylanes.plans.Plan.visits`). Without them they
        are found from the trajectory: each group at the first vertex of it that the
        trajectory reaches after the previous group (staying there for its dwell), the
        last group at the landing.
    landing_sites
        Unit vertices to divert to when the remaining groups cannot be reached; by
        default the vertices of the request's first group (back to where it came from).
    semantics
        The request's semantics (``"paper"`` or ``"skylanes"``), which say when its
        ``max_flight`` clocks started. A drone in the air is planned under paper
        semantics whatever they are (it cannot wait on the ground), with its
        constraints converted to mean the same.
    clocks
        As for :func:`~skylanes.planners.fast_plan`.
    hold
        The most steps a holding operation hovers (``0``: it keeps nothing after
        ``since``).
    version
        The version of the operation's current plan, returned as it is when nothing
        changes and plus one otherwise.
    default_horizon
        As for :func:`~skylanes.planners.fast_plan`.
    diverted_to
        The landing site of an operation diverted before (:attr:`Replanned.landing`):
        it is replanned towards that site, then the other ``landing_sites``, then held.
        Give it with the visits that diversion returned.
    position
        The drone's reported position at ``now`` in graph coordinates ``(x, y, z)``
        (:func:`skylanes.conformance.graph_position` converts longitude, latitude and
        altitude), when it is off its plan. It rejoins the graph at the nearest unit
        vertex it can reach by ``since`` at the model's speed (``d`` per step), outside
        the zones active then when one is within reach: the old
        steps before ``since`` stay held, and the new plan starts there at ``since``. A
        drone whose nearest reachable vertex is its own at ``since`` is on its plan.

    Returns
    -------
    Replanned

    Raises
    ------
    InvalidRequestError
        A ``lead`` outside ``1 .. MAX_LEAD``, ``now`` before the airspace's, an operation
        the airspace does not hold with this trajectory, visits that do not fit the
        request, unknown landing sites, or an unknown ``semantics`` or ``clocks``; a
        ``position`` that is not three finite numbers, has no unit vertex within reach,
        or comes after the plan's landing.

    Notes
    -----
    The remaining route is the request from the vertex ``p`` held at ``since``:
    ``((p,), WG_{j+1}, ..., WG_{n-1})`` when the drone has left group ``j``. Deadlines
    keep their absolute steps; a ``max_flight`` whose clock has started keeps its start
    (what is left of it bounds the flight from ``since``), the others are unchanged; the
    request's horizon keeps its absolute end. A deadline already passed or a clock
    already run out makes the remaining groups unreachable. A diversion is bounded by
    what is left of the tightest clock that has started.

    Examples
    --------
    >>> from skylanes.airspace import CompiledAirspace
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> from skylanes.planners import fast_plan
    >>> from skylanes.zones import Blocked
    >>> unit = build_unit_graph(load_map("grid:3x3:10"), d=10)
    >>> air = CompiledAirspace(unit)
    >>> request = GroupRequest(((0,), (8,)), 0, operation_id="a")
    >>> plan = fast_plan(air, request, allocate=True)
    >>> u, v = plan.trajectory.vertices[3:5].tolist()  # its piece during step 3
    >>> piece = np.array(sorted([unit.find_edge(u, v), unit.find_edge(v, u)]))
    >>> _ = air.add_zone(Blocked("x", piece, np.array([], dtype=np.int64), unit.n_edges))
    >>> answer = replan(air, request, plan.trajectory, 0, lead=2, visits=plan.visits)
    >>> answer.outcome, answer.since, answer.trajectory.path()[:3] == plan.trajectory.path()[:3]
    ('rerouted', 2, True)
    >>> air.trajectories()["a"] is answer.trajectory, air.operations_in_zone("x")
    (True, [])
    """
    return _replan(
        airspace,
        request,
        trajectory,
        now,
        lead=lead,
        visits=visits,
        landing_sites=landing_sites,
        semantics=semantics,
        clocks=clocks,
        hold=hold,
        version=version,
        default_horizon=default_horizon,
        diverted_to=diverted_to,
        position=position,
    )


def _replan(  # noqa: PLR0913 - replan's keywords, and the batch's copy
    airspace: CompiledAirspace,
    request: GroupRequest,
    trajectory: Trajectory,
    now: int,
    *,
    lead: int = 3,
    visits: Sequence[Visit] | None = None,
    landing_sites: Sequence[int] | None = None,
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
    hold: int = 30,
    version: int = 0,
    default_horizon: int = DEFAULT_HORIZON,
    diverted_to: int | None = None,
    position: npt.ArrayLike | None = None,
    in_step: InStep | None = None,
) -> Replanned:
    """:func:`replan`; with ``in_step``, planned on the copy of ``airspace`` it keeps.

    :class:`InStep` keeps a copy that holds what ``airspace`` holds (made on its first
    use): the old steps are released there instead of in a fresh copy, and every change
    made to ``airspace`` is made to it too, so that it still holds what ``airspace``
    holds after the answer. If that fails, or this raises, the copy is dropped (the next
    replan makes another); ``airspace`` is changed only as an answer says, in one act.
    """
    try:
        return _replan_on(
            airspace,
            request,
            trajectory,
            now,
            lead=lead,
            visits=visits,
            landing_sites=landing_sites,
            semantics=semantics,
            clocks=clocks,
            hold=hold,
            version=version,
            default_horizon=default_horizon,
            diverted_to=diverted_to,
            position=position,
            in_step=in_step,
        )
    except BaseException:
        if in_step is not None:
            in_step.air = None
        raise


@dataclass
class InStep:
    """A copy of an airspace that a batch of replans keeps holding what it holds.

    ``air`` is made by the first replan that plans on it (:func:`_replan`), and dropped
    (``None``) when a change of it fails; its swaps keep no journal
    (:attr:`~skylanes.airspace.Airspace.undo_swaps`), since it is thrown away then.
    """

    air: CompiledAirspace | None = None

    def of(self, airspace: CompiledAirspace) -> CompiledAirspace:
        """The copy, made from ``airspace`` if there is none."""
        if self.air is None:
            copy = airspace.copy()
            assert isinstance(copy, CompiledAirspace)
            copy.undo_swaps = False
            self.air = copy
        return self.air


def _replan_on(  # noqa: PLR0913 - _replan's keywords
    airspace: CompiledAirspace,
    request: GroupRequest,
    trajectory: Trajectory,
    now: int,
    *,
    lead: int,
    visits: Sequence[Visit] | None,
    landing_sites: Sequence[int] | None,
    semantics: Semantics,
    clocks: Clocks,
    hold: int,
    version: int,
    default_horizon: int,
    diverted_to: int | None,
    position: npt.ArrayLike | None,
    in_step: InStep | None,
) -> Replanned:
    _check_options(semantics, clocks)
    seen, sites = _checked(airspace, request, trajectory, now, lead, hold, visits, landing_sites)
    target = None if diverted_to is None else _checked_site(airspace, diverted_to)
    op = request.operation_id
    since = max(now + lead, trajectory.t0)
    for v in seen:  # a dwell in progress is flown to its end
        if v.arrival <= since < v.departure:
            since = v.departure
    j = max(v.group for v in seen if v.departure <= since)
    rejoin_at = None
    if position is not None:
        rejoin_at = _rejoin_vertex(airspace, trajectory, now, since, position)
        if rejoin_at == int(trajectory.vertices[since - trajectory.t0]):
            rejoin_at = None  # back on its own vertex at since: on its plan again
        else:  # (off its plan at its landing: it still has to reach the last group)
            j = min(j, request.n_groups - 2)
    if rejoin_at is None:
        complete = len(seen) == request.n_groups
        holding = not complete and target is None
        if (
            since >= trajectory.t_end
            or (complete and j == request.n_groups - 1)
            or (not holding and not _blocked_ahead(airspace, op, since))
        ):
            return Replanned("unchanged", trajectory, version, seen, since)

    i = since - trajectory.t0
    grounded = j == 0 and not _took_off(trajectory, seen, i)
    p = int(trajectory.vertices[i]) if rejoin_at is None else rejoin_at
    prefix = _prefix(trajectory, since) if rejoin_at is None else Trajectory(since, [rejoin_at])
    if in_step is None:  # a copy with the old steps from `since` on released, to plan on
        scratch = airspace.copy()
        assert isinstance(scratch, CompiledAirspace)
        scratch.undo_swaps = False  # (planned on, then thrown away: nothing to roll back)
        scratch.release(op, since=since)
    else:  # the batch's copy, the same steps released there (it holds the prefix)
        scratch = in_step.of(airspace)
        scratch.replace(op, prefix, since=since, rejoin=rejoin_at is not None)
    job = _Job(
        airspace,
        scratch,
        _Split(request, seen, j, since, p, grounded=grounded, semantics=semantics),
        prefix,
        since,
        version,
        rejoin=rejoin_at is not None,
        options=(clocks, default_horizon),
        in_step=in_step,
    )
    inside = [] if grounded else scratch.zones_at(scratch.unit.n_edges + p, since)
    if inside and rejoin_at is None and i > 0 and trajectory.ground_flags[i - 1]:
        reason = f"on the ground inside zone {inside[0]!r}: it stays there"
        return job.done("landed", job.prefix, landing=p, reason=reason)
    if inside:  # inside a zone at since: out by the fastest way first
        escaped = _escape(scratch, job.split, inside, clocks)
        if isinstance(escaped, str):
            return job.done("landed", job.prefix, landing=p, reason=escaped)
        job.leave(escaped, tuple(inside))
    return _fall_back(job, sites, target, hold)


def hold_at(  # noqa: PLR0913 - replan's keywords
    airspace: CompiledAirspace,
    request: GroupRequest,
    trajectory: Trajectory,
    at: int,
    *,
    visits: Sequence[Visit] | None = None,
    hold: int = 30,
    version: int = 0,
) -> Replanned:
    """Make an operation hover at the vertex its plan holds at step ``at``: a lost link.

    A drone that has lost its link flies its plan until a threshold, then hovers where
    it is by itself (it cannot be told anything): its steps up to ``at`` are kept, the
    rest released, and its hover point there reserved from ``at`` for as long as it is
    free, up to ``hold`` steps, in one act. When it is not free at ``at`` the drone
    lands there (``"landed"``); an operation that has not taken off by ``at`` does not
    (``"cancelled"``), and one that has landed by then is left as it is
    (``"unchanged"``). Once the link is back, :func:`replan` replans the holding
    operation with the visits returned here.

    Parameters
    ----------
    airspace, request, trajectory, visits, hold, version
        As for :func:`replan`.
    at
        The step from which it hovers (at least the airspace's ``now``).

    Returns
    -------
    Replanned

    Raises
    ------
    InvalidRequestError
        As for :func:`replan`.
    """
    seen, _ = _checked(airspace, request, trajectory, at, 1, hold, visits, None)
    op = request.operation_id
    at = max(at, trajectory.t0)
    if at >= trajectory.t_end:
        return Replanned("unchanged", trajectory, version, seen, at)
    j = max(v.group for v in seen if v.departure <= at) if seen[0].departure <= at else 0
    kept = seen[: j + 1]
    i = at - trajectory.t0
    if not _took_off(trajectory, seen, i):  # still on the ground
        airspace.release(op)
        return Replanned("cancelled", _prefix(trajectory, at), version + 1, kept, at)
    scratch = airspace.copy()
    assert isinstance(scratch, CompiledAirspace)
    scratch.undo_swaps = False  # (planned on, then thrown away: nothing to roll back)
    scratch.release(op, since=at)
    prefix = _prefix(trajectory, at)
    p = int(trajectory.vertices[i])
    # on the ground (a dwell) it stays there
    on_ground = i > 0 and bool(trajectory.ground_flags[i - 1])
    new = prefix if on_ground else _hold(scratch, prefix, p, hold)
    airspace.replace(op, new, since=at)
    reason = "the link is lost"
    if new.t_end == prefix.t_end:
        return Replanned("landed", new, version + 1, kept, at, p, reason)
    return Replanned("holding", new, version + 1, kept, at, None, reason)


def _took_off(trajectory: Trajectory, seen: Sequence[Visit], i: int) -> bool:
    """Whether the drone is in the air, or has been, by step ``i`` of ``trajectory``.

    A trajectory that a drone off its plan rejoined the graph with starts in the air: its
    first group was left on an earlier version (its visit comes before the take-off).
    """
    return seen[0].arrival < trajectory.t0 or bool((~trajectory.ground_flags[:i]).any())


def _fall_back(job: _Job, sites: tuple[int, ...], target: int | None, hold: int) -> Replanned:
    """Reroute, else divert, else hold, else land (or cancel before the take-off)."""
    split, clocks, horizon = job.split, job.options[0], job.options[1]
    reason = _remainder(split) if target is None else "the operation is diverted"
    if not isinstance(reason, str):
        sub, sub_semantics = reason
        answer = fast_plan(  # (a failed reroute diverts: no second search to explain it)
            job.scratch,
            sub,
            semantics=sub_semantics,
            clocks=clocks,
            default_horizon=horizon,
            explain=False,
            zone_bounds=True,
        )
        if isinstance(answer, Plan):
            return job.done("rerouted", *job.join(answer, in_air=not split.grounded))
        reason = f"remaining groups: {answer.message}"
    if split.grounded or job.on_ground():  # not in the air yet: it does not take off
        job.airspace.release(split.request.operation_id)
        job.follow(lambda s: s.release(split.request.operation_id))
        kept, since = job.kept, job.since
        return Replanned("cancelled", job.prefix, job.version + 1, kept, since, None, reason)
    for goal in (sites,) if target is None else ((target,), sites):
        answer = fast_plan(
            job.scratch,
            _diversion(split, goal),
            semantics="paper",
            clocks=clocks,
            default_horizon=horizon,
            explain=False,
            zone_bounds=True,
        )
        if isinstance(answer, Plan):
            new, _ = job.join(answer, in_air=True)
            landing = int(answer.trajectory.vertices[-1])
            return job.done("diverted", new, job.kept, landing=landing, reason=reason)
        reason = f"{reason}; landing sites: {answer.message}"
    new = _hold(job.scratch, job.prefix, split.p, hold)
    if new.t_end == job.prefix.t_end:  # its hover point is not free: it lands where it is
        return job.done("landed", new, job.kept, landing=split.p, reason=reason)
    return job.done("holding", new, job.kept, reason=reason)


@dataclass
class _Job:
    """One replan under way: the airspaces, where the old plan is cut, what is kept."""

    airspace: CompiledAirspace
    scratch: CompiledAirspace
    split: _Split
    prefix: Trajectory
    since: int
    version: int
    rejoin: bool
    options: tuple[Clocks, int]
    through: tuple[str, ...] = ()
    in_step: InStep | None = None
    """The batch's copy ``scratch`` is, to keep holding what ``airspace`` holds."""

    def follow(self, change: Callable[[CompiledAirspace], None]) -> None:
        """Make ``change`` to the batch's copy too (dropped if that fails).

        It follows a change the airspace has made already, so the answer stands: a copy
        that fails is dropped, and the next replan makes another.
        """
        if self.in_step is not None and self.in_step.air is not None:
            try:
                change(self.in_step.air)
            except Exception:
                logger.warning("the batch's copy failed; it is made again", exc_info=True)
                self.in_step.air = None
            except BaseException:
                self.in_step.air = None
                raise

    def on_ground(self) -> bool:
        """Whether the drone is still on the ground at its take-off at ``since``.

        True also when groups after the first were visited there (they share the
        take-off vertex), which leaves :attr:`_Split.grounded` false.
        """
        s = self.split
        return (
            not self.rejoin
            and not self.through
            and not _took_off(self.prefix, s.seen, s.since - self.prefix.t0)
        )

    @property
    def kept(self) -> tuple[Visit, ...]:
        """The visits of the groups left by ``since``."""
        return self.split.seen[: self.split.j + 1]

    def leave(self, escape: Trajectory, zones: tuple[str, ...]) -> None:
        """Fly ``escape`` out of ``zones`` first: the rest is planned from where it ends."""
        self.prefix = _joined(self.prefix, escape, self.split.since)
        self.through = zones
        s = self.split
        end, exit_at = escape.t_end, int(escape.vertices[-1])
        self.split = _Split(
            s.request, s.seen, s.j, end, exit_at, grounded=False, semantics=s.semantics
        )

    def join(self, plan: Plan, *, in_air: bool) -> tuple[Trajectory, tuple[Visit, ...]]:
        """The prefix then ``plan``, and the visits."""
        return _join(self.prefix, self.split.since, plan, self.kept, self.split.j, in_air=in_air)

    def done(
        self,
        outcome: Outcome,
        new: Trajectory,
        visits: tuple[Visit, ...] = (),
        *,
        landing: int | None = None,
        reason: str | None = None,
    ) -> Replanned:
        """Swap the old steps from ``since`` on for ``new``'s, in one act, and answer."""
        op = self.split.request.operation_id
        self.airspace.replace(op, new, since=self.since, rejoin=self.rejoin, through=self.through)

        def swap(scratch: CompiledAirspace) -> None:  # the way out planned gives way
            if self.through:
                scratch.release(op + _ESCAPE)
            scratch.replace(op, new, since=self.since, rejoin=self.rejoin, through=self.through)

        self.follow(swap)
        kept = visits or self.kept
        return Replanned(
            outcome,
            new,
            self.version + 1,
            kept,
            self.since,
            landing,
            reason,
            left_zones=self.through,
            rejoined=self.rejoin,
        )


def _checked_site(airspace: CompiledAirspace, site: int) -> int:
    if isinstance(site, bool) or not 0 <= int(site) < airspace.unit.n_vertices:
        msg = f"diverted_to must be a unit vertex of the graph, got {site!r}"
        raise InvalidRequestError(msg)
    return int(site)


def _rejoin_vertex(
    airspace: CompiledAirspace,
    trajectory: Trajectory,
    now: int,
    since: int,
    position: npt.ArrayLike,
) -> int:
    """The unit vertex a drone at ``position`` at ``now`` rejoins the graph at, by ``since``.

    The nearest one it can reach, outside the zones active at ``since`` when one is in
    reach.
    """
    q = np.asarray(position, dtype=np.float64).reshape(-1)
    if q.shape[0] != 3 or not np.isfinite(q).all():
        msg = f"position must be three finite graph coordinates x, y, z, got {position!r}"
        raise InvalidRequestError(msg)
    if since > trajectory.t_end:
        msg = (
            f"the operation's plan ends at step {trajectory.t_end}, before since = {since}: "
            "nothing it holds keeps it until it rejoins"
        )
        raise InvalidRequestError(msg)
    unit = airspace.unit
    reach = (since - now) * float(unit.d) + REACH_TOLERANCE_M
    dist = np.linalg.norm(np.asarray(unit.xyz, dtype=np.float64) - q, axis=1)
    best = int(np.argmin(dist))
    if dist[best] > reach:
        msg = (
            f"no unit vertex within {reach:g} m of position {q.tolist()}: the drone cannot "
            f"reach the graph by step {since}"
        )
        raise InvalidRequestError(msg)
    # the nearest one outside the zones active at since, when one is within reach (else
    # the nearest: it leaves the zone by the fastest way out from there)
    near = np.flatnonzero(dist <= reach)
    for v in near[np.argsort(dist[near], kind="stable")].tolist():
        if not _zones_holding(airspace, int(v), since):
            return int(v)
    return best


def _zones_holding(airspace: CompiledAirspace, p: int, since: int) -> list[str]:
    """Ids of the zones that block the hover point of ``p`` at step ``since``."""
    return airspace.zones_at(airspace.unit.n_edges + p, since)


def _escape(
    scratch: CompiledAirspace, split: _Split, inside: list[str], clocks: Clocks
) -> Trajectory | str:
    """The way from ``p`` out of the zones ``inside`` that enters none again, or why not.

    Along it the zones the drone is inside may only fall away. First the fastest way
    (the earliest arrival) to the nearest vertex whose hover point none of the zones
    blocks, with them all disregarded: when it enters none again it is the answer, and
    no way out is faster. Otherwise the way is made of pieces (:func:`_pieces`), and the
    earliest to end of those found is the answer. It is held on ``scratch`` (through the
    zones ``inside`` only); the rest is then planned there from where it ends.
    """
    way = _pieces(scratch, split, inside, clocks)
    if isinstance(way, str):
        found = _search_out(scratch, split, inside)
        if found is None:
            return way
        way = found
    scratch.allocate(split.request.operation_id + _ESCAPE, way, through=tuple(inside))
    return way


ESCAPE_SEARCH_STEPS = 200
"""The most steps :func:`_search_out` looks ahead (within the flight time left)."""


def _search_out(scratch: CompiledAirspace, split: _Split, zones: list[str]) -> Trajectory | None:
    """The earliest way from ``p`` at ``since`` out of ``zones`` entering none again.

    What :func:`_escape` asks when no way made of fastest pieces is found: a search step
    by step over ``(vertex, zones still inside)``. A step is allowed when its resource
    (an edge, or the hover point when the drone stays) is free of the other operations
    (under the airspace's hover policy) and every zone blocking it then is one the drone
    is still inside; the zones it is inside are then those of them that block it. The
    drone is out at a vertex whose hover point none of ``zones`` blocks, after a step
    inside none; waiting inside a zone for its window to end is one such way. It looks
    ahead at most :data:`ESCAPE_SEARCH_STEPS` steps, within the flight time the clocks
    leave; ``None`` when no way is found.
    """
    unit, n_e = scratch.unit, scratch.unit.n_edges
    left = [c.steps for c in _diversion(split, (split.p,)).max_flights()]
    steps = min([ESCAPE_SEARCH_STEPS, *left])
    free_hovers = scratch.hover == "free"
    start = (split.p, frozenset(zones))
    layers: list[dict[tuple[int, frozenset[str]], tuple[int, frozenset[str]]]] = []
    frontier = [start]
    for k in range(steps):
        t = split.since + k
        reached: dict[tuple[int, frozenset[str]], tuple[int, frozenset[str]]] = {}
        for v, still in frontier:
            edges = unit.out_edges(v).tolist()
            for r, w in [(n_e + v, v), *((e, int(unit.edge_dst[e])) for e in edges)]:
                on = scratch.zones_at(r, t)
                if any(z not in still for z in on):
                    continue  # (a zone it is not inside, or has left)
                if not (free_hovers and r >= n_e) and scratch.block_count(r, t) > len(on):
                    continue  # (another operation's resource)
                key = (w, frozenset(on))
                if key in reached:
                    continue
                reached[key] = (v, still)
                if not on and not _around(scratch, w, t + 1, zones):
                    layers.append(reached)
                    return _way_back(layers, key, split.since)
        if not reached:
            return None
        layers.append(reached)
        frontier = list(reached)
    return None


def _way_back(
    layers: list[dict[tuple[int, frozenset[str]], tuple[int, frozenset[str]]]],
    end: tuple[int, frozenset[str]],
    since: int,
) -> Trajectory:
    """The trajectory from ``since`` to the state ``end`` of the last of ``layers``."""
    verts = [end[0]]
    state = end
    for layer in reversed(layers):
        state = layer[state]
        verts.append(state[0])
    return Trajectory(since, verts[::-1])


def _pieces(
    scratch: CompiledAirspace, split: _Split, zones: list[str], clocks: Clocks
) -> Trajectory | str:
    """A way from ``p`` at ``since`` out of ``zones`` that enters none again, or why not.

    A piece is the fastest way, with ``zones`` disregarded, to a vertex outside all of
    them (tried first) or outside one of them, flown up to the first step at which it
    leaves one of them (or to its end); from there the zones still around the drone are
    left the same way (each piece leaves at least one). The earliest way to end is
    returned, the first found among equals; the all-at-once way when it leaves none
    before its end.
    """
    targets = [zones] if len(zones) == 1 else [zones, *([z] for z in zones)]
    best: Trajectory | str = f"no way out of zone {zones[0]!r}"
    for k, target in enumerate(targets):
        piece = _way_out(scratch, split, zones, target, clocks)
        if isinstance(piece, str):
            if k == 0:
                best = piece
            continue
        left_at, still = _first_exit(scratch, piece, split.since, zones)
        if left_at is None:
            end = piece.t_end
            still = _around(scratch, int(piece.vertices[-1]), end, still)
        else:
            piece, end = _prefix(piece, left_at), left_at
        if still:
            at = dataclasses.replace(split, since=end, p=int(piece.vertices[-1]))
            rest = _pieces(scratch, at, still, clocks)
            if isinstance(rest, str):
                continue
            piece = _joined(piece, rest, end)
        if k == 0 and left_at is None and not still:
            return piece  # the fastest of all ways out
        if isinstance(best, str) or piece.t_end < best.t_end:
            best = piece
    return best


def _around(scratch: CompiledAirspace, v: int, t: int, zones: list[str]) -> list[str]:
    """The zones of ``zones`` that block the hover point of ``v`` at step ``t``."""
    on = set(scratch.zones_at(scratch.unit.n_edges + v, t))
    return [z for z in zones if z in on]


def _way_out(
    scratch: CompiledAirspace, split: _Split, zones: list[str], target: list[str], clocks: Clocks
) -> Trajectory | str:
    """The fastest way from ``p`` at ``since`` out of ``target``, ``zones`` disregarded."""
    n_e = scratch.unit.n_edges
    blocked = np.unique(np.concatenate([scratch.zone(z).resources for z in target]))
    hovers = blocked[blocked >= n_e] - n_e
    exits = np.setdiff1d(np.arange(scratch.unit.n_vertices, dtype=np.int64), hovers)
    if exits.shape[0] == 0:
        return "the zones cover every vertex"
    answer = fast_plan(
        scratch,
        _diversion(split, tuple(exits.tolist())),
        semantics="paper",
        clocks=clocks,
        explain=False,
        zone_bounds=True,
        disregard=tuple(zones),
    )
    if isinstance(answer, Plan):
        return answer.trajectory
    return f"no way out of zone {zones[0]!r}: {answer.message}"


def _first_exit(
    scratch: CompiledAirspace, way: Trajectory, since: int, zones: list[str]
) -> tuple[int | None, list[str]]:
    """The first step from ``since`` on at which ``way`` leaves one of ``zones``.

    A drone leaves a zone at step ``t`` when the zone is active then and does not block
    what the drone flies during ``t`` (its edge, or its hover point when it stays; a
    step on the ground is inside no zone). Returns that step (``None``: it leaves none
    while they are active) and the zones it is still inside from there on (the zones
    whose windows ended before it dropped).
    """
    unit = scratch.unit
    verts, ground = way.vertices, way.ground_flags
    still = list(zones)
    for t in range(since, way.t_end):
        i = t - way.t0
        still = [z for z in still if scratch.zone(z).active(t)]
        if not still:
            return None, still
        u, v = int(verts[i]), int(verts[i + 1])
        on = set() if ground[i] else set(scratch.zones_at(_step_resource(unit, u, v), t))
        kept = [z for z in still if z in on]
        if len(kept) < len(still):
            return t, kept
    return None, still


def _step_resource(unit: UnitGraph, u: int, v: int) -> int:
    """The resource a drone flies in a step from ``u`` to ``v`` (a hover point if equal)."""
    return unit.n_edges + u if u == v else int(unit.find_edge(u, v))


_ESCAPE = "\x00escape"
"""Suffix of the id under which an escape is held on the scratch airspace."""


def _joined(prefix: Trajectory, tail: Trajectory, since: int) -> Trajectory:
    """``prefix`` (ending at ``since``) then ``tail`` (taking off there at ``since``)."""
    assert tail.t0 == since
    verts = np.concatenate([prefix.vertices, tail.vertices[1:]])
    ground = np.concatenate([prefix.ground_flags, tail.ground_flags])
    return Trajectory(prefix.t0, verts, ground=ground)


def _checked(  # noqa: PLR0913, PLR0917 - the arguments of replan it checks
    airspace: CompiledAirspace,
    request: GroupRequest,
    trajectory: Trajectory,
    now: int,
    lead: int,
    hold: int,
    visits: Sequence[Visit] | None,
    landing_sites: Sequence[int] | None,
) -> tuple[tuple[Visit, ...], tuple[int, ...]]:
    """The visits and landing sites of :func:`replan`, after checking its arguments."""
    _require_compiled(airspace)
    if isinstance(lead, bool) or not isinstance(lead, int) or not 1 <= lead <= MAX_LEAD:
        msg = f"lead must be a whole number of steps in [1, {MAX_LEAD}], got {lead!r}"
        raise InvalidRequestError(msg)
    if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
        msg = f"hold must be a whole number of steps >= 0, got {hold!r}"
        raise InvalidRequestError(msg)
    if now < airspace.now:
        msg = f"now = {now} is in the past of the airspace (now = {airspace.now})"
        raise InvalidRequestError(msg)
    op = request.operation_id
    held = airspace.trajectories().get(op)
    if (
        held is None
        or held.t0 != trajectory.t0
        or not np.array_equal(held.vertices, trajectory.vertices)
        or not np.array_equal(held.ground_flags, trajectory.ground_flags)
    ):
        msg = f"the airspace does not hold operation {op!r} with this trajectory"
        raise InvalidRequestError(msg)
    request.check_vertices(airspace.unit)
    seen = tuple(visits) if visits is not None else _visits_of(request, trajectory)
    _check_visits(request, trajectory, seen)
    sites = tuple(int(v) for v in (request.groups[0] if landing_sites is None else landing_sites))
    if not sites or min(sites) < 0 or max(sites) >= airspace.unit.n_vertices:
        msg = f"landing_sites must be unit vertices of the graph, got {sites!r}"
        raise InvalidRequestError(msg)

    return seen, sites


@dataclass(frozen=True)
class _Split:
    """Where the old plan is cut: the request, its visits, the last group left, the step."""

    request: GroupRequest
    seen: tuple[Visit, ...]
    j: int
    since: int
    p: int
    grounded: bool = field(kw_only=True)
    semantics: Semantics = field(kw_only=True)


def _blocked_ahead(airspace: CompiledAirspace, op: str, since: int) -> bool:
    """Whether a step ``op`` holds from ``since`` on is blocked by anything but itself."""
    return any(airspace.block_count(r, t) > 1 for t, r in airspace.holdings(op) if t >= since)


def _hold(scratch: CompiledAirspace, prefix: Trajectory, p: int, hold: int) -> Trajectory:
    """``prefix`` then a hover at ``p`` while its hover point is free, up to ``hold`` steps."""
    steps, hover, since = 0, scratch.unit.n_edges + p, prefix.t_end
    while steps < hold and scratch.available(hover, since + steps):
        steps += 1
    verts = np.concatenate([prefix.vertices, np.full(steps, p, dtype=np.int64)])
    ground = np.concatenate([prefix.ground_flags, np.zeros(steps, dtype=np.bool_)])
    return Trajectory(prefix.t0, verts, ground=ground)


def _prefix(trajectory: Trajectory, since: int) -> Trajectory:
    """The trajectory up to step ``since`` (its vertex there included)."""
    n = since - trajectory.t0
    return Trajectory(
        trajectory.t0, trajectory.vertices[: n + 1], ground=trajectory.ground_flags[:n]
    )


def _join(
    prefix: Trajectory, since: int, plan: Plan, kept: Sequence[Visit], j: int, *, in_air: bool
) -> tuple[Trajectory, tuple[Visit, ...]]:
    """``prefix`` then ``plan`` (from ``since`` on, waiting on the ground before it)."""
    sub = plan.trajectory
    moved = tuple(Visit(v.group + j, v.vertex, v.arrival, v.departure) for v in plan.visits[1:])
    if not in_air and prefix.n_steps == 0:  # not in the air yet: a new take-off
        first = plan.visits[0] if plan.visits else Visit(0, int(sub.vertices[0]), sub.t0, sub.t0)
        return sub, (Visit(0, first.vertex, first.arrival, first.departure), *moved)
    wait = sub.t0 - since  # (on the ground, under skylanes semantics)
    verts = np.concatenate(
        [prefix.vertices, np.full(wait, sub.vertices[0], dtype=np.int64), sub.vertices[1:]]
    )
    ground = np.concatenate([prefix.ground_flags, np.ones(wait, dtype=np.bool_), sub.ground_flags])
    return Trajectory(prefix.t0, verts, ground=ground), (*kept, *moved)


def _clock_start(visit: Visit, semantics: Semantics) -> int:
    """The step at which a ``max_flight`` from ``visit``'s group starts counting."""
    return visit.departure if semantics == "skylanes" else visit.arrival


def _remainder(split: _Split) -> tuple[GroupRequest, Semantics] | str:
    """The request of the remaining groups from ``p`` at ``since``, or why there is none."""
    request, seen, j, since = split.request, split.seen, split.j, split.since
    grounded, semantics = split.grounded, split.semantics
    # on the ground the request keeps its semantics; in the air it is flown as the paper's
    sub_semantics: Semantics = semantics if grounded else "paper"
    out: list[Constraint] = []
    for c in request.constraints:
        if isinstance(c, Deadline) and c.group > j:
            if c.step < since:
                return f"the deadline of group {c.group} (step {c.step}) has passed"
            out.append(Deadline(c.group - j, c.step))
        elif isinstance(c, Dwell) and c.group > j:
            out.append(Dwell(c.group - j, c.steps, c.ground))
        elif isinstance(c, MaxFlight) and c.end > j:
            if c.start > j:  # not started: the same, counted as sub_semantics counts it
                extra = request.dwell(c.start)[0] if semantics != sub_semantics else 0
                out.append(MaxFlight(c.start - j, c.end - j, c.steps + extra))
            elif grounded and semantics == "skylanes":  # starts at the take-off still to come
                out.append(MaxFlight(0, c.end - j, c.steps))
            else:
                left = c.steps - (since - _clock_start(seen[c.start], semantics))
                if left < 0:
                    return f"the max_flight clock from group {c.start} ran out"
                out.append(MaxFlight(0, c.end - j, left))
    horizon = None
    if request.horizon is not None:
        horizon = request.earliest_departure + request.horizon - since
        if horizon < 1:
            return "the request's horizon has passed"
    sub = GroupRequest(
        ((split.p,), *request.groups[j + 1 :]),
        since,
        tuple(out),
        operation_id=request.operation_id,
        horizon=horizon,
    )
    return sub, sub_semantics


def _diversion(split: _Split, sites: tuple[int, ...]) -> GroupRequest:
    """The request from ``p`` at ``since`` to the landing ``sites``, within the clocks left."""
    request, seen, j, since = split.request, split.seen, split.j, split.since
    grounded, semantics = split.grounded, split.semantics
    left: list[int] = []
    for c in request.max_flights():
        if c.start <= j < c.end:
            if grounded and semantics == "skylanes":
                left.append(c.steps)
            else:
                left.append(max(0, c.steps - (since - _clock_start(seen[c.start], semantics))))
    constraints = (MaxFlight(0, 1, min(left)),) if left else ()
    return GroupRequest(((split.p,), sites), since, constraints, operation_id=request.operation_id)


def _visits_of(request: GroupRequest, trajectory: Trajectory) -> tuple[Visit, ...]:
    """The group visits of ``trajectory``: each group at its first fitting vertex."""
    verts = trajectory.vertices.tolist()
    t0, n = trajectory.t0, trajectory.n_steps
    d0 = request.dwell(0)[0]
    out = [Visit(0, verts[0], t0, t0 + d0)]
    i = min(d0, n)
    for g in range(1, request.n_groups - 1):
        dwell = request.dwell(g)[0]
        members = set(request.groups[g])
        while i <= n and not (
            verts[i] in members
            and i + dwell <= n
            and all(v == verts[i] for v in verts[i : i + dwell + 1])
        ):
            i += 1
        if i > n:
            msg = f"the trajectory does not visit group {g} of the request"
            raise InvalidRequestError(msg)
        out.append(Visit(g, verts[i], t0 + i, t0 + i + dwell))
        i += dwell
    out.append(Visit(request.n_groups - 1, verts[-1], trajectory.t_end, trajectory.t_end))
    return tuple(out)


def _check_visits(request: GroupRequest, trajectory: Trajectory, seen: Sequence[Visit]) -> None:
    """Refuse visits that are not one per group, in order, on the trajectory."""
    ok = 1 <= len(seen) <= request.n_groups and all(v.group == g for g, v in enumerate(seen))
    for v in seen if ok else ():
        i = v.arrival - trajectory.t0
        if i < 0:  # flown on an earlier plan (before a drone off its plan rejoined)
            ok = ok and v.departure >= v.arrival and v.departure <= trajectory.t0
            continue
        ok = (
            ok
            and i <= trajectory.n_steps
            and v.departure >= v.arrival
            and int(trajectory.vertices[i]) == v.vertex
            and (v.group == 0 or v.vertex in request.groups[v.group])
        )
    if not ok:
        msg = (
            "visits must be one per waypoint group left so far, in order, on the trajectory "
            "(all of them for a plan that reaches its groups)"
        )
        raise InvalidRequestError(msg)
