"""Which observations of different trips link into clusters, compiled (numba): single linkage
under the one observation per trip rule. It gives exactly what its plain reference gives (a
Python union-find; ``tests/test_fusion_kernels.py``); cached on disk and compiled by
:func:`warm_up`.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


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
    """Compile (or load from the cache) the linkage kernel with the types clustering passes."""
    link_roots_compiled(np.array([0]), np.array([0]), np.array([1]), np.array([0, 1]), 2)
