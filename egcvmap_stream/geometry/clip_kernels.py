"""Polylines clipped to an axis-aligned box in one compiled pass (numba).

Liang-Barsky segment by segment, as ``clipping.clip_polylines_reference`` does in numpy over
all segments at once: consecutive duplicates dropped (within ``eps`` of the point before),
each segment's entry and exit parameters from the four half-planes in the same order, the
entry and exit points as ``start + t * delta``, a visible segment continuing the piece where
the one before it left the box unclipped, each piece deduplicated again and clamped to the
box. The float operations are the reference's, one by one, so the pieces are the same bit
for bit (``tests/test_geometry_batched.py``). Cached on disk and compiled by :func:`warm_up`.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
Index = NDArray[np.intp]


@numba.njit(cache=True, nogil=True, inline="always")
def _apart(ax: float, ay: float, bx: float, by: float, eps: float) -> bool:
    dx, dy = ax - bx, ay - by
    return np.sqrt(dx * dx + dy * dy) > eps


@numba.njit(cache=True, nogil=True)
def clip_lines_compiled(flat: F64, sizes: Index, lo_x: float, lo_y: float, hi_x: float, hi_y: float,
                        eps: float) -> tuple[F64, Index, Index]:
    """Line ``k`` (the points ``flat`` holds after those of the lines before it, ``sizes[k]``
    of them) clipped to the box: every piece's points one after another (deduplicated and
    clamped), each piece's number of points and the line it belongs to, in line order."""
    total = len(flat)
    rows = np.empty((2 * total + 1, 2))  # at most an entry and an exit per segment
    piece_size = np.empty(total + 1, dtype=np.intp)
    piece_line = np.empty(total + 1, dtype=np.intp)
    kx, ky = np.empty(total + 1), np.empty(total + 1)
    n_rows, n_pieces, base = 0, 0, 0
    for line in range(len(sizes)):
        m = 0
        for i in range(base, base + sizes[line]):  # duplicates: within eps of the point before
            if i == base or _apart(flat[i, 0], flat[i, 1], flat[i - 1, 0], flat[i - 1, 1], eps):
                kx[m], ky[m] = flat[i, 0], flat[i, 1]
                m += 1
        base += sizes[line]
        left_unclipped = False  # the segment before left the box at its end point
        for j in range(m - 1):
            sx, sy = kx[j], ky[j]
            dx, dy = kx[j + 1] - sx, ky[j + 1] - sy
            t_in, t_out, visible = 0.0, 1.0, True
            for axis in range(2):
                d, s = (dx, sx) if axis == 0 else (dy, sy)
                lo, hi = (lo_x, hi_x) if axis == 0 else (lo_y, hi_y)
                for side in range(2):  # inside: p * t <= q
                    p, q = (-d, s - lo) if side == 0 else (d, hi - s)
                    if p == 0:
                        visible = visible and not q < 0
                    elif p < 0:
                        t_in = max(t_in, q / p)
                    else:
                        t_out = min(t_out, q / p)
            visible = visible and t_in <= t_out
            if not visible:
                left_unclipped = False
                continue
            if not (t_in == 0 and left_unclipped):  # a new piece, from its entry point
                if t_in == 0:
                    rows[n_rows, 0], rows[n_rows, 1] = sx, sy
                else:
                    rows[n_rows, 0], rows[n_rows, 1] = sx + t_in * dx, sy + t_in * dy
                n_rows += 1
                piece_size[n_pieces], piece_line[n_pieces] = 1, line
                n_pieces += 1
            if t_out == 1:
                rows[n_rows, 0], rows[n_rows, 1] = kx[j + 1], ky[j + 1]
            else:
                rows[n_rows, 0], rows[n_rows, 1] = sx + t_out * dx, sy + t_out * dy
            n_rows += 1
            piece_size[n_pieces - 1] += 1
            left_unclipped = t_out == 1
    # every piece deduplicated (within eps of the row before) and clamped to the box
    out = np.empty((n_rows, 2))
    kept_size = np.empty(n_pieces, dtype=np.intp)
    n_out, first = 0, 0
    for k in range(n_pieces):
        kept = 0
        for i in range(first, first + piece_size[k]):
            if i == first or _apart(rows[i, 0], rows[i, 1], rows[i - 1, 0], rows[i - 1, 1], eps):
                x, y = rows[i, 0], rows[i, 1]
                x = x if x > lo_x else lo_x
                y = y if y > lo_y else lo_y
                out[n_out, 0] = x if x < hi_x else hi_x
                out[n_out, 1] = y if y < hi_y else hi_y
                n_out += 1
                kept += 1
        kept_size[k] = kept
        first += piece_size[k]
    return out[:n_out], kept_size, piece_line[:n_pieces].copy()


def warm_up() -> None:
    """Compile (or load from the cache) the kernel with the types clipping passes."""
    clip_lines_compiled(np.zeros((2, 2)), np.array([2], dtype=np.intp), -1.0, -1.0, 1.0, 1.0, 1e-9)
