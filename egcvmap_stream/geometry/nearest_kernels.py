"""Mean nearest-point distances of many pairs of resampled lines, compiled (numba).

For pair ``k`` the mean over the points of ``a[aa[k]]`` of the distance to the nearest point
of ``b[bb[k]]`` (one direction of the Chamfer distance). In numpy that is a ``(K, P, Q)``
block of squared distances per chunk of pairs; :func:`mean_nearest_pairs_compiled` walks the
pairs with no block, with the float operations of :func:`mean_nearest_pairs_reference`: the
same squared distances, the root of the smallest, numpy's pairwise summation of a row and
the division by ``P``. The two agree bit for bit (``tests/test_nearest_kernels.py``).
Cached on disk and compiled by :func:`warm_up`.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.fusion_kernels import pairwise_sum

F64 = NDArray[np.float64]
Index = NDArray[np.intp]

#: Pairs whose squared distances the reference holds at once (a few MiB).
_REFERENCE_PAIRS = 1024


def mean_nearest_pairs_reference(a: F64, b: F64, aa: Index, bb: Index) -> F64:
    """``(K,)`` for ``a`` ``(A, P, 2)``, ``b`` ``(B, Q, 2)`` and the pairs ``(aa[k], bb[k])``."""
    parts = [np.zeros(0)]
    for k in range(0, len(aa), _REFERENCE_PAIRS):
        pa, pb = a[aa[k : k + _REFERENCE_PAIRS]], b[bb[k : k + _REFERENCE_PAIRS]]
        dx = pa[:, :, None, 0] - pb[:, None, :, 0]  # (K, P, Q)
        dy = pa[:, :, None, 1] - pb[:, None, :, 1]
        # the square root (monotonic) of the nearest squared distance only
        parts.append(np.sqrt((dx * dx + dy * dy).min(axis=2)).mean(axis=1))
    return np.concatenate(parts)


@numba.njit(cache=True, nogil=True)
def mean_nearest_pairs_compiled(a: F64, b: F64, aa: Index, bb: Index) -> F64:
    """:func:`mean_nearest_pairs_reference`, pair by pair."""
    p, q = a.shape[1], b.shape[1]
    out = np.empty(len(aa))
    row = np.empty(p)
    for k in range(len(aa)):
        first, second = a[aa[k]], b[bb[k]]
        for i in range(p):
            best = np.inf
            for j in range(q):
                dx, dy = first[i, 0] - second[j, 0], first[i, 1] - second[j, 1]
                d2 = dx * dx + dy * dy
                if d2 < best:
                    best = d2
            row[i] = np.sqrt(best)
        out[k] = pairwise_sum(row) / p
    return out


def mean_nearest_pairs(a: F64, b: F64, aa: Index, bb: Index) -> F64:
    """``(K,)``: the mean over the points of ``a[aa[k]]`` ``(P, 2)`` of the distance to the
    nearest point of ``b[bb[k]]`` ``(Q, 2)``, as :func:`mean_nearest_pairs_reference` (finite
    points, ``P >= 1``)."""
    return mean_nearest_pairs_compiled(
        np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
        np.asarray(aa, dtype=np.intp), np.asarray(bb, dtype=np.intp),
    )


def warm_up() -> None:
    """Compile (or load from the cache) the kernel with the types decoding passes."""
    pts = np.zeros((2, 3, 2))
    pairs = np.zeros(1, dtype=np.intp)
    mean_nearest_pairs(pts, pts, pairs, pairs)
