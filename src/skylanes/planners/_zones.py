"""What zones tell a planner before it searches, and how a zone names a rejection.

A zone blocks each of its resources itself at every step of its window (docs/zones.md),
so every planner keeps out of it by reading the airspace's availability; nothing here
is needed for that. This module gives zones their own rejections: a request whose every
vertex of some waypoint group lies in zones active over the request's whole window is
refused at once, without a search (:func:`closed_group`), a conflict with a zone
becomes a rejection with reason ``zone`` (:func:`conflict_rejection`), and a search
that fails is told apart (:func:`zone_cause`): it failed *because of zones* when the
same planner, with the zones in force disregarded (the operations' resources still
respected), plans the request, and that plan uses a resource of some zone at a step
the zone blocks. Those zones are the ones the rejection names (:func:`zones_crossed`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from skylanes.plans import Plan, Rejection, RejectionReason
from skylanes.requests import deadline_of

if TYPE_CHECKING:
    from collections.abc import Callable

    from skylanes.airspace import Airspace
    from skylanes.plans import Conflict
    from skylanes.requests import GroupRequest
    from skylanes.trajectory import Trajectory

__all__ = [
    "closed_group",
    "conflict_rejection",
    "group_window",
    "zone_cause",
    "zones_crossed",
]

_FOREVER = 1 << 62


def group_window(request: GroupRequest, group: int) -> tuple[int, int | None]:
    """``(first, last)``: the steps in which the request can be at group ``group``.

    From ``t_s`` to the tightest deadline of that group or a later one (groups are
    visited in order), or to ``t_s + horizon``; ``last`` is ``None`` when nothing bounds
    it.
    """
    t_s = request.earliest_departure
    bounds = [
        d for g in range(group, request.n_groups) if (d := deadline_of(request, g)) is not None
    ]
    if request.horizon is not None:
        bounds.append(t_s + request.horizon)
    return t_s, (min(bounds) if bounds else None)


def closed_group(airspace: Airspace, request: GroupRequest) -> Rejection | None:
    """A rejection with reason ``zone`` if zones close a waypoint group; else ``None``.

    A group is closed when each of its vertices lies in a zone (its hover point is one
    of the zone's resources) that is active at every step of the group's window
    (:func:`group_window`), and so does every unit edge that reaches or leaves the
    vertex (a zone placed by :func:`~skylanes.zones.blocked_resources` blocks them all
    together; a hand-made :class:`~skylanes.zones.Blocked` may not), so no trajectory
    can visit it.
    """
    if not airspace.zones:
        return None
    unit = airspace.unit
    n_edges = unit.n_edges
    for g, group in enumerate(request.groups):
        vertices = list(dict.fromkeys(group))
        # (most groups have a vertex whose hover point no zone blocks: open, whatever
        # the window; the window is worked out only for the others)
        if not all(airspace.zones_on(n_edges + v) for v in vertices):
            continue
        first, last = group_window(request, g)
        stop = _FOREVER if last is None else last

        def covering(r: int, first: int = first, stop: int = stop) -> list[str]:
            return [zid for zid in airspace.zones_on(r) if airspace.zone(zid).covers(first, stop)]

        closing: list[str] = []
        for v in vertices:
            ids = covering(n_edges + v)
            out = unit.out_edge[unit.out_ptr[v] : unit.out_ptr[v + 1]].tolist()
            # (the edges into v are the reverses of those out of it: e ^ 1)
            if not ids or not all(covering(e) and covering(e ^ 1) for e in out):
                break
            closing += [z for z in ids if z not in closing]
        else:
            names = ", ".join(repr(z) for z in closing)
            until = "on" if last is None else f"to {last}"
            msg = (
                f"every vertex of waypoint group {g} lies in zone {names} from step "
                f"{first} {until}"
            )
            return Rejection(
                request.operation_id,
                RejectionReason.ZONE,
                msg,
                zone=closing[0],
                zones=tuple(closing),
            )
    return None


def conflict_rejection(operation_id: str, conflict: Conflict) -> Rejection:
    """The rejection of a trajectory's first conflict: reason ``zone`` for a zone's."""
    if conflict.zone is not None:
        return Rejection(
            operation_id,
            RejectionReason.ZONE,
            f"rejected: {conflict.describe()}",
            conflict,
            zone=conflict.zone,
        )
    return Rejection(
        operation_id, RejectionReason.CONFLICT, f"rejected: {conflict.describe()}", conflict
    )


def zones_crossed(airspace: Airspace, trajectory: Trajectory) -> tuple[str, ...]:
    """Ids of the zones that block a resource of ``trajectory`` at a step it uses it.

    In the order the trajectory meets them (the zones on one resource and step in the
    order they were added), each once; the resources are those the airspace's hover
    policy makes the trajectory use (:meth:`~skylanes.airspace.Airspace.resources`).
    """
    if not airspace.zones:
        return ()
    out: dict[str, None] = {}
    for t, r in airspace.resources(trajectory):
        for z in airspace.zones_at(r, t):
            out.setdefault(z, None)
    return tuple(out)


def zone_cause(
    airspace: Airspace,
    rejection: Rejection,
    zone_free: Callable[[], Plan | Rejection | None],
) -> Rejection:
    """``rejection`` with reason ``zone`` if the zones in force caused it, else itself.

    ``zone_free`` plans the same request with the same planner and the zones
    disregarded (the operations' resources still respected): it is called only when the
    airspace holds zones and the rejection is a search's (no reason ``zone`` or
    ``invalid`` already), and returns a plan, a rejection, or ``None`` (no answer within
    the search's limits). The zones caused the rejection when that plan exists and
    crosses a zone (:func:`zones_crossed`): the rejection names those zones, and lifting
    them is enough for that plan to fit. A zone-free plan that crosses no zone (an
    inexact search may find it with the zones lifted and miss it with them in force)
    leaves the rejection as it was.
    """
    if not airspace.zones or rejection.reason in (RejectionReason.ZONE, RejectionReason.INVALID):
        return rejection
    free = zone_free()
    if not isinstance(free, Plan):
        return rejection
    ids = zones_crossed(airspace, free.trajectory)
    if not ids:
        return rejection
    names = ", ".join(repr(z) for z in ids)
    msg = (
        f"zone {names} keeps the request out: with the zones disregarded it is planned "
        f"(arrival at step {free.arrival}) through {'it' if len(ids) == 1 else 'them'}; "
        f"with them, {rejection.reason.value}: {rejection.message}"
    )
    return Rejection(rejection.operation_id, RejectionReason.ZONE, msg, zone=ids[0], zones=ids)
