"""A compiled store of block counts per resource and step (the fast airspace's core).

Every resource ``r`` owns a sorted list of pieces, the steps at which ``count > 0``
resources in use conflict with it: a single step ``(t, count)`` in one slot, or a *run*
of consecutive steps with one count in three, ``(first, count), (last, count), (last,
count)``. The repeated last step marks the run (it is the only pair of equal steps a list
holds), so a reader needs only the steps to tell a run from single steps
(:func:`is_run_end`, :func:`piece_at`). A hold of one resource over :data:`RUN_MIN` steps
or more (a hover) goes into each list it blocks as one run, whatever its length; short
flights go in step by step, as before runs. ``steps[r]`` counts the steps list ``r`` holds,
never fewer than its slots.

The lists live in one pool of arrays (``pool_t``, ``pool_c``): ``size[r]`` slots from
``head[r]``, inside a block of ``cap[r]`` slots from ``base[r]``, with room on either side.
Blocks come in power-of-two size classes (4, 8, 16, ...). A list that has no room on the
side it needs first drops its pieces before ``now`` (its start moves on; nothing is
copied), then packs to its block's start if that makes the room; if not, it moves to a
block of the next class, placed with room on both sides, and its old block goes on that
class's free list (an intrusive stack threaded through ``pool_t``), to be reused by the
next list that grows into it. Nothing is ever compacted behind the caller's back, so no
allocation pays for the whole pool: the pool's footprint follows the peak traffic held,
not the history.

An allocation changes each list it touches once per step, shifting the entries on the
shorter side of the new one (a release does the same to close the gap); a hold rewrites
the pieces it meets once (:func:`add_range`: cut across its ends, counts moved, gaps
filled). When the lists are long (an airspace planned an hour ahead), it sorts its
``(list, step)`` pairs instead and gives each list all of its new steps at once
(:func:`allocate_merged`): :meth:`BlockStore.add` picks by the mean length of the lists it
touches (:data:`MERGE_FROM`). Readers only use ``head``, ``size`` and the pool.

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
from typing import Any, NamedTuple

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
RUN_MIN = 4
"""Steps from which a piece of a list is stored as a run (3 slots) instead of step by step."""


def frozen(a: IntArray) -> IntArray:
    """``a`` as a read-only array: itself if it is one, else a read-only view of it.

    The kernels that take a trajectory's ``(times, resources)`` are called with the
    airspace's stored arrays (read-only) and with arrays made for the call (writable);
    numba compiles a kernel once per array type it meets, and read-only is a type of its
    own. Passing both as read-only compiles each kernel once.
    """
    if not a.flags.writeable:
        return a
    view = a.view()
    view.flags.writeable = False
    return view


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
def _i64(x: int) -> int:  # pragma: no cover - compiled
    """``x`` as an ``int64``, for the arguments of a kernel called from other kernels.

    Numba compiles a called kernel once per argument types: a list index read from the
    ``int32`` conflict sets, or a literal ``1``, would each give it a copy of its own.
    """
    return int(np.int64(x))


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
def is_run_end(pool_t: Pool, i: int, end: int) -> bool:  # pragma: no cover - compiled
    """Whether slot ``i`` (of a list ending at ``end``) is the last step of a run.

    A run's last step is stored twice (the second is its trailer), the only two equal
    steps a list holds. A lookup's :func:`lower_bound` at a step ``t`` lands on a run's
    last step exactly when ``t`` lies inside the run after its first step.
    """
    return i + 1 < end and pool_t[i + 1] == pool_t[i]


@jit_inline
def piece_at(pool_t: Pool, i: int, end: int) -> tuple[int, int, int]:  # pragma: no cover
    """``(first, last, slots)`` of the piece that starts at slot ``i``: a step or a run."""
    if i + 2 < end and pool_t[i + 1] == pool_t[i + 2]:
        return int(pool_t[i]), int(pool_t[i + 1]), 3
    return int(pool_t[i]), int(pool_t[i]), 1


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
    if i < end and is_run_end(pool_t, i, end):  # inside a run: free after its end
        cur = pool_t[i] + 1
        i += 2
    while i < end and pool_t[i] == cur:
        if i + 2 < end and pool_t[i + 1] == pool_t[i + 2]:  # a run from cur
            cur = pool_t[i + 1] + 1
            i += 3
        else:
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
    if i < end and is_run_end(pool_t, i, end):  # inside a run: t and t - 1 blocked
        return t, -(t + 2), i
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
    end = head[r] + size[r]
    if i < end and (pool_t[i] == t or is_run_end(pool_t, i, end)):
        return int(pool_c[i])
    return 0


@jit_inline
def next_blocked(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """First step ``>= t`` at which ``r`` is blocked (``BIG`` if none)."""
    i = lower_bound(head, size, pool_t, r, t)
    end = head[r] + size[r]
    if i < end:
        if is_run_end(pool_t, i, end):
            return t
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
    if i < head[r] + size[r] and is_run_end(pool_t, i, head[r] + size[r]):
        return t - 1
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


@jit_inline
def group_end(times: IntArray, resources: IntArray, k: int) -> int:  # pragma: no cover
    """Index of the last step of the hold that starts at step ``k`` of a trajectory.

    A hold is a run of one resource over consecutive steps (a hover, mostly); a hold of
    :data:`RUN_MIN` steps or more is written as one run into each list it blocks.
    """
    n = resources.shape[0]
    r = resources[k]
    m = k
    while m + 1 < n and resources[m + 1] == r and times[m + 1] == times[m] + 1:
        m += 1
    return m


@jit
def demand(
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    steps: IntArray,
    pool_t: Pool,
    conf_ptr: IntArray,
    conf_idx: Int32Array,
    times: IntArray,
    resources: IntArray,
    delta: int,
) -> int:  # pragma: no cover - compiled
    """Upper bound of the fresh pool room that adding ``delta`` at ``(times, resources)`` takes.

    Counted once per distinct list: a list that ends with ``need`` slots outgrows its
    block only if ``need > cap``, and then ends in a block of ``F`` slots, the first
    doubling of ``cap`` (or 4) that holds them; on the way it passes through blocks of
    ``2 cap, 4 cap, ..., F`` slots, fewer than ``2 F`` in all. (Blocks reused from the
    free lists take no fresh room.) ``need`` is the smaller of two bounds:

    * the slots it has, plus what each piece of the change can add: a step, 1 (4 where
      the list holds runs: a run cut around it); a hold of ``L`` steps, its gaps (at most
      ``L`` slots, at most 3 per gap, and a gap per entry of the list in its span, plus
      one) and 6 for the runs it cuts at its two ends; a release only cuts (4 or 6);
    * the steps it holds, plus those the change adds: a list never holds more slots than
      steps (a run has at least :data:`RUN_MIN`), a release never adds steps.
    """
    n = resources.shape[0]
    if delta < 0:  # a release cuts nothing in lists without runs
        cuts = False
        for k in range(n):
            r = resources[k]
            for j in range(conf_ptr[r], conf_ptr[r + 1]):
                c = conf_idx[j]
                cuts = cuts or steps[c] > size[c]
        if not cuts:
            return 0
    n_single = 0
    n_run = 0
    k = 0
    while k < n:
        r = resources[k]
        m = group_end(times, resources, k)
        degree = conf_ptr[r + 1] - conf_ptr[r]
        if m - k + 1 >= RUN_MIN:
            n_run += degree
        else:
            n_single += degree * (m - k + 1)
        k = m + 1
    single = np.empty(n_single, dtype=np.int64)
    run_c = np.empty(n_run, dtype=np.int64)
    run_g = np.empty(n_run, dtype=np.int64)  # slots the hold may add to the list
    run_s = np.empty(n_run, dtype=np.int64)  # steps it may add
    ps = 0
    pr = 0
    k = 0
    while k < n:
        r = resources[k]
        m = group_end(times, resources, k)
        if m - k + 1 >= RUN_MIN:
            a = times[k]
            b = times[m]
            for j in range(conf_ptr[r], conf_ptr[r + 1]):
                c = conf_idx[j]
                run_c[pr] = c
                if delta > 0:
                    i0 = lower_bound(head, size, pool_t, c, a)
                    i1 = lower_bound_from(head, size, pool_t, c, b + 1, i0)
                    run_g[pr] = min(b - a + 1, 3 * (i1 - i0 + 2)) + 6
                    run_s[pr] = b - a + 1
                else:
                    run_g[pr] = 6 if steps[c] > size[c] else 0
                    run_s[pr] = 0
                pr += 1
        else:
            for _ in range(k, m + 1):
                for j in range(conf_ptr[r], conf_ptr[r + 1]):
                    single[ps] = conf_idx[j]
                    ps += 1
        k = m + 1
    single.sort()
    order = np.argsort(run_c)
    total = 0
    p = 0
    q = 0
    while p < n_single or q < n_run:
        if q >= n_run or (p < n_single and single[p] <= run_c[order[q]]):
            c = single[p]
        else:
            c = run_c[order[q]]
        pairs = 0
        while p < n_single and single[p] == c:
            pairs += 1
            p += 1
        g = 0
        s = 0
        while q < n_run and run_c[order[q]] == c:
            g += run_g[order[q]]
            s += run_s[order[q]]
            q += 1
        has_runs = steps[c] > size[c]
        if delta > 0:
            g += pairs * (4 if has_runs else 1)
            need = min(size[c] + g, steps[c] + s + pairs)
        else:
            g += pairs * (4 if has_runs else 0)
            need = min(size[c] + g, steps[c])
        if need <= cap[c]:
            continue
        f = 4 if cap[c] == 0 else 2 * cap[c]
        while f < need:
            f *= 2
        total += 2 * f
    return total


def growth_bound(steps: IntArray, cap: IntArray, lists: IntArray, added: IntArray) -> int:
    """Upper bound of the fresh room for ``added[i]`` more steps in each list ``lists[i]``.

    However the steps are split into allocations, in whatever order they come, with
    releases between: a list never holds more slots than steps, so never more than
    ``need``, the steps it holds now plus ``added``. Its blocks from ``cap`` up to its
    last one, ``F``, add up to fewer than ``2 F`` slots, and ``F`` is below
    ``max(4, 2 need)``; so fewer than ``4 need + 8``. Each allocation's own estimate
    (:func:`demand`) is at most twice this bound of the steps to come, so the pool has
    room for all of them if it has ``2 * growth_bound`` free slots.

    A list that gains no step takes no room, even when the steps it holds already exceed
    its block (a long hover's run, a zone's): so the bound of ``added`` is the sum of
    the differences ``growth_bound(after) - growth_bound(before)`` over the allocations
    that make it up, as the service counts a batch decision by decision.
    """
    need = steps[lists] + added
    grows = (need > cap[lists]) & (added > 0)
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
    steps: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    top: IntArray,
    free_head: IntArray,
    now: int,
) -> None:  # pragma: no cover - compiled
    """Make room for ``added`` more entries on one side of list ``c``.

    First its pieces that end before ``now`` are dropped (the list's start moves on:
    nothing is copied; a run that reaches ``now`` is kept whole). If its block then holds
    them all but neither side has the room, the list is packed to the block's start; if
    not, it moves into a block twice as large (or more), placed with half the room before
    it and at least ``added`` after it, and the old block goes on its class's free list.
    """
    h = head[c]
    end = h + size[c]
    keep = lower_bound(head, size, pool_t, c, now)
    if keep < end and is_run_end(pool_t, keep, end):
        keep -= 1
    if keep > h:
        i = h
        while i < keep:
            first, last, width = piece_at(pool_t, i, end)
            steps[c] -= last - first + 1
            i += width
        head[c] = keep
        size[c] -= keep - h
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


@jit_inline
def _emit(
    out_t: Pool, out_c: Pool, n: int, first: int, last: int, count: int
) -> int:  # pragma: no cover - compiled
    """Write the piece ``[first, last]`` of ``count`` at ``out[n:]``; return the new end.

    :data:`RUN_MIN` steps or more make a run (3 slots), fewer make one entry a step.
    """
    if first > last:
        return n
    if last - first + 1 >= RUN_MIN:
        out_t[n] = first
        out_t[n + 1] = last
        out_t[n + 2] = last
        out_c[n] = count
        out_c[n + 1] = count
        out_c[n + 2] = count
        return n + 3
    for u in range(first, last + 1):
        out_t[n] = u
        out_c[n] = count
        n += 1
    return n


@jit
def add_range(
    c: int,
    a: int,
    b: int,
    delta: int,
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    steps: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    top: IntArray,
    free_head: IntArray,
    now: int,
) -> None:  # pragma: no cover - compiled
    """Add ``delta`` to the count of list ``c`` at every step of ``[a, b]``.

    The pieces of the list that meet ``[a, b]`` (the window) are written anew: those
    inside change their count, those across ``a`` or ``b`` are cut in two, the gaps
    between them (an allocation) become new pieces, counts that reach 0 go; what lies
    before ``now`` is left out. Pieces are never joined, so a release finds its steps cut
    as its allocation left them. The window is then replaced, shifting the shorter side
    of the list (growing its block first if needed).
    """
    h = head[c]
    end = h + size[c]
    i0 = lower_bound(head, size, pool_t, c, a)
    if i0 < end and is_run_end(pool_t, i0, end):
        i0 -= 1
    i1 = lower_bound_from(head, size, pool_t, c, b + 1, i0)
    if i1 < end and is_run_end(pool_t, i1, end):
        i1 += 2
    w = i1 - i0
    out_t = np.empty(4 * w + 12, dtype=pool_t.dtype)
    out_c = np.empty(4 * w + 12, dtype=pool_c.dtype)
    n = 0
    gap = a  # the first step of [a, b] after the pieces seen so far
    old_steps = 0
    i = i0
    while i < i1:
        first, last, width = piece_at(pool_t, i, end)
        count = pool_c[i]
        old_steps += last - first + 1
        if delta > 0 and first > gap:
            n = _emit(out_t, out_c, n, max(gap, now), min(first - 1, b), delta)
        n = _emit(out_t, out_c, n, max(first, now), min(last, a - 1), count)
        if count + delta > 0:
            n = _emit(out_t, out_c, n, max(first, a, now), min(last, b), count + delta)
        n = _emit(out_t, out_c, n, max(first, b + 1, now), last, count)
        gap = max(gap, last + 1)
        i += width
    if delta > 0:
        n = _emit(out_t, out_c, n, max(gap, now), b, delta)
    new_steps = 0
    i = 0
    while i < n:
        first, last, width = piece_at(out_t, i, n)
        new_steps += last - first + 1
        i += width
    diff = n - w
    dst = i0
    if diff > 0:
        side = _side(c, diff, i0 - h, end - i1, base, head, size, cap)
        if side == 0:  # (the window is kept: only pieces before it may be dropped)
            _grow_to(
                c, diff, base, head, size, cap, steps, pool_t, pool_c, top, free_head, min(now, a)
            )
            h = head[c]
            end = h + size[c]
            i0 = lower_bound(head, size, pool_t, c, a)
            if i0 < end and is_run_end(pool_t, i0, end):
                i0 -= 1
            i1 = i0 + w
            side = _side(c, diff, i0 - h, end - i1, base, head, size, cap)
        if side < 0:
            for m in range(h, i0):
                pool_t[m - diff] = pool_t[m]
                pool_c[m - diff] = pool_c[m]
            head[c] = h - diff
            dst = i0 - diff
        else:
            for m in range(end - 1, i1 - 1, -1):
                pool_t[m + diff] = pool_t[m]
                pool_c[m + diff] = pool_c[m]
            dst = i0
    elif diff < 0:
        gone = -diff
        if i0 - h <= end - i1:
            for m in range(i0 - 1, h - 1, -1):
                pool_t[m + gone] = pool_t[m]
                pool_c[m + gone] = pool_c[m]
            head[c] = h + gone
            dst = i0 + gone
        else:
            for m in range(i1, end):
                pool_t[m - gone] = pool_t[m]
                pool_c[m - gone] = pool_c[m]
    for m in range(n):
        pool_t[dst + m] = out_t[m]
        pool_c[dst + m] = out_c[m]
    size[c] += diff
    steps[c] += new_steps - old_steps


@jit_inline
def _add_step(
    c: int,
    t: int,
    delta: int,
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    steps: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    top: IntArray,
    free_head: IntArray,
    now: int,
) -> None:  # pragma: no cover - compiled
    """Add ``delta`` to the count of list ``c`` at one step ``t``.

    A new entry opens a gap by shifting the entries on its shorter side (where its
    block has room), a removed one closes its gap the same way; a step inside a run
    cuts it (:func:`add_range`).
    """
    i = lower_bound(head, size, pool_t, c, t)
    h = head[c]
    end = h + size[c]
    if i < end:
        if is_run_end(pool_t, i, end) or (
            pool_t[i] == t and i + 2 < end and pool_t[i + 1] == pool_t[i + 2]
        ):
            add_range(
                _i64(c),
                t,
                t,
                _i64(delta),
                base,
                head,
                size,
                cap,
                steps,
                pool_t,
                pool_c,
                top,
                free_head,
                now,
            )
            return
        if pool_t[i] == t:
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
                steps[c] -= 1
            return
    if delta < 0:  # pragma: no cover - releasing what is not held
        return
    side = _side(c, 1, i - h, end - i, base, head, size, cap)
    if side == 0:  # no room: drop the steps before now, else move the list
        _grow_to(
            _i64(c),
            _i64(1),
            base,
            head,
            size,
            cap,
            steps,
            pool_t,
            pool_c,
            top,
            free_head,
            min(now, t),
        )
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
    steps[c] += 1


@jit
def apply(
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    steps: IntArray,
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
    room_made: int,
) -> bool:  # pragma: no cover - compiled
    """Add ``delta`` (+1 allocate, -1 release) to the block counts of a trajectory.

    Using ``resources[k]`` at ``times[k]`` blocks every resource conflicting with it at that
    step. A hold of :data:`RUN_MIN` steps or more (:func:`group_end`) goes into each list
    as one run (:func:`add_range`), other steps one by one (:func:`_add_step`). The caller
    guarantees room at the top of the pool (see :func:`demand`), for an allocation always;
    a release takes none unless it cuts a run: unless ``room_made`` (1), a release that meets
    a list holding runs changes nothing and returns ``False`` (the caller makes the room
    and calls again). Returns ``True`` once the change is made.
    """
    # (views without reference counts: see skylanes._numba.borrowed)
    base, head, size, cap = borrowed(base), borrowed(head), borrowed(size), borrowed(cap)
    steps, pool_t, pool_c = borrowed(steps), borrowed(pool_t), borrowed(pool_c)
    top, free_head = borrowed(top), borrowed(free_head)
    conf_ptr, conf_idx = borrowed(conf_ptr), borrowed(conf_idx)
    times, resources = borrowed(times), borrowed(resources)
    n = resources.shape[0]
    if delta < 0 and room_made == 0:  # (a release cuts nothing in lists without runs)
        for k in range(n):
            r = resources[k]
            for j in range(conf_ptr[r], conf_ptr[r + 1]):
                if steps[conf_idx[j]] > size[conf_idx[j]]:
                    return False
    k = 0
    while k < n:
        r = resources[k]
        m = group_end(times, resources, k)
        if m - k + 1 >= RUN_MIN:
            for j in range(conf_ptr[r], conf_ptr[r + 1]):
                add_range(
                    _i64(conf_idx[j]),
                    times[k],
                    times[m],
                    delta,
                    base,
                    head,
                    size,
                    cap,
                    steps,
                    pool_t,
                    pool_c,
                    top,
                    free_head,
                    now,
                )
        else:
            for q in range(k, m + 1):
                t = times[q]
                for j in range(conf_ptr[r], conf_ptr[r + 1]):
                    _add_step(
                        conf_idx[j],
                        t,
                        delta,
                        base,
                        head,
                        size,
                        cap,
                        steps,
                        pool_t,
                        pool_c,
                        top,
                        free_head,
                        now,
                    )
        k = m + 1
    return True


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
    steps: IntArray,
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

    The ``(list, step)`` pairs of the steps outside long holds are sorted, then each list
    takes all of its new steps at once: the entries before the first new step or those
    after the last (the fewer, where the block has room) shift once by the number of new
    steps, and the new steps are merged into the window between. ``O(side + steps)`` per
    list instead of ``O(tail)`` per step. It pays off when the lists are long (an
    airspace planned an hour ahead); for short ones the sort costs more than the shifts it
    saves. A list that holds runs takes its steps one by one (a step may cut a run), and
    the long holds go in last, one run per list (:func:`add_range`).
    """
    # (views without reference counts: see skylanes._numba.borrowed)
    base, head, size, cap = borrowed(base), borrowed(head), borrowed(size), borrowed(cap)
    steps, pool_t, pool_c = borrowed(steps), borrowed(pool_t), borrowed(pool_c)
    top, free_head = borrowed(top), borrowed(free_head)
    conf_ptr, conf_idx = borrowed(conf_ptr), borrowed(conf_idx)
    times, resources = borrowed(times), borrowed(resources)
    n_steps = resources.shape[0]
    if n_steps == 0:
        return
    n_pairs = 0
    k = 0
    while k < n_steps:
        r = resources[k]
        m = group_end(times, resources, k)
        if m - k + 1 < RUN_MIN:
            n_pairs += (m - k + 1) * (conf_ptr[r + 1] - conf_ptr[r])
        k = m + 1
    t_min = times.min()
    keys = np.empty(n_pairs, dtype=np.int64)
    p = 0
    k = 0
    while k < n_steps:
        r = resources[k]
        m = group_end(times, resources, k)
        if m - k + 1 < RUN_MIN:
            for q in range(k, m + 1):
                dt = times[q] - t_min
                for j in range(conf_ptr[r], conf_ptr[r + 1]):
                    keys[p] = (np.int64(conf_idx[j]) << 32) | dt
                    p += 1
        k = m + 1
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
        if steps[c] > size[c]:  # the list holds runs: step by step
            for a in range(p, q):
                u = (keys[a] & mask) + t_min
                _add_step(
                    c, u, 1, base, head, size, cap, steps, pool_t, pool_c, top, free_head, now
                )
            p = q
            continue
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
                _grow_to(
                    c,
                    added,
                    base,
                    head,
                    size,
                    cap,
                    steps,
                    pool_t,
                    pool_c,
                    top,
                    free_head,
                    min(now, first),
                )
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
        steps[c] += added
        p = q
    k = 0
    while k < n_steps:  # the long holds, one run per list
        r = resources[k]
        m = group_end(times, resources, k)
        if m - k + 1 >= RUN_MIN:
            for j in range(conf_ptr[r], conf_ptr[r + 1]):
                add_range(
                    _i64(conf_idx[j]),
                    times[k],
                    times[m],
                    _i64(1),
                    base,
                    head,
                    size,
                    cap,
                    steps,
                    pool_t,
                    pool_c,
                    top,
                    free_head,
                    now,
                )
        k = m + 1


@jit_inline
def _live_start(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, now: int
) -> int:  # pragma: no cover
    """The first slot of list ``r`` that holds a step ``>= now`` (a run's start, across it)."""
    i = lower_bound(head, size, pool_t, r, now)
    if i < head[r] + size[r] and is_run_end(pool_t, i, head[r] + size[r]):
        i -= 1
    return i


@jit
def live_entries(
    head: IntArray, size: IntArray, pool_t: Pool, now: int
) -> tuple[int, int]:  # pragma: no cover - compiled
    """``(steps, slots)`` from ``now`` on: the blocked ``(resource, step)`` pairs, and slots.

    The slots are those that hold the pairs (a run across ``now`` counts whole).
    """
    # (views without reference counts: see skylanes._numba.borrowed)
    head, size, pool_t = borrowed(head), borrowed(size), borrowed(pool_t)
    n_steps = 0
    n_slots = 0
    for r in range(head.shape[0]):
        end = head[r] + size[r]
        i = _live_start(head, size, pool_t, r, now)
        n_slots += end - i
        while i < end:
            first, last, width = piece_at(pool_t, i, end)
            n_steps += last - max(first, now) + 1
            i += width
    return n_steps, n_slots


@jit
def compact(
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    steps: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    now: int,
    new_t: Pool,
    new_c: Pool,
) -> int:  # pragma: no cover - compiled
    """Copy the pieces that reach ``now`` into ``new_t``/``new_c``; return the new top.

    Each list goes into the smallest block that holds it. ``new_t`` must have room for
    the slots of :func:`live_entries` rounded up per list (at most twice).
    Updates ``base``, ``head``, ``size``, ``cap`` and ``steps`` in place.
    """
    pos = 0
    for r in range(head.shape[0]):
        end = head[r] + size[r]
        i = _live_start(head, size, pool_t, r, now)
        keep = end - i
        held = 0
        for m in range(keep):
            new_t[pos + m] = pool_t[i + m]
            new_c[pos + m] = pool_c[i + m]
        while i < end:
            first, last, width = piece_at(pool_t, i, end)
            held += last - first + 1
            i += width
        base[r] = pos
        head[r] = pos
        size[r] = keep
        steps[r] = held
        cap[r] = 0 if keep == 0 else 4 << size_class(keep)
        pos += cap[r]
    return pos


@jit
def gather(
    rows: IntArray,
    head: IntArray,
    size: IntArray,
    steps: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    new_base: IntArray,
    new_head: IntArray,
    new_size: IntArray,
    new_cap: IntArray,
    new_steps: IntArray,
    new_t: Pool,
    new_c: Pool,
) -> int:  # pragma: no cover - compiled
    """Copy the lists ``rows`` whole into ``new_t``/``new_c`` as lists ``0, 1, ...``.

    Each goes into the smallest block that holds it (as :func:`compact` packs them);
    ``new_t`` must have room for twice their slots plus 4 per list. Fills the ``new_*``
    arrays and returns the new top.
    """
    pos = 0
    for k in range(rows.shape[0]):
        r = rows[k]
        h = head[r]
        n = size[r]
        for m in range(n):
            new_t[pos + m] = pool_t[h + m]
            new_c[pos + m] = pool_c[h + m]
        new_base[k] = pos
        new_head[k] = pos
        new_size[k] = n
        new_steps[k] = steps[r]
        new_cap[k] = 0 if n == 0 else 4 << size_class(n)
        pos += new_cap[k]
    return pos


@jit
def journal_take(
    rows: IntArray,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    free_head: IntArray,
    depth: int,
) -> tuple[Pool, Pool, IntArray, IntArray]:  # pragma: no cover - compiled
    """What a change of the lists ``rows`` may overwrite: ``(entries_t, entries_c, at, link)``.

    The entries of each list, one list after the other, and the links of the first
    ``depth`` blocks of each free list (block ``at[i]`` links to ``link[i]``): a change
    takes at most one block of a class per list it moves (its blocks only grow), and a
    block it takes from a free list loses its link. :func:`journal_put_back` writes them
    back.
    """
    total = 0
    for k in range(rows.shape[0]):
        total += size[rows[k]]
    out_t = np.empty(total, dtype=np.int32)
    out_c = np.empty(total, dtype=np.int32)
    pos = 0
    for k in range(rows.shape[0]):
        r = rows[k]
        h = head[r]
        for m in range(size[r]):
            out_t[pos + m] = pool_t[h + m]
            out_c[pos + m] = pool_c[h + m]
        pos += size[r]
    n_links = 0
    for cls in range(free_head.shape[0]):
        b = free_head[cls]
        seen = 0
        while b >= 0 and seen < depth:
            n_links += 1
            seen += 1
            b = pool_t[b]
    at = np.empty(n_links, dtype=np.int64)
    link = np.empty(n_links, dtype=np.int64)
    i = 0
    for cls in range(free_head.shape[0]):
        b = free_head[cls]
        seen = 0
        while b >= 0 and seen < depth:
            at[i] = b
            link[i] = pool_t[b]
            i += 1
            seen += 1
            b = pool_t[b]
    return out_t, out_c, at, link


@jit
def journal_put_back(
    rows: IntArray,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    entries_t: Pool,
    entries_c: Pool,
    at: IntArray,
    link: IntArray,
) -> None:  # pragma: no cover - compiled
    """Write back what :func:`journal_take` kept (``head`` and ``size`` put back first)."""
    pos = 0
    for k in range(rows.shape[0]):
        r = rows[k]
        h = head[r]
        for m in range(size[r]):
            pool_t[h + m] = entries_t[pos + m]
            pool_c[h + m] = entries_c[pos + m]
        pos += size[r]
    for i in range(at.shape[0]):
        pool_t[at[i]] = link[i]


@jit
def _load_plan(
    n_resources: int,
    conf_ptr: IntArray,
    conf_idx: Int32Array,
    times: IntArray,
    resources: IntArray,
) -> tuple[IntArray, IntArray, IntArray, IntArray, int]:  # pragma: no cover - compiled
    """What :func:`load` reads: ``(rptr, steps, tptr, tidx, bound)``.

    ``steps[rptr[r]:rptr[r + 1]]`` are the steps at which resource ``r`` is used, sorted
    (two counting sorts: by step, then by resource); ``tidx[tptr[c]:tptr[c + 1]]`` the
    resources whose use blocks list ``c`` (the conflict sets transposed); ``bound`` the
    pool slots the lists can take at most (each one's block for all its pairs).
    """
    n = times.shape[0]
    t_min = times.min() if n else 0
    span = (times.max() - t_min + 1) if n else 0
    by_step = np.zeros(span + 1, dtype=np.int64)
    for k in range(n):
        by_step[times[k] - t_min + 1] += 1
    for i in range(span):
        by_step[i + 1] += by_step[i]
    order = np.empty(n, dtype=np.int64)
    for k in range(n):
        i = times[k] - t_min
        order[by_step[i]] = k
        by_step[i] += 1
    rptr = np.zeros(n_resources + 1, dtype=np.int64)
    for k in range(n):
        rptr[resources[k] + 1] += 1
    for r in range(n_resources):
        rptr[r + 1] += rptr[r]
    fill = rptr[:-1].copy()
    steps = np.empty(n, dtype=np.int64)
    for i in range(n):  # in step order, so each resource's steps come sorted
        k = order[i]
        r = resources[k]
        steps[fill[r]] = times[k]
        fill[r] += 1
    tptr = np.zeros(n_resources + 1, dtype=np.int64)
    for r in range(n_resources):
        for j in range(conf_ptr[r], conf_ptr[r + 1]):
            tptr[conf_idx[j] + 1] += 1
    for c in range(n_resources):
        tptr[c + 1] += tptr[c]
    put = tptr[:-1].copy()
    tidx = np.empty(tptr[n_resources], dtype=np.int64)
    for r in range(n_resources):
        for j in range(conf_ptr[r], conf_ptr[r + 1]):
            c = conf_idx[j]
            tidx[put[c]] = r
            put[c] += 1
    bound = 0
    for c in range(n_resources):
        pairs = 0
        for j in range(tptr[c], tptr[c + 1]):
            r = tidx[j]
            pairs += rptr[r + 1] - rptr[r]
        if pairs:
            bound += 4 << size_class(pairs)
    return rptr, steps, tptr, tidx, bound


@jit
def load(
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    rptr: IntArray,
    steps: IntArray,
    tptr: IntArray,
    tidx: IntArray,
) -> tuple[int, int]:  # pragma: no cover - compiled
    """Fill an empty store with the uses of many trajectories at once: ``(top, bad)``.

    The same block counts as adding the trajectories one after another (:func:`apply`):
    list ``c`` counts, at each step, the uses of the resources that block it
    (:func:`_load_plan`). Each list is made whole, in order, into the smallest block that
    holds it, the blocks one after another, each list with half its block's room before
    it (as :func:`_grow_to` places a list: the next allocations shift the fewer entries,
    on either side): a sequential write per list instead of a scattered one per use.
    ``bad`` is a resource whose own list counts more than one use at a step it is used (a
    use that another blocks: the trajectories cannot all be allocated), or -1.
    """
    n_resources = base.shape[0]
    n = steps.shape[0]
    t_min = steps.min() if n else 0
    counts = np.zeros((steps.max() - t_min + 1) if n else 1, dtype=np.int64)
    seen = np.empty(n, dtype=np.int64)  # a list's distinct steps, as first met
    pos = 0
    bad = -1
    for c in range(n_resources):
        lo = BIG
        hi = -BIG
        m = 0
        for j in range(tptr[c], tptr[c + 1]):
            r = tidx[j]
            a = rptr[r]
            b = rptr[r + 1]
            if a == b:
                continue
            lo = min(lo, steps[a])
            hi = max(hi, steps[b - 1])
            for i in range(a, b):
                x = steps[i] - t_min
                if counts[x] == 0:
                    seen[m] = steps[i]
                    m += 1
                counts[x] += 1
        base[c] = pos
        head[c] = pos
        if m == 0:
            size[c] = 0
            cap[c] = 0
            continue
        for i in range(rptr[c], rptr[c + 1]):  # nothing else may block c where c is used
            if counts[steps[i] - t_min] != 1:
                bad = c
        cap[c] = 4 << size_class(m)
        start = pos + (cap[c] - m) // 2  # (half the room before it, as _grow_to places)
        head[c] = start
        if hi - lo < 4 * m:  # dense: read the steps off the counts in order
            w = start
            for t in range(lo, hi + 1):
                x = counts[t - t_min]
                if x:
                    pool_t[w] = t
                    pool_c[w] = x
                    counts[t - t_min] = 0
                    w += 1
        else:  # sparse (steps far apart): sort the ones met
            distinct = seen[:m]
            distinct.sort()
            for i in range(m):
                t = distinct[i]
                pool_t[start + i] = t
                pool_c[start + i] = counts[t - t_min]
                counts[t - t_min] = 0
        size[c] = m
        pos += cap[c]
    return pos, bad


class Journal(NamedTuple):
    """Some lists of a :class:`BlockStore` as they were (:meth:`BlockStore.journal`)."""

    rows: IntArray
    meta: IntArray
    """``(5, len(rows))``: each list's ``base``, ``head``, ``size``, ``cap`` and ``steps``."""
    zoned: IntArray
    entries_t: Pool
    entries_c: Pool
    at: IntArray
    """Free blocks a change may take, in the free lists' order ..."""
    link: IntArray
    """... and the link each holds."""
    free_head: IntArray
    top: int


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
        self.steps = np.zeros(n_resources, dtype=np.int64)
        """How many steps each list holds (its runs count every step): at least ``size``."""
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
        self.zoned = np.zeros(n_resources, dtype=np.int64)
        """How many ranges of :meth:`add_ranges` (zones) each list holds."""

    def _clone_pool(self, length: int, at_least: int) -> tuple[Pool, Pool]:
        top = int(self.top[0])
        new_t, new_c = _reserve(length, at_least), _reserve(length, at_least)
        new_t[:top] = self.pool_t[:top]
        new_c[:top] = self.pool_c[:top]
        return new_t, new_c

    def copy(self) -> BlockStore:
        """An independent copy (the used part of the pool copied once, into a reservation)."""
        other = BlockStore.__new__(BlockStore)
        top = int(self.top[0])
        state = dict(self.__dict__)
        for name in ("base", "head", "size", "cap", "steps", "free_head", "top", "zoned"):
            state[name] = state[name].copy()
        length = int(self.pool_t.shape[0])
        state["pool_t"], state["pool_c"] = _reserve(length, top), _reserve(length, top)
        state["pool_t"][:top] = self.pool_t[:top]
        state["pool_c"][:top] = self.pool_c[:top]
        other.__dict__.update(state)
        return other

    def journal(self, rows: IntArray) -> Journal:
        """What a change of the lists ``rows`` (distinct) may write, to put it back.

        Their places and lengths, their entries, the free lists' heads and the links of
        the blocks a change may take from them, and the top of the pool: it costs what
        those lists hold, not the pool. :meth:`roll_back` undoes, exactly, any change
        made since to those lists only (:meth:`add` of resources whose conflict sets they
        are, or :meth:`add_ranges` of ``rows``), finished or stopped part-way.
        """
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        entries_t, entries_c, at, link = journal_take(
            rows, self.head, self.size, self.pool_t, self.pool_c, self.free_head, rows.shape[0]
        )
        return Journal(
            rows,
            np.stack([a[rows] for a in (self.base, self.head, self.size, self.cap, self.steps)]),
            self.zoned[rows].copy(),
            entries_t,
            entries_c,
            at,
            link,
            self.free_head.copy(),
            int(self.top[0]),
        )

    def roll_back(self, journal: Journal) -> None:
        """Put back what :meth:`journal` kept: its lists as they were, and the free lists.

        Blocks taken from the top of the pool since are handed out again; a pool copied
        into a larger reservation since stays the larger one.
        """
        rows = journal.rows
        names = ("base", "head", "size", "cap", "steps")
        for name, saved in zip(names, journal.meta, strict=True):
            getattr(self, name)[rows] = saved
        self.zoned[rows] = journal.zoned
        journal_put_back(
            rows,
            self.head,
            self.size,
            self.pool_t,
            self.pool_c,
            journal.entries_t,
            journal.entries_c,
            journal.at,
            journal.link,
        )
        self.free_head[:] = journal.free_head
        self.top[0] = journal.top

    def __getstate__(self) -> dict[str, Any]:
        """Pickle only the used part of the pool."""
        top = int(self.top[0])
        state = dict(self.__dict__)
        state["pool_t"] = self.pool_t[:top].copy()
        state["pool_c"] = self.pool_c[:top].copy()
        state["length"] = int(self.pool_t.shape[0])
        for name in ("base", "head", "size", "cap", "steps", "free_head", "top", "zoned"):
            state[name] = state[name].copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore into a fresh reservation of the same length."""
        state = dict(state)
        length = state.pop("length")
        used_t, used_c = state.pop("pool_t"), state.pop("pool_c")
        if "base" not in state:  # pickled before blocks had room at both ends
            state["base"] = state["head"].copy()
        if "steps" not in state:  # pickled before runs: one step per entry
            state["steps"] = state["size"].copy()
        if "zoned" not in state:  # pickled before zones
            state["zoned"] = np.zeros(state["n"], dtype=np.int64)
        self.__dict__.update(state)
        used = used_t.shape[0]
        self.pool_t, self.pool_c = _reserve(length, used), _reserve(length, used)
        self.pool_t[:used] = used_t
        self.pool_c[:used] = used_c

    def entries(self) -> int:
        """Number of blocked ``(resource, step)`` pairs at steps from ``now`` on.

        What a store of one entry per step would hold; runs hold theirs in 3 slots each
        (:meth:`slots`).
        """
        return int(live_entries(self.head, self.size, self.pool_t, self.now)[0])

    def slots(self) -> int:
        """Number of pool slots the lists use for their steps from ``now`` on."""
        return int(live_entries(self.head, self.size, self.pool_t, self.now)[1])

    def pieces(self, r: int) -> list[tuple[int, int, int]]:
        """List ``r`` as ``(first, last, count)`` pieces: a step, or a run of steps."""
        h, end = int(self.head[r]), int(self.head[r] + self.size[r])
        out = []
        i = h
        while i < end:
            first, last, width = piece_at(self.pool_t, i, end)
            out.append((first, last, int(self.pool_c[i])))
            i += width
        return out

    def subset(self, rows: IntArray) -> BlockStore:
        """A store of the lists ``rows`` (distinct), copied whole: list ``i`` is ``rows[i]``.

        Costs what those lists hold, not the pool: the fast planner's zone-free search
        reads the lists of the zones' resources from such a copy, with the zones taken
        out (:meth:`skylanes.airspace.CompiledAirspace.zone_free_lists`).
        """
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        m = int(rows.shape[0])
        slots = int(self.size[rows].sum())
        # (room for the runs a caller takes out, which may cut pieces: virtual memory)
        other = BlockStore(m, reserve=max(4 * slots + 64 * m, _RESERVE_MIN))
        other.now = self.now
        other.merge = self.merge
        other.zoned = self.zoned[rows].copy()
        other.top[0] = gather(
            rows,
            self.head,
            self.size,
            self.steps,
            self.pool_t,
            self.pool_c,
            other.base,
            other.head,
            other.size,
            other.cap,
            other.steps,
            other.pool_t,
            other.pool_c,
        )
        return other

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
            self.steps,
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
        """:func:`growth_bound` of this store's lists (``added`` counts steps).

        A list that holds ranges of :meth:`add_ranges` (zones, whose steps may reach
        :data:`STEP_LIMIT`) is bounded by its slots instead: each step added cuts a run
        into at most 4 more slots, and each range may be cut at its two ends (6).
        """
        steps = self.steps
        zoned = self.zoned[lists]
        if zoned.any():
            steps = steps.copy()
            held = np.minimum(self.steps[lists], self.size[lists] + 3 * added + 6 * zoned + 8)
            steps[lists] = held
        return growth_bound(steps, self.cap, lists, added)

    def add_ranges(self, rows: IntArray, first: int, last: int, delta: int) -> None:
        """Add ``delta`` to the count of each list of ``rows`` itself over ``[first, last]``.

        A zone: one run per list whatever its length, counted by no conflict set; ``+1``
        blocks, ``-1`` lifts. ``rows`` are distinct; ``last`` at most ``STEP_LIMIT - 2``.

        Raises
        ------
        InvalidRequestError
            A step outside ``(-STEP_LIMIT, STEP_LIMIT)`` (nothing is changed).
        AirspaceFullError
            The pool cannot grow to the room it may take (nothing is changed).
        """
        if not (first > -STEP_LIMIT and last < STEP_LIMIT):
            msg = f"steps must lie within +-{STEP_LIMIT - 1:,} here (68 years of 1 s steps)"
            raise InvalidRequestError(msg)
        rows = np.ascontiguousarray(rows, dtype=np.int64)
        first = max(first, self.now)
        if first <= last and rows.size:
            demand = range_demand(
                self.head, self.size, self.cap, self.pool_t, rows, first, last, delta
            )
            self._ensure_room(int(demand))
            apply_ranges(*self._lists(), rows, first, last, delta, self.now)
        self.zoned[rows] += 1 if delta > 0 else -1

    def demand(
        self,
        conf_ptr: IntArray,
        conf_idx: Int32Array,
        times: IntArray,
        resources: IntArray,
        delta: int,
    ) -> int:
        """:func:`demand` of a change of this store: the fresh room it may take."""
        return int(
            demand(
                self.head,
                self.size,
                self.cap,
                self.steps,
                self.pool_t,
                conf_ptr,
                conf_idx,
                times,
                resources,
                delta,
            )
        )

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

        The room it may take (:func:`demand`) is made first, for a release too (it may
        cut a run in two).

        Raises
        ------
        InvalidRequestError
            A step outside ``(-STEP_LIMIT, STEP_LIMIT)`` (nothing is changed).
        AirspaceFullError
            The pool cannot grow to that room (nothing is changed).
        """
        times, resources = frozen(times), frozen(resources)  # (one type: see frozen)
        if times.size and not (int(times.min()) > -STEP_LIMIT and int(times.max()) < STEP_LIMIT):
            msg = f"steps must lie within +-{STEP_LIMIT - 1:,} here (68 years of 1 s steps)"
            raise InvalidRequestError(msg)
        args = (conf_ptr, conf_idx, times, resources, delta, self.now)
        if delta < 0 and apply(*self._lists(), *args, 0):  # (no runs met: no room needed)
            return
        self._ensure_room(self.demand(conf_ptr, conf_idx, times, resources, delta))
        if delta > 0:
            merge = getattr(self, "merge", None)
            if merge is None:
                merge = touched_size(self.size, conf_ptr, conf_idx, resources) >= MERGE_FROM
            if merge:
                allocate_merged(*self._lists(), conf_ptr, conf_idx, times, resources, self.now)
                return
        apply(*self._lists(), *args, 1)

    def load(
        self, conf_ptr: IntArray, conf_idx: Int32Array, times: IntArray, resources: IntArray
    ) -> int:
        """Fill this empty store with many trajectories' uses at once (see :func:`load`).

        Returns -1, or a resource used where another use blocks it (the trajectories
        cannot all be allocated): then the store is left empty again.

        Raises
        ------
        InvalidRequestError
            The store is not empty, or a step outside ``(-STEP_LIMIT, STEP_LIMIT)``
            (nothing is changed).
        """
        if self.pool_used():
            msg = "only an empty block store can be loaded"
            raise InvalidRequestError(msg)
        if times.size and not (int(times.min()) > -STEP_LIMIT and int(times.max()) < STEP_LIMIT):
            msg = f"steps must lie within +-{STEP_LIMIT - 1:,} here (68 years of 1 s steps)"
            raise InvalidRequestError(msg)
        plan = _load_plan(self.n, conf_ptr, conf_idx, times, resources)
        try:
            self._ensure_room(int(plan[4]))
            top, bad = load(
                self.base, self.head, self.size, self.cap, self.pool_t, self.pool_c, *plan[:4]
            )
            self.top[0] = top
            self.steps[:] = self.size  # (one entry a step: no runs)
        except BaseException:
            self.clear()
            raise
        if bad >= 0:
            self.clear()
        return bad

    def _lists(
        self,
    ) -> tuple[IntArray, IntArray, IntArray, IntArray, IntArray, Pool, Pool, IntArray, IntArray]:
        """The arrays the write kernels take first (the pool arrays may be replaced)."""
        return (
            self.base,
            self.head,
            self.size,
            self.cap,
            self.steps,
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
        self.steps[:] = 0
        self.free_head[:] = -1
        self.top[0] = 0
        self.zoned[:] = 0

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
def range_demand(
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    pool_t: Pool,
    rows: IntArray,
    a: int,
    b: int,
    delta: int,
) -> int:  # pragma: no cover - compiled
    """Upper bound of the fresh pool room of ``delta`` over ``[a, b]`` in each list of ``rows``.

    ``rows`` are distinct. Counted as :func:`demand` counts a hold's: the gaps a positive
    change fills (at most 3 slots each, a gap per slot in the window, plus one) and 6 for
    the pieces it cuts at its two ends.
    """
    total = 0
    for k in range(rows.shape[0]):
        c = rows[k]
        g = 6
        if delta > 0:
            i0 = lower_bound(head, size, pool_t, c, a)
            i1 = lower_bound_from(head, size, pool_t, c, b + 1, i0)
            g += min(b - a + 1, 3 * (i1 - i0 + 2))
        need = size[c] + g
        if need <= cap[c]:
            continue
        f = 4 if cap[c] == 0 else 2 * cap[c]
        while f < need:
            f *= 2
        total += 2 * f
    return total


@jit
def apply_ranges(
    base: IntArray,
    head: IntArray,
    size: IntArray,
    cap: IntArray,
    steps: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    top: IntArray,
    free_head: IntArray,
    rows: IntArray,
    a: int,
    b: int,
    delta: int,
    now: int,
) -> None:  # pragma: no cover - compiled
    """Add ``delta`` over ``[a, b]`` to each list of ``rows`` itself (not their conflicts).

    A zone: one run per list (:func:`add_range`). The caller guarantees room at the top
    of the pool (:func:`range_demand`).
    """
    for k in range(rows.shape[0]):
        add_range(
            _i64(rows[k]),
            a,
            b,
            delta,
            base,
            head,
            size,
            cap,
            steps,
            pool_t,
            pool_c,
            top,
            free_head,
            now,
        )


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
def counts_at(
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    times: IntArray,
    resources: IntArray,
    now: int,
) -> IntArray:  # pragma: no cover - compiled
    """The block count of each ``resources[k]`` at ``times[k]`` (0 before ``now``)."""
    out = np.zeros(times.shape[0], dtype=np.int64)
    for k in range(times.shape[0]):
        if times[k] >= now:
            out[k] = count_at(head, size, pool_t, pool_c, resources[k], times[k])
    return out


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


@jit
def step_resources_all(
    out_ptr: IntArray,
    out_edge: IntArray,
    edge_dst: IntArray,
    n_edges: int,
    t0s: IntArray,
    vptr: IntArray,
    vertices: IntArray,
    ground: npt.NDArray[np.bool_],
    hover_reserved: bool,  # noqa: FBT001
) -> tuple[IntArray, IntArray, IntArray]:  # pragma: no cover - compiled
    """:func:`step_resources` of many trajectories: ``(times, resources, ptr)``.

    Trajectory ``i`` departs at ``t0s[i]`` and visits ``vertices[vptr[i]:vptr[i + 1]]``,
    with the ground flags ``ground[vptr[i] - i : vptr[i + 1] - i - 1]``; its uses are
    ``times[ptr[i]:ptr[i + 1]]`` and ``resources[ptr[i]:ptr[i + 1]]`` (-1 for an illegal step).
    """
    n_ops = t0s.shape[0]
    times = np.empty(max(vertices.shape[0] - n_ops, 0), dtype=np.int64)
    res = np.empty(times.shape[0], dtype=np.int64)
    ptr = np.zeros(n_ops + 1, dtype=np.int64)
    m = 0
    for i in range(n_ops):
        lo = vptr[i]
        g0 = lo - i
        for j in range(vptr[i + 1] - lo - 1):
            if ground[g0 + j]:
                continue
            u = vertices[lo + j]
            v = vertices[lo + j + 1]
            if u == v:
                if hover_reserved:
                    times[m] = t0s[i] + j
                    res[m] = n_edges + u
                    m += 1
                continue
            e = -1
            for q in range(out_ptr[u], out_ptr[u + 1]):
                if edge_dst[out_edge[q]] == v:
                    e = out_edge[q]
                    break
            times[m] = t0s[i] + j
            res[m] = e
            m += 1
        ptr[i + 1] = m
    return times[:m], res[:m], ptr
