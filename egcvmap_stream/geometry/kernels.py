"""The loop-shaped point-to-segment kernels, compiled with numba, each beside its numpy reference.

Numpy measures every point against every segment of a polyline through ``(points, segments)``
temporaries, a dozen array calls per measurement; the loops below keep one point and one
segment in registers. Each compiled kernel performs, per point and segment, exactly the float
operations of its ``*_reference`` (no fast-math, no fused multiply-add, ties to the first
segment), so the two agree bit for bit; the reductions numpy does well (means, medians) stay
in numpy, in the order the callers always used. Compiled code is cached on disk
(``cache=True``); :func:`warm_up` compiles (or loads) every kernel before a service starts.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]


@numba.njit(cache=True, nogil=True, inline="always")
def _clip_unit(t: float) -> float:
    # np.clip's order of comparisons: max first, then min; -0.0 becomes 0.0 as there
    low = t if t > 0.0 else 0.0
    return low if low < 1.0 else 1.0


@numba.njit(cache=True, nogil=True, inline="always")
def _clip_unit_f32(t: np.float32) -> np.float32:
    low = t if t > np.float32(0.0) else np.float32(0.0)
    return low if low < np.float32(1.0) else np.float32(1.0)


@numba.njit(cache=True, nogil=True)
def nearest_each_compiled(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64) -> F64:
    """``(P, B, 2)``: from point ``p`` to its nearest point on polyline ``b`` of segments ``(B, S)``."""
    n_points, n_lines, n_segments = len(px), sx.shape[0], sx.shape[1]
    out = np.empty((n_points, n_lines, 2))
    for p in range(n_points):
        x, y = px[p], py[p]
        for b in range(n_lines):
            best, bx, by = np.inf, 0.0, 0.0
            for s in range(n_segments):
                rx = x - sx[b, s]
                ry = y - sy[b, s]
                t = _clip_unit((rx * vx[b, s] + ry * vy[b, s]) / den[b, s])
                ox = t * vx[b, s] - rx
                oy = t * vy[b, s] - ry
                d2 = ox * ox + oy * oy
                if d2 < best:
                    best, bx, by = d2, ox, oy
            out[p, b, 0] = bx
            out[p, b, 1] = by
    return out


def nearest_each_reference(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64) -> F64:
    """:func:`nearest_each_compiled` in numpy."""
    rx = px[:, None, None] - sx[None]  # (P, B, S)
    ry = py[:, None, None] - sy[None]
    t = np.clip((rx * vx[None] + ry * vy[None]) / den[None], 0.0, 1.0)
    ox = t * vx[None] - rx
    oy = t * vy[None] - ry
    best = (ox * ox + oy * oy).argmin(axis=2)[..., None]
    return np.stack([np.take_along_axis(ox, best, axis=2)[..., 0],
                     np.take_along_axis(oy, best, axis=2)[..., 0]], axis=2)


@numba.njit(cache=True, nogil=True)
def min_distances_compiled(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                           line_of: NDArray[np.intp]) -> F64:
    """``(K, P)``: distance of point ``p`` of row ``k`` (``px[k, p]``) to polyline ``line_of[k]``."""
    n_rows, n_points, n_segments = px.shape[0], px.shape[1], sx.shape[1]
    out = np.empty((n_rows, n_points))
    for k in range(n_rows):
        b = line_of[k]
        for p in range(n_points):
            x, y = px[k, p], py[k, p]
            best = np.inf
            for s in range(n_segments):
                rx = x - sx[b, s]
                ry = y - sy[b, s]
                t = _clip_unit((rx * vx[b, s] + ry * vy[b, s]) / den[b, s])
                ox = rx - t * vx[b, s]
                oy = ry - t * vy[b, s]
                d2 = ox * ox + oy * oy
                if d2 < best:
                    best = d2
            out[k, p] = np.sqrt(best)
    return out


def min_distances_reference(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                            line_of: NDArray[np.intp]) -> F64:
    """:func:`min_distances_compiled` in numpy."""
    sx, sy, vx, vy, den = (a[line_of][:, None, :] for a in (sx, sy, vx, vy, den))  # (K, 1, S)
    rx = px[:, :, None] - sx  # (K, P, S)
    ry = py[:, :, None] - sy
    t = np.clip((rx * vx + ry * vy) / den, 0.0, 1.0)
    ox = rx - t * vx
    oy = ry - t * vy
    return np.sqrt((ox * ox + oy * oy).min(axis=2))


@numba.njit(cache=True, nogil=True)
def min_distances_f32_compiled(px: F32, py: F32, sx: F32, sy: F32, vx: F32, vy: F32, inv: F32) -> F32:
    """``(K, L)`` in float32: point ``l`` of row ``k`` to the segments ``(K, S)`` of row ``k``
    (``inv``: ``1 / max(|v|^2, 1e-12)``)."""
    n_rows, n_points, n_segments = px.shape[0], px.shape[1], sx.shape[1]
    out = np.empty((n_rows, n_points), dtype=np.float32)
    for k in range(n_rows):
        for p in range(n_points):
            x, y = px[k, p], py[k, p]
            best = np.float32(np.inf)
            for s in range(n_segments):
                rx = x - sx[k, s]
                ry = y - sy[k, s]
                t = _clip_unit_f32((rx * vx[k, s] + ry * vy[k, s]) * inv[k, s])
                dx = rx - t * vx[k, s]
                dy = ry - t * vy[k, s]
                d2 = dx * dx + dy * dy
                if d2 < best:
                    best = d2
            out[k, p] = np.sqrt(best)
    return out


def min_distances_f32_reference(px: F32, py: F32, sx: F32, sy: F32, vx: F32, vy: F32, inv: F32) -> F32:
    """:func:`min_distances_f32_compiled` in numpy."""
    rx = px[:, :, None] - sx[:, None, :]  # (K, L, S)
    ry = py[:, :, None] - sy[:, None, :]
    t = np.clip((rx * vx[:, None] + ry * vy[:, None]) * inv[:, None], 0.0, 1.0)
    dx = rx - t * vx[:, None]
    dy = ry - t * vy[:, None]
    out: F32 = np.sqrt((dx * dx + dy * dy).min(axis=2))
    return out


@numba.njit(cache=True, nogil=True)
def nearest_among_compiled(x: F64, y: F64, point: NDArray[np.intp], unit: NDArray[np.intp], sx: F64, sy: F64,
                           vx: F64, vy: F64, den: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Per point ``(x, y)``: the vector to its nearest segment among the units ``(U, C)`` paired
    with it (``point[k]``, ``unit[k]``), and whether it had any. Of equally near segments the
    first of the first unit wins."""
    n = len(x)
    ox, oy = np.zeros(n), np.zeros(n)
    found = np.zeros(n, dtype=np.bool_)
    low = np.full(n, np.inf)
    first = np.full(n, np.iinfo(np.intp).max)
    for k in range(len(point)):
        p, u = point[k], unit[k]
        best, bx, by = np.inf, 0.0, 0.0
        for s in range(sx.shape[1]):
            rx = x[p] - sx[u, s]
            ry = y[p] - sy[u, s]
            t = _clip_unit((rx * vx[u, s] + ry * vy[u, s]) / den[u, s])
            dx = t * vx[u, s] - rx
            dy = t * vy[u, s] - ry
            d2 = dx * dx + dy * dy
            if d2 < best:
                best, bx, by = d2, dx, dy
        if best < low[p] or (best == low[p] and u < first[p]):
            low[p], first[p] = best, u
            ox[p], oy[p], found[p] = bx, by, True
    return ox, oy, found


def nearest_among_reference(x: F64, y: F64, point: NDArray[np.intp], unit: NDArray[np.intp], sx: F64, sy: F64,
                            vx: F64, vy: F64, den: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """:func:`nearest_among_compiled` in numpy."""
    n = len(x)
    ox, oy, found = np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool)
    if len(point) == 0:
        return ox, oy, found
    ux, uy = vx[unit], vy[unit]  # (K, C)
    rx = x[point][:, None] - sx[unit]
    ry = y[point][:, None] - sy[unit]
    t = np.clip((rx * ux + ry * uy) / den[unit], 0.0, 1.0)
    dx = t * ux - rx
    dy = t * uy - ry
    d2 = dx * dx + dy * dy
    pair = np.arange(len(point))
    arg = d2.argmin(axis=1)  # each pair's first nearest segment
    best = d2[pair, arg]
    low = np.full(n, np.inf)
    np.minimum.at(low, point, best)
    tied = best == low[point]
    first = np.full(n, np.iinfo(np.intp).max)
    np.minimum.at(first, point[tied], unit[tied])  # of equally near units, the first
    pick = pair[tied & (unit == first[point])]
    chosen = point[pick]
    ox[chosen], oy[chosen], found[chosen] = dx[pick, arg[pick]], dy[pick, arg[pick]], True
    return ox, oy, found


def warm_up() -> None:
    """Compile (or load from the cache) every kernel, so the first tile pays nothing."""
    one = np.zeros((1, 1))
    row = np.zeros(1)
    nearest_each_compiled(row, row, one, one, one, one, np.ones((1, 1)))
    min_distances_compiled(one, one, one, one, one, one, np.ones((1, 1)), np.zeros(1, dtype=np.intp))
    index = np.zeros(1, dtype=np.intp)
    nearest_among_compiled(row, row, index, index, one, one, one, one, np.ones((1, 1)))
    small = np.zeros((1, 1), dtype=np.float32)
    min_distances_f32_compiled(small, small, small, small, small, small, np.ones((1, 1), dtype=np.float32))
