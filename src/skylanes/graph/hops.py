"""Breadth-first hop counts on the unit graph (compiled): one unit edge is one step."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import numpy.typing as npt

from skylanes._numba import jit

__all__ = ["HOP_UNREACHABLE", "HopRows", "hop_ball", "hop_distances", "hop_table"]

IntArray = npt.NDArray[np.int64]
HopTable = npt.NDArray[np.uint16]

HOP_UNREACHABLE = 65535
"""Entry of :func:`hop_table` for a vertex out of reach (or 65,535 hops or more away)."""


@jit
def hop_distances(
    out_ptr: IntArray, out_edge: IntArray, edge_dst: IntArray, source: int, limit: int
) -> IntArray:  # pragma: no cover - compiled
    """Unit-edge hops from ``source`` to every vertex (-1 beyond ``limit`` or unreachable)."""
    n = out_ptr.shape[0] - 1
    dist = np.full(n, -1, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    dist[source] = 0
    queue[0] = source
    head, tail = 0, 1
    while head < tail:
        v = queue[head]
        head += 1
        if dist[v] == limit:
            continue
        for j in range(out_ptr[v], out_ptr[v + 1]):
            u = edge_dst[out_edge[j]]
            if dist[u] < 0:
                dist[u] = dist[v] + 1
                queue[tail] = u
                tail += 1
    return dist


def hop_ball(
    out_ptr: IntArray, out_edge: IntArray, edge_dst: IntArray, source: int, limit: int
) -> IntArray:
    """Vertices within ``1 .. limit`` unit edges of ``source``, in increasing id."""
    dist = hop_distances(out_ptr, out_edge, edge_dst, source, limit)
    return np.flatnonzero(dist > 0).astype(np.int64)


@jit
def _hop_rows(
    out_ptr: IntArray, out_edge: IntArray, edge_dst: IntArray, rows: HopTable, first: int
) -> None:  # pragma: no cover - compiled
    """Fill ``rows``, the rows ``first, first + 1, ...`` of :func:`hop_table`'s table."""
    n = out_ptr.shape[0] - 1
    for i in range(rows.shape[0]):
        dist = hop_distances(out_ptr, out_edge, edge_dst, first + i, HOP_UNREACHABLE - 1)
        row = rows[i]
        for v in range(n):
            if dist[v] >= 0:
                row[v] = dist[v]


def hop_table(
    out_ptr: IntArray, out_edge: IntArray, edge_dst: IntArray, *, workers: int = 2
) -> HopTable:
    """All-pairs hop counts: ``table[s, v]`` unit edges from ``s`` to ``v``.

    ``uint16``, :data:`HOP_UNREACHABLE` where ``v`` is out of reach; ``n * n * 2`` bytes
    (148 MB for the cropped Miami graph), so it is meant for city-district graphs. The
    rows are independent breadth-first searches, shared among ``workers`` threads (the
    compiled kernel releases the GIL); the table does not depend on ``workers``.

    Examples
    --------
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> unit = build_unit_graph(load_map("grid:1x3:10"), d=10)  # 0 - 1 - 2
    >>> hop_table(unit.out_ptr, unit.out_edge, unit.edge_dst).tolist()
    [[0, 1, 2], [1, 0, 1], [2, 1, 0]]
    """
    n = out_ptr.shape[0] - 1
    table = np.full((n, n), HOP_UNREACHABLE, dtype=np.uint16)
    parts = max(1, min(workers, n // 256))
    if parts == 1:
        _hop_rows(out_ptr, out_edge, edge_dst, table, 0)
        return table
    from concurrent.futures import ThreadPoolExecutor

    cuts = np.linspace(0, n, parts + 1).astype(np.int64).tolist()
    with ThreadPoolExecutor(max_workers=parts, thread_name_prefix="skylanes-hops") as pool:
        done = [
            pool.submit(_hop_rows, out_ptr, out_edge, edge_dst, table[lo:hi], lo)
            for lo, hi in itertools.pairwise(cuts)
        ]
        for f in done:
            f.result()
    return table


@jit
def _fill_rows(
    out_ptr: IntArray, out_edge: IntArray, edge_dst: IntArray, table: HopTable, sources: IntArray
) -> None:  # pragma: no cover - compiled
    """Fill the rows ``sources`` of :func:`hop_table`'s table, whatever they held."""
    n = out_ptr.shape[0] - 1
    for i in range(sources.shape[0]):
        s = sources[i]
        dist = hop_distances(out_ptr, out_edge, edge_dst, s, HOP_UNREACHABLE - 1)
        row = table[s]
        for v in range(n):
            row[v] = dist[v] if dist[v] >= 0 else HOP_UNREACHABLE


class HopRows:
    """:func:`hop_table`, its rows made the first time they are asked for.

    A row is one breadth-first search (a tenth of a millisecond for a city district), so
    a planner that reads a few rows per request pays for them as they come instead of for
    the whole table up front; the table's memory is committed only for the rows made
    (``numpy.empty`` of a large array maps pages the kernel fills in when first written).
    Several threads may ask at once: rows are made under a lock, and a row, once made,
    never changes.

    Examples
    --------
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> unit = build_unit_graph(load_map("grid:1x3:10"), d=10)  # 0 - 1 - 2
    >>> rows = HopRows(unit.out_ptr, unit.out_edge, unit.edge_dst)
    >>> rows.made
    0
    >>> rows.with_rows(np.array([2]))[2].tolist(), rows.made
    ([2, 1, 0], 1)
    >>> (rows.full() == hop_table(unit.out_ptr, unit.out_edge, unit.edge_dst)).all()
    np.True_
    """

    def __init__(self, out_ptr: IntArray, out_edge: IntArray, edge_dst: IntArray) -> None:
        self._graph = (out_ptr, out_edge, edge_dst)
        n = out_ptr.shape[0] - 1
        self._table: HopTable = np.empty((n, n), dtype=np.uint16)
        self._done = np.zeros(n, dtype=np.bool_)
        self._lock = threading.Lock()

    @property
    def made(self) -> int:
        """How many rows are made so far."""
        return int(self._done.sum())

    def with_rows(self, sources: IntArray) -> HopTable:
        """The table, with (at least) the rows of the vertices ``sources`` made.

        Only those rows may be read: the others may hold anything until they are made.
        """
        if self._done[sources].all():
            return self._table
        with self._lock:
            missing = np.unique(sources[~self._done[sources]]).astype(np.int64)
            if missing.size:
                _fill_rows(*self._graph, self._table, missing)
                self._done[missing] = True
        return self._table

    def full(self, *, workers: int = 2) -> HopTable:
        """The whole table (the rows not made yet are made, by ``workers`` threads)."""
        with self._lock:
            missing = np.flatnonzero(~self._done).astype(np.int64)
            parts = max(1, min(workers, missing.size // 256))
            if parts == 1:
                if missing.size:
                    _fill_rows(*self._graph, self._table, missing)
            else:
                from concurrent.futures import ThreadPoolExecutor

                chunks = np.array_split(missing, parts)
                with ThreadPoolExecutor(parts, thread_name_prefix="skylanes-hops") as pool:
                    for f in [
                        pool.submit(_fill_rows, *self._graph, self._table, c) for c in chunks
                    ]:
                        f.result()
            self._done[:] = True
        return self._table
