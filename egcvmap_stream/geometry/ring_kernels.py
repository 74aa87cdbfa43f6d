"""Ring-cluster fusion of a whole class in one compiled pass (numba).

A ring cluster (a crosswalk seen by several trips) is fused by the medoid of its members by
Chamfer distance, every member aligned to the medoid (the start point and direction closest
in L1), the per-point median, and the median again over the members whose mean distance from
it is not an outlier. In numpy that is some thirty array calls per cluster;
:func:`fuse_rings_compiled` fuses every cluster of a class over ragged arrays with exactly
the float operations of the numpy code (``fusion.cluster_fusion.fuse_ring``, its
reference): numpy's pairwise summation where numpy sums a contiguous row, medians as numpy
takes them (the middle value, or the mean of the two middle ones), the first of equal
minima. The two agree bit for bit (``tests/test_ring_kernels.py``). Cached on disk
(``cache=True``) and compiled by :func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.fusion_kernels import pairwise_sum

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@numba.njit(cache=True, nogil=True)
def _median_sorted(values: F64) -> float:
    """``np.median`` of a 1-D array (no NaN)."""
    ordered = np.sort(values)
    n = len(ordered)
    if n % 2 == 1:
        return ordered[n // 2]
    return (ordered[n // 2 - 1] + ordered[n // 2]) / 2.0


@numba.njit(cache=True, nogil=True, inline="always")
def _mean_nearest(a: F64, b: F64, row: F64) -> float:
    """The mean over ``a``'s points of the distance to the nearest point of ``b``."""
    p = a.shape[0]
    for i in range(p):
        best = np.inf
        for j in range(p):
            dx, dy = a[i, 0] - b[j, 0], a[i, 1] - b[j, 1]
            d = np.sqrt(dx * dx + dy * dy)
            if d < best:
                best = d
        row[i] = best
    return pairwise_sum(row) / p


@numba.njit(cache=True, nogil=True)
def _chamfer(a: F64, b: F64, row: F64) -> float:
    """``chamfer.paired_chamfer`` of one pair of rings ``(P, 2)`` (``row``: ``(P,)`` scratch).
    (Each direction's differences are negated, which squares to the same bits.)"""
    to_b = _mean_nearest(a, b, row)
    return (to_b + _mean_nearest(b, a, row)) / 2.0


@numba.njit(cache=True, nogil=True)
def _aligned(ring: F64, reference: F64, out: F64) -> None:
    """``polylines.align_ring``: ``ring`` started and run as is closest to ``reference`` (L1),
    written to ``out``."""
    p = ring.shape[0]
    cost_row = np.empty(2 * p)
    best, best_c = np.inf, 0
    for c in range(2 * p):
        for j in range(p):
            src = (j + c) % p if c < p else p - 1 - (j + c - p) % p
            cost_row[2 * j] = abs(ring[src, 0] - reference[j, 0])
            cost_row[2 * j + 1] = abs(ring[src, 1] - reference[j, 1])
        cost = pairwise_sum(cost_row)
        if cost < best:
            best, best_c = cost, c
    for j in range(p):
        src = (j + best_c) % p if best_c < p else p - 1 - (j + best_c - p) % p
        out[j, 0], out[j, 1] = ring[src, 0], ring[src, 1]


@numba.njit(cache=True, nogil=True)
def _point_median(aligned: F64, rows: NDArray[np.bool_], out: F64) -> None:
    """``np.median(aligned[rows], axis=0)`` of rings ``(m, P, 2)`` into ``out`` ``(P, 2)``."""
    m, p = aligned.shape[0], aligned.shape[1]
    values = np.empty(rows.sum())
    for j in range(p):
        for d in range(2):
            n = 0
            for r in range(m):
                if rows[r]:
                    values[n] = aligned[r, j, d]
                    n += 1
            out[j, d] = _median_sorted(values)


@numba.njit(cache=True, nogil=True)
def fuse_rings_compiled(stack: F64, members: I64, cluster_start: I64, trim_m: float) -> tuple[F64, F64]:
    """Fuse every ring cluster of a class: cluster ``c``'s members (ordered by trip) are the
    rings ``stack[members[cluster_start[c]:cluster_start[c + 1]]]`` ``(P, 2)``. Returns the
    fused rings ``(C, P, 2)`` and every member aligned to its cluster's medoid ``(M, P, 2)``."""
    n_clusters, p = len(cluster_start) - 1, stack.shape[1]
    fused = np.empty((n_clusters, p, 2))
    aligned_all = np.empty((len(members), p, 2))
    row = np.empty(p)
    for c in range(n_clusters):
        first, m = cluster_start[c], cluster_start[c + 1] - cluster_start[c]
        rings = np.empty((m, p, 2))
        for k in range(m):
            rings[k] = stack[members[first + k]]
        medoid = 0
        if m > 2:
            pair = np.zeros((m, m))
            for a in range(m):
                for b in range(a + 1, m):
                    pair[a, b] = _chamfer(rings[a], rings[b], row)
                    pair[b, a] = pair[a, b]
            best = np.inf
            for a in range(m):
                total = pairwise_sum(pair[a])
                if total < best:
                    best, medoid = total, a
        aligned = aligned_all[first:first + m]
        for k in range(m):
            _aligned(rings[k], rings[medoid], aligned[k])
        every = np.ones(m, dtype=np.bool_)
        _point_median(aligned, every, fused[c])
        if m > 2:
            spread = np.empty(m)
            for k in range(m):
                for j in range(p):
                    dx, dy = aligned[k, j, 0] - fused[c, j, 0], aligned[k, j, 1] - fused[c, j, 1]
                    row[j] = np.sqrt(dx * dx + dy * dy)
                spread[k] = pairwise_sum(row) / p
            limit = max(trim_m, 2.0 * _median_sorted(spread))
            _point_median(aligned, spread <= limit, fused[c])
    return fused, aligned_all


def warm_up() -> None:
    """Compile (or load from the cache) the kernel with the types fusion passes."""
    ring = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    fuse_rings_compiled(np.stack([ring, ring + 0.1, ring[::-1].copy()]), np.array([0, 1, 2]),
                        np.array([0, 3]), 1.0)
