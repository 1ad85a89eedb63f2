"""The compiled airspace: the block counts in numba arrays, read by the fast planner.

:class:`CompiledAirspace` keeps the same model as :class:`~skylanes.airspace.Airspace`
(the tests check that they agree) and overrides only its storage hooks
(:data:`~skylanes.airspace.plain.STORAGE_HOOKS`): block counts live in the block lists
of :mod:`skylanes.airspace._blockstore`, read by the search through the occupancy bitmap
of :mod:`skylanes.airspace._bitmap`.
"""

from __future__ import annotations

import heapq
import threading
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import numpy.typing as npt

from skylanes.airspace._bitmap import Bitmap
from skylanes.airspace._blockstore import (
    RUN_MIN,
    STEP_LIMIT,
    BlockStore,
    Journal,
    Pool,
    counts_at,
    first_blocked,
    step_resources,
    step_resources_all,
    touched_lists,
)
from skylanes.airspace.plain import Airspace, Held, HoverPolicy, IntArray
from skylanes.errors import InvalidRequestError

if TYPE_CHECKING:
    from collections.abc import Iterable, Iterator, Sequence

    from skylanes.airspace._zones import ZoneHold
    from skylanes.graph.unit import UnitGraph
    from skylanes.trajectory import Trajectory

__all__ = ["CompiledAirspace", "ZoneFreeLists"]


class ZoneFreeLists(NamedTuple):
    """The block lists of the zones' resources with the zones taken out.

    What the fast planner reads, for those resources, when it searches with the zones
    disregarded (:meth:`CompiledAirspace.zone_free_lists`): ``zmap[r]`` is resource
    ``r``'s list in ``head .. pool_c`` (as :meth:`CompiledAirspace.block_lists`), or -1
    for a resource no zone blocks (read from the airspace itself).
    """

    zmap: IntArray
    head: IntArray
    size: IntArray
    pool_t: Pool
    pool_c: Pool


class CompiledAirspace(Airspace):
    """The airspace with its block counts in compiled arrays (the block store).

    Same behaviour as :class:`Airspace` (the tests check they agree); allocation, release
    and availability run in numba kernels, and the fast planner reads the arrays directly:
    the block lists, through an occupancy bitmap made from them when a planner first asks
    (:meth:`bitmap`) and kept up to date from then on. Owners (which operation uses which
    resource at which step) stay in Python dicts.

    Planners may read one airspace from several threads at once while nobody changes it.

    Parameters
    ----------
    unit, hover, now
        As for :class:`Airspace`.
    merge
        How an allocation writes its steps into the block lists: one merge per list
        (``True``), one shift per step (``False``), or chosen by the mean length of the
        lists it touches (``None``, the default). The counts are the same either way.
    """

    def __init__(
        self,
        unit: UnitGraph,
        *,
        hover: HoverPolicy = "reserved",
        now: int = 0,
        merge: bool | None = None,
    ) -> None:
        super().__init__(unit, hover=hover, now=now)
        self.store = BlockStore(unit.n_resources)
        self.store.now = self._now
        self.store.merge = merge
        self._residual: dict[str, Held] = {}  # released in flight: steps still in use
        self._bitmap: Bitmap | None = None
        self._bitmap_lock = threading.Lock()
        self._zone_layout_of: tuple[list[ZoneHold], _ZoneLayout] | None = None
        self._zone_free: _ZoneFree | None = None  # the last zone-free lists, kept in step

    def __getstate__(self) -> dict[str, Any]:
        """Pickle without the bitmap (made again from the lists when asked)."""
        state = dict(self.__dict__)
        state["_bitmap"] = None
        state["_zone_free"] = None
        del state["_bitmap_lock"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.__dict__.setdefault("_bitmap", None)
        self.__dict__.setdefault("_zone_layout_of", None)
        self.__dict__.setdefault("_zone_free", None)
        self._bitmap_lock = threading.Lock()

    def bitmap(self) -> Bitmap:
        """The occupancy bitmap the fast planner reads (:mod:`skylanes.airspace._bitmap`).

        Made from the block lists on the first call (once, if threads ask together) and
        kept in step with every change after; an airspace nobody plans on (the service's
        overlay) never pays for it. (Whoever replaces ``store`` must drop it: set
        ``_bitmap`` to ``None``.)
        """
        bitmap = self._bitmap
        if bitmap is None:
            with self._bitmap_lock:
                bitmap = self._bitmap
                if bitmap is None:
                    bitmap = self._bitmap = Bitmap.build(self.store)
        return bitmap

    def allocate_all(self, operations: Iterable[tuple[str, Trajectory]]) -> None:
        """:meth:`Airspace.allocate_all`: all at once when the airspace is empty.

        Into an empty airspace (nothing allocated since it was made or cleared), every
        trajectory's steps are found in one compiled pass and the block lists are built
        in another (:meth:`BlockStore.load`), with the same counts as allocating them one
        after another; then every step is checked to be used by one trajectory only (its
        own list counts 1 there), which holds exactly when :meth:`Airspace.allocate` in
        order would refuse none of them. Holds (a hover of :data:`RUN_MIN` steps or more,
        written as runs) are left out of the load and added after it, trajectory by
        trajectory, each checked first as an allocation checks its steps. If anything
        would be refused, nothing is kept
        and they are allocated one by one instead, to raise what
        :meth:`Airspace.allocate` raises for the first. Otherwise (an airspace in use),
        one by one.
        """
        ops = list(operations)
        if self._ops or self._residual or self.store.pool_used() or not ops:
            super().allocate_all(ops)
            return
        if len({op for op, _ in ops}) != len(ops) or not self._load(ops):
            super().allocate_all(ops)  # (raises, for the first one refused)

    def _load(self, ops: list[tuple[str, Trajectory]]) -> bool:
        """Load ``ops`` into the empty store; ``False`` (nothing kept) if one is refused."""
        unit = self.unit
        trajectories = [tr for _, tr in ops]
        t0s = np.array([tr.t0 for tr in trajectories], dtype=np.int64)
        if int(t0s.min()) < self._now:
            return False
        lengths = np.array([tr.vertices.shape[0] for tr in trajectories], dtype=np.int64)
        vptr = np.zeros(len(ops) + 1, dtype=np.int64)
        np.cumsum(lengths, out=vptr[1:])
        verts = np.concatenate([tr.vertices for tr in trajectories])
        if verts.min() < 0 or verts.max() >= unit.n_vertices:
            return False
        ground = np.concatenate([tr.ground_flags for tr in trajectories])
        times, res, ptr = step_resources_all(
            unit.out_ptr,
            unit.out_edge,
            unit.edge_dst,
            unit.n_edges,
            t0s,
            vptr,
            verts,
            ground,
            self.hover == "reserved",
        )
        if (res < 0).any():
            return False
        if not self._fill(times, res, ptr):
            return False
        self._bitmap = None  # (made again from the lists when a planner asks)
        self._zone_free = None
        bounds = ptr.tolist()
        for i, (op, tr) in enumerate(ops):  # what Airspace._commit records, in order
            held = times[bounds[i] : bounds[i + 1]].copy(), res[bounds[i] : bounds[i + 1]].copy()
            for arr in held:
                arr.flags.writeable = False
            self._ops[op] = held
            self._trajectories[op] = tr
            self._landings.append((tr.t_end, op))
        heapq.heapify(self._landings)
        return True

    def _fill(self, times: IntArray, res: IntArray, ptr: IntArray) -> bool:
        """Fill the empty store with these uses (``ptr`` cuts them into trajectories).

        Holds are written as runs, which the bulk load does not write: the other steps are
        loaded at once, then each trajectory's holds are added as an allocation adds them,
        each checked first against everything in the store. ``False`` (the store left
        empty) if a use is blocked or a step out of the store's range.
        """
        unit = self.unit
        holding = _in_holds(times, res, ptr)
        steps = ~holding
        try:
            bad = self.store.load(unit.conflict_ptr, unit.conflict_idx, times[steps], res[steps])
        except InvalidRequestError:  # a step out of the store's range
            return False
        if bad >= 0 or not holding.any():
            return bad < 0
        try:
            held = self._add_holds(times, res, ptr, holding)
        except InvalidRequestError:  # a step out of the store's range
            held = False
        except BaseException:
            self.store.clear()
            raise
        if not held:
            self.store.clear()
        return held

    def _add_holds(
        self, times: IntArray, res: IntArray, ptr: IntArray, holding: npt.NDArray[np.bool_]
    ) -> bool:
        """Add the holds of a bulk load, trajectory by trajectory; ``False`` if one is blocked.

        The store holds every other step of the trajectories already. A hold is blocked
        if a use that the store counts conflicts with one of its steps (the conflict sets
        are symmetric, so this finds every pair that involves a hold): a trajectory's own
        other steps lie at other steps, so they never count.
        """
        st = self.store
        conf_ptr, conf_idx = self.unit.conflict_ptr, self.unit.conflict_idx
        bounds = ptr.tolist()
        owner = np.repeat(np.arange(ptr.shape[0] - 1), np.diff(ptr))
        with_holds = np.flatnonzero(np.bincount(owner[holding], minlength=ptr.shape[0] - 1))
        for i in with_holds.tolist():
            a, b = bounds[i], bounds[i + 1]
            mine = holding[a:b]
            th = np.ascontiguousarray(times[a:b][mine])
            rh = np.ascontiguousarray(res[a:b][mine])
            if int(first_blocked(st.head, st.size, st.pool_t, st.pool_c, th, rh)) >= 0:
                return False
            st.add(conf_ptr, conf_idx, th, rh, 1)
        return True

    def clear(self) -> None:
        """Release every operation at once (see :meth:`Airspace.clear`).

        The block store is emptied in place: its pool keeps the memory it has touched, so
        the next allocations cost no page faults.
        """
        super().clear()
        self._residual.clear()
        self.store.clear()
        self._bitmap = None  # (made again if a planner asks)
        self._zone_free = None

    def compact(self) -> None:
        """Pack the block lists again, without the steps before ``now`` and free blocks.

        Lists move to larger blocks as traffic grows and keep their past steps until
        they fill again, so they spread over the pool; packing them makes the next
        searches read less memory. The counts do not change, so neither do the plans.
        It copies every live entry: the caller chooses when (the simulator does it every
        few minutes of simulated time).
        """
        self.store.shrink()
        self._zone_free = None

    def block_lists(self) -> tuple[IntArray, IntArray, Pool, Pool]:
        """``(head, size, pool_t, pool_c)``: the block lists, for compiled readers.

        Each resource ``r`` has ``size[r]`` slots from ``head[r]`` in the pools: the
        steps ``pool_t`` at which it is blocked, sorted, with their counts ``pool_c``, a
        run of steps in three slots (:mod:`skylanes.airspace._blockstore`: read them
        through its lookups). Read-only for the caller, and valid until the next change
        of the airspace.
        """
        st = self.store
        return st.head, st.size, st.pool_t, st.pool_c

    def zone_free_lists(self, zone_ids: Sequence[str] | None = None) -> ZoneFreeLists:
        """The block lists of every resource a zone blocks, without the zones.

        A copy of those lists (the rest of the store is not copied), with each zone's run
        taken out again from ``now`` on: only the operations' blocks remain. With
        ``zone_ids``, only those zones are taken out (the lists of their resources keep
        the other zones' runs). The airspace itself is not changed.

        The copy is kept and kept in step with every allocation and release that follows
        (they change it as they change the airspace, in the lists of those resources
        only), so that asking again for the same zones costs nothing until the zones,
        ``now`` or the store otherwise change: a rerouting batch asks for it once per
        drone inside a zone. The arrays returned are read-only for the caller, and hold
        the counts of the airspace as it is until the next change.

        Raises
        ------
        UnknownZoneError
            A zone of ``zone_ids`` is not in the airspace.
        """
        holds = self.zones if zone_ids is None else [self.zone(z) for z in zone_ids]
        n = self.unit.n_resources
        if not holds:
            empty = np.empty(0, dtype=np.int64)
            return ZoneFreeLists(np.full(n, -1, dtype=np.int64), empty, empty, *_EMPTY_POOLS)
        kept = self._zone_free
        if kept is None or not kept.serves(holds, self._now):
            layout = self._zone_layout(holds)
            sub = self.store.subset(layout.rows)
            for (start, end), runs in layout.windows.items():
                first = self._now if start is None else max(start, self._now)
                last = STEP_LIMIT - 2 if end is None else min(end, STEP_LIMIT - 1) - 1
                if first <= last:
                    for local in runs:
                        sub.add_ranges(local, first, last, -1)
            ptr, idx = _restricted(self.unit.conflict_ptr, self.unit.conflict_idx, layout.zmap)
            kept = self._zone_free = _ZoneFree(list(holds), self._now, sub, layout.zmap, ptr, idx)
        sub = kept.store
        return ZoneFreeLists(kept.zmap, sub.head, sub.size, sub.pool_t, sub.pool_c)

    def _zone_layout(self, holds: list[ZoneHold]) -> _ZoneLayout:
        """Where the zones' resources lie in :meth:`zone_free_lists` (kept per zone set)."""
        kept = self._zone_layout_of
        if (
            kept is not None
            and len(kept[0]) == len(holds)
            and all(a is b for a, b in zip(kept[0], holds, strict=True))
        ):
            return kept[1]
        rows = np.unique(np.concatenate([h.resources for h in holds]))
        by_window: dict[tuple[int | None, int | None], list[IntArray]] = {}
        for hold in holds:
            if hold.resources.size:
                by_window.setdefault((hold.start, hold.end), []).append(hold.resources)
        windows: dict[tuple[int | None, int | None], list[IntArray]] = {}
        for window, parts in by_window.items():
            res, times = np.unique(np.concatenate(parts), return_counts=True)
            # a resource under k zones of one window is taken out k times
            windows[window] = [
                np.searchsorted(rows, res[times >= k]) for k in range(1, int(times.max()) + 1)
            ]
        zmap = np.full(self.unit.n_resources, -1, dtype=np.int64)
        zmap[rows] = np.arange(rows.shape[0], dtype=np.int64)
        layout = _ZoneLayout(rows, zmap, windows)
        self._zone_layout_of = (list(holds), layout)
        return layout

    def lists_of(self, trajectory: Trajectory) -> IntArray:
        """The block lists that allocating ``trajectory`` changes (distinct, sorted).

        Raises
        ------
        InvalidRequestError
            As :meth:`step_resources`.
        """
        _, res = self.step_resources(trajectory)
        lists, _ = touched_lists(self.unit.conflict_ptr, self.unit.conflict_idx, res)
        return lists

    def list_lengths(self, lists: IntArray) -> IntArray:
        """How many steps each block list of ``lists`` holds (a run counts every step).

        What :meth:`growth_bound` takes: a list never holds more slots than steps.
        """
        return self.store.steps[lists].copy()

    def growth_bound(self, lists: IntArray, added: IntArray) -> int:
        """Upper bound of the pool room for ``added[i]`` more steps in each list ``lists[i]``.

        In any number of allocations, in any order: a caller can keep room for
        allocations it will make later (see :func:`skylanes.airspace._blockstore.growth_bound`).
        """
        return self.store.growth_bound(lists, added)

    def room_left(self) -> int:
        """Pool slots this airspace can still hand out before it is full.

        An allocation that may take more (by its own estimate, which is at most twice
        :meth:`growth_bound` of its entries) raises
        :class:`~skylanes.errors.AirspaceFullError` and changes nothing.
        """
        return self.store.room_left()

    def block_count(self, resource: int, t: int) -> int:
        """How many resources in use at ``t`` conflict with ``resource``."""
        if not 0 <= resource < self.unit.n_resources:
            return 0
        return self.store.count(resource, t)

    def step_resources(self, trajectory: Trajectory) -> tuple[np.ndarray, np.ndarray]:
        """``(times, resources)`` arrays of a trajectory under this hover policy.

        Raises
        ------
        InvalidRequestError
            Unknown vertices or steps that are not unit edges.
        """
        unit = self.unit
        verts = trajectory.vertices
        self._check_vertices(trajectory)
        times, res = step_resources(
            unit.out_ptr,
            unit.out_edge,
            unit.edge_dst,
            unit.n_edges,
            trajectory.t0,
            verts,
            trajectory.ground_flags,
            self.hover == "reserved",
        )
        if (res < 0).any():
            k = int(np.flatnonzero(res < 0)[0])
            t = int(times[k])
            i = t - trajectory.t0
            u, v = int(verts[i]), int(verts[i + 1])
            msg = f"step {t}: {u} -> {v} is not a unit edge (nor a hover)"
            raise InvalidRequestError(msg)
        return times, res

    def _steps_from(self, trajectory: Trajectory, since: int) -> Held:
        times, res = self.step_resources(trajectory)
        keep = times >= since
        return np.ascontiguousarray(times[keep]), np.ascontiguousarray(res[keep])

    def _check_swap(
        self, operation_id: str, new: Held, old: Held, passing: list[ZoneHold]
    ) -> None:
        """:meth:`Airspace._check_swap`, the steps blocked found by a compiled scan first.

        Only the new steps blocked at all (often few) are looked at one by one.
        """
        times, res = new
        st = self.store
        blocked = counts_at(st.head, st.size, st.pool_t, st.pool_c, times, res, self._now) > 0
        if not blocked.any():
            return
        own = dict(zip(old[0].tolist(), old[1].tolist(), strict=True))
        pairs = list(zip(times[blocked].tolist(), res[blocked].tolist(), strict=True))
        self._check_pairs(operation_id, pairs, own, passing)

    def _first_blocked(self, trajectory: Trajectory) -> tuple[int, IntArray, IntArray]:
        self._check_departure(trajectory)
        times, res = self.step_resources(trajectory)
        st = self.store
        k = int(first_blocked(st.head, st.size, st.pool_t, st.pool_c, times, res))
        return k, times, res

    # -- owners: found from the operations' arrays when asked (no dict per step) ---------
    def _record_use(self, operation_id: str, times: IntArray, res: IntArray) -> None:
        pass  # the arrays in self._ops say it all

    def _forget_use(self, operation_id: str, times: IntArray, res: IntArray, cut: int) -> None:
        past = (times >= self._now) & (times < cut)
        if past.any():  # steps being flown stay in use until they pass
            self._residual[operation_id] = (times[past], res[past])

    def _drop_use_before(self, now: int) -> None:
        for op in [op for op, (times, _) in self._residual.items() if times[-1] < now]:
            del self._residual[op]

    def _holders(self) -> Iterator[tuple[str, Held]]:
        yield from self._ops.items()
        yield from self._residual.items()

    def held_arrays(self) -> list[tuple[str, IntArray, IntArray]]:
        """``(operation, steps, resources)`` of everything held, as a snapshot.

        The arrays are never changed in place (a change replaces them), so the list stays
        what it was when taken, and can be read after the airspace's lock is let go.
        Steps before :attr:`now` may be among them.
        """
        return [(op, times, res) for op, (times, res) in self._holders()]

    def in_use(self, t: int) -> dict[int, str]:
        """Resources in use at step ``t`` and the operation holding each."""
        return self.in_use_between(t, t).get(t, {})

    def in_use_between(self, first: int, last: int) -> dict[int, dict[int, str]]:
        """:meth:`Airspace.in_use` for every step of ``[first, last]`` at once."""
        out: dict[int, dict[int, str]] = {}
        first = max(first, self._now)
        for op, (times, res) in self._holders():
            if not times.size or times[-1] < first or times[0] > last:
                continue
            lo, hi = np.searchsorted(times, [first, last + 1])
            for t, r in zip(times[lo:hi].tolist(), res[lo:hi].tolist(), strict=True):
                out.setdefault(t, {})[r] = op
        return dict(sorted(out.items()))

    def _blocker(self, resource: int, t: int) -> tuple[int, str]:
        conf = self.unit.conflict_idx[
            self.unit.conflict_ptr[resource] : self.unit.conflict_ptr[resource + 1]
        ]
        best: tuple[int, str] | None = None
        for op, (times, res) in self._holders():
            if not times.size or times[0] > t or times[-1] < t:
                continue
            i = int(np.searchsorted(times, t))
            if i < times.shape[0] and times[i] == t:
                r = int(res[i])
                j = int(np.searchsorted(conf, r))
                if j < conf.shape[0] and conf[j] == r and (best is None or r < best[0]):
                    best = (r, op)
        if best is None:  # pragma: no cover - invariant
            msg = "block count without a blocking resource"
            raise AssertionError(msg)
        return best

    def _add_blocks(self, times: IntArray, res: IntArray, delta: int) -> None:
        if not times.size:
            return
        conf_ptr, conf_idx = self.unit.conflict_ptr, self.unit.conflict_idx
        self.store.add(conf_ptr, conf_idx, times, res, delta)
        kept = self._zone_free
        if kept is not None:  # the zone-free lists follow, in their resources' lists
            try:
                kept.store.add(kept.conf_ptr, kept.conf_idx, times, res, delta)
            except BaseException:
                self._zone_free = None
                raise
        if self._bitmap is not None:
            try:
                self._bitmap = self._bitmap.add(self.store, conf_ptr, conf_idx, times, res, delta)
            except MemoryError:  # no room for a larger one: the lists hold the change anyway
                self._bitmap = None  # (made again when a planner asks)
            except BaseException:
                self._bitmap = None
                raise

    def _save_blocks(self, times: IntArray, resources: IntArray) -> object:
        """A journal of the block lists that ``resources`` block (their conflict sets)."""
        del times  # (a list holds every step of its resource)
        lists, _ = touched_lists(self.unit.conflict_ptr, self.unit.conflict_idx, resources)
        return self.store.journal(lists)

    def _restore_blocks(self, saved: object) -> None:
        assert isinstance(saved, Journal)
        self.store.roll_back(saved)
        self._bitmap = None  # (made again from the lists when a planner asks)
        self._zone_free = None

    def _add_zone_blocks(self, hold: ZoneHold, delta: int) -> None:
        """A zone is one run in each of its resources' own lists (no conflict set)."""
        self._zone_free = None
        first, end = hold.window_from(self._now)
        last = STEP_LIMIT - 2 if end is None else min(end, STEP_LIMIT - 1) - 1
        rows = hold.resources
        self.store.add_ranges(rows, first, last, delta)
        if self._bitmap is not None and first <= last and rows.size:
            self._bitmap.add_ranges(self.store, rows, max(first, self._now), last, delta)

    def _drop_blocks_before(self, now: int) -> None:
        self._zone_free = None
        self.store.advance(now)
        if self._bitmap is not None:
            self._bitmap.advance(self.store, now)

    def _copy_blocks_to(self, other: Airspace) -> None:
        assert isinstance(other, CompiledAirspace)
        other.store = self.store.copy()
        other._residual = dict(self._residual)
        other._zone_free = None
        # the planners' bitmap goes along (built again from the store it costs far more)
        other._bitmap = None if self._bitmap is None else self._bitmap.copy()


_EMPTY_POOLS = (np.empty(0, dtype=np.int32), np.empty(0, dtype=np.int32))


class _ZoneFree(NamedTuple):
    """The zone-free lists kept (:meth:`CompiledAirspace.zone_free_lists`).

    For the zones ``holds`` taken out at ``now``: the copy of their resources' lists
    (``store``, list ``zmap[r]`` for resource ``r``), and the conflict sets restricted to
    those lists, in their rows (``conf_ptr``, ``conf_idx``), through which every change
    of the airspace changes the copy too.
    """

    holds: list[ZoneHold]
    now: int
    store: BlockStore
    zmap: IntArray
    conf_ptr: IntArray
    conf_idx: npt.NDArray[np.int32]

    def serves(self, holds: list[ZoneHold], now: int) -> bool:
        """Whether these are the lists of the zones ``holds`` at ``now``."""
        return (
            now == self.now
            and len(holds) == len(self.holds)
            and all(a is b for a, b in zip(holds, self.holds, strict=True))
        )


def _restricted(
    conf_ptr: IntArray, conf_idx: npt.NDArray[np.int32], zmap: IntArray
) -> tuple[IntArray, npt.NDArray[np.int32]]:
    """The conflict sets restricted to the resources ``zmap`` maps, in their rows.

    >>> ptr, idx = np.array([0, 2, 4, 5]), np.array([0, 1, 0, 2, 2], dtype=np.int32)
    >>> out = _restricted(ptr, idx, np.array([-1, 1, 0]))  # resources 2 and 1, as 0 and 1
    >>> out[0].tolist(), out[1].tolist()
    ([0, 1, 2, 3], [1, 0, 0])
    """
    keep = zmap[conf_idx] >= 0
    kept = np.zeros(conf_idx.shape[0] + 1, dtype=np.int64)
    np.cumsum(keep, out=kept[1:])
    return kept[conf_ptr], zmap[conf_idx[keep]].astype(np.int32)


class _ZoneLayout(NamedTuple):
    """Where the zones' resources lie in :meth:`CompiledAirspace.zone_free_lists`.

    ``rows``: the resources, sorted; ``zmap``: each resource's row (-1: none); per window
    ``(start, end)``, the rows to take a run out of, once per zone of it on them.
    """

    rows: IntArray
    zmap: IntArray
    windows: dict[tuple[int | None, int | None], list[IntArray]]


def _in_holds(times: IntArray, res: IntArray, ptr: IntArray) -> npt.NDArray[np.bool_]:
    """Which uses lie in a hold (:func:`~skylanes.airspace._blockstore.group_end`).

    The uses of trajectory ``i`` are ``ptr[i]:ptr[i + 1]``; a hold is a run of one
    resource over :data:`RUN_MIN` consecutive steps or more, within one trajectory.

    >>> t = np.array([5, 6, 7, 8, 9, 10, 11, 12, 13]); r = np.array([3, 3, 3, 3, 4, 4, 4, 4, 4])
    >>> _in_holds(t, r, np.array([0, 9])).astype(int).tolist()
    [1, 1, 1, 1, 1, 1, 1, 1, 1]
    >>> _in_holds(t, r, np.array([0, 6, 9])).astype(int).tolist()  # the second cut in two
    [1, 1, 1, 1, 0, 0, 0, 0, 0]
    """
    n = times.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.bool_)
    same = (res[1:] == res[:-1]) & (times[1:] == times[:-1] + 1)
    cuts = ptr[1:-1]
    cuts = cuts[(cuts > 0) & (cuts < n)]
    same[cuts - 1] = False  # (no hold runs from one trajectory into the next)
    starts = np.ones(n, dtype=np.bool_)
    starts[1:] = ~same
    group = np.cumsum(starts) - 1
    held: npt.NDArray[np.bool_] = np.bincount(group)[group] >= RUN_MIN
    return held
