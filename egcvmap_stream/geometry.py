"""Pure geometry on ``(N, 2)`` float64 point arrays: resampling, Chamfer, clipping, normalisation.

Closed rings (crosswalks) are stored without repeating the first point at the end; every
function that takes ``closed=True`` treats the last point as connected to the first.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.spatial import cKDTree
from shapely.geometry import LineString, Polygon, box

from egcvmap_stream.domain import FloatArray

#: Consecutive points closer than this (metres, or normalised units) count as duplicates.
DUPLICATE_EPS = 1e-9


def dedupe_consecutive(points: FloatArray, closed: bool = False) -> FloatArray:
    """Drop consecutive (and, for rings, wrap-around) duplicate points."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return pts.copy()
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], step > DUPLICATE_EPS])
    out = pts[keep]
    if closed:
        while len(out) > 1 and np.linalg.norm(out[-1] - out[0]) <= DUPLICATE_EPS:
            out = out[:-1]
    return out


def dedupe_consecutive_many(lines: Sequence[FloatArray]) -> list[FloatArray]:
    """:func:`dedupe_consecutive` of many open polylines (bit for bit), in one pass."""
    if not lines:
        return []
    arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lines]
    sizes = np.fromiter((len(p) for p in arrays), dtype=np.int64, count=len(arrays))
    pts = np.concatenate(arrays)
    keep = np.ones(len(pts), dtype=bool)
    if len(pts) > 1:
        keep[1:] = np.linalg.norm(pts[1:] - pts[:-1], axis=1) > DUPLICATE_EPS
    ends = np.cumsum(sizes)
    keep[(ends - sizes)[sizes > 0]] = True  # every line keeps its first point
    line_of = np.repeat(np.arange(len(arrays)), sizes)
    kept = np.bincount(line_of[keep], minlength=len(arrays))
    return np.split(pts[keep], np.cumsum(kept)[:-1])


def path_length(points: FloatArray, closed: bool = False) -> float:
    """Length of a polyline, or perimeter of a ring when ``closed``."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.0
    if closed:
        pts = np.vstack([pts, pts[:1]])
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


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


def chamfer_distance(a: FloatArray, b: FloatArray) -> float:
    """Symmetric Chamfer distance as the StreamMapNet evaluation defines it.

    The mean over ``a``'s points of the distance to the nearest point of ``b``, and the
    same from ``b`` to ``a``, averaged: ``(mean_a min_b d + mean_b min_a d) / 2``.
    Independent of point order, so reversing either polyline changes nothing.
    """
    d = np.linalg.norm(np.asarray(a)[:, None, :] - np.asarray(b)[None, :, :], axis=-1)
    return float((d.min(axis=1).mean() + d.min(axis=0).mean()) / 2.0)


def chamfer_matrix(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pairwise Chamfer distances between two stacks of resampled elements.

    ``a``: ``(A, P, 2)``, ``b``: ``(B, Q, 2)``; returns ``(A, B)`` with the same definition
    as :func:`chamfer_distance`, computed in one vectorised pass.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), dtype=np.float64)
    diff = a[:, None, :, None, :] - b[None, :, None, :, :]  # (A, B, P, Q, 2)
    d = np.sqrt(np.einsum("abpqk,abpqk->abpq", diff, diff))
    return (d.min(axis=3).mean(axis=2) + d.min(axis=2).mean(axis=2)) / 2.0


def chamfer_pairs(
    a: NDArray[np.float64], b: NDArray[np.float64], ii: NDArray[np.intp], jj: NDArray[np.intp]
) -> NDArray[np.float64]:
    """Chamfer distances of the pairs ``(a[ii[k]], b[jj[k]])``: ``(K,)``, as :func:`chamfer_matrix`.

    ``a`` ``(A, P, 2)``, ``b`` ``(B, Q, 2)``. Exact nearest-point distances from k-d trees,
    one per element, each queried with all its candidate partners' points at once: for a
    few candidate pairs among many elements, far cheaper than the full matrix.
    """
    to_b = np.empty(len(ii))
    for g in np.unique(jj):
        sel = np.nonzero(jj == g)[0]
        near, _ = cKDTree(b[g]).query(a[ii[sel]].reshape(-1, 2))
        to_b[sel] = near.reshape(len(sel), a.shape[1]).mean(axis=1)
    to_a = np.empty(len(ii))
    for q in np.unique(ii):
        sel = np.nonzero(ii == q)[0]
        near, _ = cKDTree(a[q]).query(b[jj[sel]].reshape(-1, 2))
        to_a[sel] = near.reshape(len(sel), b.shape[1]).mean(axis=1)
    return (to_b + to_a) / 2.0


def bounding_boxes(stack: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(E, P, 2)`` -> ``(E, 4)`` boxes ``[xmin, ymin, xmax, ymax]``."""
    return np.concatenate([stack.min(axis=1), stack.max(axis=1)], axis=1)


def boxes_within(boxes_a: NDArray[np.float64], boxes_b: NDArray[np.float64], gap: float) -> NDArray[np.bool_]:
    """``(A, B)`` mask of box pairs whose separation is at most ``gap`` on both axes.

    A Chamfer distance under ``d`` implies boxes within ``2 d`` of each other, so this
    prefilters candidate pairs before the exact computation.
    """
    sep_x = np.maximum(boxes_a[:, None, 0] - boxes_b[None, :, 2], boxes_b[None, :, 0] - boxes_a[:, None, 2])
    sep_y = np.maximum(boxes_a[:, None, 1] - boxes_b[None, :, 3], boxes_b[None, :, 1] - boxes_a[:, None, 3])
    return (sep_x <= gap) & (sep_y <= gap)


Box = tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax)


def _lines_of(geom: shapely.Geometry) -> list[FloatArray]:
    if geom.is_empty:
        return []
    if isinstance(geom, LineString):
        return [np.asarray(geom.coords, dtype=np.float64)[:, :2]]
    parts: list[FloatArray] = []
    for g in getattr(geom, "geoms", []):
        parts.extend(_lines_of(g))
    return parts


def _rings_of(geom: shapely.Geometry) -> list[FloatArray]:
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        ring = np.asarray(geom.exterior.coords, dtype=np.float64)[:-1, :2]
        return [ring] if len(ring) >= 3 else []
    parts: list[FloatArray] = []
    for g in getattr(geom, "geoms", []):
        parts.extend(_rings_of(g))
    return parts


def clip_polyline(points: FloatArray, bounds: Box, min_points: int = 2) -> list[FloatArray]:
    """Clip a polyline to an axis-aligned box; returns the inside pieces (maybe several).

    Segment by segment (Liang-Barsky), so the pieces keep the polyline's order and
    direction, a polyline inside the box comes back unchanged, and self-crossing or
    backtracking polylines lose nothing (an overlay would node and dissolve them).
    """
    return clip_polylines([points], bounds, min_points)[0]


def clip_polylines(lines: Sequence[FloatArray], bounds: Box, min_points: int = 2) -> list[list[FloatArray]]:
    """:func:`clip_polyline` of many polylines, their segments clipped in one pass."""
    deduped = dedupe_consecutive_many(lines)
    out: list[list[FloatArray]] = [[] for _ in lines]
    usable = [k for k, p in enumerate(deduped) if len(p) >= 2]
    if not usable:
        return out
    pts = np.concatenate([deduped[k] for k in usable])
    sizes = np.array([len(deduped[k]) for k in usable])
    first_point = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    # segment i joins pts[i] and pts[i + 1]; the joins between two lines are not segments
    seg_start = np.ones(len(pts) - 1, dtype=bool)
    seg_start[(first_point + sizes - 1)[:-1]] = False
    seg = np.flatnonzero(seg_start)
    line_of = np.repeat(np.arange(len(usable)), sizes - 1)
    start, delta = pts[seg], pts[seg + 1] - pts[seg]
    t_in = np.zeros(len(delta))
    t_out = np.ones(len(delta))
    visible = np.ones(len(delta), dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for axis, lo, hi in ((0, bounds[0], bounds[2]), (1, bounds[1], bounds[3])):
            # Inside means p * t <= q for both half-planes of this axis.
            for p, q in ((-delta[:, axis], start[:, axis] - lo), (delta[:, axis], hi - start[:, axis])):
                parallel = p == 0
                visible &= ~(parallel & (q < 0))
                ratio = q / p
                t_in = np.where(~parallel & (p < 0), np.maximum(t_in, ratio), t_in)
                t_out = np.where(~parallel & (p > 0), np.minimum(t_out, ratio), t_out)
    visible &= t_in <= t_out
    shown = np.flatnonzero(visible)
    if len(shown) == 0:
        return out
    t0, t1 = t_in[shown], t_out[shown]
    enter = np.where((t0 == 0)[:, None], start[shown], start[shown] + t0[:, None] * delta[shown])
    leave = np.where((t1 == 1)[:, None], pts[seg[shown] + 1], start[shown] + t1[:, None] * delta[shown])
    # A visible segment continues the current piece when it starts where the previous
    # segment of the same line left the box unclipped; otherwise it opens a new piece.
    before = shown - 1
    continues = (t0 == 0) & visible[before] & (t_out[before] == 1) & (line_of[before] == line_of[shown])
    continues[0] = False
    firsts = np.flatnonzero(~continues)
    # Piece k is enter[firsts[k]] then leave[firsts[k]:firsts[k + 1]]: all of them in one array.
    rows = np.empty((len(shown) + len(firsts), 2))
    at_enter = firsts + np.arange(len(firsts))
    is_enter = np.zeros(len(rows), dtype=bool)
    is_enter[at_enter] = True
    rows[is_enter] = enter[firsts]
    rows[~is_enter] = leave
    pieces = dedupe_consecutive_many(np.split(rows, at_enter[1:]))
    for a, piece in zip(firsts, pieces, strict=True):
        if len(piece) >= min_points:
            out[usable[line_of[shown[a]]]].append(_clamp(piece, bounds))
    return out


def clip_polygon(ring: FloatArray, bounds: Box) -> list[FloatArray]:
    """Clip a closed ring to an axis-aligned box; returns the inside rings (no closing point)."""
    pts = dedupe_consecutive(ring, closed=True)
    if len(pts) < 3:
        return []
    poly = Polygon(pts)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    clipped = shapely.intersection(poly, box(*bounds))
    rings = [dedupe_consecutive(r, closed=True) for r in _rings_of(clipped)]
    return [_clamp(r, bounds) for r in rings if len(r) >= 3]


def clip_element(points: FloatArray, closed: bool, bounds: Box) -> list[FloatArray]:
    return clip_polygon(points, bounds) if closed else clip_polyline(points, bounds)


def _clamp(points: FloatArray, bounds: Box) -> FloatArray:
    # shapely's intersection can land a hair outside the box through rounding.
    out = np.asarray(points, dtype=np.float64).copy()
    np.clip(out[:, 0], bounds[0], bounds[2], out=out[:, 0])
    np.clip(out[:, 1], bounds[1], bounds[3], out=out[:, 1])
    return out


def normalise(points_m: NDArray[np.float64], extent_m: float) -> NDArray[np.float64]:
    """Tile-local metres (origin at the tile centre) -> [0, 1] by the tile's fixed extent.

    ``extent_m`` is the tile's side length; points inside the tile map into [0, 1].
    Works on any array whose last axis is (x, y).
    """
    return np.asarray(points_m, dtype=np.float64) / extent_m + 0.5


def denormalise(points_unit: NDArray[np.float64], extent_m: float) -> NDArray[np.float64]:
    """Inverse of :func:`normalise`."""
    return (np.asarray(points_unit, dtype=np.float64) - 0.5) * extent_m


def orient_like(points: FloatArray, reference: FloatArray) -> FloatArray:
    """Return ``points`` or its reverse, whichever runs the same way as ``reference``.

    Both must have the same number of points (resample first).
    """
    forward = np.abs(points - reference).sum()
    backward = np.abs(points[::-1] - reference).sum()
    return points if forward <= backward else points[::-1].copy()
