"""Priority and preemption: a request may take what lower-priority operations hold.

Each operation has a priority (``0 .. MAX_PRIORITY``). A request of priority ``p`` is
planned on a view of the airspace where the resources held *only* by preemptible
operations are free: those of priority strictly below ``p`` that are not activated
(:func:`preemptible`). Operations of equal or higher priority, activated ones, and
zones block it as usual, so two operations of equal priority never conflict and a drone
in the air is never preempted.

When the plan is found, :func:`plan_preempting` releases the preemptible operations that
conflict with it (and only those), allocates it, then plans each released one again from
its own request, departing no earlier than ``earliest``, on the airspace with the new plan
in place: higher priority first, then the earliest take-off, then by operation id. One
that finds no plan is ended (preempted). Every plan is allocated against everything held,
so after the batch no two held operations conflict.

Nothing here does I/O: the caller stores the answer and then replays it on its airspace
with :meth:`Preemption.apply`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from skylanes.airspace import Airspace
from skylanes.errors import InvalidRequestError
from skylanes.planners.fast import DEFAULT_HORIZON, fast_plan
from skylanes.plans import Plan

if TYPE_CHECKING:
    from collections.abc import Callable, Mapping

    from skylanes.airspace import CompiledAirspace
    from skylanes.planners.fast import Clocks, WorkBudget
    from skylanes.plans import Rejection
    from skylanes.requests import GroupRequest, Semantics
    from skylanes.trajectory import Trajectory

__all__ = [
    "MAX_PRIORITY",
    "Holder",
    "Preemption",
    "check_priority",
    "plan_preempting",
    "preemptible",
    "preemption_view",
]

MAX_PRIORITY = 100
"""The highest priority (the lowest is 0)."""


def check_priority(priority: object) -> int:
    """``priority`` if it is a whole number in ``[0, MAX_PRIORITY]``.

    Raises
    ------
    InvalidRequestError
        Anything else.

    Examples
    --------
    >>> check_priority(40)
    40
    """
    if isinstance(priority, bool) or not isinstance(priority, int):
        msg = f"priority must be a whole number in [0, {MAX_PRIORITY}], got {priority!r}"
        raise InvalidRequestError(msg)
    if not 0 <= priority <= MAX_PRIORITY:
        msg = f"priority must be in [0, {MAX_PRIORITY}], got {priority}"
        raise InvalidRequestError(msg)
    return priority


@dataclass(frozen=True)
class Holder:
    """What preemption needs to know of an operation the airspace holds.

    Attributes
    ----------
    priority
        Its priority.
    activated
        Whether it is activated (flying, or about to): then it is never preempted.
    request
        Its request, to plan it again when it is preempted (``None``: it can only be
        ended).
    """

    priority: int
    activated: bool
    request: GroupRequest | None = None


@dataclass(frozen=True)
class Preemption:
    """The answer of :func:`plan_preempting`.

    Attributes
    ----------
    plan
        The new request's plan, or why it was rejected (then nothing else is set and
        the airspace is unchanged).
    preempted
        The operations released for it, in the order they were planned again.
    replanned
        The new plan of each preempted operation that found one.
    ended
        The preempted operations that found none (in the same order).
    """

    plan: Plan | Rejection
    preempted: tuple[str, ...] = ()
    replanned: dict[str, Plan] = field(default_factory=dict)
    ended: tuple[str, ...] = ()
    through: tuple[str, ...] = ()
    """The zones the new plan may pass through (see :func:`plan_preempting`)."""

    def apply(self, airspace: CompiledAirspace) -> None:
        """Replay the answer on ``airspace`` (as it was when it was made), all or nothing.

        Releases the preempted operations, allocates the new plan, then each new plan of
        a preempted one.

        Raises
        ------
        AllocationError, UnknownOperationError
            ``airspace`` is not the one the answer was made on (nothing is changed).
        """
        if not isinstance(self.plan, Plan):
            return
        held = airspace.trajectories()
        old = [(op, held[op]) for op in self.preempted]
        new = [(self.plan.operation_id, self.plan.trajectory)]
        new += [
            (op, self.replanned[op].trajectory) for op in self.preempted if op not in self.ended
        ]
        for op, _ in old:
            airspace.release(op)
        try:
            if self.through:  # (the new plan through those zones, the others as usual)
                airspace.allocate(*new[0], through=self.through)
                try:
                    airspace.allocate_all(new[1:])
                except BaseException:
                    airspace.release(new[0][0])
                    raise
            else:
                airspace.allocate_all(new)
        except BaseException:
            airspace.allocate_all(old)
            raise


def preemptible(holders: Mapping[str, Holder], priority: int) -> list[str]:
    """The operations a request of ``priority`` may take resources from, by id.

    Those of strictly lower priority that are not activated.

    Examples
    --------
    >>> hs = {"a": Holder(0, False), "b": Holder(5, False), "c": Holder(0, True)}
    >>> preemptible(hs, 5), preemptible(hs, 6), preemptible(hs, 0)
    (['a'], ['a', 'b'], [])
    """
    return sorted(op for op, h in holders.items() if h.priority < priority and not h.activated)


def preemption_view(
    airspace: CompiledAirspace, holders: Mapping[str, Holder], priority: int
) -> CompiledAirspace:
    """A copy of ``airspace`` without the operations a request of ``priority`` may preempt."""
    view = airspace.copy()
    held = view.trajectories()
    for op in preemptible(holders, priority):
        if op in held:
            view.release(op)
    return view  # type: ignore[return-value]


def _conflicts(probe: Airspace, trajectory: Trajectory) -> bool:
    """Whether ``trajectory`` conflicts with what ``probe`` holds (zones aside)."""
    return not probe.fits(trajectory)


def plan_preempting(  # noqa: PLR0913 - the planners' shared keywords
    airspace: CompiledAirspace,
    plan: Callable[[CompiledAirspace], Plan | Rejection],
    priority: int,
    holders: Mapping[str, Holder],
    *,
    earliest: int,
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
    default_horizon: int = DEFAULT_HORIZON,
    budget: WorkBudget | None = None,
    through: tuple[str, ...] = (),
) -> Preemption:
    """Plan a request of ``priority``, taking what preemptible operations hold if need be.

    Parameters
    ----------
    airspace
        The airspace; changed as the answer says (the preempted operations released
        and planned again, the new plan allocated).
    plan
        Plans the request on the airspace it is given, without allocating.
    priority
        The request's priority.
    holders
        The operations of the airspace that may be preempted, by id: any missing here is
        never preempted.
    earliest
        The first step a preempted operation may take off at again (the present step
        plus the time the news needs to reach its operator).
    semantics, clocks, default_horizon, budget
        As for :func:`~skylanes.planners.fast_plan`, for planning the preempted ones.
    through
        Zones of the airspace that the request (and only the request) may be planned
        through: the view it is planned on lacks them. The preempted operations planned
        again avoid them as usual.

    Returns
    -------
    Preemption
    """
    check_priority(priority)
    view = preemption_view(airspace, holders, priority)
    for zone_id in through:
        view.remove_zone(zone_id)
    answer = plan(view)
    if not isinstance(answer, Plan):
        return Preemption(answer)
    probe = Airspace(airspace.unit, hover=airspace.hover)  # the new plan alone
    probe.allocate(answer.operation_id, answer.trajectory)
    held = airspace.trajectories()
    taken = [
        op
        for op in preemptible(holders, priority)
        if op in held and op != answer.operation_id and _conflicts(probe, held[op])
    ]
    taken.sort(key=lambda op: (-holders[op].priority, held[op].t0, op))
    for op in taken:
        airspace.release(op)
    airspace.allocate(answer.operation_id, answer.trajectory, through=through)
    replanned: dict[str, Plan] = {}
    ended: list[str] = []
    for op in taken:
        request = holders[op].request
        again: Plan | Rejection | None = None
        if request is not None:
            start = max(request.earliest_departure, earliest)
            try:
                again = fast_plan(
                    airspace,
                    dataclasses.replace(request, earliest_departure=start, operation_id=op),
                    semantics=semantics,
                    clocks=clocks,
                    default_horizon=default_horizon,
                    allocate=True,
                    budget=budget,
                )
            except InvalidRequestError:  # (a deadline before the new earliest departure)
                again = None
        if isinstance(again, Plan):
            replanned[op] = again
        else:
            ended.append(op)
    return Preemption(answer, tuple(taken), replanned, tuple(ended), tuple(through))
