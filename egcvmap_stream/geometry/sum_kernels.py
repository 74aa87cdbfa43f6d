"""Sums in numpy's own order, compiled (numba), so that a loop of reductions becomes one call.

``np.add.reduce`` of a contiguous float64 vector starts from 0 and adds numpy's pairwise
sum of it (blocks of eight running sums, halves above 128 values); :func:`pairwise_sum`
is that algorithm, :func:`masked_square_sums_compiled` applies it to the squares of the
selected entries of each row of a matrix, bit for bit ``masked_square_sums_reference``.
Cached on disk (``cache=True``) and compiled by :func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

_BLOCK = 128  # numpy's PW_BLOCKSIZE: above it, the vector is halved (at a multiple of eight)


@numba.njit(cache=True, nogil=True)
def _block_sum(a: F64, lo: int, n: int) -> float:
    """numpy's sum of at most ``_BLOCK`` values: one by one under eight, else eight running sums."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r = a[lo:lo + 8].copy()
    i = 8
    while i < n - (n % 8):
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def pairwise_sum(a: F64, lo: int, n: int) -> float:
    """numpy's pairwise sum of ``a[lo:lo + n]`` (without the reduction's starting 0): above
    ``_BLOCK`` values the two halves' sums added, the halves taken in order with a stack
    (numba's cache does not take a recursive function)."""
    if n <= _BLOCK:
        return _block_sum(a, lo, n)
    task_lo, task_n = np.empty(128, dtype=np.int64), np.empty(128, dtype=np.int64)
    task_join = np.empty(128, dtype=np.bool_)
    values = np.empty(128)
    tasks, held = 1, 0
    task_lo[0], task_n[0], task_join[0] = lo, n, False
    while tasks:
        tasks -= 1
        start, size, join = task_lo[tasks], task_n[tasks], task_join[tasks]
        if join:  # both halves summed: the left one, then the right one, on the stack
            values[held - 2] = values[held - 2] + values[held - 1]
            held -= 1
        elif size <= _BLOCK:
            values[held] = _block_sum(a, start, size)
            held += 1
        else:
            half = size // 2
            half -= half % 8
            task_lo[tasks], task_n[tasks], task_join[tasks] = start, size, True
            task_lo[tasks + 1], task_n[tasks + 1], task_join[tasks + 1] = start + half, size - half, False
            task_lo[tasks + 2], task_n[tasks + 2], task_join[tasks + 2] = start, half, False
            tasks += 3
    return values[0]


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
        out[k] = 0.0 + pairwise_sum(picked, 0, count)
    return out


def masked_square_sums_reference(values: F64, mask: NDArray[np.bool_], rows: NDArray[np.intp]) -> F64:
    """:func:`masked_square_sums_compiled` in numpy: one reduction per row."""
    return np.array([np.add.reduce(values[r][mask[r]] ** 2) for r in rows.tolist()], dtype=np.float64)


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernel."""
    masked_square_sums_compiled(np.zeros((1, 1)), np.ones((1, 1), dtype=np.bool_), np.zeros(1, dtype=np.intp))
