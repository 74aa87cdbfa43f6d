"""Sums in numpy's own order, compiled (numba), so that a loop of reductions becomes one call.

``np.add.reduce`` of a contiguous float64 vector starts from 0 and adds numpy's pairwise
sum of it (``fusion_kernels.pairwise_sum``); :func:`masked_square_sums_compiled` applies it
to the squares of the selected entries of each row of a matrix, bit for bit
``masked_square_sums_reference``.
Cached on disk (``cache=True``) and compiled by :func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.fusion_kernels import pairwise_sum

F64 = NDArray[np.float64]

@numba.njit(cache=True, nogil=True)
def masked_square_sums_compiled(values: F64, mask: NDArray[np.bool_], rows: NDArray[np.intp]) -> F64:
    """``(K,)``: for each row ``rows[k]`` of ``values`` ``(R, C)``, the sum of the squares of its
    entries where ``mask`` holds, in column order, as ``np.add.reduce(values[r][mask[r]] ** 2)``."""
    out = np.empty(len(rows))
    picked = np.empty(values.shape[1])
    for k in range(len(rows)):
        r = rows[k]
        count = 0
        for c in range(values.shape[1]):
            if mask[r, c]:
                picked[count] = values[r, c] * values[r, c]
                count += 1
        out[k] = 0.0 + pairwise_sum(picked[:count])
    return out


def masked_square_sums_reference(values: F64, mask: NDArray[np.bool_], rows: NDArray[np.intp]) -> F64:
    """:func:`masked_square_sums_compiled` in numpy: one reduction per row."""
    return np.array([np.add.reduce(values[r][mask[r]] ** 2) for r in rows.tolist()], dtype=np.float64)


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernel."""
    masked_square_sums_compiled(np.zeros((1, 1)), np.ones((1, 1), dtype=np.bool_), np.zeros(1, dtype=np.intp))
