"""Which observations of different trips link into clusters, compiled (numba): the candidate
line pairs (vertices within a reach of each other) and single linkage under the one
observation per trip rule. Each gives exactly what its plain reference gives
(``cKDTree.query_pairs``, a Python union-find; ``tests/test_fusion_kernels.py``); cached on
disk and compiled by :func:`warm_up`.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@numba.njit(cache=True, nogil=True)
def near_line_pairs_compiled(x: F64, y: F64, vertex_line: I64, line_group: I64, reach: float,
                             n_lines: int) -> NDArray[np.bool_]:
    """``(n_lines, n_lines)``, True at ``[i, j]`` (``i < j``, lines of different groups) where a
    vertex of line ``i`` and one of line ``j`` are at most ``reach`` apart: the line pairs of
    ``cKDTree.query_pairs(reach)`` over the vertices (squared distances against
    ``reach ** 2``). The vertices are bucketed in columns a little wider than ``reach`` and
    sorted by y in each, so a vertex meets only those of its own and the next column within
    ``reach`` in y."""
    r2 = reach * reach
    width = reach * (1.0 + 1e-6) + 1e-9  # vertices two columns apart are further than reach
    column = np.floor(x / width).astype(np.int64)
    by_y = np.argsort(y, kind="mergesort")
    order = by_y[np.argsort(column[by_y], kind="mergesort")]  # by column, then y
    xs, ys, cs, owner = x[order], y[order], column[order], vertex_line[order]
    n = len(xs)
    near = np.zeros((n_lines, n_lines), dtype=np.bool_)
    # where each vertex's column ends, and where the next column (if adjacent) starts
    end = np.empty(n, dtype=np.int64)
    i = n - 1
    while i >= 0:
        j = i
        while j > 0 and cs[j - 1] == cs[i]:
            j -= 1
        for k in range(j, i + 1):
            end[k] = i + 1
        i = j - 1
    for a in range(n):
        la = owner[a]
        spans = ((a + 1, end[a]), (end[a], end[end[a]] if end[a] < n else n))
        for which in range(2):
            lo, hi = spans[which]
            if which == 1:
                if lo >= n or cs[lo] != cs[a] + 1:
                    break
                # the first vertex of the next column that may lie within reach in y
                lo = lo + np.searchsorted(ys[lo:hi], ys[a] - 2.0 * reach)
            for b in range(lo, hi):
                dy = ys[b] - ys[a]
                if dy > 0.0 and dy * dy > r2:
                    break  # sorted by y: every later vertex of the column is further
                lb = owner[b]
                if la == lb or line_group[la] == line_group[lb]:
                    continue
                dx = xs[b] - xs[a]
                if dx * dx + dy * dy <= r2:
                    near[min(la, lb), max(la, lb)] = True
    return near


@numba.njit(cache=True, nogil=True)
def link_roots_compiled(order: I64, ii: I64, jj: I64, group: I64, n_groups: int) -> I64:
    """Single linkage of ``len(group)`` items along the links ``(ii[k], jj[k])`` taken in
    ``order``, never joining two items of one group into a cluster: each item's cluster,
    named by its smallest item."""
    n = len(group)
    parent = np.arange(n)
    holds = np.zeros((n, n_groups), dtype=np.bool_)
    for x in range(n):
        holds[x, group[x]] = True
    for k in order:
        a, b = ii[k], jj[k]
        while parent[a] != a:
            a = parent[a]
        while parent[b] != b:
            b = parent[b]
        if a == b:
            continue
        shared = False
        for g in range(n_groups):
            if holds[a, g] and holds[b, g]:
                shared = True
                break
        if shared:
            continue
        a, b = min(a, b), max(a, b)
        parent[b] = a
        for g in range(n_groups):
            holds[a, g] |= holds[b, g]
    roots = np.empty(n, dtype=np.int64)
    for x in range(n):
        r = x
        while parent[r] != r:
            r = parent[r]
        roots[x] = r
    return roots


def warm_up() -> None:
    """Compile (or load from the cache) the linkage kernels with the types clustering passes."""
    x = np.array([0.0, 4.0, 0.0, 4.0])
    near_line_pairs_compiled(x, x.copy(), np.array([0, 0, 1, 1]), np.array([0, 1]), 1.5, 2)
    link_roots_compiled(np.array([0]), np.array([0]), np.array([1]), np.array([0, 1]), 2)
