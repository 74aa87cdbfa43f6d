"""Shift votes from the points of elements as they lie, in one compiled pass beside its numpy reference.

A trip sees a published element displaced when its pieces lie across from the element's
points, further than where it is (``updater.publication.recent_shift``). Reading that took
the element's tangents (``np.gradient`` or the ring's neighbours), the points moved into each
trip's frame, their boxes, the pieces' segments and boxes: some fifteen numpy calls before
``row_kernels.shift_votes_compiled``. :func:`shift_rows_compiled` makes them all in one pass,
with the float operations of :func:`shift_rows_reference`, which makes them in numpy; the two
agree bit for bit.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.kernels import F64
from egcvmap_stream.geometry.row_kernels import shift_votes_compiled, shift_votes_reference

Index = NDArray[np.intp]
Votes = tuple[NDArray[np.bool_], NDArray[np.bool_], F64]


@numba.njit(cache=True, nogil=True)
def shift_rows_compiled(points: F64, offsets: F64, polylines: F64, closed: bool, first: Index, last: Index,
                        gap: float, near_m: float, reach_m: float) -> Votes:
    """``shift_votes_compiled`` of each row ``g`` of ``points`` ``(G, P, 2)`` (``P >= 2``), moved by
    ``-offsets[g]``, with the unit tangents of the unmoved row (a ring's: next minus previous
    point; a line's: ``np.gradient``), against polylines ``first[g] .. last[g] - 1`` of
    ``polylines`` ``(M, Q, 2)`` (rings when ``closed``) whose box lies within ``gap`` of the row's."""
    n_rows, n_points = points.shape[0], points.shape[1]
    tx, ty = np.empty((n_rows, n_points)), np.empty((n_rows, n_points))
    px, py = np.empty((n_rows, n_points)), np.empty((n_rows, n_points))
    for g in range(n_rows):
        for p in range(n_points):
            if closed:
                after, before = (p + 1) % n_points, (p - 1) % n_points
                dx = points[g, after, 0] - points[g, before, 0]
                dy = points[g, after, 1] - points[g, before, 1]
            elif p == 0 or p == n_points - 1:
                after, before = (1, 0) if p == 0 else (p, p - 1)
                dx = points[g, after, 0] - points[g, before, 0]
                dy = points[g, after, 1] - points[g, before, 1]
            else:
                dx = (points[g, p + 1, 0] - points[g, p - 1, 0]) / 2.0
                dy = (points[g, p + 1, 1] - points[g, p - 1, 1]) / 2.0
            length = np.hypot(dx, dy)
            length = length if (length >= 1e-12 or length != length) else 1e-12  # np.maximum's NaN
            tx[g, p], ty[g, p] = dx / length, dy / length
            px[g, p] = points[g, p, 0] - offsets[g, 0]
            py[g, p] = points[g, p, 1] - offsets[g, 1]
    n_lines, q = polylines.shape[0], polylines.shape[1]
    segments = q if closed else q - 1
    sx, sy = np.empty((n_lines, segments)), np.empty((n_lines, segments))
    vx, vy, den = np.empty((n_lines, segments)), np.empty((n_lines, segments)), np.empty((n_lines, segments))
    for b in range(n_lines):
        for s in range(segments):
            e = (s + 1) % q
            sx[b, s], sy[b, s] = polylines[b, s, 0], polylines[b, s, 1]
            vx[b, s] = polylines[b, e, 0] - polylines[b, s, 0]
            vy[b, s] = polylines[b, e, 1] - polylines[b, s, 1]
            length2 = vx[b, s] * vx[b, s] + vy[b, s] * vy[b, s]
            den[b, s] = length2 if length2 > 0 else 1.0
    return shift_votes_compiled(px, py, tx, ty, _boxes(px, py), first, last,
                                _boxes(polylines[..., 0], polylines[..., 1]), gap, sx, sy, vx, vy, den,
                                near_m, reach_m)


@numba.njit(cache=True, nogil=True, inline="always")
def _boxes(x: F64, y: F64) -> F64:
    """``(R, 4)`` boxes ``[xmin, ymin, xmax, ymax]`` of rows of points; NaN spreads as in ``np.min``."""
    out = np.empty((x.shape[0], 4))
    for r in range(x.shape[0]):
        x0, y0, x1, y1 = x[r, 0], y[r, 0], x[r, 0], y[r, 0]
        for p in range(1, x.shape[1]):
            vx, vy = x[r, p], y[r, p]
            x0 = vx if (vx < x0 or vx != vx) else x0
            x1 = vx if (vx > x1 or vx != vx) else x1
            y0 = vy if (vy < y0 or vy != vy) else y0
            y1 = vy if (vy > y1 or vy != vy) else y1
        out[r, 0], out[r, 1], out[r, 2], out[r, 3] = x0, y0, x1, y1
    return out


def shift_rows_reference(points: F64, offsets: F64, polylines: F64, closed: bool, first: Index, last: Index,
                         gap: float, near_m: float, reach_m: float) -> Votes:
    """:func:`shift_rows_compiled` in numpy."""
    if closed:
        tangent = np.roll(points, -1, axis=1) - np.roll(points, 1, axis=1)
    else:
        tangent = np.gradient(points, axis=1)
    tangent = tangent / np.maximum(np.hypot(tangent[..., 0], tangent[..., 1]), 1e-12)[..., None]
    local = points - offsets[:, None, :]
    ends = np.roll(polylines, -1, axis=1) if closed else polylines[:, 1:]
    starts = polylines if closed else polylines[:, :-1]
    vx, vy = ends[..., 0] - starts[..., 0], ends[..., 1] - starts[..., 1]
    len2 = vx * vx + vy * vy

    def boxes(a: F64) -> F64:
        return np.concatenate([a.min(axis=1), a.max(axis=1)], axis=1)

    return shift_votes_reference(local[..., 0], local[..., 1], tangent[..., 0], tangent[..., 1], boxes(local),
                                 first, last, boxes(polylines), gap, starts[..., 0], starts[..., 1], vx, vy,
                                 np.where(len2 > 0, len2, 1.0), near_m, reach_m)


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernel."""
    index = np.zeros(1, dtype=np.intp)
    shift_rows_compiled(np.zeros((1, 2, 2)), np.zeros((1, 2)), np.zeros((1, 2, 2)), False, index, index + 1,
                        1.0, 1.0, 2.0)
