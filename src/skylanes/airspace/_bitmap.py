"""An occupancy bitmap beside the block lists: one bit per resource and step of a window.

The fast planner asks four things of a resource, millions of times per search: is it
blocked at ``t``, the next blocked step, the next free step, and the free run around
``t`` (its hover interval). The block lists (:mod:`skylanes.airspace._blockstore`) answer each
with a binary search over up to a few thousand entries spread over a large pool. The
bitmap answers them from one or two 64-bit words: bit ``p`` of resource ``r``'s row says
whether ``r`` is blocked at step ``b0 + p``, over a window ``[b0, end)`` of whole words.

The lists stay the truth: the bitmap is rebuilt from them (:meth:`Bitmap.build`), and the
lookups (``q_*``) fall back to them outside ``[lo, end)``, where ``lo`` is the airspace's
``now`` (the bits before it are not kept up to date), so every lookup answers exactly as
the lists do, for any step (the tests check it). An allocation reaching beyond the window
grows it (up to :data:`MAX_BYTES`); as ``now`` moves on, the rows are shifted by whole
words (:meth:`Bitmap.advance`). For the cropped Miami map (26,207 resources) the default
window of 8,192 steps is 27 MB, against the lists' 120 MB of entries at 12,000 flights.

A scan for the next (or last) blocked step that finds its word empty jumps to the next
(last) word with a bit set through a summary of each row: one bit per word. ``bits``
holds the rows, then the summaries; ``meta`` holds ``(b0, words per row, lo, end, words
per summary, where the summaries start)``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from skylanes._numba import borrowed, jit, jit_inline, leading_zeros, trailing_zeros
from skylanes.airspace._blockstore import (
    BIG,
    RUN_MIN,
    BlockStore,
    Pool,
    _reserve,
    count_at,
    frozen,
    group_end,
    is_run_end,
    lower_bound,
    next_blocked,
    next_free,
    piece_at,
    prev_blocked,
)

IntArray = npt.NDArray[np.int64]
Int32Array = npt.NDArray[np.int32]
Bits = npt.NDArray[np.uint64]

MIN_STEPS = 8192
"""Steps a bitmap covers at least (rounded up to whole words)."""
MAX_BYTES = 1 << 28
"""Size past which a bitmap does not grow (steps beyond its window use the lists)."""
MAX_STEPS = 1 << 20
"""Steps past which a bitmap does not grow, however few its resources."""

B0, NW, LO, END, SW, SUM = range(6)
_ONE = np.uint64(1)
_ALL = np.uint64(0xFFFF_FFFF_FFFF_FFFF)


@jit_inline
def _low_bit(x: np.uint64) -> int:  # pragma: no cover - compiled
    """Index of the lowest set bit of ``x`` (not 0)."""
    return int(np.int64(trailing_zeros(x)))


@jit_inline
def _leading(x: np.uint64) -> int:  # pragma: no cover - compiled
    """Zero bits above the highest set bit of ``x`` (not 0)."""
    return int(np.int64(leading_zeros(x)))


# The lists' lookups, for steps outside the window: compiled apart and called (not
# inlined at every lookup of the search, which would add half again to its compile time),
# all four in one kernel (each kernel compiled costs its own fixed time)
_FAR_BLOCKED, _FAR_NEXT_BLOCKED, _FAR_NEXT_FREE, _FAR_PREV_BLOCKED = range(4)


@jit
def _far(
    kind: int, head: IntArray, size: IntArray, pool_t: Pool, pool_c: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """The lists' lookup ``kind`` (one of ``_FAR_*``) of ``r`` at ``t``.

    ``pool_c`` is read by ``_FAR_BLOCKED`` only (the others are given ``pool_t`` for it).
    """
    if kind == _FAR_BLOCKED:
        return 1 if count_at(head, size, pool_t, pool_c, r, t) > 0 else 0
    if kind == _FAR_NEXT_BLOCKED:
        return next_blocked(head, size, pool_t, r, t)
    if kind == _FAR_NEXT_FREE:
        return next_free(head, size, pool_t, r, t)
    return prev_blocked(head, size, pool_t, r, t)


# (the kind goes in as an int64, not as a literal: one compile of _far for the four)
@jit_inline
def _far_blocked(
    head: IntArray, size: IntArray, pool_t: Pool, pool_c: Pool, r: int, t: int
) -> bool:  # pragma: no cover - compiled
    return _far(int(np.int64(_FAR_BLOCKED)), head, size, pool_t, pool_c, r, t) != 0


@jit_inline
def _far_next_blocked(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    return _far(int(np.int64(_FAR_NEXT_BLOCKED)), head, size, pool_t, pool_t, r, t)


@jit_inline
def _far_next_free(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    return _far(int(np.int64(_FAR_NEXT_FREE)), head, size, pool_t, pool_t, r, t)


@jit_inline
def _far_prev_blocked(
    head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    return _far(int(np.int64(_FAR_PREV_BLOCKED)), head, size, pool_t, pool_t, r, t)


@jit_inline
def q_blocked(
    bits: Bits,
    meta: IntArray,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    r: int,
    t: int,
) -> bool:  # pragma: no cover - compiled
    """Whether ``r`` is blocked at ``t`` (``count_at > 0``)."""
    if meta[LO] <= t < meta[END]:
        p = t - meta[B0]
        return bool((bits[r * meta[NW] + (p >> 6)] >> np.uint64(p & 63)) & _ONE != 0)
    return _far_blocked(head, size, pool_t, pool_c, r, t)


@jit_inline
def _next_word(bits: Bits, meta: IntArray, r: int, w: int) -> int:  # pragma: no cover
    """First word ``>= w`` of row ``r`` with a bit set (-1 if none), from the summary."""
    if w >= meta[NW]:
        return -1
    sw = meta[SW]
    srow = meta[SUM] + r * sw
    s = w >> 6
    y = bits[srow + s] & (_ALL << np.uint64(w & 63))
    while y == 0:
        s += 1
        if s >= sw:
            return -1
        y = bits[srow + s]
    return int(s << 6) + _low_bit(y)


@jit_inline
def _prev_word(bits: Bits, meta: IntArray, r: int, w: int, w_lo: int) -> int:  # pragma: no cover
    """Last word of ``[w_lo, w]`` of row ``r`` with a bit set (-1 if none), from the summary."""
    if w < w_lo:
        return -1
    srow = meta[SUM] + r * meta[SW]
    s = w >> 6
    y = bits[srow + s] & (_ALL >> np.uint64(63 - (w & 63)))
    while y == 0:
        s -= 1
        if s < (w_lo >> 6):
            return -1
        y = bits[srow + s]
    found = int(s << 6) + 63 - _leading(y)
    return found if found >= w_lo else -1


@jit_inline
def q_next_blocked(
    bits: Bits, meta: IntArray, head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """First step ``>= t`` at which ``r`` is blocked (``BIG`` if none), as ``next_blocked``."""
    if t < meta[LO] or t >= meta[END]:
        return _far_next_blocked(head, size, pool_t, r, t)
    p = t - meta[B0]
    w = p >> 6
    row = r * meta[NW]
    x = bits[row + w] & (_ALL << np.uint64(p & 63))
    if x == 0:  # the next word with a bit set, if any, from the summary
        w = _next_word(bits, meta, r, w + 1)
        if w < 0:
            return _far_next_blocked(head, size, pool_t, r, meta[END])
        x = bits[row + w]
    return int(meta[B0] + (w << 6)) + _low_bit(x)


@jit_inline
def q_next_free(
    bits: Bits, meta: IntArray, head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """First step ``>= t`` at which ``r`` is available, as ``next_free``."""
    if t < meta[LO] or t >= meta[END]:
        return _far_next_free(head, size, pool_t, r, t)
    nw = meta[NW]
    p = t - meta[B0]
    w = p >> 6
    row = r * nw
    x = ~bits[row + w] & (_ALL << np.uint64(p & 63))
    while x == 0:  # (runs of 64 blocked steps and more are rare: word by word)
        w += 1
        if w >= nw:
            return _far_next_free(head, size, pool_t, r, meta[END])
        x = ~bits[row + w]
    return int(meta[B0] + (w << 6)) + _low_bit(x)


@jit_inline
def q_prev_blocked(
    bits: Bits, meta: IntArray, head: IntArray, size: IntArray, pool_t: Pool, r: int, t: int
) -> int:  # pragma: no cover - compiled
    """Last step ``< t`` at which ``r`` is blocked (``-BIG`` if none), as ``prev_blocked``."""
    lo = meta[LO]
    if t - 1 < lo or t - 1 >= meta[END]:
        return _far_prev_blocked(head, size, pool_t, r, t)
    b0 = meta[B0]
    p = t - 1 - b0
    w = p >> 6
    w_lo = (lo - b0) >> 6
    keep_lo = _ALL << np.uint64((lo - b0) & 63)  # the bits before lo are not kept
    row = r * meta[NW]
    x = bits[row + w] & (_ALL >> np.uint64(63 - (p & 63)))
    if w == w_lo:
        x &= keep_lo
    elif x == 0:  # the last word before with a bit set, from the summary
        w = _prev_word(bits, meta, r, w - 1, w_lo)
        if w < 0:
            return _far_prev_blocked(head, size, pool_t, r, lo)
        x = bits[row + w]
        if w == w_lo:
            x &= keep_lo
    if x == 0:
        return _far_prev_blocked(head, size, pool_t, r, lo)
    return int(b0 + (w << 6)) + 63 - _leading(x)


@jit_inline
def q_interval_at(
    bits: Bits,
    meta: IntArray,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    r: int,
    t: int,
) -> tuple[int, int]:  # pragma: no cover - compiled
    """``(w_end, iid)`` of ``r`` at ``t``, as :func:`skylanes.airspace._blockstore.interval_at`."""
    before = q_prev_blocked(bits, meta, head, size, pool_t, r, t)
    if q_blocked(bits, meta, head, size, pool_t, pool_c, r, t):
        if before == t - 1:
            return t, -(t + 2)
        return t, before + 1
    return q_next_blocked(bits, meta, head, size, pool_t, r, t), before + 1


@jit_inline
def _set_steps(
    bits: Bits, meta: IntArray, r: int, first: int, last: int
) -> None:  # pragma: no cover
    """Set the bits of row ``r`` for the steps ``[first, last]`` (inside the window)."""
    b0, nw, sw, summary = meta[B0], meta[NW], meta[SW], meta[SUM]
    p, q = first - b0, last - b0
    w0, w1 = p >> 6, q >> 6
    for w in range(w0, w1 + 1):
        word = _ALL
        if w == w0:
            word &= _ALL << np.uint64(p & 63)
        if w == w1:
            word &= _ALL >> np.uint64(63 - (q & 63))
        bits[r * nw + w] |= word
        bits[summary + r * sw + (w >> 6)] |= _ONE << np.uint64(w & 63)


@jit_inline
def _clear_steps(
    bits: Bits, meta: IntArray, r: int, first: int, last: int
) -> None:  # pragma: no cover
    """Clear the bits of row ``r`` for the steps ``[first, last]`` (inside the window)."""
    b0, nw, sw, summary = meta[B0], meta[NW], meta[SW], meta[SUM]
    p, q = first - b0, last - b0
    w0, w1 = p >> 6, q >> 6
    for w in range(w0, w1 + 1):
        word = _ALL
        if w == w0:
            word &= _ALL << np.uint64(p & 63)
        if w == w1:
            word &= _ALL >> np.uint64(63 - (q & 63))
        bits[r * nw + w] &= ~word
        if bits[r * nw + w] == 0:
            bits[summary + r * sw + (w >> 6)] &= ~(_ONE << np.uint64(w & 63))


@jit
def fill(
    bits: Bits,
    meta: IntArray,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    first: int,
    stop: int,
) -> None:  # pragma: no cover - compiled
    """Set the bits of every blocked step of ``[first, stop)`` (inside the window)."""
    bits, meta = borrowed(bits), borrowed(meta)
    head, size, pool_t, pool_c = borrowed(head), borrowed(size), borrowed(pool_t), borrowed(pool_c)
    for r in range(head.shape[0]):
        i = lower_bound(head, size, pool_t, r, first)
        end = head[r] + size[r]
        if i < end and is_run_end(pool_t, i, end):
            i -= 1  # a run across first
        while i < end and pool_t[i] < stop:
            lo, hi, width = piece_at(pool_t, i, end)
            if pool_c[i] > 0:
                _set_steps(bits, meta, r, max(lo, first), min(hi, stop - 1))
            i += width


@jit_inline
def _refresh_steps(
    bits: Bits,
    meta: IntArray,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    c: int,
    first: int,
    last: int,
    delta: int,
) -> None:  # pragma: no cover - compiled
    """Bring row ``c`` up to date over ``[first, last]`` after its list changed there.

    An allocation (``delta > 0``) sets every bit; a release clears the gaps between the
    pieces left in the list.
    """
    if delta > 0:
        _set_steps(bits, meta, c, first, last)
        return
    end = head[c] + size[c]
    cur = first
    i = lower_bound(head, size, pool_t, c, first)
    if i < end and is_run_end(pool_t, i, end):
        cur = pool_t[i] + 1
        i += 2
    while cur <= last:
        if i < end and pool_t[i] <= last:
            p_lo, p_hi, width = piece_at(pool_t, i, end)
            if p_lo > cur:
                _clear_steps(bits, meta, c, cur, p_lo - 1)
            cur = p_hi + 1
            i += width
        else:
            _clear_steps(bits, meta, c, cur, last)
            break


@jit
def update(
    bits: Bits,
    meta: IntArray,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    conf_ptr: IntArray,
    conf_idx: Int32Array,
    times: IntArray,
    resources: IntArray,
    delta: int,
) -> None:  # pragma: no cover - compiled
    """Bring the bits of an allocation's (``delta > 0``) or release's steps up to date.

    Called after the lists changed: an allocation sets the bits of every resource that
    conflicts with one it uses; a release clears those whose count fell to zero. A long
    hold (:data:`~skylanes.airspace._blockstore.RUN_MIN` steps or more) is set word by
    word, and a release of one clears the gaps between the pieces left in each list. The
    summary follows (a word's bit is set while the word is not zero).
    """
    bits, meta = borrowed(bits), borrowed(meta)
    head, size, pool_t, pool_c = borrowed(head), borrowed(size), borrowed(pool_t), borrowed(pool_c)
    conf_ptr, conf_idx = borrowed(conf_ptr), borrowed(conf_idx)
    times, resources = borrowed(times), borrowed(resources)
    nw, b0, lo, stop = meta[NW], meta[B0], meta[LO], meta[END]
    sw, summary = meta[SW], meta[SUM]
    n = times.shape[0]
    k = 0
    while k < n:
        s = resources[k]
        m = group_end(times, resources, k)
        if m - k + 1 >= RUN_MIN:
            first, last = max(times[k], lo), min(times[m], stop - 1)
            k = m + 1
            if first > last:
                continue
            for j in range(conf_ptr[s], conf_ptr[s + 1]):
                c = conf_idx[j]
                _refresh_steps(bits, meta, head, size, pool_t, c, first, last, delta)
            continue
        for q in range(k, m + 1):
            t = times[q]
            if t < lo or t >= stop:
                continue
            p = t - b0
            word, bit = p >> 6, _ONE << np.uint64(p & 63)
            sbit = _ONE << np.uint64(word & 63)
            for j in range(conf_ptr[s], conf_ptr[s + 1]):
                c = conf_idx[j]
                if delta > 0:
                    bits[c * nw + word] |= bit
                    bits[summary + c * sw + (word >> 6)] |= sbit
                elif count_at(head, size, pool_t, pool_c, c, t) == 0:
                    bits[c * nw + word] &= ~bit
                    if bits[c * nw + word] == 0:
                        bits[summary + c * sw + (word >> 6)] &= ~sbit
        k = m + 1


@jit
def update_ranges(
    bits: Bits,
    meta: IntArray,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    rows: IntArray,
    first: int,
    last: int,
    delta: int,
) -> None:  # pragma: no cover - compiled
    """Bring the rows ``rows`` up to date over ``[first, last]`` after a zone's change.

    Called after the lists changed (:meth:`~skylanes.airspace._blockstore.BlockStore.add_ranges`):
    a zone sets the bits of its rows over its window; lifting it clears the gaps between
    the pieces left in each list.
    """
    bits, meta = borrowed(bits), borrowed(meta)
    head, size, pool_t, rows = borrowed(head), borrowed(size), borrowed(pool_t), borrowed(rows)
    first, last = max(first, meta[LO]), min(last, meta[END] - 1)
    if first > last:
        return
    for k in range(rows.shape[0]):
        _refresh_steps(bits, meta, head, size, pool_t, rows[k], first, last, delta)


@jit
def shift(bits: Bits, meta: IntArray, gone: int) -> None:  # pragma: no cover - compiled
    """Move every row ``gone`` words to the left, in place, zeroing the words freed.

    The summary is made again from the words.
    """
    bits, meta = borrowed(bits), borrowed(meta)
    words, sw, summary = meta[NW], meta[SW], meta[SUM]
    for r in range(summary // words):
        row = r * words
        for w in range(words - gone):
            bits[row + w] = bits[row + w + gone]
        for w in range(words - gone, words):
            bits[row + w] = 0
        for s in range(sw):
            bits[summary + r * sw + s] = 0
        for w in range(words - gone):
            if bits[row + w] != 0:
                bits[summary + r * sw + (w >> 6)] |= _ONE << np.uint64(w & 63)


def _zeroed_words(n: int) -> Bits:
    """``n`` zeroed words, on huge pages where the system gives them, committed now.

    Fresh pages are dear on a virtual machine, huge pages or not, once the process holds
    the hop table. A bitmap left to fault lazily makes the first allocations pay for a
    page of each row they touch, which shows in the first tenth of
    ``benchmarks/bench_service.py``'s open loop; the pages are written here instead, once.
    """
    words = _reserve(2 * n, 2 * n).view(np.uint64)[:n]
    words[:] = 0  # (touches every page)
    return words


class Bitmap:
    """The bits of one block store over a window of steps (see the module's docstring).

    Parameters
    ----------
    n_resources
        Rows.
    lo
        The airspace's ``now``: the first step whose bits are kept.
    steps
        Steps the window covers at least; at most what :data:`MAX_BYTES` allows.
    """

    def __init__(self, n_resources: int, lo: int, steps: int) -> None:
        self.n = n_resources
        max_words = max(1, min(MAX_BYTES // (8 * max(n_resources, 1)), MAX_STEPS // 64))
        words = min(max(1, -(-steps // 64)), max_words)
        b0 = lo - lo % 64
        self.max_words = max_words
        summary_words = -(-words // 64)
        # the rows, then their summaries: bit w of a row's summary says whether word w of
        # the row has a bit set (the scans for the next or last blocked step jump by it)
        self.bits = _zeroed_words(n_resources * (words + summary_words))
        self.meta = np.array(
            [b0, words, lo, b0 + 64 * words, summary_words, n_resources * words], dtype=np.int64
        )

    @classmethod
    def build(cls, store: BlockStore, *, min_steps: int | None = None) -> Bitmap:
        """A bitmap of ``store`` from ``store.now``, ``min_steps`` long at least.

        ``min_steps`` is :data:`MIN_STEPS` by default.

        The window is doubled while the last blocked step lies past it but within twice
        its length (as :meth:`add` grows it).
        """
        lo = store.now
        last = store.last_step()
        steps = max(1, MIN_STEPS if min_steps is None else min_steps)
        b0 = lo - lo % 64
        while b0 + steps <= last < b0 + 2 * steps and steps < MAX_STEPS:
            steps *= 2
        bitmap = cls(store.n, lo, steps)
        bitmap._fill(store, lo, bitmap.end)
        return bitmap

    def copy(self) -> Bitmap:
        """An independent copy (the same window and bits)."""
        other = object.__new__(Bitmap)
        other.__dict__.update(self.__dict__)
        other.bits = self.bits.copy()
        other.meta = self.meta.copy()
        return other

    @property
    def end(self) -> int:
        """The first step after the window."""
        return int(self.meta[END])

    def _fill(self, store: BlockStore, first: int, stop: int) -> None:
        fill(self.bits, self.meta, store.head, store.size, store.pool_t, store.pool_c, first, stop)

    def add(
        self,
        store: BlockStore,
        conf_ptr: IntArray,
        conf_idx: Int32Array,
        times: IntArray,
        resources: IntArray,
        delta: int,
    ) -> Bitmap:
        """Follow a change the lists have just made; returns the bitmap to use from now.

        An allocation that ends past the window, but within twice its length, gives a
        bitmap twice as long (built from the lists), while that stays within
        :data:`MAX_BYTES` and :data:`MAX_STEPS`. Steps farther ahead are left to the lists.
        """
        times, resources = frozen(times), frozen(resources)  # (one type: see frozen)
        last = int(times.max()) if delta > 0 and times.size else -BIG
        if last >= self.end:
            words = int(self.meta[NW])
            b0 = int(self.meta[B0])
            if words < self.max_words and last < b0 + 2 * 64 * words:
                lo = int(self.meta[LO])
                bigger = Bitmap(self.n, lo, 2 * 64 * words + b0 - (lo - lo % 64))
                bigger._fill(store, lo, bigger.end)
                return bigger
        update(
            self.bits,
            self.meta,
            store.head,
            store.size,
            store.pool_t,
            store.pool_c,
            conf_ptr,
            conf_idx,
            times,
            resources,
            delta,
        )
        return self

    def add_ranges(
        self, store: BlockStore, rows: IntArray, first: int, last: int, delta: int
    ) -> None:
        """Follow a zone's change of the lists (:func:`update_ranges`)."""
        update_ranges(
            self.bits, self.meta, store.head, store.size, store.pool_t, rows, first, last, delta
        )

    def advance(self, store: BlockStore, now: int) -> None:
        """``now`` moved on: drop the bits before it, shifting rows once a quarter is past."""
        meta = self.meta
        meta[LO] = max(int(meta[LO]), now)
        words = int(meta[NW])
        gone = (int(meta[LO]) - int(meta[B0])) >> 6  # whole words before lo
        if gone < max(1, words // 4):
            return
        shift(self.bits, self.meta, min(gone, words))
        old_end = int(meta[END])
        meta[B0] += 64 * gone
        meta[END] = meta[B0] + 64 * words
        self._fill(store, max(old_end, int(meta[LO])), int(meta[END]))
