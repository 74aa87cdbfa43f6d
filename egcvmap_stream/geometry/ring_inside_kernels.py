"""Which points lie strictly inside a simple ring, decided where floats can decide it (numba).

A trip's coverage ring is tested as GEOS tests a polygon: ``shapely.contains_xy(
shapely.make_valid(shapely.Polygon(ring)), x, y)``, true in the interior, false on the
boundary and outside. GEOS decides with robust (exact) orientation predicates; these kernels
decide with floats and say where floats cannot:

* :func:`simple_vertices_compiled` proves a ring simple (no two edges meet but neighbours at
  their shared vertex), each test with a margin, so GEOS finds it valid and ``make_valid``
  leaves it as it is. A ring it cannot prove simple (crossing or touching itself, too few
  distinct points, zero area, nearly so) gets no vertices: the caller asks GEOS.
* :func:`inside_points_compiled` and :func:`inside_grid_compiled` count the ring's crossings
  of a ray from each point. Every orientation is taken with a relative error bound far above
  the one of its float formula (Shewchuk's ``ccwerrboundA``, 3.3e-16): a sign outside the
  bound is the exact sign, and a point whose sign falls inside it, one on or within rounding
  of an edge or vertex, is ``AMBIGUOUS``, for the caller to ask GEOS about that point alone.
  The points kernel tests a point against the edges spanning its slab between two vertex
  heights only; the grid kernel reads one row at a time: the edges crossing the row's
  height, each crossing's abscissa computed once, only the cells within rounding of it
  tested by orientation. ``ring_points_compiled`` and ``ring_grid_compiled`` do both steps
  in one call (every point ``AMBIGUOUS`` for a ring not proved simple).

Pure-numpy references (``*_reference``) take the same decisions, array for array
(``tests/test_ring_inside_kernels.py`` checks both against each other and against shapely).
Cached on disk (``cache=True``) and compiled by :func:`warm_up` (``kernels.warm_up`` calls it).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I8 = NDArray[np.int8]
I64 = NDArray[np.int64]

OUTSIDE, INSIDE, AMBIGUOUS = 0, 1, 2

#: An orientation is trusted beyond this share of the magnitude of its two products: some
#: three thousand times the rounding bound of its formula.
ORIENTATION_MARGIN = 1e-12
#: A crossing's abscissa is trusted beyond this share of its edge's abscissae (its rounding
#: is below 1e-14 of them): cells closer to it are tested by orientation.
CROSSING_MARGIN = 1e-9


@numba.njit(cache=True, nogil=True, inline="always")
def _side(ax: float, ay: float, bx: float, by: float, px: float, py: float) -> int:
    """+1 when ``p`` lies left of ``a -> b``, -1 right, 0 when floats cannot tell."""
    left = (ax - px) * (by - py)
    right = (ay - py) * (bx - px)
    det = left - right
    bound = ORIENTATION_MARGIN * (abs(left) + abs(right))
    if det > bound:
        return 1
    if det < -bound:
        return -1
    return 0


@numba.njit(cache=True, nogil=True)
def _distinct(ring: F64) -> F64:
    """``ring``'s vertices without consecutive repeats (the closing one included)."""
    n = ring.shape[0]
    out = np.empty((n, 2))
    m = 0
    for i in range(n):
        x, y = ring[i, 0], ring[i, 1]
        if m and out[m - 1, 0] == x and out[m - 1, 1] == y:
            continue
        out[m, 0] = x
        out[m, 1] = y
        m += 1
    while m > 1 and out[m - 1, 0] == out[0, 0] and out[m - 1, 1] == out[0, 1]:
        m -= 1
    return out[:m].copy()


@numba.njit(cache=True, nogil=True)
def _apart(v: F64, i: int, j: int) -> bool:
    """Whether edges ``i`` and ``j`` (not neighbours) provably share no point."""
    m = v.shape[0]
    ax, ay, bx, by = v[i, 0], v[i, 1], v[(i + 1) % m, 0], v[(i + 1) % m, 1]
    cx, cy, dx, dy = v[j, 0], v[j, 1], v[(j + 1) % m, 0], v[(j + 1) % m, 1]
    if (max(ax, bx) < min(cx, dx) or max(cx, dx) < min(ax, bx)
            or max(ay, by) < min(cy, dy) or max(cy, dy) < min(ay, by)):
        return True
    s, t = _side(ax, ay, bx, by, cx, cy), _side(ax, ay, bx, by, dx, dy)
    if s != 0 and s == t:  # c -> d lies strictly on one side of a -> b's line
        return True
    s, t = _side(cx, cy, dx, dy, ax, ay), _side(cx, cy, dx, dy, bx, by)
    return s != 0 and s == t


@numba.njit(cache=True, nogil=True)
def _turns(v: F64, i: int) -> bool:
    """Whether edge ``i`` and the next meet only at their shared vertex: they turn, or go
    on straight ahead (never folding back onto each other)."""
    m = v.shape[0]
    ax, ay = v[i, 0], v[i, 1]
    bx, by = v[(i + 1) % m, 0], v[(i + 1) % m, 1]
    cx, cy = v[(i + 2) % m, 0], v[(i + 2) % m, 1]
    if _side(ax, ay, bx, by, cx, cy) != 0:
        return True
    ahead = (bx - ax) * (cx - bx) + (by - ay) * (cy - by)
    return ahead > ORIENTATION_MARGIN * (abs((bx - ax) * (cx - bx)) + abs((by - ay) * (cy - by)))


@numba.njit(cache=True, nogil=True)
def simple_vertices_compiled(ring: F64) -> F64:
    """``(m, 2)``: the distinct vertices of ``ring`` ``(n, 2)`` when it is provably a simple
    polygon's boundary, else ``(0, 2)`` (ask GEOS)."""
    v = _distinct(ring)
    m = v.shape[0]
    none = np.zeros((0, 2))
    if m < 3 or not np.all(np.isfinite(v)):
        return none
    for i in range(m):
        if not _turns(v, i):
            return none
    for i in range(m):
        # neighbours share a vertex (tested above); with three edges all are neighbours
        for j in range(i + 2, m if i > 0 else m - 1):
            if not _apart(v, i, j):
                return none
    return v


@numba.njit(cache=True, nogil=True, inline="always")
def _point_inside(vx: F64, vy: F64, px: float, py: float) -> int:
    """``OUTSIDE``, ``INSIDE`` or ``AMBIGUOUS`` for one point (ring's bounding box tested by the caller)."""
    m = vx.shape[0]
    crossings = 0
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        ax, ay, bx, by = vx[i], vy[i], vx[j], vy[j]
        band = (ay > py) != (by > py)
        # only an edge whose box holds the point can hold it (an upper vertex, a level edge)
        if band or (min(ax, bx) <= px <= max(ax, bx) and min(ay, by) <= py <= max(ay, by)):
            s = _side(ax, ay, bx, by, px, py)
            if s == 0:
                return AMBIGUOUS
            if band and (by > ay) == (s > 0):  # the edge crosses the ray right of the point
                crossings += 1
    return crossings & 1


@numba.njit(cache=True, nogil=True)
def _slabs(vx: F64, vy: F64) -> tuple[F64, I64, I64]:
    """The ring's distinct vertex heights, and per slab between two of them the edges that
    span it (``edges[starts[s]:starts[s + 1]]``): a point strictly inside a slab can meet no
    other edge's box or cross its height."""
    levels = np.unique(vy)
    m = vx.shape[0]
    counts = np.zeros(max(len(levels) - 1, 0) + 1, dtype=np.int64)
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        low, high = min(vy[i], vy[j]), max(vy[i], vy[j])
        for s in range(np.searchsorted(levels, low), np.searchsorted(levels, high)):
            counts[s + 1] += 1
    starts = np.cumsum(counts)
    edges = np.empty(starts[-1], dtype=np.int64)
    filled = starts[:-1].copy()
    for i in range(m):
        j = i + 1 if i + 1 < m else 0
        low, high = min(vy[i], vy[j]), max(vy[i], vy[j])
        for s in range(np.searchsorted(levels, low), np.searchsorted(levels, high)):
            edges[filled[s]] = i
            filled[s] += 1
    return levels, starts, edges


@numba.njit(cache=True, nogil=True)
def inside_points_compiled(vertices: F64, points: F64) -> I8:
    """``(N,)``: ``OUTSIDE``, ``INSIDE`` or ``AMBIGUOUS`` for each of ``points`` ``(N, 2)``
    against the simple ring of ``vertices`` (``simple_vertices_compiled``). A point at a
    vertex's height is tested against every edge; any other, against its slab's edges only
    (``_slabs``): the same decisions."""
    vx, vy = vertices[:, 0].copy(), vertices[:, 1].copy()
    out = np.zeros(points.shape[0], dtype=np.int8)
    x0, x1, y0, y1 = vx.min(), vx.max(), vy.min(), vy.max()
    levels, starts, edges = _slabs(vx, vy)
    for k in range(points.shape[0]):
        px, py = points[k, 0], points[k, 1]
        if not (x0 <= px <= x1 and y0 <= py <= y1):
            continue
        s = np.searchsorted(levels, py, side="right") - 1
        if levels[s] == py:
            out[k] = _point_inside(vx, vy, px, py)
            continue
        crossings = 0
        state = 0
        for e in range(starts[s], starts[s + 1]):
            crossing = _crossing(vx, vy, edges[e], px, py)
            if crossing < 0:
                state = AMBIGUOUS
                break
            crossings += crossing
        out[k] = state if state else crossings & 1
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _crossing(vx: F64, vy: F64, i: int, px: float, py: float) -> int:
    """Whether edge ``i`` (to the next vertex, the last to the first) crosses the ray from
    ``(px, py)`` towards +x, decided exactly by the side the point lies on: 1 or 0, and -1
    when the point lies on the edge's line (``_side`` 0)."""
    j = i + 1 if i + 1 < vx.shape[0] else 0
    side = _side(vx[i], vy[i], vx[j], vy[j], px, py)
    if side == 0:
        return -1
    return 1 if (vy[j] > vy[i]) == (side > 0) else 0


@numba.njit(cache=True, nogil=True)
def inside_grid_compiled(vertices: F64, centres: F64) -> I8:
    """``(S, S)``: ``inside_points_compiled`` at the cell centres ``(centres[col],
    centres[row])`` of a square grid, one row at a time."""
    vx, vy = vertices[:, 0].copy(), vertices[:, 1].copy()
    size = centres.shape[0]
    m = vx.shape[0]
    out = np.zeros((size, size), dtype=np.int8)
    x0, x1, y0, y1 = vx.min(), vx.max(), vy.min(), vy.max()
    cross = np.empty(m)
    slack = np.empty(m)
    edge = np.empty(m, dtype=np.int64)
    for r in range(size):
        y = centres[r]
        if not y0 <= y <= y1:
            continue
        if np.any(vy == y):  # a vertex at the row's height: each cell on its own
            for c in range(size):
                x = centres[c]
                if x0 <= x <= x1:
                    out[r, c] = _point_inside(vx, vy, x, y)
            continue
        k = 0  # no vertex at y: the row meets the boundary only where edges cross it
        for i in range(m):
            j = i + 1 if i + 1 < m else 0
            ay, by = vy[i], vy[j]
            if (ay > y) != (by > y):
                ax, bx = vx[i], vx[j]
                cross[k] = ax + (y - ay) * (bx - ax) / (by - ay)
                slack[k] = CROSSING_MARGIN * (abs(ax) + abs(bx))
                edge[k] = i
                k += 1
        for c in range(size):
            x = centres[c]
            if not x0 <= x <= x1:
                continue
            crossings = 0
            state = 0
            for q in range(k):
                if x < cross[q] - slack[q]:
                    crossings += 1
                elif x <= cross[q] + slack[q]:
                    crossing = _crossing(vx, vy, edge[q], x, y)
                    if crossing < 0:
                        state = AMBIGUOUS
                        break
                    crossings += crossing
            out[r, c] = state if state else crossings & 1
    return out


@numba.njit(cache=True, nogil=True)
def ring_points_compiled(ring: F64, points: F64) -> I8:
    """``inside_points_compiled`` for ``ring`` as a trip sent it: every point ``AMBIGUOUS``
    when the ring is not provably simple."""
    vertices = simple_vertices_compiled(ring)
    if vertices.shape[0] == 0:
        return np.full(points.shape[0], AMBIGUOUS, dtype=np.int8)
    return inside_points_compiled(vertices, points)


@numba.njit(cache=True, nogil=True)
def ring_grid_compiled(ring: F64, centres: F64) -> I8:
    """``inside_grid_compiled`` for ``ring`` as a trip sent it: every cell ``AMBIGUOUS`` when
    the ring is not provably simple."""
    vertices = simple_vertices_compiled(ring)
    if vertices.shape[0] == 0:
        return np.full((centres.shape[0], centres.shape[0]), AMBIGUOUS, dtype=np.int8)
    return inside_grid_compiled(vertices, centres)


@numba.njit(cache=True, nogil=True)
def rings_points_compiled(rings: F64, ends: I64, points: F64) -> I8:
    """``(R, N)``: ``ring_points_compiled`` of ring ``r`` (``rings[ends[r - 1]:ends[r]]``, all
    rings one after another) and its own ``points[r]`` ``(R, N, 2)``, every ring in one call."""
    out = np.empty((points.shape[0], points.shape[1]), dtype=np.int8)
    start = 0
    for r in range(points.shape[0]):
        out[r] = ring_points_compiled(rings[start:ends[r]], points[r])
        start = ends[r]
    return out


# ---- pure-numpy references: the same decisions, array at a time ----

def _side_reference(ax: F64, ay: F64, bx: F64, by: F64, px: F64, py: F64) -> NDArray[np.int64]:
    left = (ax - px) * (by - py)
    right = (ay - py) * (bx - px)
    det = left - right
    bound = ORIENTATION_MARGIN * (np.abs(left) + np.abs(right))
    return np.where(det > bound, 1, np.where(det < -bound, -1, 0))


def simple_vertices_reference(ring: F64) -> F64:
    """``simple_vertices_compiled`` in numpy: every pair of edges at once."""
    ring = np.asarray(ring, dtype=np.float64)
    keep = np.ones(len(ring), dtype=bool)
    keep[1:] = np.any(ring[1:] != ring[:-1], axis=1)
    v = ring[keep]
    while len(v) > 1 and np.array_equal(v[-1], v[0]):
        v = v[:-1]
    none = np.zeros((0, 2))
    m = len(v)
    if m < 3 or not np.isfinite(v).all():
        return none
    a, b, c = v, np.roll(v, -1, axis=0), np.roll(v, -2, axis=0)
    side = _side_reference(a[:, 0], a[:, 1], b[:, 0], b[:, 1], c[:, 0], c[:, 1])
    along = (b - a) * (c - b)
    ahead = along.sum(axis=1) > ORIENTATION_MARGIN * np.abs(along).sum(axis=1)
    if not np.all((side != 0) | ahead):
        return none
    i, j = np.triu_indices(m, 2)
    pairs = ~((i == 0) & (j == m - 1))
    i, j = i[pairs], j[pairs]
    p, q, r, s = a[i], b[i], a[j], b[j]
    boxes_apart = ((np.maximum(p[:, 0], q[:, 0]) < np.minimum(r[:, 0], s[:, 0]))
                   | (np.maximum(r[:, 0], s[:, 0]) < np.minimum(p[:, 0], q[:, 0]))
                   | (np.maximum(p[:, 1], q[:, 1]) < np.minimum(r[:, 1], s[:, 1]))
                   | (np.maximum(r[:, 1], s[:, 1]) < np.minimum(p[:, 1], q[:, 1])))
    sr = _side_reference(p[:, 0], p[:, 1], q[:, 0], q[:, 1], r[:, 0], r[:, 1])
    ss = _side_reference(p[:, 0], p[:, 1], q[:, 0], q[:, 1], s[:, 0], s[:, 1])
    sp = _side_reference(r[:, 0], r[:, 1], s[:, 0], s[:, 1], p[:, 0], p[:, 1])
    sq = _side_reference(r[:, 0], r[:, 1], s[:, 0], s[:, 1], q[:, 0], q[:, 1])
    apart = boxes_apart | ((sr != 0) & (sr == ss)) | ((sp != 0) & (sp == sq))
    return v if apart.all() else none


def inside_points_reference(vertices: F64, points: F64) -> I8:
    """``inside_points_compiled`` in numpy: every point against every edge at once."""
    vx, vy, xs, ys = vertices[:, 0], vertices[:, 1], points[:, 0], points[:, 1]
    ax, ay = vx[None, :], vy[None, :]
    bx, by = np.roll(vx, -1)[None, :], np.roll(vy, -1)[None, :]
    px, py = xs[:, None], ys[:, None]
    band = (ay > py) != (by > py)
    boxed = ((np.minimum(ax, bx) <= px) & (px <= np.maximum(ax, bx))
             & (np.minimum(ay, by) <= py) & (py <= np.maximum(ay, by)))
    side = _side_reference(ax, ay, bx, by, px, py)
    ambiguous = ((band | boxed) & (side == 0)).any(axis=1)
    crossings = (band & ((by > ay) == (side > 0))).sum(axis=1)
    within = (vx.min() <= xs) & (xs <= vx.max()) & (vy.min() <= ys) & (ys <= vy.max())
    out = np.where(ambiguous, AMBIGUOUS, crossings & 1)
    return np.where(within, out, OUTSIDE).astype(np.int8)


def inside_grid_reference(vertices: F64, centres: F64) -> I8:
    """``inside_grid_compiled`` in numpy: per row, the cells against the row's crossings."""
    vx, vy = vertices[:, 0], vertices[:, 1]
    size = len(centres)
    out = np.zeros((size, size), dtype=np.int8)
    ax, ay, bx, by = vx, vy, np.roll(vx, -1), np.roll(vy, -1)
    xs = centres
    within_x = (vx.min() <= xs) & (xs <= vx.max())
    for r, y in enumerate(centres):
        if not vy.min() <= y <= vy.max():
            continue
        if np.any(vy == y):
            out[r] = inside_points_reference(vertices, np.stack([xs, np.full(size, y)], axis=1))
            continue
        band = (ay > y) != (by > y)
        eax, eay, ebx, eby = ax[band], ay[band], bx[band], by[band]
        cross = eax + (y - eay) * (ebx - eax) / (eby - eay)
        slack = CROSSING_MARGIN * (np.abs(eax) + np.abs(ebx))
        left = xs[:, None] < cross[None, :] - slack[None, :]
        near = ~left & (xs[:, None] <= cross[None, :] + slack[None, :])
        side = _side_reference(eax[None, :], eay[None, :], ebx[None, :], eby[None, :],
                               xs[:, None], np.full((size, 1), y))
        right_of = (eby > eay)[None, :] == (side > 0)
        crossings = (left | (near & right_of)).sum(axis=1)
        ambiguous = (near & (side == 0)).any(axis=1)
        row = np.where(ambiguous, AMBIGUOUS, crossings & 1)
        out[r] = np.where(within_x, row, OUTSIDE)
    return out


def rings_points_reference(rings: F64, ends: I64, points: F64) -> I8:
    """``rings_points_compiled`` in numpy: each ring proved simple, then its points tested."""
    out = np.empty(points.shape[:2], dtype=np.int8)
    for r, (start, stop) in enumerate(zip([0, *ends[:-1].tolist()], ends.tolist(), strict=True)):
        vertices = simple_vertices_reference(rings[start:stop])
        out[r] = inside_points_reference(vertices, points[r]) if len(vertices) else AMBIGUOUS
    return out


def warm_up() -> None:
    """Compile (or load from the cache) the kernels with the types coverage passes: rings
    read-only (as a trip's ``coverage_m`` comes, ``domain.frozen_points``) or not, points
    read-only or not."""
    for ring_writeable in (False, True):
        ring = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
        ring.flags.writeable = ring_writeable
        ring_grid_compiled(ring, np.array([0.5, 1.5]))
        for points_writeable in (False, True):
            points = np.array([[1.0, 1.0]])
            points.flags.writeable = points_writeable
            ring_points_compiled(ring, points)
    rings_points_compiled(np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0]]), np.array([3]), np.zeros((1, 1, 2)))
