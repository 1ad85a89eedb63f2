"""A compiled store of block counts per resource and step (the fast airspace's core).

Every resource ``r`` owns a sorted list of ``(t, count)`` entries, the steps at which
``count > 0`` resources in use conflict with it. The lists live in one pool of arrays
(``pool_t``, ``pool_c``): ``size[r]`` entries from ``head[r]``, inside a block of
``cap[r]`` slots from ``base[r]``, with room on either side. Blocks come in power-of-two
size classes (4, 8, 16, ...). A list that has no room on the side it needs first drops its
entries before ``now`` (its start moves on; nothing is copied), then packs to its block's
start if that makes the room; if not, it moves to a block of the next class, placed with
room on both sides, and its old block goes on that class's free list (an intrusive stack
threaded through ``pool_t``), to be reused by the next list that grows into it. Nothing
is ever compacted behind the caller's back, so no allocation pays for the whole pool: the
pool's footprint follows the peak traffic held, not the history.

An allocation changes each list it touches once per step, shifting the entries on the
shorter side of the new one (a release does the same to close the gap). When the lists
are long (an airspace planned an hour ahead), it sorts its ``(list, step)`` pairs instead
and gives each list all of its new steps at once (:func:`allocate_merged`):
:meth:`BlockStore.add` picks by the mean length of the lists it touches
(:data:`MERGE_FROM`). Readers only use ``head`` and ``size``.

The pool is a large *reservation* of virtual memory (``MAP_NORESERVE`` on Linux): pages
are committed by the kernel only when first written, so growth costs a page fault now
and then instead of a copy of everything. Where that is not available, or a reservation
runs out, the pool is copied into one four times larger (rare: growth is geometric).

The plain reference is :class:`skylanes.airspace.Airspace`; the tests check the two agree.
"""

from __future__ import annotations

import logging
import mmap
import sys
from typing import Any

import numpy as np
import numpy.typing as npt

from skylanes._numba import borrowed, jit, jit_inline
from skylanes.errors import AirspaceFullError, InvalidRequestError

IntArray = npt.NDArray[np.int64]
Int32Array = npt.NDArray[np.int32]
Pool = npt.NDArray[np.int32]
"""The pool arrays: ``int32`` steps and counts (half the memory traffic of ``int64``)."""

logger = logging.getLogger(__name__)

BIG = 1 << 60
"""'Never' as a step."""

N_CLASSES = 56
"""Size classes of pool blocks: class ``k`` holds ``4 << k`` entries."""

_MAP_NORESERVE = 0x4000  # Linux value; Python's mmap module does not export it before 3.13
_RESERVE_PER_RESOURCE = 4096
_RESERVE_MIN = 1 << 16
_RESERVE_MAX = (1 << 31) - 1  # pool indices (the free lists) are int32 too
STEP_LIMIT = (1 << 31) - 1
"""Steps the pool can hold: ``-STEP_LIMIT < t < STEP_LIMIT`` (68 years of 1 s steps)."""
_EAGER_MAX = 1 << 22
MERGE_FROM = 128.0
"""Mean length of the lists an allocation touches from which it merges instead of shifts."""


def _reserve(n: int, at_least: int = 0) -> Pool:
    """A zeroed int32 pool of ``n`` entries whose memory is committed only when used.

    Without lazy reservations (other platforms, strict overcommit) the pool is allocated
    for real, so it starts at no more than ``_EAGER_MAX`` entries (but ``at_least``) and
    grows by copies.
    """
    if sys.platform.startswith("linux"):
        flags = mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | _MAP_NORESERVE
        try:
            buf = mmap.mmap(-1, n * 4, flags=flags)
        except OSError:  # pragma: no cover - strict overcommit or no address space
            logger.debug("no lazy reservation of %d entries; allocating the pool", n)
        else:
            if hasattr(mmap, "MADV_HUGEPAGE"):
                buf.madvise(mmap.MADV_HUGEPAGE)
            return np.frombuffer(buf, dtype=np.int32)
    return np.zeros(max(at_least, min(n, _EAGER_MAX)), dtype=np.int32)


@jit_inline
def lower_bound(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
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


@jit_inline
def lower_bound_from(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int, i: int
) -> int:  # pragma: no cover - compiled
    """:func:`lower_bound` of ``r`` at ``t``, searched forward from pool index ``i``.

    ``i`` must lie in ``[head[r], lower_bound(r, t)]`` (every entry of ``r`` before it is
    earlier than ``t``), such as the answer of an earlier query at a step ``<= t``. The
    search gallops from ``i`` (1, 2, 4, ... entries) and ends in a binary search: a few
    probes near ``i`` when ``t`` moves on a little, as it does along a search's loop of
    later departures, instead of a binary search over the whole list.
    """
    end = head[r] + size[r]
    if i >= end or pool_t[i] >= t:
        return i
    lo = i  # pool_t[lo] < t
    step = 1
    hi = lo + 1
    while hi < end and pool_t[hi] < t:
        lo = hi
        step *= 2
        hi = lo + step
    hi = min(hi, end)
    lo += 1
    while lo < hi:  # the answer lies in [lo, hi]
        mid = (lo + hi) >> 1
        if pool_t[mid] < t:
            lo = mid + 1
        else:
            hi = mid
    return lo


@jit_inline
def next_free_from(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int, i: int
) -> tuple[int, int]:  # pragma: no cover - compiled
    """:func:`next_free` searched from hint ``i`` (as :func:`lower_bound_from`).

    Returns ``(step, hint)``: the first step ``>= t`` at which ``r`` is available, and
    a hint for a later query (the index of the first entry at or after that step).
    """
    i = lower_bound_from(head, size, pool_t, r, t, i)
    end = head[r] + size[r]
    cur = t
    while i < end and pool_t[i] == cur:
        cur += 1
        i += 1
    return cur, i


@jit_inline
def interval_at_from(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int, i: int
) -> tuple[int, int, int]:  # pragma: no cover - compiled
    """:func:`interval_at` searched from hint ``i``: ``(w_end, iid, hint)``."""
    i = lower_bound_from(head, size, pool_t, r, t, i)
    first = head[r]
    end = first + size[r]
    before = pool_t[i - 1] + 1 if i > first else -BIG + 1
    if i < end and pool_t[i] == t:
        if i > first and pool_t[i - 1] == t - 1:
            return t, -(t + 2), i
        return t, before, i
    return (pool_t[i] if i < end else BIG), before, i


@jit_inline
def count_at(
    head: IntArray, size: IntArray, pool_t: Pool, pool_c: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """Block count of resource ``r`` at step ``t``."""
    i = lower_bound(head, size, pool_t, r, t)
    if i < head[r] + size[r] and pool_t[i] == t:
        return int(pool_c[i])
    return 0


@jit_inline
def next_blocked(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """First step ``>= t`` at which ``r`` is blocked (``BIG`` if none)."""
    i = lower_bound(head, size, pool_t, r, t)
    if i < head[r] + size[r]:
        return int(pool_t[i])
    return BIG


@jit_inline
def next_free(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """First step ``>= t`` at which ``r`` is available."""
    return next_free_from(head, size, pool_t, r, t, lower_bound(head, size, pool_t, r, t))[0]


@jit_inline
def prev_blocked(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """Last step ``< t`` at which ``r`` is blocked (``-BIG`` if none)."""
    i = lower_bound(head, size, pool_t, r, t)
    if i > head[r]:
        return int(pool_t[i - 1])
    return -BIG


@jit_inline
def interval_at(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> tuple[int, int]:  # pragma: no cover - compiled
    """``(w_end, iid)`` of ``r`` at ``t``, from one binary search.

    Free at ``t``: ``w_end = next_blocked(r, t)`` and ``iid = prev_blocked(r, t) + 1``,
    the start of the free run. Blocked at ``t``: ``w_end = t``, and ``iid`` is the start
    of the run that ends at ``t - 1``, or ``-(t + 2)`` when ``t - 1`` is blocked too.
    """
    i = lower_bound(head, size, pool_t, r, t)
    w_end, iid, _ = interval_at_from(head, size, pool_t, r, t, i)
    return w_end, iid


@jit
def touched_lists(
    conf_ptr: IntArray, conf_idx: Int32Array, resources: IntArray
) -> tuple[IntArray, IntArray]:  # pragma: no cover - compiled
    """``(lists, added)``: the distinct lists that blocking ``resources`` changes.

    ``lists`` is sorted; ``added[i]`` counts the ``(list, step)`` pairs list ``lists[i]``
    receives. A trajectory uses one resource per step, so that is at most the number of
    entries the list gains.
    """
    n_pairs = 0
    for k in range(resources.shape[0]):
        r = resources[k]
        n_pairs += conf_ptr[r + 1] - conf_ptr[r]
    # conf_idx's type: the sort is then the one symmetric_csr compiles (numba compiles a
    # sort for each element type)
    every = np.empty(n_pairs, dtype=np.int32)
    p = 0
    for k in range(resources.shape[0]):
        r = resources[k]
        for j in range(conf_ptr[r], conf_ptr[r + 1]):
            every[p] = conf_idx[j]
            p += 1
    every.sort()
    lists = np.empty(n_pairs, dtype=np.int64)
    added = np.empty(n_pairs, dtype=np.int64)
    m = 0
    for p in range(n_pairs):
        if m and lists[m - 1] == every[p]:
            added[m - 1] += 1
        else:
            lists[m] = every[p]
            added[m] = 1
            m += 1
    return lists[:m], added[:m]


@jit
def demand(
    cap: IntArray,
    size: IntArray,
    conf_ptr: IntArray,
    conf_idx: Int32Array,
    resources: IntArray,
) -> int:  # pragma: no cover - compiled
    """Upper bound of the fresh pool room that adding ``resources`` may take.

    Counted once per distinct list: a list that gains ``n`` entries outgrows its block
    only if ``size + n > cap``, and then ends in a block of ``F`` slots, the first
    doubling of ``cap`` (or 4) that holds them. Growing one step at a time, it passes
    through blocks of ``2 cap, 4 cap, ..., F`` slots, fewer than ``2 F`` in all; merging,
    it takes one block of ``F``. (Blocks reused from the free lists take no fresh room.)
    """
    lists, added = touched_lists(conf_ptr, conf_idx, resources)
    total = 0
    for m in range(lists.shape[0]):
        c = lists[m]
        need = size[c] + added[m]
        if need <= cap[c]:
            continue
        f = 4 if cap[c] == 0 else 2 * cap[c]
        while f < need:
            f *= 2
        total += 2 * f
    return total


def growth_bound(size: IntArray, cap: IntArray, lists: IntArray, added: IntArray) -> int:
    """Upper bound of the fresh room for ``added[i]`` more entries in each list ``lists[i]``.

    However the entries are split into allocations, and in whatever order they come: a
    list's blocks from ``cap`` up to its last one, ``F``, add up to fewer than ``2 F``
    slots, and ``F`` is below ``max(4, 2 need)``, ``need`` its final length; so fewer than
    ``4 need + 8``. Each allocation's own estimate (:func:`demand`) is at most twice this
    bound of the entries to come, so the pool has room for all of them if it has
    ``2 * growth_bound`` free slots.
    """
    need = size[lists] + added
    grows = need > cap[lists]
    return int((4 * need[grows] + 8).sum())


@jit_inline
def size_class(cap: int) -> int:  # pragma: no cover - compiled
    """The class ``k`` of a block of ``cap = 4 << k`` entries."""
    k = 0
    while (4 << k) < cap:
        k += 1
    return k


@jit_inline
def _side(
    c: int,
    added: int,
    before: int,
    after: int,
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
) -> int:  # pragma: no cover - compiled
    """Which entries of list ``c`` to shift by ``added`` to open a gap in it.

    ``before`` entries lie before the gap and ``after`` after it. Returns -1 to shift
    those before toward the block's start, +1 to shift those after toward its end (the
    fewer, where the block has room on that side), 0 if neither side has room.
    """
    front = head[c] - base[c]
    back = base[c] + cap[c] - head[c] - size[c]
    if before <= after:
        if front >= added:
            return -1
        if back >= added:
            return 1
    else:
        if back >= added:
            return 1
        if front >= added:
            return -1
    return 0


@jit
def _grow_to(
    c: int,
    added: int,
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    top: IntArray,
    free_head: IntArray,
    now: int,
) -> None:  # pragma: no cover - compiled
    """Make room for ``added`` more entries on one side of list ``c``.

    First its steps before ``now`` are dropped (the list's start moves on: nothing is
    copied). If its block then holds them all but neither side has the room, the list is
    packed to the block's start; if not, it moves into a block twice as large (or more),
    placed with half the room before it and at least ``added`` after it, and the old
    block goes on its class's free list.
    """
    stale = lower_bound(head, size, pool_t, c, now) - head[c]
    if stale > 0:
        head[c] += stale
        size[c] -= stale
    need = size[c] + added
    if need <= cap[c]:
        if head[c] - base[c] < added and base[c] + cap[c] - head[c] - size[c] < added:
            h, b = head[c], base[c]
            for m in range(size[c]):
                pool_t[b + m] = pool_t[h + m]
                pool_c[b + m] = pool_c[h + m]
            head[c] = b
        return
    new_cap = 4 if cap[c] == 0 else 2 * cap[c]
    while new_cap < need:
        new_cap *= 2
    cls = size_class(new_cap)
    start = free_head[cls]
    if start >= 0:
        free_head[cls] = pool_t[start]
    else:
        start = top[0]
        top[0] = start + new_cap
    front = min((new_cap - size[c]) // 2, new_cap - need)
    old = head[c]
    for m in range(size[c]):
        pool_t[start + front + m] = pool_t[old + m]
        pool_c[start + front + m] = pool_c[old + m]
    if cap[c] > 0:  # the old block goes on its class's free list
        old_cls = size_class(cap[c])
        pool_t[base[c]] = free_head[old_cls]
        free_head[old_cls] = base[c]
    base[c] = start
    head[c] = start + front
    cap[c] = new_cap


@jit
def apply(
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    top: IntArray,
    free_head: IntArray,
    conf_ptr: IntArray,
    conf_idx: Int32Array,
    times: IntArray,
    resources: IntArray,
    delta: int,
    now: int,
) -> None:  # pragma: no cover - compiled
    """Add ``delta`` (+1 allocate, -1 release) to the block counts of a trajectory.

    Using ``resources[k]`` at ``times[k]`` blocks every resource conflicting with it at that
    step. A new entry opens a gap by shifting the entries on its shorter side (where its
    block has room), a removed one closes its gap the same way. The caller guarantees room
    at the top of the pool (see :func:`demand`).
    """
    # (views without reference counts: see skylanes._numba.borrowed)
    base, head, size, cap = borrowed(base), borrowed(head), borrowed(size), borrowed(cap)
    pool_t, pool_c = borrowed(pool_t), borrowed(pool_c)
    top, free_head = borrowed(top), borrowed(free_head)
    conf_ptr, conf_idx = borrowed(conf_ptr), borrowed(conf_idx)
    times, resources = borrowed(times), borrowed(resources)
    for k in range(resources.shape[0]):
        r = resources[k]
        t = times[k]
        for j in range(conf_ptr[r], conf_ptr[r + 1]):
            c = conf_idx[j]
            i = lower_bound(head, size, pool_t, c, t)
            h = head[c]
            end = h + size[c]
            if i < end and pool_t[i] == t:
                pool_c[i] += delta
                if pool_c[i] == 0:  # remove the entry, shifting the shorter side over it
                    if i - h < end - 1 - i:
                        for m in range(i, h, -1):
                            pool_t[m] = pool_t[m - 1]
                            pool_c[m] = pool_c[m - 1]
                        head[c] = h + 1
                    else:
                        for m in range(i, end - 1):
                            pool_t[m] = pool_t[m + 1]
                            pool_c[m] = pool_c[m + 1]
                    size[c] -= 1
                continue
            if delta < 0:  # pragma: no cover - releasing what is not held
                continue
            side = _side(c, 1, i - h, end - i, base, head, size, cap)
            if side == 0:  # no room: drop the steps before now, else move the list
                _grow_to(c, 1, base, head, size, cap, pool_t, pool_c, top, free_head, now)
                i = lower_bound(head, size, pool_t, c, t)
                h = head[c]
                end = h + size[c]
                side = _side(c, 1, i - h, end - i, base, head, size, cap)
            if side < 0:
                for m in range(h - 1, i - 1):
                    pool_t[m] = pool_t[m + 1]
                    pool_c[m] = pool_c[m + 1]
                head[c] = h - 1
                i -= 1
            else:
                for m in range(end, i, -1):
                    pool_t[m] = pool_t[m - 1]
                    pool_c[m] = pool_c[m - 1]
            pool_t[i] = t
            pool_c[i] = delta
            size[c] += 1


@jit
def touched_size(
    size: IntArray, conf_ptr: IntArray, conf_idx: Int32Array, resources: IntArray
) -> float:  # pragma: no cover - compiled
    """Mean length of the lists that blocking ``resources`` changes (every 8th step)."""
    total = 0
    n = 0
    for k in range(0, resources.shape[0], 8):
        r = resources[k]
        for j in range(conf_ptr[r], conf_ptr[r + 1]):
            total += size[conf_idx[j]]
            n += 1
    return total / n if n else 0.0


@jit
def allocate_merged(
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    top: IntArray,
    free_head: IntArray,
    conf_ptr: IntArray,
    conf_idx: Int32Array,
    times: IntArray,
    resources: IntArray,
    now: int,
) -> None:  # pragma: no cover - compiled
    """:func:`apply` with ``delta = +1``, one merge per list instead of one shift per step.

    The ``(list, step)`` pairs are sorted, then each list takes all of its new steps at
    once: the entries before the first new step or those after the last (the fewer, where
    the block has room) shift once by the number of new steps, and the new steps are
    merged into the window between. ``O(side + steps)`` per list instead of ``O(tail)``
    per step. It pays off when the lists are long (an airspace planned an hour ahead);
    for short ones the sort costs more than the shifts it saves.
    """
    # (views without reference counts: see skylanes._numba.borrowed)
    base, head, size, cap = borrowed(base), borrowed(head), borrowed(size), borrowed(cap)
    pool_t, pool_c = borrowed(pool_t), borrowed(pool_c)
    top, free_head = borrowed(top), borrowed(free_head)
    conf_ptr, conf_idx = borrowed(conf_ptr), borrowed(conf_idx)
    times, resources = borrowed(times), borrowed(resources)
    n_pairs = 0
    for k in range(resources.shape[0]):
        r = resources[k]
        n_pairs += conf_ptr[r + 1] - conf_ptr[r]
    if n_pairs == 0:
        return
    t_min = times.min()
    keys = np.empty(n_pairs, dtype=np.int64)
    p = 0
    for k in range(resources.shape[0]):
        r = resources[k]
        dt = times[k] - t_min
        for j in range(conf_ptr[r], conf_ptr[r + 1]):
            keys[p] = (np.int64(conf_idx[j]) << 32) | dt
            p += 1
    keys.sort()
    mask = np.int64(0xFFFFFFFF)
    p = 0
    while p < n_pairs:
        c = keys[p] >> 32
        q = p
        distinct = 0
        while q < n_pairs and (keys[q] >> 32) == c:
            if q == p or keys[q] != keys[q - 1]:
                distinct += 1
            q += 1
        first = (keys[p] & mask) + t_min
        last = (keys[q - 1] & mask) + t_min
        # the window [i0, i1) of old entries among the new steps
        i0 = lower_bound(head, size, pool_t, c, first)
        i1 = lower_bound_from(head, size, pool_t, c, last + 1, i0)
        present = 0  # new steps already in the list (their counts just go up)
        i = i0
        a = p
        while i < i1 and a < q:
            u = (keys[a] & mask) + t_min
            if pool_t[i] < u:
                i += 1
            elif pool_t[i] > u:
                a += 1
            else:
                present += 1
                i += 1
                a += 1
                while a < q and keys[a] == keys[a - 1]:
                    a += 1
        added = distinct - present
        h = head[c]
        end = h + size[c]
        side = 1
        if added > 0:
            side = _side(c, added, i0 - h, end - i1, base, head, size, cap)
            if side == 0:
                _grow_to(c, added, base, head, size, cap, pool_t, pool_c, top, free_head, now)
                i0 = lower_bound(head, size, pool_t, c, first)
                i1 = lower_bound_from(head, size, pool_t, c, last + 1, i0)
                h = head[c]
                end = h + size[c]
                side = _side(c, added, i0 - h, end - i1, base, head, size, cap)
        if side > 0:
            # the entries after the window move up; merge from the back into the gap
            if added > 0:
                for m in range(end - 1, i1 - 1, -1):
                    pool_t[m + added] = pool_t[m]
                    pool_c[m + added] = pool_c[m]
            w = i1 + added - 1
            i = i1 - 1
            a = q - 1
            while a >= p:
                u = (keys[a] & mask) + t_min
                mult = 1
                while a - mult >= p and keys[a - mult] == keys[a]:
                    mult += 1
                while i >= i0 and pool_t[i] > u:
                    pool_t[w] = pool_t[i]
                    pool_c[w] = pool_c[i]
                    w -= 1
                    i -= 1
                if i >= i0 and pool_t[i] == u:
                    pool_t[w] = u
                    pool_c[w] = pool_c[i] + mult
                    i -= 1
                else:
                    pool_t[w] = u
                    pool_c[w] = mult
                w -= 1
                a -= mult
        else:
            # the entries before the window move down; merge from the front into the gap
            for m in range(h, i0):
                pool_t[m - added] = pool_t[m]
                pool_c[m - added] = pool_c[m]
            head[c] = h - added
            w = i0 - added
            i = i0
            a = p
            while a < q:
                u = (keys[a] & mask) + t_min
                mult = 1
                while a + mult < q and keys[a + mult] == keys[a]:
                    mult += 1
                while i < i1 and pool_t[i] < u:
                    pool_t[w] = pool_t[i]
                    pool_c[w] = pool_c[i]
                    w += 1
                    i += 1
                if i < i1 and pool_t[i] == u:
                    pool_t[w] = u
                    pool_c[w] = pool_c[i] + mult
                    i += 1
                else:
                    pool_t[w] = u
                    pool_c[w] = mult
                w += 1
                a += mult
        size[c] += added
        p = q


@jit
def live_entries(
    head: IntArray, size: IntArray, pool_t: Pool, now: int
) -> int:  # pragma: no cover - compiled
    """Number of entries at steps ``>= now``."""
    # (views without reference counts: see skylanes._numba.borrowed)
    head, size, pool_t = borrowed(head), borrowed(size), borrowed(pool_t)
    total = 0
    for r in range(head.shape[0]):
        total += head[r] + size[r] - lower_bound(head, size, pool_t, r, now)
    return total


@jit
def compact(
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    now: int,
    new_t: Pool,
    new_c: Pool,
) -> int:  # pragma: no cover - compiled
    """Copy the entries at steps ``>= now`` into ``new_t``/``new_c``; return the new top.

    Each list goes into the smallest block that holds it. ``new_t`` must have room for
    ``live_entries`` rounded up per list (at most twice).
    Updates ``base``, ``head``, ``size`` and ``cap`` in place.
    """
    pos = 0
    for r in range(head.shape[0]):
        i = lower_bound(head, size, pool_t, r, now)
        keep = head[r] + size[r] - i
        for m in range(keep):
            new_t[pos + m] = pool_t[i + m]
            new_c[pos + m] = pool_c[i + m]
        base[r] = pos
        head[r] = pos
        size[r] = keep
        cap[r] = 0 if keep == 0 else 4 << size_class(keep)
        pos += cap[r]
    return pos


class BlockStore:
    """Block counts per (resource, step), in compiled-friendly arrays.

    Parameters
    ----------
    n_resources
        Number of resources of the unit graph.
    reserve
        Entries reserved for the pool at first (virtual memory, committed as used); by
        default 4,096 per resource, between 65,536 and 2**34.
    """

    def __init__(self, n_resources: int, *, reserve: int | None = None) -> None:
        self.n = n_resources
        if reserve is None:
            reserve = _RESERVE_PER_RESOURCE * n_resources
            reserve = min(max(reserve, _RESERVE_MIN), _RESERVE_MAX)
        self.base = np.zeros(n_resources, dtype=np.int64)
        """Where each list's block starts (its entries start at ``head``, at or after it)."""
        self.head = np.zeros(n_resources, dtype=np.int64)
        self.size = np.zeros(n_resources, dtype=np.int64)
        self.cap = np.zeros(n_resources, dtype=np.int64)
        self.free_head = np.full(N_CLASSES, -1, dtype=np.int64)
        self.pool_t = _reserve(reserve)
        self.pool_c = _reserve(reserve)
        self.top = np.zeros(1, dtype=np.int64)
        self.now = 0
        self.grown = 0
        """How many times the pool was copied into a larger reservation."""
        self.merge: bool | None = None
        """How :meth:`add` allocates: one merge per list (``True``), one shift per step
        (``False``), or by the mean length of the lists it touches (``None``)."""

    def _clone_pool(self, length: int, at_least: int) -> tuple[Pool, Pool]:
        top = int(self.top[0])
        new_t, new_c = _reserve(length, at_least), _reserve(length, at_least)
        new_t[:top] = self.pool_t[:top]
        new_c[:top] = self.pool_c[:top]
        return new_t, new_c

    def copy(self) -> BlockStore:
        """An independent copy."""
        other = BlockStore.__new__(BlockStore)
        other.__setstate__(self.__getstate__())
        return other

    def __getstate__(self) -> dict[str, Any]:
        """Pickle only the used part of the pool."""
        top = int(self.top[0])
        state = dict(self.__dict__)
        state["pool_t"] = self.pool_t[:top].copy()
        state["pool_c"] = self.pool_c[:top].copy()
        state["length"] = int(self.pool_t.shape[0])
        for name in ("base", "head", "size", "cap", "free_head", "top"):
            state[name] = state[name].copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore into a fresh reservation of the same length."""
        state = dict(state)
        length = state.pop("length")
        used_t, used_c = state.pop("pool_t"), state.pop("pool_c")
        if "base" not in state:  # pickled before blocks had room at both ends
            state["base"] = state["head"].copy()
        self.__dict__.update(state)
        used = used_t.shape[0]
        self.pool_t, self.pool_c = _reserve(length, used), _reserve(length, used)
        self.pool_t[:used] = used_t
        self.pool_c[:used] = used_c

    def entries(self) -> int:
        """Number of ``(resource, step)`` entries at steps from ``now`` on."""
        return int(live_entries(self.head, self.size, self.pool_t, self.now))

    def pool_used(self) -> int:
        """Pool slots handed out so far (blocks in use and on free lists)."""
        return int(self.top[0])

    def count(self, r: int, t: int) -> int:
        """Block count of ``r`` at ``t`` (0 before ``now``)."""
        if t < self.now:
            return 0
        return int(count_at(self.head, self.size, self.pool_t, self.pool_c, r, t))

    def shrink(self) -> None:
        """Rebuild the pool without the steps before ``now`` and without free blocks.

        Never needed for correctness, and never called implicitly: it copies every live
        entry, so a caller decides when a pause is acceptable (after a traffic peak).
        """
        length, used = self.pool_t.shape[0], int(self.top[0])
        new_t, new_c = _reserve(length, used), _reserve(length, used)
        top = compact(
            self.base,
            self.head,
            self.size,
            self.cap,
            self.pool_t,
            self.pool_c,
            self.now,
            new_t,
            new_c,
        )
        self.pool_t, self.pool_c = new_t, new_c
        self.top[0] = top
        self.free_head[:] = -1

    def room_left(self) -> int:
        """Pool slots that can still be handed out (the pool grows up to its limit)."""
        return _RESERVE_MAX - int(self.top[0])

    def growth_bound(self, lists: IntArray, added: IntArray) -> int:
        """:func:`growth_bound` of this store's lists."""
        return growth_bound(self.size, self.cap, lists, added)

    def _ensure_room(self, needed: int) -> None:
        length = self.pool_t.shape[0]
        if int(self.top[0]) + needed <= length:
            return
        top = int(self.top[0])
        new_length = min(max(4 * length, top + 2 * needed), _RESERVE_MAX)
        if top + needed > new_length:
            msg = f"the airspace's block pool is full ({top:,} entries in use)"
            raise AirspaceFullError(msg)
        logger.info("block pool full (%d entries): copying it into %d", length, new_length)
        self.pool_t, self.pool_c = self._clone_pool(new_length, int(self.top[0]) + needed)
        self.grown += 1

    def add(
        self,
        conf_ptr: IntArray,
        conf_idx: Int32Array,
        times: IntArray,
        resources: IntArray,
        delta: int,
    ) -> None:
        """Apply ``delta`` for a trajectory's ``(times, resources)``.

        Raises
        ------
        InvalidRequestError
            A step outside ``(-STEP_LIMIT, STEP_LIMIT)`` (nothing is changed).
        """
        if times.size and not (int(times.min()) > -STEP_LIMIT and int(times.max()) < STEP_LIMIT):
            msg = f"steps must lie within +-{STEP_LIMIT - 1:,} here (68 years of 1 s steps)"
            raise InvalidRequestError(msg)
        if delta > 0:
            self._ensure_room(int(demand(self.cap, self.size, conf_ptr, conf_idx, resources)))
            merge = getattr(self, "merge", None)
            if merge is None:
                merge = touched_size(self.size, conf_ptr, conf_idx, resources) >= MERGE_FROM
            if merge:
                allocate_merged(*self._lists(), conf_ptr, conf_idx, times, resources, self.now)
                return
        apply(*self._lists(), conf_ptr, conf_idx, times, resources, delta, self.now)

    def _lists(
        self,
    ) -> tuple[IntArray, IntArray, IntArray, IntArray, Pool, Pool, IntArray, IntArray]:
        """The arrays the write kernels take first (the pool arrays may be replaced)."""
        return (
            self.base,
            self.head,
            self.size,
            self.cap,
            self.pool_t,
            self.pool_c,
            self.top,
            self.free_head,
        )

    def clear(self) -> None:
        """Empty every list; the pool is kept (its pages stay committed) and reused."""
        self.base[:] = 0
        self.head[:] = 0
        self.size[:] = 0
        self.cap[:] = 0
        self.free_head[:] = -1
        self.top[0] = 0

    def advance(self, now: int) -> None:
        """Steps before ``now`` no longer matter; lists drop them when they next grow."""
        self.now = now

    def last_step(self) -> int:
        """The last step at which some resource is blocked (``now - 1`` if none is)."""
        used = self.size > 0
        if not used.any():
            return self.now - 1
        return max(int(self.pool_t[(self.head + self.size - 1)[used]].max()), self.now - 1)


@jit
def first_blocked(
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    times: IntArray,
    resources: IntArray,
) -> int:  # pragma: no cover - compiled
    """Index of the first ``(times[k], resources[k])`` that is blocked, or -1."""
    # (views without reference counts: see skylanes._numba.borrowed)
    head, size, pool_t, pool_c = borrowed(head), borrowed(size), borrowed(pool_t), borrowed(pool_c)
    times, resources = borrowed(times), borrowed(resources)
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
