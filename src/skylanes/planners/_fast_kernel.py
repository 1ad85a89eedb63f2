"""The compiled search of the ``fast`` planner (see :mod:`skylanes.planners.fast`).

A label-setting search over labels ``(layer, vertex, arrival time, refs)`` in one bucket
queue ordered by time (last in, first out within a key), across all waypoint-group layers
at once. ``refs`` hold, for every open ``MaxFlight`` constraint, the time its clock
started (``BIG`` when not open), and a label is dominated by an earlier one at the same
vertex, layer and hover interval whose refs are all at least as late. Hover intervals are
the maximal runs of steps where the vertex's hover point is free (``reserved``) or the
whole timeline (``free``): within one, an earlier arrival can wait for any later one.

The airspace is read through its occupancy bitmap (:mod:`skylanes.airspace._bitmap`), which
falls back to the block lists outside its window: the same answers as the lists, from a
word or two instead of a binary search.

**What the search takes.** :func:`search` takes six bundles (named tuples, which numba
passes as one value each): :class:`Graph` (the unit graph's out-edges), :class:`Air` (the
airspace's block lists, its bitmap and its hover policy, and the lists a search with the
zones disregarded reads for the zones' resources), :class:`Request` (the request,
encoded by :func:`skylanes.planners.fast._encode`), :class:`Bounds` (the A* bounds of
:func:`lower_bounds`), :class:`Options` (the search's time window and switches) and
:class:`Scratch` (the buffers a caller keeps between searches). Its steps are small
helpers inlined into it (``jit_inline``): :func:`_seed` makes the labels of the start
group, then each label taken from the queue is settled (:func:`_settle`), may take off by
the start group's deadline (:func:`_take_off_by_deadline`), claims the next group where it
stands (:func:`_claims`) and moves along the out-edges (:func:`_moves`).

**The label table.** Every label is a row of one ``int64`` table; its columns are named
by the constants ``LAY .. REF`` (``docs/kernels.md`` shows a table of a worked example):

========  ==============================================================================
``LAY``   layer: how many groups are claimed, less one
``VER``   vertex
``TIM``   the step at which the label is at ``VER``
``PAR``   the label it was made from (``NONE`` for a seed)
``KIND``  how it was made: ``START``, ``GROUND``, ``MOVE`` or ``CLAIM`` (below)
``DEP``   a move's departure step, a claim's claim step, a seed's ``t_s``
``GND``   1 when the dwell of a claim (or of the start) is on the ground, else 0
``IVAL``  the id of the label's hover interval (written when it is settled)
``NBAG``  the next older settled label of its layer and vertex (``NONE``: none)
``NQ``    the next label of its queue key (each key's labels form a stack)
``WEND``  the end of its hover interval, the last step it can leave at plus one
``REF``   the first of one column per ``MaxFlight``: the step its clock started
========  ==============================================================================

**The sentinels.** ``NONE`` (-1): no label (``PAR`` of a seed, the end of a ``NBAG`` or
``NQ`` chain, an empty queue key or bag). ``BIG`` (``1 << 60``, from the block store):
"never" (a free run that never ends, a clock that is not running, a bound beyond reach).
An ``IVAL`` is the first step of the free run of ``h(VER)`` (``-BIG + 1`` when it has been
free forever, as :func:`~skylanes.airspace._bitmap.q_interval_at` numbers them),
``FREE_ID`` (0) under hover ``free`` (one interval: the whole timeline) or ``GROUND_ID``
(``-(1 << 61)``, below every step) for a seed on the ground. ``UNSET`` (``-(1 << 62)``)
is the ``WEND`` of a label whose hover interval is found when it leaves the queue. The
statuses are ``FOUND .. LIMIT``; ``CUT_BY_CONSTRAINT`` and ``CUT_BY_HORIZON`` are the bits
of why labels were cut, which decide the status when nothing is found.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from skylanes._numba import borrowed, cached, jit, jit_inline
from skylanes.airspace._bitmap import (
    Bits,
    fill,
    q_blocked,
    q_interval_at,
    q_next_blocked,
    q_next_free,
)
from skylanes.airspace._blockstore import (
    BIG,
    Pool,
    apply,
    count_at,
    interval_at,
    next_blocked,
    next_free,
)
from skylanes.graph.hops import HOP_UNREACHABLE

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

# -- the kinds of label (column KIND) ---------------------------------------------------
START = 0  # a seed in the air at t_s (paper semantics)
GROUND = 1  # a seed on the ground at the start (skylanes semantics): it takes off later
MOVE = 2  # made along one unit edge
CLAIM = 3  # claims the next group at its vertex (and dwells there)

# -- the statuses of a search (the first item search returns) ---------------------------
FOUND = 0  # the goal label is the earliest claim of the last group
NO_PATH = 1  # the queue ran empty, nothing was cut
HORIZON = 2  # the queue ran empty, and the horizon (t_end) cut a label
CONSTRAINT = 3  # the queue ran empty, and a constraint (deadline, MaxFlight) cut a label
LIMIT = 4  # the search made max_labels labels

# -- why labels were cut (bits of the flags that decide a status other than FOUND) -------
CUT_BY_CONSTRAINT = 1
CUT_BY_HORIZON = 2

# -- the sentinels ------------------------------------------------------------------------
NONE = -1  # no label: PAR of a seed, the end of an NBAG or NQ chain, an empty key or bag
GROUND_ID = -(1 << 61)  # IVAL of a seed on the ground (below every step: its own interval)
FREE_ID = 0  # IVAL under hover "free": one hover interval, the whole timeline
UNSET = -(1 << 62)
"""``WEND`` of a label whose hover interval is found when it comes out of the queue."""
UNREACHABLE = HOP_UNREACHABLE  # an entry of the hop table: no path

# -- the columns of the label table (see the module docstring) --------------------------
LAY, VER, TIM, PAR, KIND, DEP, GND, IVAL, NBAG, NQ, WEND, REF = range(12)

TABLE_START = 1024
"""Rows of the label table :func:`search` makes when the caller's scratch has none."""


class Graph(NamedTuple):
    """The unit graph as the search reads it (:class:`skylanes.graph.unit.UnitGraph`)."""

    out_ptr: IntArray
    """The out-edges of vertex ``v`` are ``out_edge[out_ptr[v] : out_ptr[v + 1]]``."""
    out_edge: IntArray
    """Edge ids, by source vertex."""
    edge_dst: IntArray
    """The vertex each edge leads to."""
    n_edges: int
    """Unit edges: the hover point of vertex ``v`` is resource ``n_edges + v``."""
    n_vertices: int
    """Unit vertices."""


class Air(NamedTuple):
    """The airspace as the search reads it: block lists, bitmap and hover policy."""

    head: IntArray
    """Where each resource's list starts in the pools (:mod:`skylanes.airspace._blockstore`)."""
    size: IntArray
    """The length of each resource's list."""
    pool_t: Pool
    """The steps of the lists' entries."""
    pool_c: Pool
    """The counts of the lists' entries."""
    bits: Bits
    """The occupancy bitmap's words (:class:`skylanes.airspace._bitmap.Bitmap`)."""
    meta: IntArray
    """The bitmap's window."""
    reserved: bool
    """Whether hovering needs the hover point (hover ``reserved``)."""
    zone_free: bool
    """Whether the zones are disregarded: then the resources of ``zmap`` are read from the
    lists ``zhead .. zpool_c`` (theirs without the zones), the others as always."""
    zmap: IntArray
    """With ``zone_free``: each resource's row in the zone-free lists, -1 for a resource
    no zone blocks (empty otherwise)."""
    zhead: IntArray
    """The zone-free lists (:meth:`skylanes.airspace.CompiledAirspace.zone_free_lists`)."""
    zsize: IntArray
    """Their lengths."""
    zpool_t: Pool
    """Their steps."""
    zpool_c: Pool
    """Their counts."""


class Request(NamedTuple):
    """A request encoded as arrays (:func:`skylanes.planners.fast._encode`)."""

    group_ptr: IntArray
    """Group ``g`` is ``group_v[group_ptr[g] : group_ptr[g + 1]]``."""
    group_v: IntArray
    """The groups' vertices, one group after the other, without repeats."""
    dwell_steps: IntArray
    """The steps of dwell at each group."""
    dwell_ground: BoolArray
    """Whether each group's dwell is on the ground."""
    mf_start: IntArray
    """The group at which each ``MaxFlight`` clock starts."""
    mf_end: IntArray
    """The group at which it ends."""
    mf_steps: IntArray
    """Its budget in steps."""
    deadline: IntArray
    """The last step to claim each group at (``BIG``: none)."""


class Bounds(NamedTuple):
    """The bounds of a request on the idle graph, ``(k, V)`` each (:func:`lower_bounds`)."""

    hlb: IntArray
    """Steps from ``v`` in layer ``g`` to the last group, at least: the queue's A* bound."""
    hnext: IntArray
    """Steps from ``v`` in layer ``g`` to the next group, at least: for pruning."""


class Options(NamedTuple):
    """The window and the switches of one search."""

    t_s: int
    """The request's earliest departure."""
    t_end: int
    """The last step a label may be at."""
    skylanes: bool
    """``skylanes`` semantics (else ``paper``)."""
    pareto: bool
    """Pareto labels over the clocks (else greedy)."""
    max_labels: int
    """The labels after which the search stops (status ``LIMIT``)."""


class Scratch(NamedTuple):
    """The buffers a caller keeps between searches."""

    bag_head: IntArray
    """``(k * V,)`` of ``NONE``: the newest settled label of each cell, left as found."""
    table: IntArray
    """``(rows, REF + max(m, 1))``: the label table to fill (grown when full)."""


class _Work(NamedTuple):
    """Views of what one search makes for itself (owned by :func:`search`)."""

    q_head: IntArray
    """The newest label of each queue key, from ``t_s`` (``NONE``: empty)."""
    cur: IntArray
    """The refs of a label being made."""
    mine: IntArray
    """The refs of the label taken from the queue."""
    starts: BoolArray
    """Whether a ``MaxFlight`` clock starts at each group."""
    later_deadline: IntArray
    """The least deadline of the groups after each group."""


@jit
def lower_bounds(
    out_ptr: IntArray,
    out_edge: IntArray,
    edge_dst: IntArray,
    group_ptr: IntArray,
    group_v: IntArray,
    dwell_steps: IntArray,
    limit: int,
    chain: bool,  # noqa: FBT001
) -> IntArray:  # pragma: no cover - compiled
    """``h[g, v]``: idle-graph steps from ``v`` in layer ``g`` to the last group, at least.

    With ``chain=False``: to the next group only (``h[g, v]`` to group ``g + 1``).

    Multi-source breadth-first search backwards from each group (the unit graph holds every
    edge in both directions), the sources starting at their own bound; ``BIG`` where the
    last group is out of reach or beyond ``limit``.
    """
    k = group_ptr.shape[0] - 1
    n = out_ptr.shape[0] - 1
    h = np.full((k, n), BIG, dtype=np.int64)
    for j in range(group_ptr[k - 1], group_ptr[k]):
        h[k - 1, group_v[j]] = 0
    queue = np.empty(n, dtype=np.int64)
    for g in range(k - 2, -1, -1):
        # sources: the vertices of group g + 1, at dwell + their own bound, sorted
        ns = group_ptr[g + 2] - group_ptr[g + 1]
        src = np.empty(ns, dtype=np.int64)
        off = np.empty(ns, dtype=np.int64)
        for i in range(ns):
            u = group_v[group_ptr[g + 1] + i]
            src[i] = u
            off[i] = (h[g + 1, u] + (dwell_steps[g + 1] if g + 1 < k - 1 else 0)) if chain else 0
        order = np.argsort(off, kind="mergesort")
        dist = h[g]
        head, tail, nxt = 0, 0, 0
        while True:
            take_src = nxt < ns and (head == tail or off[order[nxt]] <= dist[queue[head]])
            if take_src:
                u = src[order[nxt]]
                du = off[order[nxt]]
                nxt += 1
                if du >= limit or du >= dist[u]:
                    continue
                dist[u] = du
                queue[tail % n] = u
                tail += 1
                continue
            if head == tail:
                break
            v = queue[head % n]
            head += 1
            dv = dist[v]
            if dv + 1 > limit:
                continue
            for jj in range(out_ptr[v], out_ptr[v + 1]):
                u = edge_dst[out_edge[jj]]
                if dist[u] > dv + 1:
                    dist[u] = dv + 1
                    queue[tail % n] = u
                    tail += 1
    return h


@jit
def lower_bounds_from_table(
    hops: npt.NDArray[np.uint16],
    group_ptr: IntArray,
    group_v: IntArray,
    dwell_steps: IntArray,
    limit: int,
    chain: bool,  # noqa: FBT001
) -> IntArray:  # pragma: no cover - compiled
    """:func:`lower_bounds` from an all-pairs hop table (:func:`skylanes.graph.hops.hop_table`).

    The same values: ``h[g, v]`` is the least ``offset(u) + hops[u, v]`` over the vertices
    ``u`` of group ``g + 1`` (offset as in :func:`lower_bounds`), where that is at most
    ``limit``; ``BIG`` elsewhere. A pass over a few table rows instead of a search (one
    half of :func:`lower_bounds_pair_from_table`).
    """
    if chain:
        return lower_bounds_pair_from_table(hops, group_ptr, group_v, dwell_steps, limit, 0)[0]
    return lower_bounds_pair_from_table(hops, group_ptr, group_v, dwell_steps, 0, limit)[1]


@jit
def lower_bounds_pair_from_table(
    hops: npt.NDArray[np.uint16],
    group_ptr: IntArray,
    group_v: IntArray,
    dwell_steps: IntArray,
    limit_chain: int,
    limit_next: int,
) -> tuple[IntArray, IntArray]:  # pragma: no cover - compiled
    """Both bounds of a request in one pass over the table rows.

    ``h[g, v]`` as :func:`lower_bounds` with ``chain=True`` up to ``limit_chain``, and
    ``nxt[g, v]`` with ``chain=False`` up to ``limit_next`` (a limit of 0 leaves that
    bound at ``BIG`` beyond the last group; the tests check both against the searches).
    """
    k = group_ptr.shape[0] - 1
    n = hops.shape[0]
    h = np.full((k, n), BIG, dtype=np.int64)
    nxt = np.full((k, n), BIG, dtype=np.int64)
    for j in range(group_ptr[k - 1], group_ptr[k]):
        h[k - 1, group_v[j]] = 0
        nxt[k - 1, group_v[j]] = 0
    for g in range(k - 2, -1, -1):
        row, row_n = h[g], nxt[g]
        for i in range(group_ptr[g + 1], group_ptr[g + 2]):
            u = group_v[i]
            off = h[g + 1, u] + (dwell_steps[g + 1] if g + 1 < k - 1 else 0)
            chain_ok = off < limit_chain
            next_ok = limit_next > 0
            if not chain_ok and not next_ok:
                continue
            src = hops[u]
            for v in range(n):
                d = np.int64(src[v])
                if d == UNREACHABLE:
                    continue
                if chain_ok:
                    val = off + d
                    if val <= limit_chain and val < row[v]:
                        row[v] = val
                if next_ok and d <= limit_next and d < row_n[v]:
                    row_n[v] = d
    return h, nxt


# ---------------------------------------------------------------------------------------
# The search's helpers, inlined into it. The arrays they are given are views that hold no
# reference (skylanes._numba.borrowed): an inlined helper binds its arguments at every
# call, and each binding of a counted array costs two atomic instructions.


@jit_inline
def _borrow_graph(graph: Graph) -> Graph:  # pragma: no cover - compiled
    """``graph`` with its arrays as views without reference counts."""
    return Graph(
        borrowed(graph.out_ptr),
        borrowed(graph.out_edge),
        borrowed(graph.edge_dst),
        graph.n_edges,
        graph.n_vertices,
    )


@jit_inline
def _borrow_air(air: Air) -> Air:  # pragma: no cover - compiled
    """``air`` with its arrays as views without reference counts."""
    return Air(
        borrowed(air.head),
        borrowed(air.size),
        borrowed(air.pool_t),
        borrowed(air.pool_c),
        borrowed(air.bits),
        borrowed(air.meta),
        air.reserved,
        air.zone_free,
        borrowed(air.zmap),
        borrowed(air.zhead),
        borrowed(air.zsize),
        borrowed(air.zpool_t),
        borrowed(air.zpool_c),
    )


@jit_inline
def _borrow_request(req: Request) -> Request:  # pragma: no cover - compiled
    """``req`` with its arrays as views without reference counts."""
    return Request(
        borrowed(req.group_ptr),
        borrowed(req.group_v),
        borrowed(req.dwell_steps),
        borrowed(req.dwell_ground),
        borrowed(req.mf_start),
        borrowed(req.mf_end),
        borrowed(req.mf_steps),
        borrowed(req.deadline),
    )


# The lookups of a zone-free search in the zone-free lists (Air.zmap): compiled apart and
# called, as the bitmap's own fallbacks to the lists are (only a search that explains a
# rejection takes them)
@jit
def _zf_blocked(air: Air, z: int, t: int) -> bool:  # pragma: no cover - compiled
    return count_at(air.zhead, air.zsize, air.zpool_t, air.zpool_c, z, t) > 0


@jit
def _zf_next_blocked(air: Air, z: int, t: int) -> int:  # pragma: no cover - compiled
    return next_blocked(air.zhead, air.zsize, air.zpool_t, z, t)


@jit
def _zf_next_free(air: Air, z: int, t: int) -> int:  # pragma: no cover - compiled
    return next_free(air.zhead, air.zsize, air.zpool_t, z, t)


@jit
def _zf_interval(air: Air, z: int, t: int) -> tuple[int, int]:  # pragma: no cover - compiled
    return interval_at(air.zhead, air.zsize, air.zpool_t, z, t)


@jit_inline
def _blocked(air: Air, r: int, t: int) -> bool:  # pragma: no cover - compiled
    """Whether resource ``r`` is blocked at step ``t``."""
    if air.zone_free and air.zmap[r] >= 0:
        return _zf_blocked(air, air.zmap[r], t)
    return q_blocked(air.bits, air.meta, air.head, air.size, air.pool_t, air.pool_c, r, t)


@jit_inline
def _next_blocked(air: Air, r: int, t: int) -> int:  # pragma: no cover - compiled
    """The first step ``>= t`` at which ``r`` is blocked (``BIG``: never)."""
    if air.zone_free and air.zmap[r] >= 0:
        return _zf_next_blocked(air, air.zmap[r], t)
    return q_next_blocked(air.bits, air.meta, air.head, air.size, air.pool_t, r, t)


@jit_inline
def _next_free(air: Air, r: int, t: int) -> int:  # pragma: no cover - compiled
    """The first step ``>= t`` at which ``r`` is free."""
    if air.zone_free and air.zmap[r] >= 0:
        return _zf_next_free(air, air.zmap[r], t)
    return q_next_free(air.bits, air.meta, air.head, air.size, air.pool_t, r, t)


@jit_inline
def _interval(air: Air, r: int, t: int) -> tuple[int, int]:  # pragma: no cover - compiled
    """``(end, id)`` of the free run of ``r`` around ``t`` (see ``q_interval_at``)."""
    if air.zone_free and air.zmap[r] >= 0:
        return _zf_interval(air, air.zmap[r], t)
    return q_interval_at(air.bits, air.meta, air.head, air.size, air.pool_t, air.pool_c, r, t)


@jit
def _interval_called(air: Air, r: int, t: int) -> tuple[int, int]:  # pragma: no cover - compiled
    """:func:`_interval` compiled apart and called, not inlined.

    For :func:`_settle`, which looks up the hover interval only of the labels made without
    one (seeds, claims, take-offs by a deadline): few against the moves, whose lookup
    (:func:`_moves`) stays inlined. One copy of the lookup less in the search to compile.
    """
    return _interval(air, r, t)


@jit
def _grow(table: IntArray) -> IntArray:  # pragma: no cover - compiled
    """``table`` copied into one twice as long.

    Compiled apart and called (not inlined): it runs when the table is full, which is
    rare, and is called from five places, which would each get a copy of it.
    """
    out = np.empty((2 * table.shape[0], table.shape[1]), dtype=np.int64)
    for i in range(table.shape[0]):  # (a loop: a slice assignment compiles its error text)
        for c in range(table.shape[1]):
            out[i, c] = table[i, c]
    return out


@jit_inline
def _new_label(
    table: IntArray,
    n: int,
    q_head: IntArray,
    t_s: int,
    layer: int,
    v: int,
    t: int,
    parent: int,
    kind: int,
    dep: int,
    ground: int,
    refs: IntArray,
    f: int,
) -> None:  # pragma: no cover - compiled
    """Write label ``n`` and push it on the stack of key ``f``.

    The caller makes room first (a full table is copied into one twice as long by
    :func:`_grow`). Each key's labels form a stack (last in, first out) linked through
    ``NQ``.
    """
    table[n, LAY], table[n, VER], table[n, TIM], table[n, PAR] = layer, v, t, parent
    table[n, KIND], table[n, DEP], table[n, GND] = kind, dep, ground
    table[n, WEND] = UNSET
    for c in range(refs.shape[0]):
        table[n, REF + c] = refs[c]
    slot = f - t_s
    table[n, NQ] = q_head[slot]
    q_head[slot] = n


@jit_inline
def _load_refs(table: IntArray, lab: int, refs: IntArray) -> None:  # pragma: no cover - compiled
    """Copy the clocks of label ``lab`` into ``refs``."""
    for c in range(refs.shape[0]):
        refs[c] = table[lab, REF + c]


@jit_inline
def _start_first_clocks(
    req: Request, refs: IntArray, t: int
) -> None:  # pragma: no cover - compiled
    """Start at ``t`` the clocks that start at the start group (the take-off)."""
    for c in range(req.mf_start.shape[0]):
        if req.mf_start[c] == 0:
            refs[c] = t


@jit_inline
def _dominated(
    table: IntArray,
    b: int,
    iid: int,
    t: int,
    refs: IntArray,
    m: int,
    pareto: bool,  # noqa: FBT001
) -> bool:  # pragma: no cover - compiled
    """Whether a settled label of the same cell and hover interval dominates ``(t, refs)``.

    ``b`` is the cell's newest settled label: the bag, newest first, holds each interval's
    labels in one run, so only the current run is scanned. A label dominates if it is
    earlier (unless ``pareto``) or has every clock started at least as late.
    """
    while b >= 0 and table[b, IVAL] == iid:
        if not pareto and table[b, TIM] < t:
            return True
        better = True
        for c in range(m):
            if table[b, REF + c] < refs[c]:
                better = False
                break
        if better:
            return True
        b = table[b, NBAG]
    return False


@jit_inline
def _hopeless(
    g: int, v: int, t: int, refs: IntArray, req: Request, bounds: Bounds
) -> bool:  # pragma: no cover - compiled
    """Whether a layer-``g`` label at ``v`` at ``t`` must miss a constraint, idle speed."""
    k = req.group_ptr.shape[0] - 1
    hnext, hlb = bounds.hnext, bounds.hlb
    if g + 1 < k and hnext[g, v] < BIG and t + hnext[g, v] > req.deadline[g + 1]:
        return True  # (BIG only means "farther than every leg budget": no verdict here)
    for c in range(req.mf_start.shape[0]):
        if req.mf_start[c] <= g < req.mf_end[c]:
            # hnext is BIG beyond the largest leg budget: a verdict for legs only
            if req.mf_end[c] == g + 1 and (hnext[g, v] < BIG or req.mf_start[c] == g):
                need = t + hnext[g, v]
            elif req.mf_end[c] == k - 1:
                need = t + hlb[g, v]
            else:
                continue
            if need - refs[c] > req.mf_steps[c]:
                return True
    return False


@jit_inline
def _seed(
    req: Request, bounds: Bounds, opts: Options, work: _Work, table_own: IntArray
) -> tuple[IntArray, IntArray, int, int]:  # pragma: no cover - compiled
    """Label each vertex of the start group: ``(table owner, table, labels, cut flags)``."""
    table = borrowed(table_own)
    t_s, s0, cur = opts.t_s, req.dwell_steps[0], work.cur
    n, flags = 0, 0
    for j in range(req.group_ptr[0], req.group_ptr[1]):
        v = req.group_v[j]
        for c in range(cur.shape[0]):
            cur[c] = BIG
        _start_first_clocks(req, cur, t_s + s0 if opts.skylanes else t_s)
        if bounds.hlb[0, v] >= BIG:
            continue
        f = t_s + s0 + bounds.hlb[0, v]
        if f > opts.t_end:
            flags |= CUT_BY_HORIZON
            continue
        kd = GROUND if opts.skylanes else START
        gr = 1 if req.dwell_ground[0] else 0
        if n == table.shape[0]:
            table_own = _grow(table)
            table = borrowed(table_own)
        _new_label(table, n, work.q_head, t_s, 0, v, t_s + s0, NONE, kd, t_s, gr, cur, f)
        n += 1
    return table_own, table, n, flags


@jit_inline
def _settle(
    graph: Graph,
    air: Air,
    req: Request,
    opts: Options,
    work: _Work,
    bag_head: IntArray,
    table: IntArray,
    lab: int,
) -> tuple[bool, int]:  # pragma: no cover - compiled
    """Settle label ``lab`` unless dominated: ``(settled, end of its hover interval)``.

    Dominance is within (layer, vertex, hover interval). The labels of one cell come out in
    time order (the A* key is ``t`` plus a bound of the cell), so the bag, newest first,
    holds each interval's labels in one run: only the current run is scanned. (The seed on
    the ground, the oldest label of its cell, has an interval of its own.)
    """
    g, v, t = table[lab, LAY], table[lab, VER], table[lab, TIM]
    if table[lab, KIND] == GROUND:
        iid, w_end = GROUND_ID, opts.t_end
    elif table[lab, WEND] != UNSET:  # found when the label was made
        iid, w_end = table[lab, IVAL], table[lab, WEND]
    elif not air.reserved:
        iid, w_end = FREE_ID, BIG
    else:
        w_end, iid = _interval_called(air, graph.n_edges + v, t)
    cell = g * graph.n_vertices + v
    _load_refs(table, lab, work.mine)
    m = req.mf_start.shape[0]
    if _dominated(table, bag_head[cell], iid, t, work.mine, m, opts.pareto):
        return False, w_end
    table[lab, IVAL] = iid
    table[lab, NBAG] = bag_head[cell]
    bag_head[cell] = lab
    return True, w_end


@jit_inline
def _take_off_by_deadline(
    graph: Graph,
    air: Air,
    req: Request,
    bounds: Bounds,
    opts: Options,
    work: _Work,
    table_own: IntArray,
    n: int,
    lab: int,
) -> tuple[IntArray, IntArray, int, int]:  # pragma: no cover - compiled
    """A deadline on the start group: take off by it, hovering here if need be.

    The ground label ``lab`` departs (or claims) by ``tk`` at the latest; a later departure
    takes off at ``tk`` and hovers here: one hover step from ``tk`` (a label of its own),
    since taking off earlier only starts the clocks earlier and needs more hover steps.
    Returns ``(table owner, table, labels, cut flags)``.
    """
    table = borrowed(table_own)
    g, v = table[lab, LAY], table[lab, VER]
    tk = req.deadline[0] + req.dwell_steps[0]
    f = tk + 1 + bounds.hlb[g, v]
    flags = 0
    if f <= opts.t_end and not (air.reserved and _blocked(air, graph.n_edges + v, tk)):
        _load_refs(table, lab, work.cur)
        _start_first_clocks(req, work.cur, tk)
        if n == table.shape[0]:
            table_own = _grow(table)
            table = borrowed(table_own)
        _new_label(table, n, work.q_head, opts.t_s, g, v, tk + 1, lab, MOVE, tk, 0, work.cur, f)
        n += 1
    elif f > opts.t_end:
        flags |= CUT_BY_HORIZON
    return table_own, table, n, flags


@jit_inline
def _in_group(req: Request, g: int, v: int) -> bool:  # pragma: no cover - compiled
    """Whether vertex ``v`` is in group ``g``."""
    for j in range(req.group_ptr[g], req.group_ptr[g + 1]):  # noqa: SIM110 (a kernel)
        if req.group_v[j] == v:
            return True
    return False


@jit_inline
def _last_claim(
    t: int,
    s: int,
    w_end: int,
    t_end: int,
    grounded: bool,  # noqa: FBT001
    every: bool,  # noqa: FBT001
    reserved: bool,  # noqa: FBT001
    ground: bool,  # noqa: FBT001
) -> int:  # pragma: no cover - compiled
    """The last claim step of a label at ``t``, whose claim dwells ``s`` steps.

    ``t``, or later while hovering here before a ground dwell, or later on the ground; one
    claim per hover interval of its seed (``reserved``), each step with ``every``.
    """
    c_last = t
    if grounded:
        if reserved or every:
            c_last = t_end - s  # (free: the first claim can hover for any)
    elif every:
        if not reserved:
            c_last = t_end - s
        elif ground or s == 0:
            c_last = min(w_end, t_end - s)
        else:  # hovering through the dwell too
            c_last = min(w_end - s, t_end - s)
    elif reserved and ground and s > 0:
        c_last = min(w_end, t_end - s)
    return c_last


@jit_inline
def _claim_allowed(
    req: Request,
    table: IntArray,
    lab: int,
    g1: int,
    cl: int,
    grounded: bool,  # noqa: FBT001
) -> bool:  # pragma: no cover - compiled
    """Whether claiming group ``g1`` at ``cl`` from ``lab`` meets the constraints ending there."""
    ok = req.deadline[g1] >= cl and not (grounded and cl - req.dwell_steps[0] > req.deadline[0])
    for c in range(req.mf_start.shape[0]):
        ref = cl if grounded and req.mf_start[c] == 0 else table[lab, REF + c]
        if req.mf_end[c] == g1 and cl - ref > req.mf_steps[c]:
            ok = False
    return ok


@jit_inline
def _claim_refs(
    req: Request,
    opts: Options,
    refs: IntArray,
    g1: int,
    cl: int,
    s: int,
    grounded: bool,  # noqa: FBT001
) -> None:  # pragma: no cover - compiled
    """Turn the clocks in ``refs`` (the claimer's) into those of a claim of ``g1`` at ``cl``."""
    for c in range(req.mf_start.shape[0]):
        if grounded and req.mf_start[c] == 0:
            refs[c] = cl  # it leaves the start group by claiming here
        if req.mf_end[c] == g1:
            refs[c] = BIG
        elif req.mf_start[c] == g1:
            refs[c] = cl + s if opts.skylanes else cl


@jit
def _claims(
    graph: Graph,
    air: Air,
    req: Request,
    bounds: Bounds,
    opts: Options,
    work: _Work,
    table_own: IntArray,
    n: int,
    lab: int,
    w_end: int,
) -> tuple[IntArray, IntArray, int, int, int, int]:  # pragma: no cover - compiled
    """Claim the next group at the vertex of ``lab``, in its group.

    Returns ``(table owner, table, labels, goal, cut flags, least cut key)``: ``goal`` is
    the claim of the last group (``NONE``: none).

    Compiled apart and called (not inlined): it runs only for the labels at a vertex of
    the next group, few against the moves, and numba's compile time grows faster than
    the length of the function it compiles, so the search and this compile in less time
    apart than together. The helpers it calls are inlined into it.
    """
    table = borrowed(table_own)
    k = req.group_ptr.shape[0] - 1
    g1, v, t = table[lab, LAY] + 1, table[lab, VER], table[lab, TIM]
    h = graph.n_edges + v
    t_end, cur = opts.t_end, work.cur
    # still on the ground at the start: claiming here is the take-off, at this step or any
    # later one (on the ground until then)
    grounded = table[lab, KIND] == GROUND
    s = req.dwell_steps[g1] if g1 < k - 1 else 0
    ground = req.dwell_ground[g1] if g1 < k - 1 else False
    # with Pareto labels, a clock that starts here makes every later claim worth a label of
    # its own (a later start, a later arrival); a claim from the ground starts the start
    # group's clocks too
    every = opts.pareto and (work.starts[g1] or (grounded and work.starts[0]))
    c_last = _last_claim(t, s, w_end, t_end, grounded, every, air.reserved, ground)
    goal, flags, min_cut = NONE, 0, BIG
    tau = t + s
    while tau - s <= c_last:
        cl = tau - s
        if not _claim_allowed(req, table, lab, g1, cl, grounded):
            flags |= CUT_BY_CONSTRAINT
            min_cut = min(min_cut, tau + bounds.hlb[g1, v])
            break
        if not ground and s > 0 and air.reserved:
            # the dwell hovers: its steps need the hover point
            nb = cl
            if not _blocked(air, h, cl):
                nb = _next_blocked(air, h, cl)
            if nb < cl + s:
                if not grounded:
                    break  # (with ``every``, c_last keeps it in the interval)
                # from the ground: the next step the dwell fits
                tau = _next_free(air, h, nb) + s
                continue
        if tau > t_end:
            flags |= CUT_BY_HORIZON
            break
        f = tau + bounds.hlb[g1, v]
        if f > t_end:
            flags |= CUT_BY_HORIZON
            break
        _load_refs(table, lab, cur)
        _claim_refs(req, opts, cur, g1, cl, s, grounded)
        if g1 < k - 1 and _hopeless(g1, v, tau, cur, req, bounds):
            flags |= CUT_BY_CONSTRAINT
            min_cut = min(min_cut, tau + bounds.hlb[g1, v])
            break
        if n == table.shape[0]:
            table_own = _grow(table)
            table = borrowed(table_own)
        gnd = 1 if ground else 0
        _new_label(table, n, work.q_head, opts.t_s, g1, v, tau, lab, CLAIM, cl, gnd, cur, f)
        if g1 == k - 1:
            goal = n
        n += 1
        if goal >= 0 or n >= opts.max_labels:
            break
        # next claim whose seed falls in another hover interval
        if every:
            tau += 1
        elif not _blocked(air, h, tau):
            tau = _next_blocked(air, h, tau) + 1
        else:
            tau += 1
    return table_own, table, n, goal, flags, min_cut


@jit_inline
def _departure_bound(
    req: Request, work: _Work, table: IntArray, lab: int
) -> int:  # pragma: no cover - compiled
    """The last step the constraints let label ``lab`` depart at."""
    g = table[lab, LAY]
    grounded = table[lab, KIND] == GROUND
    tau_c = work.later_deadline[g] - 1
    if grounded:  # the take-off: by the start group's deadline
        tau_c = min(tau_c, req.deadline[0] + req.dwell_steps[0])
    for c in range(req.mf_start.shape[0]):
        if req.mf_start[c] <= g < req.mf_end[c] and not (grounded and req.mf_start[c] == 0):
            tau_c = min(tau_c, table[lab, REF + c] + req.mf_steps[c] - 1)
    return int(tau_c)


@jit_inline
def _moves(
    graph: Graph,
    air: Air,
    req: Request,
    bounds: Bounds,
    opts: Options,
    work: _Work,
    bag_head: IntArray,
    table_own: IntArray,
    n: int,
    lab: int,
    w_end: int,
) -> tuple[IntArray, IntArray, int, int, int]:  # pragma: no cover - compiled
    """Move from label ``lab`` along every out-edge of its vertex.

    Each edge is tried at its first free departure, then (hover ``reserved``) at the first
    one whose arrival falls in each later hover interval of the next vertex, until the
    latest departure (the end of the hover interval, the horizon or a constraint). Returns
    ``(table owner, table, labels, cut flags, least cut key)``.
    """
    table = borrowed(table_own)
    m, t_end, cur, hlb = req.mf_start.shape[0], opts.t_end, work.cur, bounds.hlb
    g, v, t = table[lab, LAY], table[lab, VER], table[lab, TIM]
    grounded = table[lab, KIND] == GROUND
    flags, min_cut = 0, BIG
    tau_c = _departure_bound(req, work, table, lab)
    tau_max = min(w_end, t_end - 1, tau_c)
    # a take-off starts the start group's clock: with Pareto labels, every later take-off
    # is worth a label of its own
    each_departure = opts.pareto and grounded and work.starts[0]
    for jj in range(graph.out_ptr[v], graph.out_ptr[v + 1]):
        e = graph.out_edge[jj]
        u = graph.edge_dst[e]
        if hlb[g, u] >= BIG:
            continue
        tau = t
        while True:
            tau = _next_free(air, e, tau)
            if tau > tau_max:
                if tau > tau_c:
                    flags |= CUT_BY_CONSTRAINT
                    min_cut = min(min_cut, tau + 1 + hlb[g, u])
                elif tau > t_end - 1:
                    flags |= CUT_BY_HORIZON
                break
            _load_refs(table, lab, cur)
            if grounded:
                _start_first_clocks(req, cur, tau)
            f = tau + 1 + hlb[g, u]
            if f > t_end:
                flags |= CUT_BY_HORIZON
                break
            if (m > 0 or req.deadline[g + 1] < BIG) and _hopeless(g, u, tau + 1, cur, req, bounds):
                flags |= CUT_BY_CONSTRAINT
                min_cut = min(min_cut, f)
                break
            if not air.reserved:
                if n == table.shape[0]:
                    table_own = _grow(table)
                    table = borrowed(table_own)
                _new_label(
                    table, n, work.q_head, opts.t_s, g, u, tau + 1, lab, MOVE, tau, 0, cur, f
                )
                n += 1
                if each_departure and n < opts.max_labels:
                    tau += 1
                    continue
                break
            # the hover interval at the arrival (as when it comes out of the queue)
            a = tau + 1
            a_end, a_iid = _interval(air, graph.n_edges + u, a)
            free_a = a_end > a
            # dominated already by a label settled there (see _settle)?
            cell_u = bag_head[g * graph.n_vertices + u]
            if not _dominated(table, cell_u, a_iid, a, cur, m, opts.pareto):
                if n == table.shape[0]:
                    table_own = _grow(table)
                    table = borrowed(table_own)
                _new_label(table, n, work.q_head, opts.t_s, g, u, a, lab, MOVE, tau, 0, cur, f)
                table[n, WEND] = a_end
                table[n, IVAL] = a_iid
                n += 1
                if n >= opts.max_labels:
                    break
            if each_departure:
                tau += 1
            elif free_a:
                tau = a_end
                if tau >= BIG:
                    break
            else:
                tau += 1
    return table_own, table, n, flags, min_cut


@jit_inline
def _status(goal: int, n: int, max_labels: int, flags: int) -> int:  # pragma: no cover - compiled
    """The status of a search that made ``n`` labels, with these cut ``flags``."""
    if goal >= 0:
        return FOUND
    if n >= max_labels:
        return LIMIT
    if flags & CUT_BY_CONSTRAINT:
        return CONSTRAINT
    if flags & CUT_BY_HORIZON:
        return HORIZON
    return NO_PATH


@jit
def search(
    graph: Graph,
    air: Air,
    req: Request,
    bounds: Bounds,
    opts: Options,
    scratch: Scratch,
) -> tuple[int, int, IntArray, IntArray, int]:  # pragma: no cover - compiled
    """Earliest arrival at the last group: ``(status, goal, labels, label table, min_cut)``.

    ``scratch.table`` is where the labels go: it is grown (copied into one twice as long)
    when full, and returned as the fourth item (the caller keeps it for its next search).
    The third, ``labels``, is its first ``n`` rows. ``min_cut`` is the least key
    (``t + hlb``) of a label that a constraint cut (``BIG`` if none): a greedy search whose
    answer arrives no later than it is exact (see :func:`skylanes.planners.fast.fast_plan`).
    ``scratch.bag_head`` is left as it was found.

    ``bounds.hlb`` orders the queue by ``t + hlb[layer, vertex]`` (A*): a consistent bound,
    so labels of one vertex and layer still come out in time order and the first claim of
    the last group is the earliest. ``bounds.hnext`` (steps to the next group) prunes labels
    that cannot meet a ``MaxFlight`` ending at the next or the last group, or the next
    group's deadline, even at idle speed.
    """
    k = req.group_ptr.shape[0] - 1
    m = req.mf_start.shape[0]
    width = max(m, 1)
    # The helpers get views that hold no reference (see the helpers' section above). The
    # arguments live until this returns; the arrays made here are owned by the *_own
    # names, used again at the end.
    graph, air, req = _borrow_graph(graph), _borrow_air(air), _borrow_request(req)
    bounds = Bounds(borrowed(bounds.hlb), borrowed(bounds.hnext))
    bag_head = borrowed(scratch.bag_head)
    table_own = scratch.table
    if not table_own.shape[0]:
        table_own = np.empty((TABLE_START, REF + width), dtype=np.int64)
    span = opts.t_end - opts.t_s + 2
    q_own = np.full(span, NONE, dtype=np.int64)
    refs_own = np.empty((2, width), dtype=np.int64)
    starts_own = np.zeros(k, dtype=np.bool_)  # a MaxFlight clock starts at the group
    for c in range(m):
        starts_own[req.mf_start[c]] = True
    later_own = np.full(k + 1, BIG, dtype=np.int64)  # min deadline of groups > g
    for g in range(k - 1, -1, -1):
        later_own[g] = min(later_own[g + 1], req.deadline[g + 1] if g + 1 < k else BIG)
    work = _Work(
        borrowed(q_own),
        borrowed(refs_own[0]),
        borrowed(refs_own[1]),
        borrowed(starts_own),
        borrowed(later_own),
    )
    q_head = work.q_head

    table_own, table, n, flags = _seed(req, bounds, opts, work, table_own)
    min_cut = BIG  # the least key of a label the constraints cut (see fast_plan's exact)
    goal = NONE
    # -- the queue, in time order ------------------------------------------------------
    for slot in range(span):
        while q_head[slot] >= 0 and goal < 0:
            lab = q_head[slot]
            q_head[slot] = table[lab, NQ]
            settled, w_end = _settle(graph, air, req, opts, work, bag_head, table, lab)
            if not settled:
                continue
            g = table[lab, LAY]
            if table[lab, KIND] == GROUND and req.deadline[0] < BIG:
                table_own, table, n, cut = _take_off_by_deadline(
                    graph, air, req, bounds, opts, work, table_own, n, lab
                )
                flags |= cut
            if g + 1 < k and _in_group(req, g + 1, table[lab, VER]):
                table_own, table, n, goal, cut, least = _claims(
                    graph, air, req, bounds, opts, work, table_own, n, lab, w_end
                )
                flags, min_cut = flags | cut, min(min_cut, least)
                if goal >= 0:
                    break
            if g == k - 1:
                continue
            table_own, table, n, cut, least = _moves(
                graph, air, req, bounds, opts, work, bag_head, table_own, n, lab, w_end
            )
            flags, min_cut = flags | cut, min(min_cut, least)
            if n >= opts.max_labels:
                break
        if goal >= 0 or n >= opts.max_labels:
            break

    for i in range(n):  # leave the scratch as we found it
        bag_head[table[i, LAY] * graph.n_vertices + table[i, VER]] = NONE
    status = _status(goal, n, opts.max_labels, flags)
    # the owners of the views made here are used last here, so they live until now
    q_own[0] = NONE
    refs_own[0, 0] = BIG
    starts_own[0] = False
    later_own[0] = BIG
    return status, goal, table_own[:n], table_own, min_cut


@jit
def reconstruct(
    table: IntArray, goal: int, s0: int
) -> tuple[int, IntArray, BoolArray, IntArray]:  # pragma: no cover - compiled
    """The trajectory of label ``goal``: ``(t0, vertices, ground flags, visits)``.

    ``visits`` rows are ``(group, vertex, arrival, departure)``. The plain reference is
    ``skylanes.planners.fast._reconstruct_reference``; the tests check they agree.
    """
    length = 0
    x = goal
    while x >= 0:
        length += 1
        x = table[x, PAR]
    chain = np.empty(length, dtype=np.int64)
    x = goal
    for i in range(length - 1, -1, -1):
        chain[i] = x
        x = table[x, PAR]
    first = chain[0]
    v0 = table[first, VER]
    if table[first, KIND] == GROUND:
        take_off = table[chain[1], DEP]
        t0 = take_off - s0
    else:
        t0 = table[first, DEP]
        take_off = t0 + s0
    n = table[goal, TIM] - t0 + 1
    verts = np.empty(n, dtype=np.int64)
    ground = np.zeros(max(n - 1, 0), dtype=np.bool_)
    claims = 1
    for i in range(1, length):
        if table[chain[i], KIND] == CLAIM:
            claims += 1
    visits = np.empty((claims, 4), dtype=np.int64)
    visits[0, 0], visits[0, 1], visits[0, 2], visits[0, 3] = 0, v0, t0, take_off
    for i in range(s0 + 1):
        verts[i] = v0
    for i in range(s0):
        ground[i] = table[first, GND] != 0
    pos = s0 + 1  # vertices written; the step into verts[pos] is ground[pos - 1]
    cur = take_off
    prev_v = v0
    nv = 1
    for i in range(1, length):
        lab = chain[i]
        kind, v, t, dep = table[lab, KIND], table[lab, VER], table[lab, TIM], table[lab, DEP]
        if kind == MOVE:
            for _ in range(dep - cur):  # hover until the departure
                verts[pos] = prev_v
                pos += 1
            verts[pos] = v
            pos += 1
        else:  # a claim: hover until it, then dwell
            for _ in range(dep - cur):
                verts[pos] = v
                pos += 1
            on_ground = table[lab, GND] != 0
            for _ in range(t - dep):
                verts[pos] = v
                ground[pos - 1] = on_ground
                pos += 1
            visits[nv, 0], visits[nv, 1], visits[nv, 2], visits[nv, 3] = table[lab, LAY], v, dep, t
            nv += 1
        cur, prev_v = t, v
    return t0, verts[:pos], ground[: max(pos - 1, 0)], visits


def kernels_cached() -> bool:
    """Whether numba's cache holds the planner's main kernels, compiled from these sources.

    The search, :func:`reconstruct`, the bounds and the airspace's kernels that planning
    calls first (:func:`skylanes._numba.cached`).
    """
    return all(cached(k) for k in (search, reconstruct, lower_bounds_pair_from_table, fill, apply))
