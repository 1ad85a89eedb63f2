"""A compiled store of block counts per resource and step (the fast airspace's core).

Every resource ``r`` owns a sorted list of ``(t, count)`` entries, the steps at which
``count > 0`` resources in use conflict with it. The lists live in one pool of arrays
(``pool_t``, ``pool_c``) at ``head[r]``, with ``size[r]`` entries and room for ``cap[r]``.
A list that outgrows its room moves to the end of the pool with twice the room; the pool
is compacted (dropping steps before ``now``) or grown from Python, between kernel calls,
so memory stays proportional to the traffic in flight.

The plain reference is :class:`skylanes.airspace.Airspace`; the tests check the two agree.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from skylanes._numba import jit

IntArray = npt.NDArray[np.int64]
Int32Array = npt.NDArray[np.int32]

BIG = 1 << 60
"""'Never' as a step."""


@jit
def lower_bound(
    head: IntArray, size: IntArray, pool_t: IntArray, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """Index (into the pool) of the first entry of ``r`` with step ``>= t``."""
    lo = head[r]
    hi = lo + size[r]
    while lo < hi:
        mid = (lo + hi) >> 1
        if pool_t[mid] < t:
            lo = mid + 1
        else:
            hi = mid
    return int(lo)


@jit
def count_at(
    head: IntArray, size: IntArray, pool_t: IntArray, pool_c: IntArray, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """Block count of resource ``r`` at step ``t``."""
    i = lower_bound(head, size, pool_t, r, t)
    if i < head[r] + size[r] and pool_t[i] == t:
        return int(pool_c[i])
    return 0


@jit
def next_blocked(
    head: IntArray, size: IntArray, pool_t: IntArray, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """First step ``>= t`` at which ``r`` is blocked (``BIG`` if none)."""
    i = lower_bound(head, size, pool_t, r, t)
    if i < head[r] + size[r]:
        return int(pool_t[i])
    return BIG


@jit
def next_free(
    head: IntArray, size: IntArray, pool_t: IntArray, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """First step ``>= t`` at which ``r`` is available."""
    i = lower_bound(head, size, pool_t, r, t)
    end = head[r] + size[r]
    cur = t
    while i < end and pool_t[i] == cur:
        cur += 1
        i += 1
    return cur


@jit
def prev_blocked(
    head: IntArray, size: IntArray, pool_t: IntArray, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """Last step ``< t`` at which ``r`` is blocked (``-BIG`` if none)."""
    i = lower_bound(head, size, pool_t, r, t)
    if i > head[r]:
        return int(pool_t[i - 1])
    return -BIG


@jit
def demand(
    cap: IntArray,
    conf_ptr: IntArray,
    conf_idx: Int32Array,
    resources: IntArray,
) -> int:  # pragma: no cover - compiled
    """Upper bound of the pool room that adding ``resources`` may take."""
    total = 0
    for k in range(resources.shape[0]):
        r = resources[k]
        for j in range(conf_ptr[r], conf_ptr[r + 1]):
            c = conf_idx[j]
            total += 2 * (cap[c] + 2)
    return total


@jit
def apply(
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    pool_t: IntArray,
    pool_c: IntArray,
    top: IntArray,
    conf_ptr: IntArray,
    conf_idx: Int32Array,
    times: IntArray,
    resources: IntArray,
    delta: int,
) -> None:  # pragma: no cover - compiled
    """Add ``delta`` (+1 allocate, -1 release) to the block counts of a trajectory.

    Using ``resources[k]`` at ``times[k]`` blocks every resource conflicting with it at that
    step. The caller guarantees room in the pool (see :func:`demand`).
    """
    for k in range(resources.shape[0]):
        r = resources[k]
        t = times[k]
        for j in range(conf_ptr[r], conf_ptr[r + 1]):
            c = conf_idx[j]
            i = lower_bound(head, size, pool_t, c, t)
            end = head[c] + size[c]
            if i < end and pool_t[i] == t:
                pool_c[i] += delta
                if pool_c[i] == 0:  # remove the entry
                    for m in range(i, end - 1):
                        pool_t[m] = pool_t[m + 1]
                        pool_c[m] = pool_c[m + 1]
                    size[c] -= 1
                continue
            if delta < 0:  # pragma: no cover - releasing what is not held
                continue
            if size[c] == cap[c]:  # move the list to the end of the pool, twice the room
                new_cap = 2 * cap[c] + 4
                start = top[0]
                for m in range(size[c]):
                    pool_t[start + m] = pool_t[head[c] + m]
                    pool_c[start + m] = pool_c[head[c] + m]
                i = start + (i - head[c])
                head[c] = start
                cap[c] = new_cap
                top[0] = start + new_cap
                end = head[c] + size[c]
            for m in range(end, i, -1):
                pool_t[m] = pool_t[m - 1]
                pool_c[m] = pool_c[m - 1]
            pool_t[i] = t
            pool_c[i] = delta
            size[c] += 1


@jit
def compact(
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    pool_t: IntArray,
    pool_c: IntArray,
    now: int,
    room: int,
) -> tuple[IntArray, IntArray, int]:  # pragma: no cover - compiled
    """Rebuild the pool without steps before ``now``; ``room`` extra entries at the end.

    Updates ``head``, ``size`` and ``cap`` in place; returns the new pool arrays and top.
    """
    n = head.shape[0]
    live = 0
    for r in range(n):
        i = lower_bound(head, size, pool_t, r, now)
        keep = head[r] + size[r] - i
        live += 2 * keep + 2
    new_t = np.zeros(live + room, dtype=np.int64)
    new_c = np.zeros(live + room, dtype=np.int64)
    pos = 0
    for r in range(n):
        i = lower_bound(head, size, pool_t, r, now)
        end = head[r] + size[r]
        keep = end - i
        for m in range(keep):
            new_t[pos + m] = pool_t[i + m]
            new_c[pos + m] = pool_c[i + m]
        head[r] = pos
        size[r] = keep
        cap[r] = 2 * keep + 2
        pos += cap[r]
    return new_t, new_c, pos


class BlockStore:
    """Block counts per (resource, step), in compiled-friendly arrays.

    Parameters
    ----------
    n_resources
        Number of resources of the unit graph.
    """

    def __init__(self, n_resources: int) -> None:
        self.n = n_resources
        self.head = np.zeros(n_resources, dtype=np.int64)
        self.size = np.zeros(n_resources, dtype=np.int64)
        self.cap = np.zeros(n_resources, dtype=np.int64)
        self.pool_t = np.zeros(max(1024, 4 * n_resources), dtype=np.int64)
        self.pool_c = np.zeros_like(self.pool_t)
        self.top = np.zeros(1, dtype=np.int64)
        self.now = 0

    def copy(self) -> BlockStore:
        """An independent copy."""
        other = BlockStore.__new__(BlockStore)
        other.n = self.n
        for name in ("head", "size", "cap", "pool_t", "pool_c", "top"):
            setattr(other, name, getattr(self, name).copy())
        other.now = self.now
        return other

    def entries(self) -> int:
        """Number of live ``(resource, step)`` entries."""
        return int(self.size.sum())

    def count(self, r: int, t: int) -> int:
        """Block count of ``r`` at ``t``."""
        return int(count_at(self.head, self.size, self.pool_t, self.pool_c, r, t))

    def _compact(self, room: int) -> None:
        self.pool_t, self.pool_c, top = compact(
            self.head, self.size, self.cap, self.pool_t, self.pool_c, self.now, room
        )
        self.top[0] = top

    def _reserve(self, needed: int) -> None:
        if int(self.top[0]) + needed <= self.pool_t.shape[0]:
            return
        self._compact(max(needed, 2 * self.entries() + 2 * self.n))

    def add(
        self,
        conf_ptr: IntArray,
        conf_idx: Int32Array,
        times: IntArray,
        resources: IntArray,
        delta: int,
    ) -> None:
        """Apply ``delta`` for a trajectory's ``(times, resources)``."""
        if delta > 0:
            self._reserve(int(demand(self.cap, conf_ptr, conf_idx, resources)))
        apply(
            self.head,
            self.size,
            self.cap,
            self.pool_t,
            self.pool_c,
            self.top,
            conf_ptr,
            conf_idx,
            times,
            resources,
            delta,
        )

    def advance(self, now: int) -> None:
        """Steps before ``now`` no longer matter; compact when the pool is 3/4 used."""
        self.now = now
        length = self.pool_t.shape[0]
        if int(self.top[0]) > 3 * length // 4:
            live = 2 * self.entries() + 2 * self.n
            self._compact(max(length // 4, live))


@jit
def first_blocked(
    head: IntArray,
    size: IntArray,
    pool_t: IntArray,
    pool_c: IntArray,
    times: IntArray,
    resources: IntArray,
) -> int:  # pragma: no cover - compiled
    """Index of the first ``(times[k], resources[k])`` that is blocked, or -1."""
    for k in range(resources.shape[0]):
        if count_at(head, size, pool_t, pool_c, resources[k], times[k]) > 0:
            return k
    return -1


@jit
def step_resources(
    out_ptr: IntArray,
    out_edge: IntArray,
    edge_dst: IntArray,
    n_edges: int,
    t0: int,
    vertices: IntArray,
    ground: npt.NDArray[np.bool_],
    hover_reserved: bool,  # noqa: FBT001
) -> tuple[IntArray, IntArray]:  # pragma: no cover - compiled
    """``(times, resources)`` a trajectory uses; resource -1 marks an illegal step."""
    n = vertices.shape[0] - 1
    times = np.empty(n, dtype=np.int64)
    res = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        if ground[i]:
            continue
        u = vertices[i]
        v = vertices[i + 1]
        if u == v:
            if hover_reserved:
                times[m] = t0 + i
                res[m] = n_edges + u
                m += 1
            continue
        e = -1
        for j in range(out_ptr[u], out_ptr[u + 1]):
            if edge_dst[out_edge[j]] == v:
                e = out_edge[j]
                break
        times[m] = t0 + i
        res[m] = e
        m += 1
    return times[:m], res[:m]
