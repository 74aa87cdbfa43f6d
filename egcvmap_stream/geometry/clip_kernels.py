"""Clipping many polylines to a box in one compiled pass (numba).

``clipping.clip_polylines_reference`` clips every segment of every line at once in numpy: some
sixty array calls, each on a few hundred values, for a tile's fused lines. The loops below
walk the same segments one by one with the same float operations (Liang-Barsky against the
four half-planes in the same order, the same divisions, NaN kept where numpy's ``maximum``,
``minimum`` and ``clip`` keep it, no fast-math), so the pieces are the same bit for bit
(``tests/test_geometry_clipping.py``). Cached on disk (``cache=True``) and compiled by
:func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: ``points.DUPLICATE_EPS``: consecutive points closer than this are one.
_DUPLICATE_EPS = 1e-9


@numba.njit(cache=True, nogil=True, inline="always")
def _kept(x: F64, y: F64, i: int) -> bool:
    """Whether point ``i`` is not a duplicate of point ``i - 1`` (``dedupe_consecutive``)."""
    dx, dy = x[i] - x[i - 1], y[i] - y[i - 1]
    return bool(np.sqrt(dx * dx + dy * dy) > _DUPLICATE_EPS)


@numba.njit(cache=True, nogil=True, inline="always")
def _clamped(v: float, lo: float, hi: float) -> float:
    # np.clip: the larger of v and lo, then the smaller of that and hi; NaN stays NaN
    low = v if (v != v or v > lo) else lo
    return low if (low != low or low < hi) else hi


@numba.njit(cache=True, nogil=True)
def clip_lines_compiled(pts: F64, sizes: I64, x_lo: float, y_lo: float, x_hi: float, y_hi: float,
                        min_points: int) -> tuple[F64, I64, I64]:
    """``clip_polylines_reference``: the polylines ``pts`` ``(N, 2)`` holds one after another
    (``sizes`` points each) clipped to the box; the pieces one after another, each's count of
    points and the line it comes from."""
    n = len(pts)
    out = np.empty((2 * n + 1, 2))
    piece_sizes = np.empty(n + 1, np.int64)
    owner = np.empty(n + 1, np.int64)
    xs, ys = np.empty(n), np.empty(n)  # one line without its consecutive duplicates
    px, py = np.empty(2 * n + 1), np.empty(2 * n + 1)  # its pieces as drawn, one after another
    drawn = np.empty(n + 1, np.int64)  # the drawn pieces' counts of points
    n_rows, n_pieces, first = 0, 0, 0
    for line in range(len(sizes)):
        m = 0
        for i in range(first, first + sizes[line]):
            if i == first or _kept(pts[:, 0], pts[:, 1], i):
                xs[m], ys[m] = pts[i, 0], pts[i, 1]
                m += 1
        first += sizes[line]
        if m < 2:
            continue
        n_drawn, n_points = 0, 0
        previous_whole = False  # the segment before was visible and left the box unclipped
        for s in range(m - 1):
            sx, sy = xs[s], ys[s]
            dx, dy = xs[s + 1] - sx, ys[s + 1] - sy
            t_in, t_out, visible = 0.0, 1.0, True
            for k in range(4):  # inside is p * t <= q, for x then y, low side then high side
                if k == 0:
                    p, q = -dx, sx - x_lo
                elif k == 1:
                    p, q = dx, x_hi - sx
                elif k == 2:
                    p, q = -dy, sy - y_lo
                else:
                    p, q = dy, y_hi - sy
                if p == 0:
                    if q < 0:
                        visible = False
                    continue
                ratio = q / p
                if p < 0:
                    if t_in != t_in or ratio != ratio:
                        t_in = np.nan
                    elif ratio > t_in:
                        t_in = ratio
                elif p > 0:
                    if t_out != t_out or ratio != ratio:
                        t_out = np.nan
                    elif ratio < t_out:
                        t_out = ratio
            if not (visible and t_in <= t_out):
                previous_whole = False
                continue
            if not (t_in == 0 and previous_whole):  # a new piece opens where the segment enters
                drawn[n_drawn] = 0
                n_drawn += 1
                if t_in == 0:
                    px[n_points], py[n_points] = sx, sy
                else:
                    px[n_points], py[n_points] = sx + t_in * dx, sy + t_in * dy
                n_points += 1
                drawn[n_drawn - 1] += 1
            if t_out == 1:
                px[n_points], py[n_points] = xs[s + 1], ys[s + 1]
            else:
                px[n_points], py[n_points] = sx + t_out * dx, sy + t_out * dy
            n_points += 1
            drawn[n_drawn - 1] += 1
            previous_whole = t_out == 1
        # each piece without its consecutive duplicates, clamped into the box, if long enough
        begin = 0
        for piece in range(n_drawn):
            kept = 0
            for i in range(begin, begin + drawn[piece]):
                if i == begin or _kept(px, py, i):
                    out[n_rows + kept, 0] = _clamped(px[i], x_lo, x_hi)
                    out[n_rows + kept, 1] = _clamped(py[i], y_lo, y_hi)
                    kept += 1
            begin += drawn[piece]
            if kept >= min_points:
                piece_sizes[n_pieces], owner[n_pieces] = kept, line
                n_pieces += 1
                n_rows += kept
    return out[:n_rows].copy(), piece_sizes[:n_pieces].copy(), owner[:n_pieces].copy()


def warm_up() -> None:
    """Compile (or load from the cache) the kernel with the types clipping passes."""
    clip_lines_compiled(np.array([[0.0, 0.0], [2.0, 0.0]]), np.array([2]), -1.0, -1.0, 1.0, 1.0, 2)
