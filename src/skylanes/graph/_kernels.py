"""Compiled kernels of the flight-graph construction (numba, nopython).

The plain reference implementations live in :mod:`skylanes.graph._reference`; the tests
check the two against each other.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from skylanes._numba import jit

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@jit
def segment_distance(
    p0: FloatArray, p1: FloatArray, q0: FloatArray, q1: FloatArray
) -> float:  # pragma: no cover - compiled
    """Minimum 3D distance between segments ``[p0, p1]`` and ``[q0, q1]``.

    Degenerate segments (points) are allowed. Closest points by clamped parameters
    (the classic method of Ericson, "Real-Time Collision Detection", 5.1.9).
    """
    d1x, d1y, d1z = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    d2x, d2y, d2z = q1[0] - q0[0], q1[1] - q0[1], q1[2] - q0[2]
    rx, ry, rz = p0[0] - q0[0], p0[1] - q0[1], p0[2] - q0[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    f = d2x * rx + d2y * ry + d2z * rz
    tiny = 1e-18
    if a <= tiny and e <= tiny:
        s = 0.0
        t = 0.0
    elif a <= tiny:
        s = 0.0
        t = min(max(f / e, 0.0), 1.0)
    else:
        c = d1x * rx + d1y * ry + d1z * rz
        if e <= tiny:
            t = 0.0
            s = min(max(-c / a, 0.0), 1.0)
        else:
            b = d1x * d2x + d1y * d2y + d1z * d2z
            denom = a * e - b * b
            s = min(max((b * f - c * e) / denom, 0.0), 1.0) if denom > tiny * a * e else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                t = 0.0
                s = min(max(-c / a, 0.0), 1.0)
            elif t > 1.0:
                t = 1.0
                s = min(max((b - c) / a, 0.0), 1.0)
    dx = rx + d1x * s - d2x * t
    dy = ry + d1y * s - d2y * t
    dz = rz + d1z * s - d2z * t
    return math.sqrt(dx * dx + dy * dy + dz * dz)


@jit
def follows_straight(
    xyz: FloatArray, a: int, b: int, u: int, v: int, d: float, eps: float
) -> bool:  # pragma: no cover - compiled
    """True when edge ``(u, v)`` continues edge ``(a, b)`` (``b == u``) in a straight line.

    This is PRUNE-RULE exceptions 1-2: both pieces have length ``d`` (within ``eps``) and
    the two drones, one on each piece during the same step, stay at least ``d - eps``
    apart all through the step (the exact minimum of their linear relative motion).
    """
    if b != u:
        return False
    w1x, w1y, w1z = xyz[b, 0] - xyz[a, 0], xyz[b, 1] - xyz[a, 1], xyz[b, 2] - xyz[a, 2]
    w2x, w2y, w2z = xyz[v, 0] - xyz[u, 0], xyz[v, 1] - xyz[u, 1], xyz[v, 2] - xyz[u, 2]
    l1 = math.sqrt(w1x * w1x + w1y * w1y + w1z * w1z)
    l2 = math.sqrt(w2x * w2x + w2y * w2y + w2z * w2z)
    if abs(l1 - d) > eps or abs(l2 - d) > eps:
        return False
    # the drones are w1 + tau (w2 - w1) apart at time tau of the step: its minimum over
    # [0, 1] must stay at least d - eps (the separation check's own tolerance)
    vx, vy, vz = w2x - w1x, w2y - w1y, w2z - w1z
    vv = vx * vx + vy * vy + vz * vz
    tau = 0.0
    if vv > 0.0:
        tau = min(max(-(w1x * vx + w1y * vy + w1z * vz) / vv, 0.0), 1.0)
    px, py, pz = w1x + tau * vx, w1y + tau * vy, w1z + tau * vz
    return math.sqrt(px * px + py * py + pz * pz) >= d - eps


@jit
def _edges_conflict(
    xyz: FloatArray, a: int, b: int, u: int, v: int, d: float, eps: float
) -> bool:  # pragma: no cover - compiled
    """Whether directed edges ``(a, b)`` and ``(u, v)`` conflict, given their pieces are close.

    Exception 3 (an edge and its reverse) is decided on the vertex pair, so that it also
    covers two distinct pieces between the same two vertices.
    """
    if a == v and b == u:
        return False
    if follows_straight(xyz, a, b, u, v, d, eps):
        return False
    return not follows_straight(xyz, u, v, a, b, d, eps)


@jit
def conflict_pairs(
    xyz: FloatArray,
    piece_a: IntArray,
    piece_b: IntArray,
    cand: IntArray,
    d: float,
    eps: float,
) -> tuple[IntArray, IntArray]:  # pragma: no cover - compiled
    """Turn candidate object pairs into directed resource conflict pairs.

    Objects ``0..P-1`` are the undirected pieces ``(piece_a[p], piece_b[p])``; objects
    ``P..P+V-1`` are the hover points of vertices ``0..V-1``. Resources are the directed
    edges ``2p`` (``a -> b``) and ``2p + 1`` (``b -> a``) followed by hover points
    ``2P + v``. ``cand`` is an ``(K, 2)`` array of object pairs with ``i < j`` (no self
    pairs). Returns ``(src, dst)`` holding each conflicting resource pair once, in one
    orientation; self-conflicts and symmetry are added by the caller.
    """
    n_pieces = piece_a.shape[0]
    n_edges = 2 * n_pieces
    k = cand.shape[0]
    out_src = np.empty(4 * k, dtype=np.int64)
    out_dst = np.empty(4 * k, dtype=np.int64)
    m = 0
    limit = d - eps
    for c in range(k):
        i = cand[c, 0]
        j = cand[c, 1]
        if i < n_pieces:
            i0, i1 = piece_a[i], piece_b[i]
        else:
            i0 = i - n_pieces
            i1 = i0
        if j < n_pieces:
            j0, j1 = piece_a[j], piece_b[j]
        else:
            j0 = j - n_pieces
            j1 = j0
        if segment_distance(xyz[i0], xyz[i1], xyz[j0], xyz[j1]) >= limit:
            continue
        if i < n_pieces and j < n_pieces:
            # four directed combinations; exceptions 1-2 remove straight continuations
            for di in range(2):
                ea, eb = (i0, i1) if di == 0 else (i1, i0)
                for dj in range(2):
                    fa, fb = (j0, j1) if dj == 0 else (j1, j0)
                    if _edges_conflict(xyz, ea, eb, fa, fb, d, eps):
                        out_src[m] = 2 * i + di
                        out_dst[m] = 2 * j + dj
                        m += 1
        elif i < n_pieces:
            for di in range(2):
                out_src[m] = 2 * i + di
                out_dst[m] = n_edges + j0
                m += 1
        else:
            # i is a hover point, so j (> i) is one too
            out_src[m] = n_edges + i0
            out_dst[m] = n_edges + j0
            m += 1
    return out_src[:m], out_dst[:m]


@jit
def symmetric_csr(
    n_resources: int, src: IntArray, dst: IntArray
) -> tuple[IntArray, npt.NDArray[np.int32]]:  # pragma: no cover - compiled
    """CSR of the symmetric closure of ``(src, dst)`` plus every self pair, rows sorted."""
    counts = np.ones(n_resources, dtype=np.int64)  # the self pair
    for k in range(src.shape[0]):
        counts[src[k]] += 1
        counts[dst[k]] += 1
    ptr = np.zeros(n_resources + 1, dtype=np.int64)
    for r in range(n_resources):
        ptr[r + 1] = ptr[r] + counts[r]
    idx = np.empty(ptr[n_resources], dtype=np.int32)
    fill = ptr[:-1].copy()
    for r in range(n_resources):
        idx[fill[r]] = r
        fill[r] += 1
    for k in range(src.shape[0]):
        s, t = src[k], dst[k]
        idx[fill[s]] = t
        fill[s] += 1
        idx[fill[t]] = s
        fill[t] += 1
    for r in range(n_resources):
        idx[ptr[r] : ptr[r + 1]].sort()
    return ptr, idx
