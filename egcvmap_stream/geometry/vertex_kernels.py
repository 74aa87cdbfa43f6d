"""Visvalingam's reduction of a ring to its most significant vertices, compiled (numba).

Removing the vertex of the smallest triangle (with its two neighbours) until ``keep`` are
left changes only the two neighbours' triangles, so only those are recomputed. Per removal
in Python that is a scan of a list and two area calls; :func:`significant_vertices_compiled`
runs the same loop over arrays with the same float operations per area (those of
:func:`triangle_areas`) and the same tie rule (the first smallest, as ``argmin``), so it
keeps the same vertices as :func:`significant_vertices_reference`
(``tests/test_geometry_batched.py``). Cached on disk and compiled by :func:`warm_up`.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


def triangle_areas(ring: F64) -> F64:
    """``(P,)``: the area of the triangle every vertex of ``ring`` ``(P, 2)`` makes with its
    two neighbours around the ring."""
    prev = np.roll(ring, 1, axis=0)
    nxt = np.roll(ring, -1, axis=0)
    return 0.5 * np.abs(
        (prev[:, 0] - ring[:, 0]) * (nxt[:, 1] - ring[:, 1])
        - (nxt[:, 0] - ring[:, 0]) * (prev[:, 1] - ring[:, 1])
    )


def significant_vertices_reference(ring: F64, keep: int = 4) -> I64:
    """Indices (in ring order) of the ``keep`` vertices of ``ring`` the reduction retains."""
    idx = list(range(len(ring)))
    if len(idx) <= keep:
        return np.asarray(idx, dtype=np.int64)
    xs = [float(v) for v in ring[:, 0]]
    ys = [float(v) for v in ring[:, 1]]

    def area(k: int) -> float:
        n = len(idx)
        p, c, q = idx[k - 1], idx[k], idx[(k + 1) % n]
        return 0.5 * abs((xs[p] - xs[c]) * (ys[q] - ys[c]) - (xs[q] - xs[c]) * (ys[p] - ys[c]))

    areas = [float(a) for a in triangle_areas(ring)]
    while len(idx) > keep:
        k = min(range(len(areas)), key=areas.__getitem__)  # the first smallest, as argmin
        del idx[k]
        del areas[k]
        n = len(idx)
        areas[(k - 1) % n] = area((k - 1) % n)
        areas[k % n] = area(k % n)
    return np.asarray(idx, dtype=np.int64)


@numba.njit(cache=True, nogil=True, inline="always")
def _area(xs: F64, ys: F64, p: int, c: int, q: int) -> float:
    return 0.5 * abs((xs[p] - xs[c]) * (ys[q] - ys[c]) - (xs[q] - xs[c]) * (ys[p] - ys[c]))


@numba.njit(cache=True, nogil=True)
def significant_vertices_compiled(xs: F64, ys: F64, keep: int) -> I64:
    """:func:`significant_vertices_reference` of the ring of coordinates ``xs``, ``ys``."""
    n = len(xs)
    idx = np.arange(n)
    if n <= keep:
        return idx
    areas = np.empty(n)
    for c in range(n):
        areas[c] = _area(xs, ys, (c - 1) % n, c, (c + 1) % n)
    while n > keep:
        k = 0
        for i in range(1, n):
            if areas[i] < areas[k]:
                k = i
        for i in range(k, n - 1):  # the vertex and its area out, the rest moved up
            idx[i] = idx[i + 1]
            areas[i] = areas[i + 1]
        n -= 1
        before, after = (k - 1) % n, k % n
        areas[before] = _area(xs, ys, idx[(before - 1) % n], idx[before], idx[(before + 1) % n])
        areas[after] = _area(xs, ys, idx[(after - 1) % n], idx[after], idx[(after + 1) % n])
    return idx[:keep].copy()


def significant_vertices(ring: F64, keep: int = 4) -> I64:
    """Indices (in ring order) of the ``keep`` vertices of ``ring`` ``(P, 2)`` Visvalingam's
    reduction retains (all of them where it has at most ``keep``)."""
    pts = np.asarray(ring, dtype=np.float64)
    xs, ys = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    return significant_vertices_compiled(xs, ys, keep)


def warm_up() -> None:
    """Compile (or load from the cache) the reduction with the types the anchors pass."""
    significant_vertices(np.zeros((5, 2)))
