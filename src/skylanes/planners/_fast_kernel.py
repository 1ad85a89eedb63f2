"""The compiled search of the ``fast`` planner (see :mod:`skylanes.planners.fast`).

A label-setting search over labels ``(layer, vertex, arrival time, refs)`` in one bucket
queue ordered by time (last in, first out within a key), across all waypoint-group layers
at once. ``refs`` hold, for every open ``MaxFlight`` constraint, the time its clock
started (``BIG`` when not open), and a label is dominated by an earlier one at the same
vertex, layer and hover interval whose refs are all at least as late. Hover intervals are
the maximal runs of steps where the vertex's hover point is free (``reserved``) or the
whole timeline (``free``): within one, an earlier arrival can wait for any later one.

The airspace is read through its occupancy bitmap (:mod:`skylanes.airspace._bitmap`), which falls
back to the block lists outside its window: the same answers as the lists, from a word
or two instead of a binary search.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from skylanes._numba import borrowed, jit, jit_inline
from skylanes.airspace._bitmap import Bits, q_blocked, q_interval_at, q_next_blocked, q_next_free
from skylanes.airspace._blockstore import BIG, Pool
from skylanes.graph.hops import HOP_UNREACHABLE

IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

START, GROUND, MOVE, CLAIM = 0, 1, 2, 3
FOUND, NO_PATH, HORIZON, CONSTRAINT, LIMIT = 0, 1, 2, 3, 4
GROUND_ID = -(1 << 61)
UNREACHABLE = HOP_UNREACHABLE


# columns of the label table
LAY, VER, TIM, PAR, KIND, DEP, GND, IVAL, NBAG, NQ, WEND, REF = range(12)
UNSET = -(1 << 62)
"""``WEND`` of a label whose hover interval is found when it comes out of the queue."""


@jit_inline
def _grow(table: IntArray) -> IntArray:  # pragma: no cover - compiled
    out = np.empty((2 * table.shape[0], table.shape[1]), dtype=np.int64)
    out[: table.shape[0]] = table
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
    g: int,
    v: int,
    t: int,
    refs: IntArray,
    k: int,
    mf_start: IntArray,
    mf_end: IntArray,
    mf_steps: IntArray,
    deadline: IntArray,
    hlb: IntArray,
    hnext: IntArray,
) -> bool:  # pragma: no cover - compiled
    """Whether a layer-``g`` label at ``v`` at ``t`` must miss a constraint, idle speed."""
    if g + 1 < k and hnext[g, v] < BIG and t + hnext[g, v] > deadline[g + 1]:
        return True  # (BIG only means "farther than every leg budget": no verdict here)
    for c in range(mf_start.shape[0]):
        if mf_start[c] <= g < mf_end[c]:
            # hnext is BIG beyond the largest leg budget: a verdict for legs only
            if mf_end[c] == g + 1 and (hnext[g, v] < BIG or mf_start[c] == g):
                need = t + hnext[g, v]
            elif mf_end[c] == k - 1:
                need = t + hlb[g, v]
            else:
                continue
            if need - refs[c] > mf_steps[c]:
                return True
    return False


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


@jit
def search(
    out_ptr: IntArray,
    out_edge: IntArray,
    edge_dst: IntArray,
    n_edges: int,
    n_vertices: int,
    head: IntArray,
    size: IntArray,
    pool_t: Pool,
    pool_c: Pool,
    bits: Bits,
    meta: IntArray,
    hover_reserved: bool,  # noqa: FBT001
    skylanes: bool,  # noqa: FBT001
    group_ptr: IntArray,
    group_v: IntArray,
    dwell_steps: IntArray,
    dwell_ground: BoolArray,
    mf_start: IntArray,
    mf_end: IntArray,
    mf_steps: IntArray,
    deadline: IntArray,
    t_s: int,
    t_end: int,
    max_labels: int,
    bag_head: IntArray,
    pareto: bool,  # noqa: FBT001
    hlb: IntArray,
    hnext: IntArray,
    table: IntArray,
) -> tuple[int, int, IntArray, IntArray, int]:  # pragma: no cover - compiled
    """Earliest arrival at the last group: ``(status, goal, labels, label table, min_cut)``.

    ``table`` is where the labels go, ``(rows, REF + max(m, 1))``: a scratch the caller
    keeps between searches; it is grown (copied into one twice as long) when full, and
    returned as the fourth item. The third, ``labels``, is its first ``n`` rows.
    ``min_cut`` is the least key (``t + hlb``) of a label that a constraint cut (``BIG``
    if none): a greedy search whose answer arrives no later than it is exact (see
    :func:`skylanes.planners.fast.fast_plan`).

    ``head .. pool_c`` are the airspace's block lists and ``bits, meta`` its bitmap
    (:class:`skylanes.airspace._bitmap.Bitmap`), made from them. Table columns: see ``LAY .. REF``
    (``DEP``: departure step of a move, claim step of a claim, ``t_s`` of a seed).
    ``bag_head`` is a ``(k * V,)`` scratch array of -1 that is
    left as it was found. ``hlb`` (from :func:`lower_bounds`) orders the queue by
    ``t + hlb[layer, vertex]`` (A*): a consistent bound, so labels of one vertex and layer
    still come out in time order and the first claim of the last group is the earliest.
    ``hnext`` (steps to the next group) prunes labels that cannot meet a ``MaxFlight``
    ending at the next or the last group, or the next group's deadline, even at idle speed.
    """
    k = group_ptr.shape[0] - 1
    m = mf_start.shape[0]
    width = max(m, 1)
    # The loops below work on views that hold no reference (skylanes._numba.borrowed):
    # the helpers inlined there bind their arrays at every call, and each binding of a
    # counted array costs two atomic instructions. The arguments live until this returns;
    # the arrays made here are owned by the *_own names, used again at the end.
    out_ptr, out_edge, edge_dst = borrowed(out_ptr), borrowed(out_edge), borrowed(edge_dst)
    head, size, pool_t, pool_c = borrowed(head), borrowed(size), borrowed(pool_t), borrowed(pool_c)
    bits, meta = borrowed(bits), borrowed(meta)
    group_ptr, group_v = borrowed(group_ptr), borrowed(group_v)
    dwell_steps, dwell_ground = borrowed(dwell_steps), borrowed(dwell_ground)
    mf_start, mf_end, mf_steps = borrowed(mf_start), borrowed(mf_end), borrowed(mf_steps)
    deadline, bag_head = borrowed(deadline), borrowed(bag_head)
    hlb, hnext = borrowed(hlb), borrowed(hnext)
    table_own = table if table.shape[0] else np.empty((1024, REF + width), dtype=np.int64)
    table = borrowed(table_own)
    n = 0
    span = t_end - t_s + 2
    q_own = np.full(span, -1, dtype=np.int64)
    q_head = borrowed(q_own)
    starts = np.zeros(k, dtype=np.bool_)  # a MaxFlight clock starts at the group
    for c in range(m):
        starts[mf_start[c]] = True
    later_deadline = np.full(k + 1, BIG, dtype=np.int64)  # min deadline of groups > g
    for g in range(k - 1, -1, -1):
        later_deadline[g] = min(later_deadline[g + 1], deadline[g + 1] if g + 1 < k else BIG)
    status_flags = 0  # bit 1: a claim failed its constraints; bit 2: the horizon cut a move
    min_cut = BIG  # the least key of a label the constraints cut (see fast_plan's exact)
    goal = -1
    refs_own = np.empty((2, width), dtype=np.int64)
    cur = borrowed(refs_own[0])  # the refs of a label being made
    mine = borrowed(refs_own[1])  # the refs of the label taken from the queue

    # -- seeds: the start group --------------------------------------------------------
    s0 = dwell_steps[0]
    for j in range(group_ptr[0], group_ptr[1]):
        v = group_v[j]
        for c in range(width):
            cur[c] = BIG
        for c in range(m):
            if mf_start[c] == 0:
                cur[c] = t_s + s0 if skylanes else t_s
        if hlb[0, v] >= BIG:
            continue
        f = t_s + s0 + hlb[0, v]
        if f > t_end:
            status_flags |= 2
            continue
        kd = GROUND if skylanes else START
        gr = 1 if dwell_ground[0] else 0
        if n == table.shape[0]:
            table_own = _grow(table)
            table = borrowed(table_own)
        _new_label(table, n, q_head, t_s, 0, v, t_s + s0, -1, kd, t_s, gr, cur, f)
        n += 1

    # -- the queue, in time order ------------------------------------------------------
    for slot in range(span):
        while q_head[slot] >= 0 and goal < 0:
            lab = q_head[slot]
            q_head[slot] = table[lab, NQ]
            g, v, t = table[lab, LAY], table[lab, VER], table[lab, TIM]
            h = n_edges + v
            # hover interval and latest departure
            if table[lab, KIND] == GROUND:
                iid, w_end = GROUND_ID, t_end
            elif table[lab, WEND] != UNSET:  # found when the label was made
                iid, w_end = table[lab, IVAL], table[lab, WEND]
            elif not hover_reserved:
                iid, w_end = 0, BIG
            else:
                w_end, iid = q_interval_at(bits, meta, head, size, pool_t, pool_c, h, t)
            # dominance within (layer, vertex, interval). The labels of one cell come out
            # in time order (the A* key is t plus a bound of the cell), so the bag, newest
            # first, holds each interval's labels in one run: scan only the current run.
            # (The seed on the ground, the oldest label of its cell, has its own id.)
            cell = g * n_vertices + v
            for c in range(width):
                mine[c] = table[lab, REF + c]
            if _dominated(table, bag_head[cell], iid, t, mine, m, pareto):
                continue
            table[lab, IVAL] = iid
            table[lab, NBAG] = bag_head[cell]
            bag_head[cell] = lab

            # -- a deadline on the start group: take off by it, hovering here if need be
            if table[lab, KIND] == GROUND and deadline[0] < BIG:
                # the ground label departs (or claims) by ``tk`` at the latest; a later
                # departure takes off at ``tk`` and hovers here: one hover step from
                # ``tk`` (a label of its own), since taking off earlier only starts the
                # clocks earlier and needs more hover steps
                tk = deadline[0] + s0
                f = tk + 1 + hlb[g, v]
                if f <= t_end and not (
                    hover_reserved and q_blocked(bits, meta, head, size, pool_t, pool_c, h, tk)
                ):
                    for c in range(width):
                        cur[c] = table[lab, REF + c]
                    for c in range(m):
                        if mf_start[c] == 0:
                            cur[c] = tk
                    if n == table.shape[0]:
                        table_own = _grow(table)
                        table = borrowed(table_own)
                    _new_label(table, n, q_head, t_s, g, v, tk + 1, lab, MOVE, tk, 0, cur, f)
                    n += 1
                elif f > t_end:
                    status_flags |= 2

            # -- claim the next group here --------------------------------------------
            if g + 1 < k:
                member = False
                for j in range(group_ptr[g + 1], group_ptr[g + 2]):
                    if group_v[j] == v:
                        member = True
                        break
                if member:
                    # still on the ground at the start: claiming here is the take-off, at
                    # this step or any later one (on the ground until then)
                    grounded = table[lab, KIND] == GROUND
                    g1 = g + 1
                    s = dwell_steps[g1] if g1 < k - 1 else 0
                    ground = dwell_ground[g1] if g1 < k - 1 else False
                    # with Pareto labels, a clock that starts here makes every later claim
                    # worth a label of its own (a later start, a later arrival); a claim
                    # from the ground starts the start group's clocks too
                    every = pareto and (starts[g1] or (grounded and starts[0]))
                    # claim times: t, or later while hovering here before a ground dwell,
                    # or later on the ground; one claim per hover interval of its seed
                    # (``reserved``), each step with ``every``
                    c_last = t
                    if grounded:
                        if hover_reserved or every:
                            c_last = t_end - s  # (free: the first claim can hover for any)
                    elif every:
                        if not hover_reserved:
                            c_last = t_end - s
                        elif ground or s == 0:
                            c_last = min(w_end, t_end - s)
                        else:  # hovering through the dwell too
                            c_last = min(w_end - s, t_end - s)
                    elif hover_reserved and ground and s > 0:
                        c_last = min(w_end, t_end - s)
                    tau = t + s
                    while tau - s <= c_last:
                        cl = tau - s
                        ok = deadline[g1] >= cl and not (grounded and cl - s0 > deadline[0])
                        for c in range(m):
                            ref = cl if grounded and mf_start[c] == 0 else table[lab, REF + c]
                            if mf_end[c] == g1 and cl - ref > mf_steps[c]:
                                ok = False
                        if not ok:
                            status_flags |= 1
                            min_cut = min(min_cut, tau + hlb[g1, v])
                            break
                        if not ground and s > 0 and hover_reserved:
                            # the dwell hovers: its steps need the hover point
                            nb = cl
                            if not q_blocked(bits, meta, head, size, pool_t, pool_c, h, cl):
                                nb = q_next_blocked(bits, meta, head, size, pool_t, h, cl)
                            if nb < cl + s:
                                if not grounded:
                                    break  # (with ``every``, c_last keeps it in the interval)
                                # from the ground: the next step the dwell fits
                                tau = q_next_free(bits, meta, head, size, pool_t, h, nb) + s
                                continue
                        if tau > t_end:
                            status_flags |= 2
                            break
                        f = tau + hlb[g1, v]
                        if f > t_end:
                            status_flags |= 2
                            break
                        for c in range(width):
                            cur[c] = table[lab, REF + c]
                        for c in range(m):
                            if grounded and mf_start[c] == 0:
                                cur[c] = cl  # it leaves the start group by claiming here
                            if mf_end[c] == g1:
                                cur[c] = BIG
                            elif mf_start[c] == g1:
                                cur[c] = cl + s if skylanes else cl
                        if g1 < k - 1 and _hopeless(
                            g1, v, tau, cur, k, mf_start, mf_end, mf_steps, deadline, hlb, hnext
                        ):
                            status_flags |= 1
                            min_cut = min(min_cut, tau + hlb[g1, v])
                            break
                        if n == table.shape[0]:
                            table_own = _grow(table)
                            table = borrowed(table_own)
                        _new_label(
                            table,
                            n,
                            q_head,
                            t_s,
                            g1,
                            v,
                            tau,
                            lab,
                            CLAIM,
                            cl,
                            1 if ground else 0,
                            cur,
                            f,
                        )
                        if g1 == k - 1:
                            goal = n
                        n += 1
                        if goal >= 0 or n >= max_labels:
                            break
                        # next claim whose seed falls in another hover interval
                        if every:
                            tau += 1
                        elif not q_blocked(bits, meta, head, size, pool_t, pool_c, h, tau):
                            tau = q_next_blocked(bits, meta, head, size, pool_t, h, tau) + 1
                        else:
                            tau += 1
                    if goal >= 0:
                        break
            if g == k - 1:
                continue

            # -- moves ----------------------------------------------------------------
            tau_c = later_deadline[g] - 1  # the constraints' bound on departures
            if table[lab, KIND] == GROUND:  # the take-off: by the start group's deadline
                tau_c = min(tau_c, deadline[0] + s0)
            for c in range(m):
                if mf_start[c] <= g < mf_end[c] and not (
                    table[lab, KIND] == GROUND and mf_start[c] == 0
                ):
                    tau_c = min(tau_c, table[lab, REF + c] + mf_steps[c] - 1)
            tau_max = min(w_end, t_end - 1, tau_c)
            # a take-off starts the start group's clock: with Pareto labels, every later
            # take-off is worth a label of its own
            each_departure = pareto and table[lab, KIND] == GROUND and starts[0]
            for jj in range(out_ptr[v], out_ptr[v + 1]):
                e = out_edge[jj]
                u = edge_dst[e]
                hu = n_edges + u
                if hlb[g, u] >= BIG:
                    continue
                tau = t
                while True:
                    tau = q_next_free(bits, meta, head, size, pool_t, e, tau)
                    if tau > tau_max:
                        if tau > tau_c:
                            status_flags |= 1
                            min_cut = min(min_cut, tau + 1 + hlb[g, u])
                        elif tau > t_end - 1:
                            status_flags |= 2
                        break
                    for c in range(width):
                        cur[c] = table[lab, REF + c]
                    if table[lab, KIND] == GROUND:
                        for c in range(m):
                            if mf_start[c] == 0:
                                cur[c] = tau
                    f = tau + 1 + hlb[g, u]
                    if f > t_end:
                        status_flags |= 2
                        break
                    if (m > 0 or deadline[g + 1] < BIG) and _hopeless(
                        g, u, tau + 1, cur, k, mf_start, mf_end, mf_steps, deadline, hlb, hnext
                    ):
                        status_flags |= 1
                        min_cut = min(min_cut, f)
                        break
                    if not hover_reserved:
                        if n == table.shape[0]:
                            table_own = _grow(table)
                            table = borrowed(table_own)
                        _new_label(table, n, q_head, t_s, g, u, tau + 1, lab, MOVE, tau, 0, cur, f)
                        n += 1
                        if each_departure and n < max_labels:
                            tau += 1
                            continue
                        break
                    # the hover interval at the arrival (as when it comes out of the queue)
                    a = tau + 1
                    a_end, a_iid = q_interval_at(bits, meta, head, size, pool_t, pool_c, hu, a)
                    free_a = a_end > a
                    # dominated already by a label settled there (see the bag scan above)?
                    cell_u = bag_head[g * n_vertices + u]
                    if not _dominated(table, cell_u, a_iid, a, cur, m, pareto):
                        if n == table.shape[0]:
                            table_own = _grow(table)
                            table = borrowed(table_own)
                        _new_label(table, n, q_head, t_s, g, u, a, lab, MOVE, tau, 0, cur, f)
                        table[n, WEND] = a_end
                        table[n, IVAL] = a_iid
                        n += 1
                        if n >= max_labels:
                            break
                    if each_departure:
                        tau += 1
                    elif free_a:
                        tau = a_end
                        if tau >= BIG:
                            break
                    else:
                        tau += 1
            if n >= max_labels:
                break
        if goal >= 0 or n >= max_labels:
            break

    for i in range(n):  # leave the scratch as we found it
        bag_head[table[i, LAY] * n_vertices + table[i, VER]] = -1
    if goal >= 0:
        status = FOUND
    elif n >= max_labels:
        status = LIMIT
    elif status_flags & 1:
        status = CONSTRAINT
    elif status_flags & 2:
        status = HORIZON
    else:
        status = NO_PATH
    # the owners of the views made here are used last here, so they live until now
    q_own[0] = -1
    refs_own[0, 0] = BIG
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
