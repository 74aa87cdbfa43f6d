"""Trip alignment's nearest segments, every class and every piece of a round in one compiled pass.

Laying a trip onto the published map (``updater.evidence.trip_offset``) measures each point
of the trip's pieces against the published lines of its class, within a radius. A pass per
class, pairing every point with every line's box first, made a pair per point and line
(a million for a tile) before the segment index pruned them. Here the lines of all classes
are one index of units (each line's units a range of it), each piece (a run of consecutive
points) is paired with the lines of its class whose box lies near the piece's box, and only
its points are measured against those: the segments, the boxes each point is tested
against and the choice among equally near segments are ``segments.SegmentIndex.nearest``'s,
so each point's vector is the same bit for bit. :func:`pieces_nearest_reference` is the same
in numpy (``kernels.nearest_among_reference`` on every pair), tested against it.
:func:`alignment_round_compiled` is a whole round over every trip in one call: moving each
trip's points by its offset, measuring them, and keeping the pulls within the radius, trip by
trip (``alignment_round_reference`` the same in numpy).
:func:`segment_index` builds a ``SegmentIndex`` (whose ``of`` is its numpy reference) in one
compiled pass instead of some fifteen numpy calls.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.kernels import nearest_among_reference, nearest_on_line
from egcvmap_stream.geometry.segments import SEGMENTS_PER_UNIT, SegmentIndex

F64 = NDArray[np.float64]
Index = NDArray[np.intp]


@numba.njit(cache=True, nogil=True)
def pieces_nearest_compiled(x: F64, y: F64, starts: Index, first_line: Index, last_line: Index, boxes: F64,
                            first_unit: Index, units: Index, unit_boxes: F64, gap: float, sx: F64,
                            sy: F64, vx: F64, vy: F64, den: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """Per point ``(x, y)`` (piece ``g`` holds points ``starts[g] .. starts[g + 1] - 1``): the vector to
    its nearest segment among the units of lines ``first_line[g] .. last_line[g] - 1`` (line
    ``b`` holds units ``first_unit[b] ..`` , ``units[b]`` of them) whose box and the unit's,
    widened by ``gap``, hold the point; and whether it had any. Of equally near segments the
    first of the first unit wins. A line whose box lies more than twice ``gap`` from the
    piece's box holds none of its points, and is not looked at."""
    n = len(x)
    ox, oy = np.zeros(n), np.zeros(n)
    found = np.zeros(n, dtype=np.bool_)
    low = np.full(n, np.inf)
    first = np.full(n, np.iinfo(np.intp).max)
    reach = 2.0 * gap  # looser than the points' own test: no line a point would measure is left out
    for g in range(len(starts) - 1):
        start, stop = starts[g], starts[g + 1]
        if stop <= start:
            continue
        x0, y0, x1, y1 = x[start], y[start], x[start], y[start]
        for p in range(start + 1, stop):
            x0, x1 = min(x0, x[p]), max(x1, x[p])
            y0, y1 = min(y0, y[p]), max(y1, y[p])
        for b in range(first_line[g], last_line[g]):
            if (max(x0 - boxes[b, 2], boxes[b, 0] - x1) > reach
                    or max(y0 - boxes[b, 3], boxes[b, 1] - y1) > reach):
                continue
            for p in range(start, stop):
                if not (x[p] >= boxes[b, 0] - gap and x[p] <= boxes[b, 2] + gap
                        and y[p] >= boxes[b, 1] - gap and y[p] <= boxes[b, 3] + gap):
                    continue
                for u in range(first_unit[b], first_unit[b] + units[b]):
                    if not (x[p] >= unit_boxes[u, 0] - gap and x[p] <= unit_boxes[u, 2] + gap
                            and y[p] >= unit_boxes[u, 1] - gap and y[p] <= unit_boxes[u, 3] + gap):
                        continue
                    best, bx, by = nearest_on_line(x[p], y[p], sx, sy, vx, vy, den, u)
                    if best < low[p] or (best == low[p] and u < first[p]):
                        low[p], first[p] = best, u
                        ox[p], oy[p], found[p] = bx, by, True
    return ox, oy, found


def pieces_nearest_reference(x: F64, y: F64, starts: Index, first_line: Index, last_line: Index, boxes: F64,
                             first_unit: Index, units: Index, unit_boxes: F64, gap: float, sx: F64,
                             sy: F64, vx: F64, vy: F64, den: F64) -> tuple[F64, F64, NDArray[np.bool_]]:
    """:func:`pieces_nearest_compiled` in numpy: every point against every unit of its piece's
    lines whose boxes hold it (no pruning by the piece's box)."""
    piece = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    span = (last_line - first_line)[piece]
    point = np.repeat(np.arange(len(x)), span)
    line = np.concatenate([np.arange(a, b) for a, b in zip(first_line[piece], last_line[piece], strict=True)]
                          or [np.zeros(0, dtype=np.intp)]).astype(np.intp)
    near = _holds(boxes[line], x[point], y[point], gap)
    point, line = point[near], line[near]
    unit = np.concatenate([np.arange(first_unit[b], first_unit[b] + units[b]) for b in line.tolist()]
                          or [np.zeros(0, dtype=np.intp)]).astype(np.intp)
    point = np.repeat(point, units[line])
    near = _holds(unit_boxes[unit], x[point], y[point], gap)
    return nearest_among_reference(x, y, point[near], unit[near], sx, sy, vx, vy, den)


def _holds(boxes: F64, x: F64, y: F64, gap: float) -> NDArray[np.bool_]:
    """Whether each box ``[xmin, ymin, xmax, ymax]``, widened by ``gap``, holds its point."""
    return ((x >= boxes[:, 0] - gap) & (x <= boxes[:, 2] + gap)
            & (y >= boxes[:, 1] - gap) & (y <= boxes[:, 3] + gap))


@numba.njit(cache=True, nogil=True)
def alignment_round_compiled(x: F64, y: F64, piece_points: Index, piece_trip: Index, piece_class: Index,
                             active: NDArray[np.bool_], offsets: F64, first_line: Index, boxes: F64,
                             first_unit: Index, units: Index, unit_boxes: F64, gap: float, radius: float,
                             sx: F64, sy: F64, vx: F64, vy: F64, den: F64) -> tuple[F64, NDArray[np.int64]]:
    """One round of trip alignment over all trips: the points ``(x, y)`` of the pieces (piece
    ``g``: ``piece_points[g]`` points of trip ``piece_trip[g]``, class ``piece_class[g]``, whose
    lines are ``first_line[c] .. first_line[c + 1] - 1``) of the ``active`` trips, each moved by
    its trip's ``offsets``, measured by :func:`pieces_nearest_compiled`; returns the vectors
    ``(K, 2)`` of those whose nearest segment lies closer than ``radius`` (``hypot``), in the
    points' order (by trip, as the pieces are), and how many each trip has."""
    n_pieces = len(piece_points)
    taken_pieces = 0
    n = 0
    for g in range(n_pieces):
        if active[piece_trip[g]]:
            taken_pieces += 1
            n += piece_points[g]
    px, py, owner = np.empty(n), np.empty(n), np.empty(n, dtype=np.intp)
    starts = np.zeros(taken_pieces + 1, dtype=np.intp)
    lo, hi = np.empty(taken_pieces, dtype=np.intp), np.empty(taken_pieces, dtype=np.intp)
    at, source, piece = 0, 0, 0
    for g in range(n_pieces):
        trip, count = piece_trip[g], piece_points[g]
        if active[trip]:
            for k in range(count):
                px[at] = x[source + k] + offsets[trip, 0]
                py[at] = y[source + k] + offsets[trip, 1]
                owner[at] = trip
                at += 1
            lo[piece], hi[piece] = first_line[piece_class[g]], first_line[piece_class[g] + 1]
            starts[piece + 1] = at
            piece += 1
        source += count
    ox, oy, found = pieces_nearest_compiled(px, py, starts, lo, hi, boxes, first_unit, units, unit_boxes,
                                            gap, sx, sy, vx, vy, den)
    counts = np.zeros(len(active), dtype=np.int64)
    vectors = np.empty((n, 2))
    kept = 0
    for p in range(n):
        if found[p] and np.hypot(ox[p], oy[p]) < radius:
            vectors[kept, 0], vectors[kept, 1] = ox[p], oy[p]
            counts[owner[p]] += 1
            kept += 1
    return vectors[:kept].copy(), counts


def alignment_round_reference(x: F64, y: F64, piece_points: Index, piece_trip: Index, piece_class: Index,
                              active: NDArray[np.bool_], offsets: F64, first_line: Index, boxes: F64,
                              first_unit: Index, units: Index, unit_boxes: F64, gap: float, radius: float,
                              sx: F64, sy: F64, vx: F64, vy: F64, den: F64) -> tuple[F64, NDArray[np.int64]]:
    """:func:`alignment_round_compiled` in numpy."""
    owner = np.repeat(piece_trip, piece_points)
    taken_pieces, taken = active[piece_trip], active[owner]
    px = x[taken] + offsets[owner[taken], 0]
    py = y[taken] + offsets[owner[taken], 1]
    starts = np.concatenate([[0], np.cumsum(piece_points[taken_pieces])]).astype(np.intp)
    cls = piece_class[taken_pieces]
    ox, oy, found = pieces_nearest_reference(px, py, starts, first_line[cls], first_line[cls + 1], boxes,
                                             first_unit, units, unit_boxes, gap, sx, sy, vx, vy, den)
    keep = found & (np.hypot(ox, oy) < radius)
    counts = np.bincount(owner[taken][keep], minlength=len(active)).astype(np.int64)
    return np.stack([ox[keep], oy[keep]], axis=1), counts


@numba.njit(cache=True, nogil=True)
def run_sums_compiled(values: F64, starts: Index, stops: Index) -> F64:
    """``(R, 2)``: the sum of rows ``starts[r] .. stops[r] - 1`` of ``values`` ``(K, 2)`` for each
    run ``r``, added row after row from the first, as ``np.add.reduce(run, axis=0)`` adds them (a
    reduction across rows is not pairwise), bit for bit; 0 for an empty run."""
    out = np.zeros((len(starts), 2))
    for r in range(len(starts)):
        a, b = starts[r], stops[r]
        if b <= a:
            continue
        sx, sy = values[a, 0], values[a, 1]
        for k in range(a + 1, b):
            sx += values[k, 0]
            sy += values[k, 1]
        out[r, 0], out[r, 1] = sx, sy
    return out


def run_sums_reference(values: F64, starts: Index, stops: Index) -> F64:
    """:func:`run_sums_compiled` in numpy: one reduction per run."""
    return np.array([np.add.reduce(values[a:b], axis=0) for a, b in zip(starts, stops, strict=True)]
                    ).reshape(-1, 2)


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernel."""
    row, index = np.zeros(1), np.zeros(1, dtype=np.intp)
    one = np.zeros((1, 1))
    pieces_nearest_compiled(row, row, np.array([0, 1], dtype=np.intp), index, index + 1, np.zeros((1, 4)),
                            index, index + 1, np.zeros((1, 4)), 0.0, one, one, one, one, np.ones((1, 1)))
    segment_index_compiled(np.zeros((1, 2, 2)), False, 1, SEGMENTS_PER_UNIT)
    alignment_round_compiled(row, row, index + 1, index, index, np.ones(1, dtype=np.bool_), np.zeros((1, 2)),
                             np.array([0, 1], dtype=np.intp), np.zeros((1, 4)), index, index + 1,
                             np.zeros((1, 4)), 0.0, 1.0, one, one, one, one, np.ones((1, 1)))
    run_sums_compiled(np.zeros((1, 2)), index, index + 1)


def segment_index(polylines: F64, closed: bool) -> SegmentIndex:
    """``SegmentIndex.of(polylines, closed)`` in one compiled pass, array for array the same."""
    stack = np.ascontiguousarray(polylines, dtype=np.float64)
    segments = stack.shape[1] if closed else stack.shape[1] - 1
    units = -(-segments // SEGMENTS_PER_UNIT)
    arrays = segment_index_compiled(stack, closed, units, SEGMENTS_PER_UNIT)
    return SegmentIndex(*arrays, units)


@numba.njit(cache=True, nogil=True)
def segment_index_compiled(polylines: F64, closed: bool, units: int, per_unit: int
                           ) -> tuple[F64, F64, F64, F64, F64, F64, F64]:
    """``SegmentIndex.of``'s arrays: per unit ``(B * units, per_unit)`` starts ``sx, sy``,
    directions ``vx, vy`` and ``|v|^2`` (1 where 0), then ``(B * units, 4)`` unit boxes and
    ``(B, 4)`` polyline boxes; a last short unit repeats its last segment."""
    lines, q = polylines.shape[0], polylines.shape[1]
    segments = q if closed else q - 1
    rows = lines * units
    sx, sy = np.empty((rows, per_unit)), np.empty((rows, per_unit))
    vx, vy, den = np.empty((rows, per_unit)), np.empty((rows, per_unit)), np.empty((rows, per_unit))
    unit_boxes, boxes = np.empty((rows, 4)), np.empty((lines, 4))
    for b in range(lines):
        x0, y0 = polylines[b, 0, 0], polylines[b, 0, 1]
        x1, y1 = x0, y0
        for p in range(1, q):
            x0, x1 = min(x0, polylines[b, p, 0]), max(x1, polylines[b, p, 0])
            y0, y1 = min(y0, polylines[b, p, 1]), max(y1, polylines[b, p, 1])
        boxes[b, 0], boxes[b, 1], boxes[b, 2], boxes[b, 3] = x0, y0, x1, y1
        for u in range(units):
            r = b * units + u
            for c in range(per_unit):
                s = min(u * per_unit + c, segments - 1)
                e = (s + 1) % q
                ax, ay = polylines[b, s, 0], polylines[b, s, 1]
                ex, ey = polylines[b, e, 0], polylines[b, e, 1]
                dx, dy = ex - ax, ey - ay
                length2 = dx * dx + dy * dy
                sx[r, c], sy[r, c], vx[r, c], vy[r, c] = ax, ay, dx, dy
                den[r, c] = length2 if length2 > 0 else 1.0
                lo_x, hi_x = min(ax, ex), max(ax, ex)
                lo_y, hi_y = min(ay, ey), max(ay, ey)
                if c > 0:  # the unit's box so far
                    lo_x, lo_y = min(unit_boxes[r, 0], lo_x), min(unit_boxes[r, 1], lo_y)
                    hi_x, hi_y = max(unit_boxes[r, 2], hi_x), max(unit_boxes[r, 3], hi_y)
                unit_boxes[r, 0], unit_boxes[r, 1] = lo_x, lo_y
                unit_boxes[r, 2], unit_boxes[r, 3] = hi_x, hi_y
    return sx, sy, vx, vy, den, unit_boxes, boxes
