"""Trip alignment's nearest segments, every class and every piece of a round in one compiled pass.

Laying a trip onto the published map (``updater.evidence.trip_offset``) measures each point
of the trip's pieces against the published lines of its class, within a radius. A pass per
class, pairing every point with every line's box first, made a pair per point and line
(a million for a tile) before the segment index pruned them. Here the lines of all classes
are one index of units (each line's units a range of it), each piece (a run of consecutive
points) is paired with the lines of its class whose box lies near the piece's box, and only
its points are measured against those: the segments, the boxes each point is tested
against and the choice among equally near segments are ``kernels.nearest_in_units_compiled``'s,
so each point's vector is the same bit for bit. :func:`pieces_nearest_reference` is the same
in numpy (``kernels.nearest_among_reference`` on every pair), tested against it.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.kernels import nearest_among_reference, nearest_on_line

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


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernel."""
    row, index = np.zeros(1), np.zeros(1, dtype=np.intp)
    one = np.zeros((1, 1))
    pieces_nearest_compiled(row, row, np.array([0, 1], dtype=np.intp), index, index + 1, np.zeros((1, 4)),
                            index, index + 1, np.zeros((1, 4)), 0.0, one, one, one, one, np.ones((1, 1)))
