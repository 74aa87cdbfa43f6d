"""Pure geometry on ``(N, 2)`` float64 point arrays: resampling, Chamfer, clipping, normalisation.

Closed rings (crosswalks) are stored without repeating the first point at the end; every
function that takes ``closed=True`` treats the last point as connected to the first.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
from numpy.typing import NDArray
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


def resample_many(elements: Sequence[FloatArray], closed: Sequence[bool], n: int) -> FloatArray:
    """Resample each element to ``n`` points; returns ``(E, n, 2)``."""
    if not elements:
        return np.zeros((0, n, 2), dtype=np.float64)
    return np.stack([resample(p, n, c) for p, c in zip(elements, closed, strict=True)])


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
    pts = dedupe_consecutive(points)
    if len(pts) < 2:
        return []
    start, delta = pts[:-1], np.diff(pts, axis=0)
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
    pieces: list[FloatArray] = []
    current: list[FloatArray] = []
    for i in np.flatnonzero(visible):
        enter = pts[i] if t_in[i] == 0 else start[i] + t_in[i] * delta[i]
        leave = pts[i + 1] if t_out[i] == 1 else start[i] + t_out[i] * delta[i]
        if current and not (t_in[i] == 0 and visible[i - 1] and t_out[i - 1] == 1):
            pieces.append(np.array(current))
            current = []
        if not current:
            current.append(enter)
        current.append(leave)
    if current:
        pieces.append(np.array(current))
    pieces = [dedupe_consecutive(p) for p in pieces]
    return [_clamp(p, bounds) for p in pieces if len(p) >= min_points]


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
