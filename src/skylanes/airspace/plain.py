"""The plain airspace: the reference twin, block counts and owners in dicts per step.

:class:`Airspace` is the model of :mod:`skylanes.airspace` written as plainly as it can
be: every step in use is a key of a dict. :class:`~skylanes.airspace.CompiledAirspace`
overrides its storage hooks (:data:`STORAGE_HOOKS`) with compiled arrays and must agree
with it on every answer. The package docstring (:mod:`skylanes.airspace`) has an example.
"""

from __future__ import annotations

import heapq
from collections import defaultdict
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from skylanes.airspace._zones import ZoneHold, hold_of
from skylanes.errors import (
    AllocationError,
    InvalidRequestError,
    InvalidZoneError,
    UnknownOperationError,
    UnknownZoneError,
)
from skylanes.plans import Conflict

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Sequence

    from skylanes.graph.unit import UnitGraph
    from skylanes.trajectory import Trajectory
    from skylanes.zones import Blocked, Zone

__all__ = ["STORAGE_HOOKS", "Airspace", "Held", "HoverPolicy", "IntArray", "ZoneHold"]

HoverPolicy = Literal["free", "reserved"]

IntArray = npt.NDArray[np.int64]
Held = tuple[IntArray, IntArray]
"""``(times, resources)``: the steps and resources an operation holds, by step."""


def _no_holdings() -> Held:
    return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)


def _past_keys(table: dict[int, Any], old: int, new: int) -> list[int]:
    """The keys of ``table`` in ``[old, new)``, by whichever is shorter to scan."""
    if new - old < len(table):
        return [t for t in range(old, new) if t in table]
    return [t for t in table if t < new]


STORAGE_HOOKS = (
    "block_count",
    "_first_blocked",
    "_record_use",
    "_forget_use",
    "_drop_use_before",
    "_blocker",
    "_add_blocks",
    "_drop_blocks_before",
    "_copy_blocks_to",
    "_add_zone_blocks",
)
"""The seam between the two twins: the storage hooks :class:`Airspace` implements with
dicts and :class:`~skylanes.airspace.CompiledAirspace` overrides with compiled arrays.

Everything else (checks, owners' trajectories, landings, the order of a change) is shared
code on :class:`Airspace` that calls only these. Block counts: ``block_count`` (read),
``_first_blocked`` (the first step of a trajectory that is not available), ``_add_blocks``
(``+1`` / ``-1`` over conflict sets), ``_drop_blocks_before`` (the rolling horizon),
``_copy_blocks_to``, ``_add_zone_blocks`` (``+1`` / ``-1`` on a zone's own resources over
its window). Owners: ``_record_use``, ``_forget_use`` (a release, keeping the
steps being flown), ``_drop_use_before`` and ``_blocker`` (who holds what blocks a step).
"""


class Airspace:
    """Resources in use per step, with owners, over one unit graph.

    Parameters
    ----------
    unit
        The unit graph with its conflict sets.
    hover
        ``"reserved"`` (hovering uses ``h(v)``) or ``"free"`` (the paper's model).
    now
        The first step kept; departures before it are refused.
    """

    undo_swaps: bool = True
    """Whether :meth:`replace` and :meth:`release` keep what they write to put it back if
    they fail part-way.

    ``False`` only for a scratch copy that is thrown away when a change of it fails (a
    rerouting batch's, a replan's: the change then costs no journal).
    """

    def __init__(self, unit: UnitGraph, *, hover: HoverPolicy = "reserved", now: int = 0) -> None:
        if hover not in ("free", "reserved"):
            msg = f"hover policy must be 'free' or 'reserved', got {hover!r}"
            raise InvalidRequestError(msg)
        self.unit = unit
        self.hover: HoverPolicy = hover
        self._now = int(now)
        self._use: dict[int, dict[int, str]] = {}  # t -> {resource in use: operation}
        self._block: dict[int, defaultdict[int, int]] = {}  # t -> {resource: block count}
        self._ops: dict[str, Held] = {}  # operation -> (steps, resources) it holds
        self._trajectories: dict[str, Trajectory] = {}
        self._landings: list[tuple[int, str]] = []  # heap of (landing step, operation)
        self._zones: dict[str, ZoneHold] = {}  # zone id -> what it blocks and when
        self._zones_of: dict[int, list[str]] = {}  # resource -> ids of the zones on it

    # -- queries -------------------------------------------------------------------------
    @property
    def now(self) -> int:
        """The first step the airspace keeps."""
        return self._now

    @property
    def operations(self) -> list[str]:
        """Ids of the operations that hold resources, in allocation order."""
        return list(self._ops)

    @property
    def n_operations(self) -> int:
        """How many operations hold resources (``len(operations)``, without the list)."""
        return len(self._ops)

    def trajectories(self) -> dict[str, Trajectory]:
        """The trajectories of the operations still in the airspace, by operation id.

        ``skylanes.schedule.schedule_table(unit, airspace.trajectories())`` exports them.
        """
        return dict(self._trajectories)

    def copy(self) -> Airspace:
        """An independent copy (the unit graph is shared: it is immutable)."""
        other = self.__class__(self.unit, hover=self.hover, now=self._now)
        other._use = {t: dict(use) for t, use in self._use.items()}
        other._ops = dict(self._ops)  # (the arrays are never changed in place)
        other._trajectories = dict(self._trajectories)
        other._landings = list(self._landings)
        other._zones = dict(self._zones)
        other._zones_of = {r: list(ids) for r, ids in self._zones_of.items()}
        self._copy_blocks_to(other)
        return other

    def clear(self) -> None:
        """Forget every operation and free every step at once; ``now`` stays.

        Steps kept in use by a release with ``since`` are freed too, and zones are
        removed. An airspace used as
        a scratch (the service's overlay of decided allocations) is emptied and used again
        instead of being made anew.

        Examples
        --------
        >>> from skylanes.graph import build_unit_graph, load_map
        >>> from skylanes.trajectory import Trajectory
        >>> air = Airspace(build_unit_graph(load_map("grid:1x3:10"), d=10))
        >>> air.allocate("a", Trajectory(0, [0, 1, 2]))
        >>> air.clear()
        >>> air.n_operations, air.available(0, 0)
        (0, True)
        """
        self._use.clear()
        self._block.clear()
        self._ops.clear()
        self._trajectories.clear()
        self._landings.clear()
        self._zones.clear()
        self._zones_of.clear()

    def holdings(self, operation_id: str) -> list[tuple[int, int]]:
        """The ``(step, resource)`` pairs that ``operation_id`` holds (from ``now`` on)."""
        if operation_id not in self._ops:
            msg = f"no operation {operation_id!r} in the airspace"
            raise UnknownOperationError(msg)
        times, res = self._ops[operation_id]
        keep = times >= self._now
        return list(zip(times[keep].tolist(), res[keep].tolist(), strict=True))

    def in_use(self, t: int) -> dict[int, str]:
        """Resources in use at step ``t`` and the operation holding each."""
        return dict(self._use.get(t, {}))

    def in_use_between(self, first: int, last: int) -> dict[int, dict[int, str]]:
        """:meth:`in_use` for the steps of ``[first, last]`` where something is in use."""
        first = max(first, self._now)
        if last - first < len(self._use):
            steps = [t for t in range(first, last + 1) if t in self._use]
        else:
            steps = sorted(t for t in self._use if first <= t <= last)
        return {t: dict(self._use[t]) for t in steps}

    def block_count(self, resource: int, t: int) -> int:
        """How many resources in use at ``t`` conflict with ``resource``, and zones on it.

        The zones that block ``resource`` itself at ``t`` count one each (from ``now`` on).
        """
        blocks = self._block.get(t)
        held = 0 if blocks is None else blocks.get(resource, 0)
        if t < self._now or resource not in self._zones_of:
            return held
        return held + sum(self._zones[z].active(t) for z in self._zones_of[resource])

    def available(self, resource: int, t: int, *, zones: bool = True) -> bool:
        """Whether ``resource`` can be used during step ``t``.

        Hover points are always available under the ``free`` policy. Steps before ``now``
        are never available. With ``zones=False`` the zones are disregarded: only the
        operations' resources in use count (what a planner asks to tell whether the
        zones alone keep a request out).
        """
        if t < self._now:
            return False
        if self.hover == "free" and resource >= self.unit.n_edges:
            return True
        count = self.block_count(resource, t)
        if not zones and count and resource in self._zones_of:
            count -= len(self.zones_at(resource, t))
        return count == 0

    # -- zones ---------------------------------------------------------------------------
    @property
    def zones(self) -> list[ZoneHold]:
        """The zones in the airspace, in the order they were added."""
        return list(self._zones.values())

    def zone(self, zone_id: str) -> ZoneHold:
        """The zone ``zone_id``.

        Raises
        ------
        UnknownZoneError
            No such zone in the airspace.
        """
        if zone_id not in self._zones:
            msg = f"no zone {zone_id!r} in the airspace"
            raise UnknownZoneError(msg)
        return self._zones[zone_id]

    def zones_on(self, resource: int) -> list[str]:
        """Ids of the zones that block ``resource`` at some step, in the order added."""
        return list(self._zones_of.get(resource, ()))

    def zones_at(self, resource: int, t: int) -> list[str]:
        """Ids of the zones that block ``resource`` at step ``t``, in the order added."""
        if t < self._now:
            return []
        return [z for z in self._zones_of.get(resource, ()) if self._zones[z].active(t)]

    def add_zone(
        self,
        zone: Zone | Blocked,
        *,
        start: int | None = None,
        end: int | None = None,
        crs: str | None = None,
    ) -> ZoneHold:
        """Block a zone's resources over its window; returns what it blocks.

        A :class:`~skylanes.zones.Zone` is placed on the graph
        (:func:`~skylanes.zones.blocked_resources`, ``crs`` for a graph without one) and
        keeps its window; a :class:`~skylanes.zones.Blocked` takes ``start`` and ``end``
        (``None``: from the beginning, permanent). The zone blocks each resource itself,
        at every step of ``[start, end)`` from ``now`` on, whatever is allocated there
        already: operations approved before keep their plans (the simulator counts
        their incursions). No operation holds it; :meth:`remove_zone` lifts it whole.

        Raises
        ------
        InvalidZoneError
            A zone with this id is already in the airspace, or the window or the
            resources do not fit (:func:`skylanes.airspace._zones.hold_of`).

        Examples
        --------
        >>> from skylanes.graph import build_unit_graph, load_map
        >>> from skylanes.zones import Blocked
        >>> import numpy as np
        >>> unit = build_unit_graph(load_map("grid:1x2:20"), d=10)
        >>> air = Airspace(unit)
        >>> e = unit.find_edge(0, 2)
        >>> held = air.add_zone(Blocked("crane", np.array([e]), np.array([], dtype=np.int64),
        ...                             unit.n_edges), start=5, end=9)
        >>> air.available(e, 4), air.available(e, 5), air.available(e, 9)
        (True, False, True)
        >>> air.remove_zone("crane")
        >>> air.available(e, 5)
        True
        """
        hold = hold_of(self.unit, zone, start=start, end=end, crs=crs)
        if hold.zone_id in self._zones:
            msg = f"zone {hold.zone_id!r} is already in the airspace; remove it first"
            raise InvalidZoneError(msg)
        self._add_zone_blocks(hold, +1)
        self._zones[hold.zone_id] = hold
        for r in hold.resources.tolist():
            self._zones_of.setdefault(r, []).append(hold.zone_id)
        return hold

    def remove_zone(self, zone_id: str) -> None:
        """Lift zone ``zone_id``: its resources are free again (unless something else blocks them).

        Raises
        ------
        UnknownZoneError
            No such zone in the airspace.
        """
        hold = self.zone(zone_id)
        self._add_zone_blocks(hold, -1)
        del self._zones[zone_id]
        for r in hold.resources.tolist():
            ids = self._zones_of[r]
            ids.remove(zone_id)
            if not ids:
                del self._zones_of[r]

    def operations_in_zone(self, zone_id: str) -> list[str]:
        """Operations that hold a resource of zone ``zone_id`` at a step it blocks.

        Allocated before the zone was added (nothing can be allocated into it after).

        Raises
        ------
        UnknownZoneError
            No such zone in the airspace.
        """
        hold = self.zone(zone_id)
        first, end = hold.window_from(self._now)
        out = []
        for op, (times, res) in self._ops.items():
            inside = (times >= first) & np.isin(res, hold.resources)
            if end is not None:
                inside &= times < end
            if inside.any():
                out.append(op)
        return out

    def _add_zone_blocks(self, hold: ZoneHold, delta: int) -> None:
        """Storage of a zone's blocks: the plain twin reads the zones themselves."""
        del hold, delta

    def resources(self, trajectory: Trajectory) -> Iterator[tuple[int, int]]:
        """The ``(step, resource)`` pairs a trajectory uses under this hover policy.

        Raises
        ------
        InvalidRequestError
            A vertex is not in the unit graph, or a step is neither a unit edge nor a
            stay at one vertex.
        """
        unit = self.unit
        verts = trajectory.vertices
        self._check_vertices(trajectory)
        ground = trajectory.ground_flags
        for i in range(trajectory.n_steps):
            t = trajectory.t0 + i
            u, v = int(verts[i]), int(verts[i + 1])
            if ground[i]:
                continue
            if u == v:
                if self.hover == "reserved":
                    yield t, unit.n_edges + u
                continue
            e = unit.find_edge(u, v)
            if e < 0:
                msg = f"step {t}: {u} -> {v} is not a unit edge (nor a hover)"
                raise InvalidRequestError(msg)
            yield t, e

    def first_conflict(self, trajectory: Trajectory) -> Conflict | None:
        """The first step at which ``trajectory`` uses a resource that is not available.

        Returns ``None`` when every resource is available. Raises
        :class:`~skylanes.errors.InvalidRequestError` for illegal steps and for a take-off
        before ``now``.
        """
        return self._scan(trajectory)[0]

    def fits(self, trajectory: Trajectory) -> bool:
        """Whether every resource of ``trajectory`` is available (nothing is changed).

        Cheaper than :meth:`first_conflict`: the holder of a blocking resource is not
        looked up. Raises :class:`~skylanes.errors.InvalidRequestError` as
        :meth:`first_conflict` does.
        """
        return self._first_blocked(trajectory)[0] < 0

    def _first_blocked(self, trajectory: Trajectory) -> tuple[int, IntArray, IntArray]:
        """The steps of ``trajectory`` and the first one that is not available.

        ``(k, times, res)``, ``k`` the index of that step or ``-1`` when all are.
        """
        self._check_departure(trajectory)
        pairs = list(self.resources(trajectory))
        times = np.array([t for t, _ in pairs], dtype=np.int64)
        res = np.array([r for _, r in pairs], dtype=np.int64)
        for k, (t, r) in enumerate(pairs):
            if self.block_count(r, t):
                return k, times, res
        return -1, times, res

    def _scan(self, trajectory: Trajectory) -> tuple[Conflict | None, Held]:
        """The first conflict of ``trajectory`` (or ``None``) and what it would hold."""
        k, times, res = self._first_blocked(trajectory)
        if k < 0:
            return None, (times, res)
        t, r = int(times[k]), int(res[k])
        zones = self.zones_at(r, t)
        if zones:
            conflict = Conflict(step=t, resource=r, blocking_resource=r, holder="", zone=zones[0])
        else:
            blocker, holder = self._blocker(r, t)
            conflict = Conflict(step=t, resource=r, blocking_resource=blocker, holder=holder)
        return conflict, _no_holdings()

    # -- changes -------------------------------------------------------------------------
    def allocate(
        self, operation_id: str, trajectory: Trajectory, *, through: Sequence[str] = ()
    ) -> None:
        """Mark the trajectory's resources in use, atomically.

        ``through`` names zones whose own blocks the steps may use, as for
        :meth:`replace` (a planner's scratch copy holds a way out of a zone so).

        Raises
        ------
        AllocationError
            A resource is not available (nothing is changed).
        InvalidRequestError
            Illegal steps, a take-off before ``now``, or an id already in use.
        UnknownZoneError
            A zone of ``through`` is not in the airspace.
        """
        self._check_new(operation_id)
        if through:
            passing = [self.zone(z) for z in through]
            self._check_departure(trajectory)
            pairs = list(self.resources(trajectory))
            self._check_pairs(operation_id, pairs, {}, passing)
            steps = np.array([t for t, _ in pairs], dtype=np.int64)
            used = np.array([r for _, r in pairs], dtype=np.int64)
            self._commit(operation_id, trajectory, steps, used)
            return
        conflict, (times, res) = self._scan(trajectory)
        if conflict is not None:
            raise AllocationError(conflict)
        self._commit(operation_id, trajectory, times, res)

    def allocate_all(self, operations: Iterable[tuple[str, Trajectory]]) -> None:
        """:meth:`allocate` each ``(operation_id, trajectory)`` in order, all or nothing.

        The airspace ends as if each were allocated in turn. If one of them cannot be,
        the error is the one :meth:`allocate` raises for the first that it refuses, and
        nothing is changed. (:class:`~skylanes.airspace.CompiledAirspace` allocates them
        all at once into an empty airspace: a service's rebuild after a restart.)

        Raises
        ------
        AllocationError, InvalidRequestError
            As :meth:`allocate`, for the first operation it refuses.
        """
        done: list[str] = []
        try:
            for op, trajectory in operations:
                self.allocate(op, trajectory)
                done.append(op)
        except BaseException:
            for op in reversed(done):
                self.release(op)
            raise

    def try_allocate(self, operation_id: str, trajectory: Trajectory) -> bool:
        """:meth:`allocate` if every resource is available; ``False`` (nothing changed) if not.

        Cheaper than :meth:`first_conflict` then :meth:`allocate` when the caller only needs
        to know whether the trajectory fits: the steps are scanned once and the holder of a
        blocking resource is not looked up.

        Raises
        ------
        InvalidRequestError
            Illegal steps, a take-off before ``now``, or an id already in use.
        """
        self._check_new(operation_id)
        k, times, res = self._first_blocked(trajectory)
        if k >= 0:
            return False
        self._commit(operation_id, trajectory, times, res)
        return True

    def _check_new(self, operation_id: str) -> None:
        if operation_id in self._ops:
            msg = f"operation {operation_id!r} already holds resources; release it first"
            raise InvalidRequestError(msg)

    def _commit(
        self, operation_id: str, trajectory: Trajectory, times: IntArray, res: IntArray
    ) -> None:
        times.flags.writeable = False
        res.flags.writeable = False
        self._record_use(operation_id, times, res)
        self._add_blocks(times, res, +1)
        self._ops[operation_id] = (times, res)
        self._trajectories[operation_id] = trajectory
        heapq.heappush(self._landings, (trajectory.t_end, operation_id))

    def release(self, operation_id: str, *, since: int | None = None) -> None:
        """Free exactly what ``operation_id`` holds (its steps from ``now`` on).

        With ``since``, steps before it stay in use until they pass (a drone in the air
        still occupies the step it is flying); the operation is forgotten all the same.

        A release that fails part-way (no memory, an interrupt) changes nothing: the
        operation still holds what it held (rolled back as :meth:`replace` is).

        Raises
        ------
        UnknownOperationError
            The operation holds nothing here (never allocated, released, or landed before
            ``now``).
        """
        if operation_id not in self._ops:
            msg = f"no operation {operation_id!r} in the airspace"
            raise UnknownOperationError(msg)
        cut = self._now if since is None else max(self._now, since)
        times, res = self._ops[operation_id]
        keep = times >= cut
        saved = self._save_blocks(times[keep], res[keep]) if self.undo_swaps else None
        try:
            self._add_blocks(times[keep], res[keep], -1)
        except BaseException:
            if saved is not None:
                self._restore_blocks(saved)
            raise
        del self._ops[operation_id]
        self._trajectories.pop(operation_id, None)
        self._forget_use(operation_id, times, res, cut)

    def replace(
        self,
        operation_id: str,
        trajectory: Trajectory,
        *,
        since: int,
        rejoin: bool = False,
        through: Sequence[str] = (),
    ) -> None:
        """Swap the steps ``operation_id`` holds from ``since`` on for ``trajectory``'s.

        An in-flight replan: ``trajectory`` must be the operation's own up to ``since``
        (the same take-off, vertices and ground flags; or take off at ``since`` or later
        when the operation's does too). Its steps from ``since`` on are checked as if
        the operation held nothing from there (its own old steps block nothing), then the
        old steps from ``since`` on are released and the new ones allocated in one act;
        the steps before ``since`` stay as they are. If a new step is not available, or
        the swap fails part-way (no memory, a full block pool, an interrupt), nothing is
        changed: the block counts it may write are copied first and put back (the
        compiled twin keeps the block lists the old and new steps touch, and puts them
        back: it costs what those lists hold, not the whole store).

        With ``rejoin``, ``trajectory`` starts at ``since`` or later, anywhere: a drone off
        its plan that comes back to the graph there (later only on the ground). The old
        steps before ``since`` stay held until they pass, and ``trajectory`` becomes the
        operation's.

        ``through`` names zones whose own blocks the new steps may use: a drone inside
        a zone when it is announced leaves it (no operation's step is ever let through).

        Raises
        ------
        UnknownOperationError
            The operation holds nothing here.
        InvalidRequestError
            ``since`` before ``now``, illegal steps, or a ``trajectory`` that is not the
            operation's before ``since``.
        AllocationError
            A new step is not available (nothing is changed).

        Examples
        --------
        >>> from skylanes.graph import build_unit_graph, load_map
        >>> from skylanes.trajectory import Trajectory
        >>> air = Airspace(build_unit_graph(load_map("grid:1x3:10"), d=10))  # 0 - 1 - 2
        >>> air.allocate("a", Trajectory(0, [0, 1, 2]))
        >>> air.replace("a", Trajectory(0, [0, 1, 0]), since=1)
        >>> air.trajectories()["a"].path()
        [(0, 0), (1, 1), (0, 2)]
        """
        if operation_id not in self._ops:
            msg = f"no operation {operation_id!r} in the airspace"
            raise UnknownOperationError(msg)
        since = int(since)
        if since < self._now:
            msg = f"since = {since} is in the past of the airspace (now = {self._now})"
            raise InvalidRequestError(msg)
        if rejoin:
            if trajectory.t0 < since:
                msg = f"a rejoining trajectory starts at {trajectory.t0}, before since = {since}"
                raise InvalidRequestError(msg)
        else:
            _check_same_until(self._trajectories[operation_id], trajectory, since)
        self._check_vertices(trajectory)
        passing = [self.zone(z) for z in through]
        new_t, new_r = self._steps_from(trajectory, since)
        times, res = self._ops[operation_id]
        tail = times >= since
        old_t, old_r = times[tail], res[tail]
        self._check_swap(operation_id, (new_t, new_r), (old_t, old_r), passing)
        # a change that fails part-way (or whose undo would not fit) is rolled back from a
        # copy of the counts it touches, not by applying the opposite change
        saved = None
        if self.undo_swaps:
            saved = self._save_blocks(
                np.concatenate([old_t, new_t]), np.concatenate([old_r, new_r])
            )
        try:
            self._add_blocks(old_t, old_r, -1)
            self._add_blocks(new_t, new_r, +1)
        except BaseException:
            if saved is not None:
                self._restore_blocks(saved)
            raise
        self._forget_use(operation_id, old_t, old_r, since)
        self._record_use(operation_id, new_t, new_r)
        held_t = np.concatenate([times[~tail], new_t])
        held_r = np.concatenate([res[~tail], new_r])
        held_t.flags.writeable = False
        held_r.flags.writeable = False
        self._ops[operation_id] = (held_t, held_r)
        self._trajectories[operation_id] = trajectory
        heapq.heappush(self._landings, (trajectory.t_end, operation_id))

    def _steps_from(self, trajectory: Trajectory, since: int) -> Held:
        """``(times, resources)`` of ``trajectory``'s steps from ``since`` on."""
        pairs = [(t, r) for t, r in self.resources(trajectory) if t >= since]
        return (
            np.array([t for t, _ in pairs], dtype=np.int64),
            np.array([r for _, r in pairs], dtype=np.int64),
        )

    def _check_swap(
        self,
        operation_id: str,
        new: Held,
        old: Held,
        passing: list[ZoneHold],
    ) -> None:
        """Refuse a new step of :meth:`replace` blocked by anything else.

        Anything else than the operation's own ``old`` step then and the zones ``passing``.
        """
        own = dict(zip(old[0].tolist(), old[1].tolist(), strict=True))
        pairs = list(zip(new[0].tolist(), new[1].tolist(), strict=True))
        self._check_pairs(operation_id, pairs, own, passing)

    def _check_pairs(
        self,
        operation_id: str,
        pairs: list[tuple[int, int]],
        own: dict[int, int],
        passing: list[ZoneHold],
    ) -> None:
        """:meth:`_check_swap` of the ``(step, resource)`` pairs, ``own`` by step."""
        conf_ptr, conf_idx = self.unit.conflict_ptr, self.unit.conflict_idx
        for t, r in pairs:
            count = self.block_count(r, t)
            mine = own.get(t)
            if mine is not None:
                conf = conf_idx[conf_ptr[mine] : conf_ptr[mine + 1]]
                j = int(np.searchsorted(conf, r))
                count -= int(j < conf.shape[0] and conf[j] == r)
            for hold in passing:
                if hold.active(t):
                    k = int(np.searchsorted(hold.resources, r))
                    count -= int(k < hold.resources.shape[0] and hold.resources[k] == r)
            if count > 0:
                raise AllocationError(self._conflict_besides(operation_id, r, t))

    def _conflict_besides(self, operation_id: str, resource: int, t: int) -> Conflict:
        """The conflict of ``resource`` at ``t`` with a zone or another operation's step."""
        zones = self.zones_at(resource, t)
        if zones:
            return Conflict(t, resource, resource, "", zone=zones[0])
        conf_ptr, conf_idx = self.unit.conflict_ptr, self.unit.conflict_idx
        use = self.in_use(t)
        for c in conf_idx[conf_ptr[resource] : conf_ptr[resource + 1]].tolist():
            if c in use and use[c] != operation_id:
                return Conflict(t, resource, c, use[c])
        msg = "block count without a blocking resource"  # pragma: no cover - invariant
        raise AssertionError(msg)  # pragma: no cover

    def advance(self, now: int) -> None:
        """Drop every step before ``now``; operations that have landed are forgotten."""
        if now < self._now:
            msg = f"the airspace cannot go back in time (now = {self._now}, asked {now})"
            raise InvalidRequestError(msg)
        self._drop_use_before(now)
        self._drop_blocks_before(now)
        while self._landings and self._landings[0][0] <= now:
            _, op = heapq.heappop(self._landings)
            tr = self._trajectories.get(op)
            if tr is not None and tr.t_end <= now:  # (not re-allocated under the same id)
                del self._ops[op]
                del self._trajectories[op]
        self._now = now

    # -- owners (the plain reference: a dict per step) ----------------------------------
    def _record_use(self, operation_id: str, times: IntArray, res: IntArray) -> None:
        for t, r in zip(times.tolist(), res.tolist(), strict=True):
            self._use.setdefault(t, {})[r] = operation_id

    def _forget_use(self, operation_id: str, times: IntArray, res: IntArray, cut: int) -> None:
        """``operation_id`` stops using its steps from ``cut`` on (the rest stay until passed)."""
        del operation_id
        keep = times >= cut
        for t, r in zip(times[keep].tolist(), res[keep].tolist(), strict=True):
            use = self._use[t]
            del use[r]
            if not use:
                del self._use[t]

    def _drop_use_before(self, now: int) -> None:
        for t in _past_keys(self._use, self._now, now):
            del self._use[t]

    # -- block-count storage (the plain reference: a dict per step) ----------------------
    def _add_blocks(self, times: IntArray, res: IntArray, delta: int) -> None:
        conf_ptr, conf_idx = self.unit.conflict_ptr, self.unit.conflict_idx
        for t, r in zip(times.tolist(), res.tolist(), strict=True):
            blocks = self._block.setdefault(t, defaultdict(int))
            for c in conf_idx[conf_ptr[r] : conf_ptr[r + 1]].tolist():
                left = blocks[c] + delta
                if left:
                    blocks[c] = left
                else:
                    del blocks[c]
            if not blocks:
                del self._block[t]

    def _drop_blocks_before(self, now: int) -> None:
        for t in _past_keys(self._block, self._now, now):
            del self._block[t]

    def _save_blocks(self, times: IntArray, resources: IntArray) -> object:
        """A copy of the block counts a change of ``(times, resources)`` may write.

        For :meth:`_restore_blocks`: here the counts at ``times``.
        """
        del resources  # (a step's counts are one dict here)
        return {t: dict(self._block[t]) if t in self._block else None for t in set(times.tolist())}

    def _restore_blocks(self, saved: object) -> None:
        """Put back the block counts :meth:`_save_blocks` copied."""
        assert isinstance(saved, dict)
        for t, blocks in saved.items():
            if blocks is None:
                self._block.pop(t, None)
            else:
                self._block[t] = defaultdict(int, blocks)

    def _copy_blocks_to(self, other: Airspace) -> None:
        other._block = {t: defaultdict(int, b) for t, b in self._block.items()}

    # -- helpers -------------------------------------------------------------------------
    def _check_vertices(self, trajectory: Trajectory) -> None:
        verts, n = trajectory.vertices, self.unit.n_vertices
        if verts.min() < 0 or verts.max() >= n:
            bad = int(verts[(verts < 0) | (verts >= n)][0])
            msg = f"unknown unit vertex {bad} (the graph has {n})"
            raise InvalidRequestError(msg)

    def _check_departure(self, trajectory: Trajectory) -> None:
        if trajectory.t0 < self._now:
            msg = (
                f"take-off at step {trajectory.t0} is in the past of the airspace "
                f"(now = {self._now})"
            )
            raise InvalidRequestError(msg)

    def _blocker(self, resource: int, t: int) -> tuple[int, str]:
        use = self._use[t]
        conf_ptr, conf_idx = self.unit.conflict_ptr, self.unit.conflict_idx
        for c in conf_idx[conf_ptr[resource] : conf_ptr[resource + 1]].tolist():
            if c in use:
                return c, use[c]
        msg = "block count without a blocking resource"  # pragma: no cover - invariant
        raise AssertionError(msg)  # pragma: no cover


def _check_same_until(old: Trajectory, new: Trajectory, since: int) -> None:
    """Refuse a ``new`` trajectory that is not ``old`` before step ``since``.

    Raises
    ------
    InvalidRequestError
        Another take-off, vertex or ground flag at a step before ``since``.
    """
    if old.t0 >= since:  # not in the air before since: any take-off from since on
        if new.t0 < since:
            msg = f"the new trajectory takes off at step {new.t0}, before since = {since}"
            raise InvalidRequestError(msg)
        return
    if new.t0 != old.t0:
        msg = f"the new trajectory takes off at step {new.t0}, not {old.t0} as the old one"
        raise InvalidRequestError(msg)
    n = min(since, old.t_end) - old.t0  # the steps that stay
    if (
        new.n_steps < n
        or (old.t_end < since and new.t_end != old.t_end)
        or not np.array_equal(new.vertices[: n + 1], old.vertices[: n + 1])
        or not np.array_equal(new.ground_flags[:n], old.ground_flags[:n])
    ):
        msg = f"the new trajectory is not the old one before step {since}"
        raise InvalidRequestError(msg)
