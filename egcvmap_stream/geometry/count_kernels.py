"""Whether enough of a row's points lie near its polylines, compiled (numba).

The evidence's observation test asks, of each row (an element's points against one trip's
pieces), whether at least a share of the points it looked at lie within each of a few radii
of their nearest segment, as ``row_kernels.grouped_distances_compiled`` measures it.
:func:`grouped_near_shares_compiled` answers that without every distance: it measures only
the points it is asked about, stops a point's search once a segment is surely within every
radius, and stops a row once every answer is settled, so it answers exactly what comparing
every distance answers (``grouped_near_shares_reference``, on the counts of
``grouped_near_counts_reference``, tested against it). Cached on disk (``cache=True``) and
compiled by :func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.kernels import nearest_on_line
from egcvmap_stream.geometry.row_kernels import (
    grouped_distances_reference,
    holds_point,
    mark_near_lines,
    nearest_unit_in_lines,
)

F64 = NDArray[np.float64]


@numba.njit(cache=True, nogil=True)
def grouped_near_shares_compiled(px: F64, py: F64, taken: NDArray[np.bool_], radii: F64, share: float,
                                 row_boxes: F64, first: NDArray[np.intp], last: NDArray[np.intp], boxes: F64,
                                 units: int, unit_boxes: F64, gap: float, sx: F64, sy: F64, vx: F64, vy: F64,
                                 den: F64) -> NDArray[np.bool_]:
    """``(R, G)``: whether ``counts[r, g] / max(taken[g].sum(), 1) >= share`` (float division, as
    numpy divides them), ``counts[r, g]`` the points of row ``g`` that ``taken`` selects lying
    closer than ``radii[r]`` (``hypot``) to their nearest segment as
    ``row_kernels.grouped_distances_compiled`` measures it: ``grouped_near_shares_reference``,
    exactly.

    A row's answers depend only on whether each count reaches ``need``, the least whole count
    whose share is ``share`` or more, so a row stops once every radius's count has reached it
    or can no longer reach it with the points left. A point's search stops at a segment so
    close that its distance is under every radius whichever segment is the nearest (``stop``:
    a margin far beyond the rounding of a squared distance). A row's points run along one
    element, so the unit where the previous point's search ended is tried first (if its box
    and its polyline's hold the point, as the full search demands): a squared distance under
    ``stop`` there settles the point as the full search would, since its nearest is at least
    that close."""
    n_rows, n_points, n_radii = px.shape[0], px.shape[1], len(radii)
    answers = np.zeros((n_radii, n_rows), dtype=np.bool_)
    counts = np.zeros(n_radii, dtype=np.int64)
    stop = (radii.min() * (1.0 - 1e-9)) ** 2 if n_radii else -1.0
    near = np.zeros(boxes.shape[0], dtype=np.bool_)
    for g in range(n_rows):
        left = 0
        for p in range(n_points):
            if taken[g, p]:
                left += 1
        looked = max(left, 1)
        need = 0
        while need / looked < share:  # the least count that answers yes (at most looked + 1)
            need += 1
            if need > looked:
                break
        counts[:] = 0
        settled = _settled(counts, need, left)
        if not settled:
            mark_near_lines(row_boxes, g, boxes, first, last, gap, near)
            settled = True  # no polyline near: no point is, every count stays 0
            for b in range(first[g], last[g]):
                if near[b]:
                    settled = False
                    break
        hint = -1
        for p in range(n_points):
            if settled:
                break
            if not taken[g, p]:
                continue
            left -= 1
            x, y = px[g, p], py[g, p]
            if (hint >= 0 and holds_point(boxes, hint // units, x, y, gap)
                    and holds_point(unit_boxes, hint, x, y, gap)
                    and nearest_on_line(x, y, sx, sy, vx, vy, den, hint)[0] < stop):
                for r in range(n_radii):
                    counts[r] += 1
            else:
                found, close, ox, oy, hint = nearest_unit_in_lines(x, y, first[g], last[g], near, boxes,
                                                                   units, unit_boxes, gap, sx, sy, vx, vy,
                                                                   den, stop)
                if close:
                    for r in range(n_radii):
                        counts[r] += 1
                elif found:
                    distance = np.hypot(ox, oy)
                    for r in range(n_radii):
                        if distance < radii[r]:
                            counts[r] += 1
            settled = _settled(counts, need, left)
        for r in range(n_radii):
            answers[r, g] = counts[r] >= need
    return answers


@numba.njit(cache=True, nogil=True, inline="always")
def _settled(counts: NDArray[np.int64], need: int, left: int) -> bool:
    """Whether every count has reached ``need`` or cannot with ``left`` more points."""
    for r in range(len(counts)):  # noqa: SIM110 (a loop compiles; a generator in all() does not)
        if counts[r] < need <= counts[r] + left:
            return False
    return True


def grouped_near_counts_reference(px: F64, py: F64, taken: NDArray[np.bool_], radii: F64, row_boxes: F64,
                                  first: NDArray[np.intp], last: NDArray[np.intp], boxes: F64, units: int,
                                  unit_boxes: F64, gap: float, sx: F64, sy: F64, vx: F64, vy: F64,
                                  den: F64) -> NDArray[np.int64]:
    """``(R, G)``: how many of the points of row ``g`` that ``taken`` selects lie closer than
    ``radii[r]`` to their nearest segment, in numpy: every distance
    (``row_kernels.grouped_distances_reference``), then the counts."""
    distances = grouped_distances_reference(px, py, row_boxes, first, last, boxes, units, unit_boxes, gap, sx,
                                            sy, vx, vy, den)
    return np.add.reduce(taken[None] & (distances[None] < radii[:, None, None]), axis=2).astype(np.int64)


def grouped_near_shares_reference(px: F64, py: F64, taken: NDArray[np.bool_], radii: F64, share: float,
                                  *index: object) -> NDArray[np.bool_]:
    """:func:`grouped_near_shares_compiled` from every count (:func:`grouped_near_counts_reference`)."""
    counts = grouped_near_counts_reference(px, py, taken, radii, *index)  # type: ignore[arg-type]
    looked = np.maximum(np.add.reduce(taken, axis=1), 1)
    answers: NDArray[np.bool_] = counts / looked >= share
    return answers


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernel."""
    one, index = np.zeros((1, 1)), np.zeros(1, dtype=np.intp)
    grouped_near_shares_compiled(one, one, np.ones((1, 1), dtype=np.bool_), np.ones(1), 0.5, np.zeros((1, 4)),
                                 index, index + 1, np.zeros((1, 4)), 1, np.zeros((1, 4)), 0.0, one, one, one,
                                 one, np.ones((1, 1)))
