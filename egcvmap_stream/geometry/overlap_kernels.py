"""How far resampled lines run along each other, for every candidate pair at once (numba).

Clustering links two lines of different trips when enough of each lies within a radius of
the other; their distance is the mean offset over the overlap. In numpy that is a dozen
array calls per chunk of pairs (point-to-segment distances both ways in float32, then
counts, shares and masked means); :func:`line_overlaps_compiled` measures every pair in one
pass, each line's float32 segments set up once and a point further than the radius (and a
centimetre) from the other line's box left unmeasured, as it cannot count. The classical
fuser drops a fused element lying along a better-scored one of its class;
:func:`lying_along_compiled` decides it for all elements in one pass. Each performs exactly
the float operations of its numpy reference (float32 distances widened to float64, numpy's
pairwise summation of each row of masked distances, the same divisions); they agree bit for
bit (``tests/test_overlap_kernels.py``). Cached on disk (``cache=True``) and compiled by
:func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.fusion_kernels import pairwise_sum
from egcvmap_stream.geometry.kernels import _clip_unit_f32, nearest_sq_f32
from egcvmap_stream.geometry.segments import point_segment_distances

F64 = NDArray[np.float64]
F32 = NDArray[np.float32]
I64 = NDArray[np.int64]
Overlaps = tuple[F64, NDArray[np.bool_]]

#: Slack of the box test that spares measuring far points, metres (float32 errs by microns).
_BOX_SLACK_M = 0.01


def line_overlaps(stack: F64, length: F64, ii: I64, jj: I64, radius: float, min_overlap_m: float,
                  min_overlap_fraction: float) -> Overlaps:
    """For each pair ``(ii[k], jj[k])`` of the lines ``stack`` ``(E, L, 2)`` (lengths
    ``length`` ``(E,)``): their link distance and whether they link. They link when each has
    a point within ``radius`` of the other and the mean of their lengths' shares within it
    reaches ``min(min_overlap_m, min_overlap_fraction * shorter)``; the distance is the mean
    of the two mean offsets over the overlap, plus a hundredth of the shorter line's share
    left out."""
    if len(ii) == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    lines = stack.astype(np.float32)  # as ``point_segment_distances`` measures them
    sx, sy = lines[:, :-1, 0], lines[:, :-1, 1]
    vx, vy = lines[:, 1:, 0] - sx, lines[:, 1:, 1] - sy
    inv = 1.0 / np.maximum(vx * vx + vy * vy, 1e-12)
    c = np.ascontiguousarray
    return line_overlaps_compiled(c(lines[..., 0]), c(lines[..., 1]), c(sx), c(sy), c(vx), c(vy),
                                  c(inv, dtype=np.float32), c(length, dtype=np.float64),
                                  c(ii, dtype=np.int64), c(jj, dtype=np.int64), float(radius),
                                  float(min_overlap_m), float(min_overlap_fraction))


@numba.njit(cache=True, nogil=True, inline="always")
def _to_line(x: np.float32, y: np.float32, sx: F32, sy: F32, vx: F32, vy: F32, inv: F32, b: int) -> float:
    """Float32 distance of ``(x, y)`` to line ``b``'s segments, widened to float64."""
    return float(np.sqrt(nearest_sq_f32(x, y, sx, sy, vx, vy, inv, b)))


@numba.njit(cache=True, nogil=True)
def _near_side(px: F32, py: F32, sx: F32, sy: F32, vx: F32, vy: F32, inv: F32, a: int, b: int,
               radius: float, row: F64) -> tuple[int, float]:
    """How many of line ``a``'s points lie within ``radius`` of line ``b``, and the pairwise
    sum of their distances (the others counted as 0.0, as ``np.where`` leaves them)."""
    count = 0
    # A point further than this from line b's box is further than ``radius`` from every one of
    # its segments, float32 rounding (microns at tile coordinates) included: it is not measured.
    far2 = (radius + _BOX_SLACK_M) ** 2
    lo_x, hi_x, lo_y, hi_y = np.inf, -np.inf, np.inf, -np.inf
    for v in range(px.shape[1]):
        lo_x, hi_x = min(lo_x, float(px[b, v])), max(hi_x, float(px[b, v]))
        lo_y, hi_y = min(lo_y, float(py[b, v])), max(hi_y, float(py[b, v]))
    for p in range(px.shape[1]):
        x, y = float(px[a, p]), float(py[a, p])
        gx = max(lo_x - x, 0.0, x - hi_x)
        gy = max(lo_y - y, 0.0, y - hi_y)
        if gx * gx + gy * gy > far2:
            row[p] = 0.0
            continue
        d = _to_line(px[a, p], py[a, p], sx, sy, vx, vy, inv, b)
        near = d <= radius
        count += near
        row[p] = d if near else 0.0
    return count, pairwise_sum(row)


@numba.njit(cache=True, nogil=True)
def line_overlaps_compiled(px: F32, py: F32, sx: F32, sy: F32, vx: F32, vy: F32, inv: F32, length: F64,
                           ii: I64, jj: I64, radius: float, min_overlap_m: float,
                           min_overlap_fraction: float) -> Overlaps:
    """:func:`line_overlaps` given the lines' float32 points ``(E, L)`` and segments
    ``(E, L - 1)`` (``inv``: ``1 / max(|v|^2, 1e-12)``)."""
    n_points = px.shape[1]
    dist = np.empty(len(ii))
    ok = np.zeros(len(ii), dtype=np.bool_)
    row = np.empty(n_points)
    for k in range(len(ii)):
        i, j = ii[k], jj[k]
        n_ab, sum_ab = _near_side(px, py, sx, sy, vx, vy, inv, i, j, radius, row)
        n_ba, sum_ba = _near_side(px, py, sx, sy, vx, vy, inv, j, i, radius, row)
        overlap = (n_ab / n_points * length[i] + n_ba / n_points * length[j]) / 2.0
        shorter = min(length[i], length[j])
        need = min(min_overlap_m, min_overlap_fraction * shorter)
        ok[k] = overlap >= need and n_ab > 0 and n_ba > 0
        mean_ab = sum_ab / max(n_ab, 1)
        mean_ba = sum_ba / max(n_ba, 1)
        dist[k] = (mean_ab + mean_ba) / 2.0 + 0.01 * (1.0 - overlap / max(shorter, 1e-9))
    return dist, ok


def line_overlaps_reference(stack: F64, length: F64, ii: I64, jj: I64, radius: float, min_overlap_m: float,
                            min_overlap_fraction: float) -> Overlaps:
    """:func:`line_overlaps` in numpy."""
    a, b = stack[ii], stack[jj]
    d_ab = point_segment_distances(a, b)
    d_ba = point_segment_distances(b, a)
    near_ab = d_ab <= radius
    near_ba = d_ba <= radius
    overlap = (near_ab.mean(axis=1) * length[ii] + near_ba.mean(axis=1) * length[jj]) / 2.0
    shorter = np.minimum(length[ii], length[jj])
    need = np.minimum(min_overlap_m, min_overlap_fraction * shorter)
    ok = (overlap >= need) & near_ab.any(axis=1) & near_ba.any(axis=1)
    mean_ab = np.where(near_ab, d_ab, 0.0).sum(axis=1) / np.maximum(near_ab.sum(axis=1), 1)
    mean_ba = np.where(near_ba, d_ba, 0.0).sum(axis=1) / np.maximum(near_ba.sum(axis=1), 1)
    dist = (mean_ab + mean_ba) / 2.0 + 0.01 * (1.0 - overlap / np.maximum(shorter, 1e-9))
    return dist, ok


def lying_along(points: F64, start: I64, kind: I64, order: I64, radius: float,
                min_share: float) -> NDArray[np.bool_]:
    """Which of the outlines (rings closed by their first point; outline ``k`` is
    ``points[start[k] : start[k + 1]]``) to keep: each, taken in ``order``, is dropped when at
    least ``min_share`` of its points lie within ``radius`` of an outline of its ``kind`` kept
    before it."""
    every = np.ascontiguousarray(points, dtype=np.float64)
    # float32, as ``segments.point_segment_distances`` measures (the segments between two
    # outlines are never read)
    pts = every.astype(np.float32)
    vx, vy = pts[1:, 0] - pts[:-1, 0], pts[1:, 1] - pts[:-1, 1]
    inv = 1.0 / np.maximum(vx * vx + vy * vy, 1e-12)
    c = np.ascontiguousarray
    return lying_along_compiled(c(every[:, 0]), c(every[:, 1]), c(pts[:, 0]), c(pts[:, 1]), c(vx), c(vy),
                                c(inv, dtype=np.float32), start, c(kind, dtype=np.int64),
                                c(order, dtype=np.int64), float(radius), float(min_share))


@numba.njit(cache=True, nogil=True)
def lying_along_compiled(x: F64, y: F64, px: F32, py: F32, vx: F32, vy: F32, inv: F32, start: I64, kind: I64,
                         order: I64, radius: float, min_share: float) -> NDArray[np.bool_]:
    """Which outlines to keep when each, taken in ``order``, is dropped if at least
    ``min_share`` of its points lie within ``radius`` of an outline of its ``kind`` kept
    before it (float32 point-to-segment distances, as ``segments.point_segment_distances``
    measures them). Outline ``k`` is the points ``start[k]:start[k + 1]`` of ``x, y`` (in
    float32: ``px, py``); segment ``i`` runs from point ``i`` by ``(vx[i], vy[i])`` (``inv``:
    ``1 / max(|v|^2, 1e-12)``). Only outlines whose boxes, widened by ``radius``, overlap are
    measured."""
    n = len(start) - 1
    lo_x, hi_x, lo_y, hi_y = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    for k in range(n):
        lo_x[k], hi_x[k], lo_y[k], hi_y[k] = np.inf, -np.inf, np.inf, -np.inf
        for i in range(start[k], start[k + 1]):
            lo_x[k], hi_x[k] = min(lo_x[k], x[i]), max(hi_x[k], x[i])
            lo_y[k], hi_y[k] = min(lo_y[k], y[i]), max(hi_y[k], y[i])
    keep = np.ones(n, dtype=np.bool_)
    accepted = np.zeros(n, dtype=np.bool_)
    for k in order:
        for o in range(n):
            if not accepted[o] or kind[o] != kind[k]:
                continue
            if not (lo_x[o] <= hi_x[k] + radius and lo_y[o] <= hi_y[k] + radius
                    and hi_x[o] >= lo_x[k] - radius and hi_y[o] >= lo_y[k] - radius):
                continue
            near = 0
            for p in range(start[k], start[k + 1]):
                best = np.float32(np.inf)
                for s in range(start[o], start[o + 1] - 1):
                    rx = px[p] - px[s]
                    ry = py[p] - py[s]
                    t = _clip_unit_f32((rx * vx[s] + ry * vy[s]) * inv[s])
                    dx = rx - t * vx[s]
                    dy = ry - t * vy[s]
                    d2 = dx * dx + dy * dy
                    if d2 < best:
                        best = d2
                near += float(np.sqrt(best)) <= radius
            if near / (start[k + 1] - start[k]) >= min_share:
                keep[k] = False
                break
        accepted[k] = keep[k]
    return keep


def lying_along_reference(outlines: list[F64], kind: I64, order: I64, radius: float,
                          min_share: float) -> NDArray[np.bool_]:
    """:func:`lying_along_compiled` of the ``outlines`` ``(P_k, 2)`` in numpy: every pair of
    one kind whose boxes overlap measured at once, then the outlines taken in ``order``."""
    n = len(outlines)
    sizes = np.array([len(o) for o in outlines])
    every = np.concatenate(outlines)
    firsts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    lo, hi = np.minimum.reduceat(every, firsts), np.maximum.reduceat(every, firsts)
    near = ((kind[:, None] == kind[None, :])
            & (lo[None, :, :] <= hi[:, None, :] + radius).all(axis=2)
            & (hi[None, :, :] >= lo[:, None, :] - radius).all(axis=2))
    np.fill_diagonal(near, False)
    along = np.zeros((n, n), dtype=bool)
    ii, jj = np.nonzero(near)
    for i, j in zip(ii, jj, strict=True):
        share = (point_segment_distances(outlines[i][None], outlines[j][None])[0] <= radius).mean()
        along[i, j] = share >= min_share
    keep = np.ones(n, dtype=bool)
    accepted = np.zeros(n, dtype=bool)
    for k in order:
        keep[k] = not (along[k] & accepted).any()
        accepted[k] = keep[k]
    return keep


def warm_up() -> None:
    """Compile (or load from the cache) the kernel with the types clustering passes."""
    stack = np.array([[[0.0, 0.0], [4.0, 0.0]], [[0.0, 0.5], [4.0, 0.5]]])
    pair = np.array([0], dtype=np.int64)
    line_overlaps(stack, np.array([4.0, 4.0]), pair, pair + 1, 1.0, 3.0, 0.6)
    x, x32 = np.zeros(4), np.zeros(4, dtype=np.float32)
    lying_along_compiled(x, x, x32, x32, x32, x32, x32 + 1.0, np.array([0, 2, 4]), np.array([0, 0]),
                         np.array([1, 0]), 1.0, 0.8)
