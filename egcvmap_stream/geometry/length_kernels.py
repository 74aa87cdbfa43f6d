"""Lengths of many open polylines in one compiled pass (numba).

:func:`path_lengths_compiled` measures every polyline with the float operations of
``points.path_length`` (each step's root of the squared coordinate differences, the steps
added by numpy's pairwise summation), so it returns the same lengths bit for bit as its
reference, one ``path_length`` per line (``tests/test_length_kernels.py``). Cached on disk and
compiled by :func:`warm_up`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.fusion_kernels import pairwise_sum
from egcvmap_stream.geometry.points import path_length

F64 = NDArray[np.float64]
Index = NDArray[np.intp]


def path_lengths_reference(lines: Sequence[F64]) -> F64:
    """``(E,)``: ``path_length`` of every open polyline."""
    return np.array([path_length(line) for line in lines], dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def path_lengths_compiled(flat: F64, first: Index, sizes: Index) -> F64:
    """The length of line ``k``, the points ``flat[first[k]:first[k] + sizes[k]]``."""
    out = np.zeros(len(sizes))
    steps = np.empty(max(1, sizes.max() if len(sizes) else 1))
    for k in range(len(sizes)):
        n, base = sizes[k], first[k]
        if n < 2:
            continue
        for i in range(n - 1):
            dx = flat[base + i + 1, 0] - flat[base + i, 0]
            dy = flat[base + i + 1, 1] - flat[base + i, 1]
            steps[i] = np.sqrt(dx * dx + dy * dy)
        out[k] = pairwise_sum(steps[: n - 1])
    return out


def path_lengths(lines: Sequence[F64]) -> F64:
    """``(E,)``: the length of every open polyline ``(N_k, 2)``, as ``path_length`` of each."""
    if not lines:
        return np.zeros(0)
    sizes = np.array([len(line) for line in lines], dtype=np.intp)
    flat = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines])
    return path_lengths_compiled(flat, np.cumsum(sizes) - sizes, sizes)


def warm_up() -> None:
    """Compile (or load from the cache) the kernel with the types the features pass."""
    path_lengths([np.zeros((3, 2))])
