"""Uniform resampling by arc length.

``resample`` one line; ``resample_stack`` / ``resample_many`` many, bit for bit as ``resample``;
``resample_batch`` many on one shared arc-length axis (one ``np.interp``), the same points up
to rounding, which the fusers use.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.points import DUPLICATE_EPS, FloatArray, dedupe_consecutive


def resample(points: FloatArray, n: int, closed: bool = False) -> FloatArray:
    """Resample uniformly by arc length to ``n`` points.

    Open polylines keep both endpoints. Closed rings start at their first point and return
    ``n`` points evenly spaced around the ring (the closing point is not repeated).
    Degenerate input (one distinct point) returns that point repeated ``n`` times.
    """
    if n < 1:
        raise ValueError("n must be >= 1")
    pts = dedupe_consecutive(points, closed)
    if len(pts) == 0:
        raise ValueError("cannot resample an empty point set")
    if len(pts) == 1:
        return np.repeat(pts, n, axis=0)
    if closed:
        pts = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if closed:
        targets = np.arange(n, dtype=np.float64) * (total / n)
    else:
        targets = np.linspace(0.0, total, n) if n > 1 else np.array([0.0])
    out = np.empty((n, 2), dtype=np.float64)
    out[:, 0] = np.interp(targets, cum, pts[:, 0])
    out[:, 1] = np.interp(targets, cum, pts[:, 1])
    if not closed and n > 1:
        out[-1] = pts[-1]  # exact endpoint despite interpolation rounding
    return out


def resample_stack(lines: Sequence[FloatArray], n: int, closed: bool) -> FloatArray:
    """:func:`resample` of every line (or ring) at once: ``(E, n, 2)``, bit for bit the same.

    The lines are padded into one ``(E, L, 2)`` array so that deduplication, arc lengths
    and interpolation each run as one numpy call; every float operation is the one
    :func:`resample` (and ``np.interp``) performs per line, in the same order, so the
    results are identical, not merely close. Empty lines raise ``ValueError``.
    """
    return resample_stack_counted(lines, n, closed)[0]


def resample_stack_counted(
    lines: Sequence[FloatArray], n: int, closed: bool
) -> tuple[FloatArray, NDArray[np.int64]]:
    """:func:`resample_stack` and each line's number of distinct points
    (``len(dedupe_consecutive(line, closed))``)."""
    if n < 1:
        raise ValueError("n must be >= 1")
    count = len(lines)
    if count == 0:
        return np.zeros((0, n, 2), dtype=np.float64), np.zeros(0, dtype=np.int64)
    sizes = np.fromiter((len(p) for p in lines), dtype=np.int64, count=count)
    if sizes.min() == 0:
        raise ValueError("cannot resample an empty point set")
    width = int(sizes.max()) + 1  # room for a ring's closing point
    col = np.arange(width)
    real = col[None, :] < sizes[:, None]
    padded = np.zeros((count, width, 2), dtype=np.float64)
    padded[real] = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines])

    # dedupe_consecutive: drop points within DUPLICATE_EPS of their predecessor ...
    step = np.linalg.norm(np.diff(padded, axis=1), axis=2)
    keep = real.copy()
    keep[:, 1:] &= step > DUPLICATE_EPS
    kept = keep.sum(axis=1)
    order = np.argsort(~keep, axis=1, kind="stable")  # kept points first, in order
    pts = np.take_along_axis(padded, order[..., None], axis=1)
    if closed:
        # ... and, for rings, the trailing run of points equal to the first one.
        near_first = np.linalg.norm(pts - pts[:, :1], axis=2) <= DUPLICATE_EPS
        index = np.where(col[None, :] < kept[:, None], col[None, :], -1)
        last_far = np.where(near_first, -1, index).max(axis=1)
        kept = np.maximum(last_far + 1, np.minimum(kept, 1))
    distinct = kept.astype(np.int64)
    out = np.empty((count, n, 2), dtype=np.float64)
    single = kept == 1
    out[single] = pts[single, :1]
    many = np.flatnonzero(~single)
    if len(many) == 0:
        return out, distinct
    pts, kept = pts[many], kept[many]
    rows = np.arange(len(many))
    if closed:
        pts[rows, kept] = pts[:, 0]
        kept = kept + 1
    inside = col[None, :] < kept[:, None]
    seg = np.linalg.norm(np.diff(pts, axis=1), axis=2)
    seg[~inside[:, 1:]] = 0.0
    cum = np.concatenate([np.zeros((len(many), 1)), np.cumsum(seg, axis=1)], axis=1)
    total = cum[rows, kept - 1]
    if closed:
        targets = np.arange(n, dtype=np.float64)[None, :] * (total / n)[:, None]
    elif n > 1:
        targets = np.arange(n, dtype=np.float64)[None, :] * (total / (n - 1))[:, None]
        targets[:, -1] = total
    else:
        targets = np.zeros((len(many), 1))
    # np.interp, row by row: the segment j with cum[j] <= t, then slope * (t - cum[j]) + y[j].
    knots = np.where(inside, cum, np.inf)
    j = (knots[:, None, :] <= targets[:, :, None]).sum(axis=2) - 1
    at_end = j >= (kept - 1)[:, None]
    j = np.minimum(j, (kept - 2)[:, None])
    x0 = np.take_along_axis(cum, j, axis=1)
    x1 = np.take_along_axis(cum, j + 1, axis=1)
    result = np.empty((len(many), n, 2), dtype=np.float64)
    for axis in (0, 1):
        fp = pts[..., axis]
        y0 = np.take_along_axis(fp, j, axis=1)
        y1 = np.take_along_axis(fp, j + 1, axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            value = (y1 - y0) / (x1 - x0) * (targets - x0) + y0
        value = np.where(targets == x0, y0, value)
        result[..., axis] = np.where(at_end, fp[rows, kept - 1][:, None], value)
    if not closed and n > 1:
        result[:, -1] = pts[rows, kept - 1]
    out[many] = result
    return out, distinct


def resample_many(
    elements: Sequence[FloatArray], closed: Sequence[bool], n: int
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Lines and rings together: ``(E, n, 2)`` as :func:`resample` of each (bit for bit; one
    :func:`resample_stack_counted` pass per kind) and each one's number of distinct points."""
    flags = np.asarray(closed, dtype=bool)
    out = np.zeros((len(elements), n, 2), dtype=np.float64)
    distinct = np.zeros(len(elements), dtype=np.int64)
    for kind in (False, True):
        rows = np.flatnonzero(flags == kind)
        if len(rows):
            out[rows], distinct[rows] = resample_stack_counted([elements[int(r)] for r in rows], n, kind)
    return out, distinct


def concat_axis(
    lines: Sequence[FloatArray], closed: bool
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """All lines on one arc-length axis: ``(axis, points, start, length)``.

    Line ``k`` occupies ``[start[k], start[k] + length[k]]`` of ``axis`` (shifted by ``k``
    so that the stretches of consecutive lines never touch), so one ``np.interp`` samples
    every line at once. Rings are closed by repeating their first point.
    """
    parts = [np.vstack([ln, ln[:1]]) for ln in lines] if closed else list(lines)
    pts = np.concatenate(parts)
    sizes = np.array([len(q) for q in parts])
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    step = np.sqrt((np.diff(pts, axis=0) ** 2).sum(axis=1))
    step[first[1:] - 1] = 0.0  # no step between one line and the next
    cum = np.concatenate([[0.0], np.cumsum(step)])
    length = cum[first + sizes - 1] - cum[first]
    axis = cum + np.repeat(np.arange(len(parts), dtype=np.float64), sizes)
    return axis, pts, axis[first], length


def sample_axis(axis: FloatArray, pts: FloatArray, at: FloatArray) -> FloatArray:
    out = np.empty((*at.shape, 2))
    out[..., 0] = np.interp(at, axis, pts[:, 0])
    out[..., 1] = np.interp(at, axis, pts[:, 1])
    return out


def resample_batch(lines: Sequence[FloatArray], n: int, closed: bool) -> tuple[FloatArray, FloatArray]:
    """Resample every line (or ring) uniformly by arc length to ``n`` points in one pass.

    Returns ``(E, n, 2)`` and the lengths (perimeters) ``(E,)``; the same points as
    :func:`geometry.resample` up to rounding. Lines must have at least two points.
    """
    if not lines:
        return np.zeros((0, n, 2)), np.zeros(0)
    axis, pts, start, length = concat_axis(lines, closed)
    frac = np.arange(n) / n if closed else np.linspace(0.0, 1.0, n)
    return sample_axis(axis, pts, start[:, None] + length[:, None] * frac[None, :]), length
