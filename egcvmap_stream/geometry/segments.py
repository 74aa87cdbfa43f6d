"""Points to segments: nearest distances, nearest vectors and one box-pruned segment index.

Polylines are ``(B, Q, 2)`` stacks (resampled elements or pieces); a closed one (a ring) is
joined back to its first vertex. Every function measures a point against each segment
``s + t v`` with ``t = clip(((p - s) . v) / |v|^2, 0, 1)`` (``|v|^2`` taken as 1 for a
zero-length segment), the same float operations in the same order everywhere, so that a
pruned measurement (``SegmentIndex``) gives bit for bit what the full one gives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.boxes import points_near_boxes, radius_gap
from egcvmap_stream.geometry.kernels import (
    displaced_compiled,
    min_distances_compiled,
    min_distances_f32_compiled,
    min_distances_within_compiled,
    near_along_compiled,
    nearest_among_reference,
    nearest_each_compiled,
)
from egcvmap_stream.geometry.points import FloatArray
from egcvmap_stream.geometry.row_kernels import near_count_compiled, nearest_rows_compiled
from egcvmap_stream.geometry.shift_kernels import shift_rows_compiled


def point_segment_distances(points: FloatArray, lines: FloatArray) -> FloatArray:
    """``(K, L, 2)`` points to ``(K, M, 2)`` polylines (pairwise by ``K``) -> ``(K, L)`` distances."""
    points = points.astype(np.float32)  # half the memory traffic; centimetres are plenty
    lines = lines.astype(np.float32)
    sx, sy = lines[:, :-1, 0], lines[:, :-1, 1]
    vx, vy = lines[:, 1:, 0] - sx, lines[:, 1:, 1] - sy  # (K, S)
    inv = 1.0 / np.maximum(vx * vx + vy * vy, 1e-12)
    c = np.ascontiguousarray
    out = min_distances_f32_compiled(c(points[..., 0]), c(points[..., 1]), c(sx), c(sy), c(vx), c(vy),
                                     np.asarray(inv, dtype=np.float32))  # float32 already: no copy
    return out.astype(np.float64)


Segments = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64],
                 NDArray[np.float64]]


def polyline_segments(polylines: NDArray[np.float64], closed: bool) -> Segments:
    """``(sx, sy, vx, vy, den)``, each ``(B, S)``: starts, directions, ``|v|^2`` (1 where 0)."""
    ends = np.roll(polylines, -1, axis=1) if closed else polylines[:, 1:]
    starts = polylines if closed else polylines[:, :-1]
    vx = ends[..., 0] - starts[..., 0]
    vy = ends[..., 1] - starts[..., 1]
    len2 = vx * vx + vy * vy
    sx, sy = _xy(starts)
    return sx, sy, np.ascontiguousarray(vx), np.ascontiguousarray(vy), np.where(len2 > 0, len2, 1.0)


def _xy(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The x and y of points ``(..., 2)`` as two contiguous arrays, as the kernels take them."""
    return np.ascontiguousarray(points[..., 0]), np.ascontiguousarray(points[..., 1])


def point_to_polyline_mean(
    points: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool
) -> NDArray[np.float64]:
    """``(A, B)``: mean over ``points[a]``'s points of the distance to polyline ``polylines[b]``.

    ``points``: ``(A, P, 2)``; ``polylines``: ``(B, Q, 2)`` with ``Q >= 2`` vertices, joined
    back to the first vertex when ``closed``.
    """
    a = np.asarray(points, dtype=np.float64)
    b = np.asarray(polylines, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), dtype=np.float64)
    rows = np.repeat(np.arange(len(a)), len(b))
    lines = np.tile(np.arange(len(b)), len(a))
    dist = min_distances_compiled(*_xy(a[rows]), *polyline_segments(b, closed), lines)
    return dist.reshape(len(a), len(b), -1).mean(axis=2)


def pairwise_polyline_mean(
    points: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool
) -> NDArray[np.float64]:
    """``(K,)``: ``point_to_polyline_mean`` of ``points[k]`` to ``polylines[k]`` only, bit for bit."""
    rows = np.arange(len(points))
    return indexed_polyline_mean(points, polylines, closed, rows, rows)


def indexed_polyline_mean(
    points: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool,
    point_rows: NDArray[np.intp], line_rows: NDArray[np.intp],
) -> NDArray[np.float64]:
    """``(K,)``: ``point_to_polyline_mean`` of ``points[point_rows[k]]`` to ``polylines[line_rows[k]]``
    (bit for bit), the polylines' segments set up once however many pairs use them."""
    if len(point_rows) == 0:
        return np.zeros(0, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)[point_rows]
    dist = min_distances_compiled(*_xy(pts), *polyline_segments(polylines, closed),
                                  np.asarray(line_rows, dtype=np.intp))
    return dist.mean(axis=1)


def nearest_vectors(
    points: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool
) -> NDArray[np.float64]:
    """``(P, 2)``: from each point to its nearest point on any of ``polylines`` ``(B, Q, 2)``.

    Of equally near segments the first (polyline by polyline, segment by segment) wins. Rows
    are inf when there is no polyline.
    """
    if len(polylines) == 0:
        return np.full((len(points), 2), np.inf)
    each = nearest_vectors_each(points, polylines, closed)  # (P, B, 2)
    best = (each[..., 0] * each[..., 0] + each[..., 1] * each[..., 1]).argmin(axis=1)
    return each[np.arange(len(points)), best]


def point_to_polylines_min(
    points: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool
) -> NDArray[np.float64]:
    """``(P,)``: each point's distance to the nearest of ``polylines`` ``(B, Q, 2)`` (inf if none)."""
    if len(polylines) == 0:
        return np.full(len(points), np.inf)
    return np.hypot(*nearest_vectors(points, polylines, closed).T)


def nearest_vectors_each(
    points: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool
) -> NDArray[np.float64]:
    """``(P, B, 2)``: from each point to its nearest point on each of ``polylines`` ``(B, Q, 2)``."""
    pts = np.asarray(points, dtype=np.float64)
    return nearest_each_compiled(*_xy(pts), *polyline_segments(polylines, closed))


def displaced_points(
    points: NDArray[np.float64], tangents: NDArray[np.float64], polylines: NDArray[np.float64], closed: bool,
    near_m: float, reach_m: float,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.float64]]:
    """Per point ``(P, 2)`` with unit tangent ``(P, 2)``: ``(in_place, displaced, vector)``.

    Of the nearest vectors to each of ``polylines`` (``nearest_vectors_each``), those *across*
    the point's direction (``|v . tangent| < near_m``) count: ``in_place`` when one is shorter
    than ``near_m``, ``displaced`` when one lies in ``[near_m, reach_m)``, ``vector`` the
    shortest of those (the first of equally short ones; 0 where none). Compiled
    (``kernels.displaced_compiled``, beside its numpy reference).
    """
    pts = np.asarray(points, dtype=np.float64)
    return displaced_compiled(*_xy(pts), *_xy(np.asarray(tangents, dtype=np.float64)),
                              *polyline_segments(polylines, closed), near_m, reach_m)


def near_and_along(
    points: NDArray[np.float64], directions: NDArray[np.float64], lines: NDArray[np.float64], radius: float,
    min_cos: float,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """``(E, P)`` twice, for open ``lines`` ``(E, L, 2)`` and ``points`` ``(P, 2)``: whether a
    segment of line ``e`` passes within ``radius`` of point ``p``, and whether one does running
    along the point's unit direction (``|cos| >= min_cos``). Compiled
    (``kernels.near_along_compiled``, beside its numpy reference)."""
    sx, sy = _xy(lines[:, :-1])
    vx = np.ascontiguousarray(lines[:, 1:, 0] - sx)
    vy = np.ascontiguousarray(lines[:, 1:, 1] - sy)
    len2 = np.maximum(vx * vx + vy * vy, 1e-12)
    return near_along_compiled(*_xy(points), *_xy(directions), sx, sy, vx, vy, len2, radius, min_cos)


def indexed_distances(
    points: NDArray[np.float64], segments: Segments, line_rows: NDArray[np.intp]
) -> NDArray[np.float64]:
    """``(K, P)``: distance of each point of ``points[k]`` ``(K, P, 2)`` to polyline ``line_rows[k]``
    of ``segments`` (``polyline_segments``), as ``point_to_polyline_mean`` measures it."""
    return min_distances_compiled(*_xy(points), *segments, np.asarray(line_rows, dtype=np.intp))


def indexed_distances_within(
    points: NDArray[np.float64], segments: Segments, line_rows: NDArray[np.intp], limit_m: float
) -> NDArray[np.float64]:
    """``indexed_distances``, except that rows whose mean distance is over ``limit_m`` may come back
    all inf (those found over it as their points are measured in order: the far ones)."""
    return min_distances_within_compiled(*_xy(points), *segments, np.asarray(line_rows, dtype=np.intp),
                                         limit_m)


def indexed_nearest_vectors(
    points: NDArray[np.float64], segments: Segments, line_rows: NDArray[np.intp]
) -> NDArray[np.float64]:
    """``(K, P, 2)``: ``nearest_vectors`` of the points of ``points[k]`` to polyline ``line_rows[k]``."""
    return nearest_rows_compiled(*_xy(points), *segments, np.asarray(line_rows, dtype=np.intp))


def count_near(
    points: NDArray[np.float64], segments: Segments, lines: NDArray[np.intp], radius: float
) -> int:
    """How many of ``points`` ``(P, 2)`` lie closer than ``radius`` to the nearest of the polylines
    ``lines`` of ``segments``: ``(point_to_polylines_min(points, those) < radius).sum()``, bit for bit."""
    return int(near_count_compiled(*_xy(points), *segments, np.asarray(lines, dtype=np.intp), radius))


def displaced_rows(
    points: NDArray[np.float64], offsets: NDArray[np.float64], first: NDArray[np.intp],
    last: NDArray[np.intp], polylines: NDArray[np.float64], closed: bool, near_m: float, reach_m: float,
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.float64]]:
    """``displaced_points`` of each row of ``points`` ``(G, P, 2)`` (``P >= 2``), moved by
    ``-offsets[g]``, with the unit tangents of the unmoved row (a ring's: next minus previous
    point; a line's: ``np.gradient`` along it), against its own polylines
    ``polylines[first[g]:last[g]]``, of those the ones whose box lies within ``reach_m`` of the
    row's (the others can be neither in place nor displaced): ``(G, P)``, ``(G, P)``, ``(G, P, 2)``.
    One compiled pass (``shift_kernels.shift_rows_compiled``, beside its numpy reference)."""
    if points.shape[1] < 2:
        raise ValueError("rows need at least 2 points for their tangents")
    c = np.ascontiguousarray
    return shift_rows_compiled(c(points, dtype=np.float64), c(offsets, dtype=np.float64),
                               c(polylines, dtype=np.float64), closed, c(first, dtype=np.intp),
                               c(last, dtype=np.intp), radius_gap(reach_m), near_m, reach_m)


#: Segments per unit of a ``SegmentIndex``: a unit's box prunes most of a long line's segments.
SEGMENTS_PER_UNIT = 5


@dataclass(frozen=True, slots=True)
class SegmentIndex:
    """Polylines ``(B, Q, 2)`` as units of ``SEGMENTS_PER_UNIT`` consecutive segments, in order.

    Per unit ``(U, C)``: starts, directions, ``|v|^2`` (1 if 0), and ``(U, 4)`` boxes
    ``[xmin, ymin, xmax, ymax]``; ``boxes`` the same per polyline, ``units`` per polyline.
    The arrays hold the very values ``nearest_vectors`` computes, and the units keep its
    order of segments (unit ``u`` of polyline ``b`` is ``b * units + u``; a last short unit
    repeats its last segment, which measures the same), so distances measured on a subset
    of them are bit for bit the ones it measures.
    """

    sx: NDArray[np.float64]
    sy: NDArray[np.float64]
    vx: NDArray[np.float64]
    vy: NDArray[np.float64]
    den: NDArray[np.float64]
    unit_boxes: NDArray[np.float64]
    boxes: NDArray[np.float64]
    units: int

    @classmethod
    def of(cls, polylines: NDArray[np.float64], closed: bool) -> SegmentIndex:
        ends = np.roll(polylines, -1, axis=1) if closed else polylines[:, 1:]
        starts = polylines if closed else polylines[:, :-1]
        v = ends - starts
        len2 = (v * v).sum(axis=2)
        den = np.where(len2 > 0, len2, 1.0)
        b, s = len2.shape
        units = -(-s // SEGMENTS_PER_UNIT)
        pad = np.minimum(np.arange(units * SEGMENTS_PER_UNIT), s - 1)

        def unit(a: NDArray[np.float64]) -> NDArray[np.float64]:
            return a[:, pad].reshape(b * units, SEGMENTS_PER_UNIT, *a.shape[2:])

        us, ue = unit(starts), unit(ends)
        unit_boxes = np.concatenate([np.minimum(us, ue).min(axis=1), np.maximum(us, ue).max(axis=1)], axis=1)
        boxes = np.concatenate([polylines.min(axis=1), polylines.max(axis=1)], axis=1)
        c = np.ascontiguousarray  # the layout the compiled kernels are built for
        return cls(c(us[..., 0]), c(us[..., 1]), c(unit(v[..., 0])), c(unit(v[..., 1])), c(unit(den)),
                   unit_boxes, boxes, units)

    def nearest(
        self, x: NDArray[np.float64], y: NDArray[np.float64], point: NDArray[np.intp], line: NDArray[np.intp],
        radius: float,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
        """``nearest_vectors`` for points ``(x, y)`` among candidates: ``(ox, oy, found)`` per point.

        Point ``point[k]`` is measured against the segments of polyline ``line[k]`` (pairs
        unique, in any order) when the polyline's box lies within ``radius`` of it, in the
        units whose box does too. Among
        equally near segments the first in the index's order wins, as in ``nearest_vectors``:
        where a point's nearest segment lies within ``radius``, its vector is the same, bit for
        bit. Points without a candidate: ``found`` False, 0.
        The numpy reference of ``alignment_kernels.pieces_nearest_compiled``.
        """
        near = points_near_boxes(x[point], y[point], self.boxes[line], radius)
        near_point, unit = self.near_units(x, y, point[near], line[near], radius)
        return nearest_among_reference(x, y, near_point, unit, self.sx, self.sy, self.vx, self.vy, self.den)

    def near_units(
        self, x: NDArray[np.float64], y: NDArray[np.float64], point: NDArray[np.intp], line: NDArray[np.intp],
        radius: float,
    ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """The pairs ``(point, unit)`` of the units of polylines ``line[k]`` near ``point[k]``."""
        unit = (line[:, None] * self.units + np.arange(self.units)[None, :]).ravel()
        point = np.repeat(point, self.units)
        near = points_near_boxes(x[point], y[point], self.unit_boxes[unit], radius)
        return point[near], unit[near]
