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


@numba.njit(cache=True, nogil=True, inline="always")
def nearest_on_line(x: float, y: float, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                    b: int) -> tuple[float, float, float]:
    """``(squared distance, vector x, vector y)`` from ``(x, y)`` to its nearest point on
    polyline ``b`` of segments ``(B, S)``, the first of equally near segments; ``(inf, 0, 0)``
    when no distance compares (NaN)."""
    best, bx, by = np.inf, 0.0, 0.0
    for s in range(sx.shape[1]):
        rx = x - sx[b, s]
        ry = y - sy[b, s]
        t = _clip_unit((rx * vx[b, s] + ry * vy[b, s]) / den[b, s])
        ox = t * vx[b, s] - rx
        oy = t * vy[b, s] - ry
        d2 = ox * ox + oy * oy
        if d2 < best:
            best, bx, by = d2, ox, oy
    return best, bx, by


@numba.njit(cache=True, nogil=True)
def nearest_each_compiled(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64) -> F64:
    """``(P, B, 2)``: from point ``p`` to its nearest point on polyline ``b`` of segments ``(B, S)``."""
    n_points, n_lines = len(px), sx.shape[0]
    out = np.empty((n_points, n_lines, 2))
    for p in range(n_points):
        x, y = px[p], py[p]
        for b in range(n_lines):
            _, bx, by = nearest_on_line(x, y, sx, sy, vx, vy, den, b)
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
    return min_distances_within_compiled(px, py, sx, sy, vx, vy, den, line_of, np.inf)  # no row stops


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
def min_distances_within_compiled(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                                  line_of: NDArray[np.intp], limit: float) -> F64:
    """:func:`min_distances_compiled`, but a row stops being measured (and comes back all inf) once
    the running sum of its distances, point by point, exceeds ``limit * (1 + 1e-9)`` per point:
    its mean distance, however summed, is then over ``limit``. Other rows are exact.

    A polyline's segments are taken in runs of ``_RUN`` (the run where the previous point's
    nearest lay first), and a run whose box lies farther than the nearest so far, beyond any
    rounding, is not measured: none of its segments could be nearer, so each distance is the
    minimum over every segment, bit for bit."""
    n_rows, n_points, n_segments = px.shape[0], px.shape[1], sx.shape[1]
    out = np.empty((n_rows, n_points))
    most = limit * (1.0 + 1e-9) * n_points
    n_runs = -(-n_segments // _RUN)
    run_boxes = np.empty((sx.shape[0], n_runs, 4))
    boxed = np.zeros(sx.shape[0], dtype=np.bool_)
    for k in range(n_rows):
        b = line_of[k]
        if not boxed[b]:
            _run_boxes(sx, sy, vx, vy, b, run_boxes[b])
            boxed[b] = True
        total = 0.0
        hint = 0
        for p in range(n_points):
            x, y = px[k, p], py[k, p]
            best = _run_min(x, y, sx, sy, vx, vy, den, b, hint, np.inf)
            bar = _beyond(best)
            for r in range(n_runs):
                if r == hint:
                    continue
                if _box_d2(run_boxes[b, r], x, y) > bar:
                    continue
                d2 = _run_min(x, y, sx, sy, vx, vy, den, b, r, best)
                if d2 < best:
                    best, hint = d2, r
                    bar = _beyond(best)
            out[k, p] = np.sqrt(best)
            total += out[k, p]
            if total > most:
                out[k, :] = np.inf
                break
    return out


#: Segments per run of :func:`min_distances_within_compiled`'s pruning.
_RUN = 5


@numba.njit(cache=True, nogil=True, inline="always")
def _run_boxes(sx: F64, sy: F64, vx: F64, vy: F64, b: int, out: F64) -> None:
    """The boxes ``[xmin, ymin, xmax, ymax]`` of polyline ``b``'s runs of ``_RUN`` segments (each
    segment's start and start plus direction), NaN kept (its box then prunes nothing)."""
    n_segments = sx.shape[1]
    for r in range(out.shape[0]):
        x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
        for s in range(r * _RUN, min(r * _RUN + _RUN, n_segments)):
            ax, ay = sx[b, s], sy[b, s]
            ex, ey = ax + vx[b, s], ay + vy[b, s]
            if ax != ax or ay != ay or ex != ex or ey != ey:
                x0, y0, x1, y1 = -np.inf, -np.inf, np.inf, np.inf
                break
            x0, x1 = min(x0, ax, ex), max(x1, ax, ex)
            y0, y1 = min(y0, ay, ey), max(y1, ay, ey)
        out[r, 0], out[r, 1], out[r, 2], out[r, 3] = x0, y0, x1, y1


@numba.njit(cache=True, nogil=True, inline="always")
def _run_min(x: float, y: float, sx: F64, sy: F64, vx: F64, vy: F64, den: F64, b: int, r: int,
             best: float) -> float:
    """The least squared distance from ``(x, y)`` to run ``r``'s segments of polyline ``b``, or
    ``best`` if none is less."""
    for s in range(r * _RUN, min(r * _RUN + _RUN, sx.shape[1])):
        rx = x - sx[b, s]
        ry = y - sy[b, s]
        t = _clip_unit((rx * vx[b, s] + ry * vy[b, s]) / den[b, s])
        ox = rx - t * vx[b, s]
        oy = ry - t * vy[b, s]
        d2 = ox * ox + oy * oy
        if d2 < best:
            best = d2
    return best


@numba.njit(cache=True, nogil=True, inline="always")
def _beyond(best: float) -> float:
    """A squared box distance past which no segment can measure under ``best`` (a squared
    distance), rounding included: a billionth of the distance and a nanometre beyond it."""
    reach = np.sqrt(best) * (1.0 + 1e-9) + 1e-9
    return reach * reach


@numba.njit(cache=True, nogil=True, inline="always")
def _box_d2(box: F64, x: float, y: float) -> float:
    """The squared distance from ``(x, y)`` to ``box`` ``[xmin, ymin, xmax, ymax]`` (0 inside;
    NaN compares as inside, so prunes nothing)."""
    dx = max(box[0] - x, x - box[2], 0.0)
    dy = max(box[1] - y, y - box[3], 0.0)
    return dx * dx + dy * dy


def min_distances_within_reference(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                                   line_of: NDArray[np.intp], limit: float) -> F64:
    """:func:`min_distances_within_compiled` in numpy."""
    out = min_distances_reference(px, py, sx, sy, vx, vy, den, line_of)
    over = (np.cumsum(out, axis=1) > limit * (1.0 + 1e-9) * px.shape[1]).any(axis=1)
    out[over] = np.inf
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def nearest_sq_f32(x: np.float32, y: np.float32, sx: F32, sy: F32, vx: F32, vy: F32, inv: F32,
                   k: int) -> np.float32:
    """Float32 squared distance of ``(x, y)`` to row ``k``'s segments (the nearest)."""
    best = np.float32(np.inf)
    for s in range(sx.shape[1]):
        rx = x - sx[k, s]
        ry = y - sy[k, s]
        t = _clip_unit_f32((rx * vx[k, s] + ry * vy[k, s]) * inv[k, s])
        dx = rx - t * vx[k, s]
        dy = ry - t * vy[k, s]
        d2 = dx * dx + dy * dy
        if d2 < best:
            best = d2
    return best


@numba.njit(cache=True, nogil=True)
def min_distances_f32_compiled(px: F32, py: F32, sx: F32, sy: F32, vx: F32, vy: F32, inv: F32) -> F32:
    """``(K, L)`` in float32: point ``l`` of row ``k`` to the segments ``(K, S)`` of row ``k``
    (``inv``: ``1 / max(|v|^2, 1e-12)``)."""
    n_rows, n_points = px.shape[0], px.shape[1]
    out = np.empty((n_rows, n_points), dtype=np.float32)
    for k in range(n_rows):
        for p in range(n_points):
            out[k, p] = np.sqrt(nearest_sq_f32(px[k, p], py[k, p], sx, sy, vx, vy, inv, k))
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


def nearest_among_reference(x: F64, y: F64, point: NDArray[np.intp], unit: NDArray[np.intp], sx: F64, sy: F64,
                            vx: F64, vy: F64, den: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Per point ``(x, y)``: the vector to its nearest segment among the units paired with it,
    given the pairs ``(point, unit)`` whose unit box holds the point (``SegmentIndex.near_units``;
    pairs unique, in any order), and whether it had any. Of equally near segments the first of
    the first unit wins. The numpy reference of the compiled kernels that search units."""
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


@numba.njit(cache=True, nogil=True)
def project_compiled(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, seg_len: F64,
                     cum: F64) -> tuple[F64, F64]:
    """Per point: arc length along one polyline of segments ``(S,)`` and signed left offset, at
    its nearest segment (the first of equally near ones); ``t`` clipped to each segment, but
    not below 0 on the first nor above 1 on the last (the ends extrapolated)."""
    n, n_segments = len(px), len(sx)
    along, offset = np.empty(n), np.empty(n)
    for p in range(n):
        best, bs, bt, brx, bry = np.inf, 0, 0.0, 0.0, 0.0
        for s in range(n_segments):
            rx = px[p] - sx[s]
            ry = py[p] - sy[s]
            t = (rx * vx[s] + ry * vy[s]) / (seg_len[s] * seg_len[s])
            if s > 0:
                t = t if t >= 0.0 else 0.0  # np.maximum's choice: t itself when equal
            if s < n_segments - 1:
                t = t if t <= 1.0 else 1.0
            fx = rx - t * vx[s]
            fy = ry - t * vy[s]
            d2 = fx * fx + fy * fy
            if d2 < best:
                best, bs, bt, brx, bry = d2, s, t, rx, ry
        along[p] = cum[bs] + bt * seg_len[bs]
        offset[p] = (vx[bs] * bry - vy[bs] * brx) / seg_len[bs]
    return along, offset


def project_reference(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, seg_len: F64,
                      cum: F64) -> tuple[F64, F64]:
    """:func:`project_compiled` in numpy."""
    rx = px[:, None] - sx[None, :]  # (N, S)
    ry = py[:, None] - sy[None, :]
    t = (rx * vx + ry * vy) / (seg_len * seg_len)
    np.maximum(t[:, 1:], 0.0, out=t[:, 1:])
    np.minimum(t[:, :-1], 1.0, out=t[:, :-1])
    fx = rx - t * vx
    fy = ry - t * vy
    seg = (fx * fx + fy * fy).argmin(axis=1)
    rows = np.arange(len(px))
    s = cum[seg] + t[rows, seg] * seg_len[seg]
    cross = vx[seg] * ry[rows, seg] - vy[seg] * rx[rows, seg]
    return s, cross / seg_len[seg]


@numba.njit(cache=True, nogil=True)
def displaced_compiled(px: F64, py: F64, tx: F64, ty: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                       near_m: float, reach_m: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_], F64]:
    """Per point with unit tangent ``(tx, ty)``, against each polyline of segments ``(B, S)``:
    the nearest vector ``v`` (as :func:`nearest_each_compiled`), *across* when
    ``|v . tangent| < near_m``. Returns whether an across vector is shorter than ``near_m``
    (in place), whether one lies in ``[near_m, reach_m)`` (displaced), and the shortest such
    (the first of equally short ones; 0 if none)."""
    n_points, n_lines = len(px), sx.shape[0]
    in_place = np.zeros(n_points, dtype=np.bool_)
    displaced = np.zeros(n_points, dtype=np.bool_)
    out = np.zeros((n_points, 2))
    for p in range(n_points):
        x, y = px[p], py[p]
        shortest = np.inf
        for b in range(n_lines):
            _, bx, by = nearest_on_line(x, y, sx, sy, vx, vy, den, b)
            dist = np.hypot(bx, by)
            if not abs(bx * tx[p] + by * ty[p]) < near_m:
                continue
            if dist < near_m:
                in_place[p] = True
            elif dist < reach_m and dist < shortest:
                shortest = dist
                displaced[p] = True
                out[p, 0] = bx
                out[p, 1] = by
    return in_place, displaced, out


def displaced_reference(px: F64, py: F64, tx: F64, ty: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                        near_m: float, reach_m: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_], F64]:
    """:func:`displaced_compiled` in numpy."""
    vec = nearest_each_reference(px, py, sx, sy, vx, vy, den)  # (P, B, 2)
    tangent = np.stack([tx, ty], axis=1)
    dist = np.hypot(vec[..., 0], vec[..., 1])
    across = np.abs((vec * tangent[:, None, :]).sum(axis=2)) < near_m
    in_place = (across & (dist < near_m)).any(axis=1)
    candidate = across & (dist >= near_m) & (dist < reach_m)
    nearest = np.where(candidate, dist, np.inf).argmin(axis=1)
    rows = np.arange(len(px))
    displaced = candidate[rows, nearest]
    out = np.where(displaced[:, None], vec[rows, nearest], 0.0)
    return in_place, displaced, out


@numba.njit(cache=True, nogil=True)
def near_along_compiled(px: F64, py: F64, dx: F64, dy: F64, sx: F64, sy: F64, vx: F64, vy: F64, len2: F64,
                        radius: float, min_cos: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """``(E, P)`` twice: whether a segment of line ``e`` (``(E, S)``; ``len2``: ``max(|v|^2, 1e-12)``)
    passes within ``radius`` of point ``p``, and whether one does running along the point's unit
    direction ``(dx, dy)`` (``|cos| >= min_cos``)."""
    n_lines, n_segments, n_points = sx.shape[0], sx.shape[1], len(px)
    near = np.zeros((n_lines, n_points), dtype=np.bool_)
    along = np.zeros((n_lines, n_points), dtype=np.bool_)
    r2 = radius * radius
    for e in range(n_lines):
        for p in range(n_points):
            for s in range(n_segments):
                rx = px[p] - sx[e, s]
                ry = py[p] - sy[e, s]
                t = _clip_unit((rx * vx[e, s] + ry * vy[e, s]) / len2[e, s])
                ox = rx - t * vx[e, s]
                oy = ry - t * vy[e, s]
                if ox * ox + oy * oy <= r2:
                    near[e, p] = True
                    if abs(vx[e, s] * dx[p] + vy[e, s] * dy[p]) / np.sqrt(len2[e, s]) >= min_cos:
                        along[e, p] = True
                        break
    return near, along


def near_along_reference(px: F64, py: F64, dx: F64, dy: F64, sx: F64, sy: F64, vx: F64, vy: F64, len2: F64,
                         radius: float, min_cos: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """:func:`near_along_compiled` in numpy."""
    sx, sy, vx, vy, len2 = (a[:, None, :] for a in (sx, sy, vx, vy, len2))  # (E, 1, S)
    rx = px[None, :, None] - sx  # (E, P, S)
    ry = py[None, :, None] - sy
    t = np.clip((rx * vx + ry * vy) / len2, 0.0, 1.0)
    near = (rx - t * vx) ** 2 + (ry - t * vy) ** 2 <= radius * radius
    along = np.abs(vx * dx[None, :, None] + vy * dy[None, :, None]) / np.sqrt(len2) >= min_cos
    return np.asarray(near.any(axis=2)), np.asarray((near & along).any(axis=2))


def warm_up() -> None:
    """Compile (or load from the cache) every kernel, so the first tile pays nothing."""
    one = np.zeros((1, 1))
    row = np.zeros(1)
    nearest_each_compiled(row, row, one, one, one, one, np.ones((1, 1)))
    min_distances_compiled(one, one, one, one, one, one, np.ones((1, 1)), np.zeros(1, dtype=np.intp))
    min_distances_within_compiled(one, one, one, one, one, one, np.ones((1, 1)), np.zeros(1, dtype=np.intp),
                                  1.0)
    project_compiled(row, row, row, row, row, row, np.ones(1), np.zeros(2))
    displaced_compiled(row, row, row, row, one, one, one, one, np.ones((1, 1)), 1.0, 2.0)
    near_along_compiled(row, row, row, row, one, one, one, one, np.ones((1, 1)), 1.0, 0.5)
    small = np.zeros((1, 1), dtype=np.float32)
    min_distances_f32_compiled(small, small, small, small, small, small, np.ones((1, 1), dtype=np.float32))
    # imported here: the row and fusion kernels build on this module's loops
    from egcvmap_stream.geometry import (
        alignment_kernels,
        box_kernels,
        clip_kernels,
        count_kernels,
        fragment_kernels,
        fusion_kernels,
        length_kernels,
        link_kernels,
        nearest_kernels,
        overlap_kernels,
        ring_inside_kernels,
        ring_kernels,
        row_kernels,
        sequential_kernels,
        shift_kernels,
        sum_kernels,
        vertex_kernels,
    )

    row_kernels.warm_up()
    sequential_kernels.warm_up()
    fusion_kernels.warm_up()
    link_kernels.warm_up()
    overlap_kernels.warm_up()
    fragment_kernels.warm_up()
    ring_kernels.warm_up()
    ring_inside_kernels.warm_up()
    alignment_kernels.warm_up()
    box_kernels.warm_up()
    clip_kernels.warm_up()
    shift_kernels.warm_up()
    vertex_kernels.warm_up()
    nearest_kernels.warm_up()
    length_kernels.warm_up()
    count_kernels.warm_up()
    sum_kernels.warm_up()
