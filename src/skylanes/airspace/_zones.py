"""Zones held by an airspace: what each blocks, and when (shared by both twins).

A zone blocks each of its resources *itself* (not the resources that conflict with it)
at every step of its window ``[start, end)``; no operation holds it. The airspace keeps
one :class:`ZoneHold` per zone and, per resource, the ids of the zones on it: memory
follows the resources a zone blocks, never the length of its window.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from skylanes.errors import InvalidZoneError

if TYPE_CHECKING:
    from skylanes.graph.unit import UnitGraph
    from skylanes.zones import Blocked, Zone

__all__ = ["ZoneHold", "hold_of"]

IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class ZoneHold:
    """One zone in an airspace.

    Attributes
    ----------
    zone_id
        The zone's id.
    resources
        The resources it blocks (directed unit edges, then hover points ``E + v``),
        sorted and distinct.
    start
        The first step it blocks; ``None``: from the beginning.
    end
        The first step it no longer blocks; ``None``: permanent.
    """

    zone_id: str
    resources: IntArray
    start: int | None
    end: int | None

    def active(self, t: int) -> bool:
        """Whether the zone blocks its resources at step ``t``."""
        return (self.start is None or self.start <= t) and (self.end is None or t < self.end)

    def covers(self, first: int, last: int) -> bool:
        """Whether the zone is active at every step of ``[first, last]``."""
        return (self.start is None or self.start <= first) and (
            self.end is None or last < self.end
        )

    def window_from(self, now: int) -> tuple[int, int | None]:
        """``(a, end)``: the steps from ``now`` on that it blocks, ``[a, end)``."""
        a = now if self.start is None else max(self.start, now)
        return a, self.end


def hold_of(
    unit: UnitGraph,
    zone: Zone | Blocked,
    *,
    start: int | None = None,
    end: int | None = None,
    crs: str | None = None,
) -> ZoneHold:
    """The :class:`ZoneHold` of a zone, or of a zone's :class:`~skylanes.zones.Blocked`.

    A :class:`~skylanes.zones.Zone` brings its window (``start`` and ``end`` must then be
    left out) and is placed on the graph with :func:`~skylanes.zones.blocked_resources`
    (``crs`` for a graph without one); a ``Blocked`` takes the window given.

    Raises
    ------
    InvalidZoneError
        A window given with a Zone, a window that ends before it starts, or a Blocked of
        another graph.
    """
    from skylanes.zones import Blocked, Zone, blocked_resources

    if isinstance(zone, Zone):
        if start is not None or end is not None:
            msg = f"zone {zone.id!r} brings its own window: give start and end only with a Blocked"
            raise InvalidZoneError(msg)
        blocked = blocked_resources(unit, zone, crs=crs)
        start, end = zone.start, zone.end
    elif isinstance(zone, Blocked):
        blocked = zone
    else:  # reachable from untyped callers
        msg = f"a zone must be a Zone or a Blocked, got {type(zone).__name__}"  # type: ignore[unreachable]
        raise InvalidZoneError(msg)
    if blocked.n_edges != unit.n_edges:
        msg = (
            f"zone {blocked.zone_id!r} was placed on a graph of {blocked.n_edges} unit "
            f"edges, this airspace's has {unit.n_edges}"
        )
        raise InvalidZoneError(msg)
    for name, value in (("start", start), ("end", end)):
        if value is not None and (
            isinstance(value, bool) or not isinstance(value, int | np.integer)
        ):
            msg = (
                f"zone {blocked.zone_id!r}: {name} must be an integer step or None, got {value!r}"
            )
            raise InvalidZoneError(msg)
    start = None if start is None else int(start)
    end = None if end is None else int(end)
    if start is not None and end is not None and end <= start:
        msg = f"zone {blocked.zone_id!r}: its window ends (step {end}) before it starts ({start})"
        raise InvalidZoneError(msg)
    res = np.unique(np.asarray(blocked.resources, dtype=np.int64))
    if res.size and (res[0] < 0 or res[-1] >= unit.n_resources):
        msg = f"zone {blocked.zone_id!r}: a resource out of range [0, {unit.n_resources})"
        raise InvalidZoneError(msg)
    res.flags.writeable = False
    return ZoneHold(zone_id=blocked.zone_id, resources=res, start=start, end=end)
