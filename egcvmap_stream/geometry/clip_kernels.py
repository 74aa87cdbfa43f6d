"""Clipping polylines to a box in one compiled pass (numba).

:func:`clip_polylines_compiled` takes the steps of ``clipping.clip_polylines`` (its numpy
reference, tested against it bit for bit): each line's consecutive duplicates dropped, its
segments clipped one by one (Liang-Barsky), consecutive visible segments joined into pieces,
each piece's duplicates dropped and its points clamped to the box. The same float operations
in the same order, so the same pieces; a loop per segment instead of some hundred array calls.
Cached on disk (``cache=True``) and compiled by :func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.boxes import Box
from egcvmap_stream.geometry.points import DUPLICATE_EPS, FloatArray, split_rows

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
_AS_FLOAT64 = partial(np.asarray, dtype=np.float64)


@numba.njit(cache=True, nogil=True)
def clip_polylines_compiled(pts: F64, sizes: I64, x_lo: float, y_lo: float, x_hi: float, y_hi: float,
                            min_points: int, eps: float) -> tuple[F64, I64, I64]:
    """The lines ``pts`` ``(N, 2)`` holds one after another (``sizes`` points each) clipped to
    the box: every piece's points one after another ``(M, 2)``, each piece's number of points,
    and the line it is of; pieces of fewer than ``min_points`` points are left out."""
    n_lines = len(sizes)
    # a line's consecutive duplicates: a point within eps of the point before it goes
    keep = np.ones(len(pts), dtype=np.bool_)
    for i in range(1, len(pts)):
        dx, dy = pts[i, 0] - pts[i - 1, 0], pts[i, 1] - pts[i - 1, 1]
        keep[i] = math.sqrt(dx * dx + dy * dy) > eps
    rows = np.empty((2 * len(pts) + 1, 2))
    piece_size = np.zeros(len(pts) + 1, dtype=np.int64)
    piece_line = np.zeros(len(pts) + 1, dtype=np.int64)
    n_rows, n_pieces = 0, 0
    kept = np.empty(len(pts), dtype=np.int64)
    prev_visible, prev_out, prev_line = False, 0.0, -1
    start = 0
    for line in range(n_lines):
        count = 0
        for i in range(start, start + sizes[line]):
            if keep[i] or i == start:
                kept[count] = i
                count += 1
        start += sizes[line]
        for k in range(count - 1):  # the line's segments, none when it has fewer than 2 points
            a, b = kept[k], kept[k + 1]
            sx, sy = pts[a, 0], pts[a, 1]
            dx, dy = pts[b, 0] - sx, pts[b, 1] - sy
            t_in, t_out, visible = 0.0, 1.0, True
            for axis in range(2):
                d, s = (dx, sx) if axis == 0 else (dy, sy)
                lo, hi = (x_lo, x_hi) if axis == 0 else (y_lo, y_hi)
                for side in range(2):  # inside: p * t <= q
                    p, q = (-d, s - lo) if side == 0 else (d, hi - s)
                    if p == 0:
                        if q < 0:
                            visible = False
                        continue
                    ratio = q / p
                    if p < 0:
                        t_in = ratio if ratio > t_in else t_in  # np.maximum keeps the first of equals
                    else:
                        t_out = ratio if ratio < t_out else t_out
            visible = visible and t_in <= t_out
            if visible:
                joins = t_in == 0 and prev_visible and prev_out == 1 and prev_line == line
                if not joins:
                    piece_line[n_pieces] = line
                    n_pieces += 1
                    if t_in == 0:
                        rows[n_rows, 0], rows[n_rows, 1] = sx, sy
                    else:
                        rows[n_rows, 0], rows[n_rows, 1] = sx + t_in * dx, sy + t_in * dy
                    n_rows += 1
                    piece_size[n_pieces - 1] += 1
                if t_out == 1:
                    rows[n_rows, 0], rows[n_rows, 1] = pts[b, 0], pts[b, 1]
                else:
                    rows[n_rows, 0], rows[n_rows, 1] = sx + t_out * dx, sy + t_out * dy
                n_rows += 1
                piece_size[n_pieces - 1] += 1
            prev_visible, prev_out, prev_line = visible, t_out, line
    # each piece's consecutive duplicates dropped, its points clamped; short pieces left out
    out = np.empty((n_rows, 2))
    sizes_out = np.zeros(n_pieces, dtype=np.int64)
    lines_out = np.zeros(n_pieces, dtype=np.int64)
    m, taken, first = 0, 0, 0
    for g in range(n_pieces):
        begin = m
        for r in range(first, first + piece_size[g]):
            if r > first:
                dx, dy = rows[r, 0] - rows[r - 1, 0], rows[r, 1] - rows[r - 1, 1]
                if not math.sqrt(dx * dx + dy * dy) > eps:
                    continue
            x = rows[r, 0] if rows[r, 0] > x_lo else x_lo  # np.clip: the larger, then the smaller
            y = rows[r, 1] if rows[r, 1] > y_lo else y_lo
            out[m, 0] = x if x < x_hi else x_hi
            out[m, 1] = y if y < y_hi else y_hi
            m += 1
        first += piece_size[g]
        if m - begin >= min_points:
            sizes_out[taken], lines_out[taken] = m - begin, piece_line[g]
            taken += 1
        else:
            m = begin
    return out[:m].copy(), sizes_out[:taken].copy(), lines_out[:taken].copy()


def clip_polylines_one_pass(lines: Sequence[FloatArray], bounds: Box, min_points: int = 2
                            ) -> list[list[FloatArray]]:
    """``clipping.clip_polylines`` of polylines ``(N, 2)`` in one compiled call, piece for piece
    and bit for bit (each piece a view of one array, as there)."""
    out: list[list[FloatArray]] = [[] for _ in lines]
    if not lines:
        return out
    arrays = list(map(_AS_FLOAT64, lines))  # (N, 2) each, read in C: no Python-level call per line
    sizes = np.array(list(map(len, arrays)), dtype=np.int64)
    x_lo, y_lo, x_hi, y_hi = map(float, bounds)
    rows, piece_sizes, owners = clip_polylines_compiled(
        np.concatenate(arrays).reshape(-1, 2), sizes, x_lo, y_lo, x_hi, y_hi, min_points, DUPLICATE_EPS)
    for owner, piece in zip(owners.tolist(), split_rows(rows, piece_sizes), strict=True):
        out[owner].append(piece)
    return out


def warm_up() -> None:
    """Compile (or load from the cache) this module's kernel."""
    clip_polylines_compiled(np.zeros((2, 2)), np.array([2], dtype=np.int64), -1.0, -1.0, 1.0, 1.0, 2,
                            DUPLICATE_EPS)
