"""Many rows of points against indexed lines, compiled with numba, each beside its numpy reference.

The updater measures all elements of a tile against one table of segments (every element
resampled once), row ``k`` against the line(s) it names, instead of one call per element.
Same rules as :mod:`egcvmap_stream.geometry.kernels`: each compiled kernel performs exactly
the float operations of its ``*_reference``, and the property tests assert equality.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry.kernels import (
    F64,
    displaced_reference,
    nearest_among_reference,
    nearest_each_reference,
    nearest_on_line,
)
from egcvmap_stream.geometry.points import DUPLICATE_EPS
from egcvmap_stream.geometry.resampling import resample_stack_counted


@numba.njit(cache=True, nogil=True)
def nearest_rows_compiled(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                          line_of: NDArray[np.intp]) -> F64:
    """``(K, P, 2)``: from point ``p`` of row ``k`` (``px[k, p]``) to its nearest point on polyline
    ``line_of[k]`` of segments ``(B, S)``, the float operations of :func:`nearest_each_compiled`."""
    n_rows, n_points = px.shape[0], px.shape[1]
    out = np.empty((n_rows, n_points, 2))
    for k in range(n_rows):
        b = line_of[k]
        for p in range(n_points):
            x, y = px[k, p], py[k, p]
            _, bx, by = nearest_on_line(x, y, sx, sy, vx, vy, den, b)
            out[k, p, 0] = bx
            out[k, p, 1] = by
    return out


def nearest_rows_reference(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                           line_of: NDArray[np.intp]) -> F64:
    """:func:`nearest_rows_compiled` in numpy."""
    sx, sy, vx, vy, den = (a[line_of][:, None, :] for a in (sx, sy, vx, vy, den))  # (K, 1, S)
    rx = px[:, :, None] - sx  # (K, P, S)
    ry = py[:, :, None] - sy
    t = np.clip((rx * vx + ry * vy) / den, 0.0, 1.0)
    ox = t * vx - rx
    oy = t * vy - ry
    best = (ox * ox + oy * oy).argmin(axis=2)[..., None]
    return np.stack([np.take_along_axis(ox, best, axis=2)[..., 0],
                     np.take_along_axis(oy, best, axis=2)[..., 0]], axis=2)


@numba.njit(cache=True, nogil=True)
def near_count_compiled(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                        lines: NDArray[np.intp], radius: float) -> int:
    """How many points ``(x, y)`` have their nearest point on the polylines ``lines`` (rows of
    segments ``(B, S)``) closer than ``radius``: the vector of :func:`nearest_each_compiled` to
    the nearest of them (the first of equally near, line by line), measured by ``hypot``."""
    count = 0
    for p in range(len(px)):
        best, bx, by = np.inf, 0.0, 0.0
        for b in lines:
            d2, ox, oy = nearest_on_line(px[p], py[p], sx, sy, vx, vy, den, b)
            if d2 < best:  # the first of equally near lines, as one loop over all their segments
                best, bx, by = d2, ox, oy
        if best < np.inf and np.hypot(bx, by) < radius:
            count += 1
    return count


def near_count_reference(px: F64, py: F64, sx: F64, sy: F64, vx: F64, vy: F64, den: F64,
                         lines: NDArray[np.intp], radius: float) -> int:
    """:func:`near_count_compiled` in numpy."""
    if len(lines) == 0:
        return 0
    each = nearest_each_reference(px, py, sx[lines], sy[lines], vx[lines], vy[lines], den[lines])  # (P, L, 2)
    best = (each[..., 0] * each[..., 0] + each[..., 1] * each[..., 1]).argmin(axis=1)
    vec = each[np.arange(len(px)), best]
    return int((np.hypot(vec[:, 0], vec[:, 1]) < radius).sum())


@numba.njit(cache=True, nogil=True)
def shift_votes_compiled(px: F64, py: F64, tx: F64, ty: F64, boxes: F64, first: NDArray[np.intp],
                         last: NDArray[np.intp], line_boxes: F64, gap: float, sx: F64, sy: F64, vx: F64,
                         vy: F64, den: F64, near_m: float,
                         reach_m: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_], F64]:
    """:func:`displaced_compiled` of each row ``g`` of points ``(G, P)`` (unit tangents ``tx``,
    ``ty``) against the polylines ``first[g] .. last[g] - 1`` of segments ``(M, S)``, of those
    the ones whose box lies within ``gap`` of the row's box ``boxes[g]`` on both axes
    (``boxes_within``): ``(G, P)`` in place, ``(G, P)`` displaced, ``(G, P, 2)`` vectors."""
    n_rows, n_points = px.shape[0], px.shape[1]
    in_place = np.zeros((n_rows, n_points), dtype=np.bool_)
    displaced = np.zeros((n_rows, n_points), dtype=np.bool_)
    out = np.zeros((n_rows, n_points, 2))
    near = np.zeros(line_boxes.shape[0], dtype=np.bool_)
    for g in range(n_rows):
        for b in range(first[g], last[g]):
            sep_x = max(boxes[g, 0] - line_boxes[b, 2], line_boxes[b, 0] - boxes[g, 2])
            sep_y = max(boxes[g, 1] - line_boxes[b, 3], line_boxes[b, 1] - boxes[g, 3])
            near[b] = sep_x <= gap and sep_y <= gap
        for p in range(n_points):
            x, y = px[g, p], py[g, p]
            shortest = np.inf
            for b in range(first[g], last[g]):
                if not near[b]:
                    continue
                _, bx, by = nearest_on_line(x, y, sx, sy, vx, vy, den, b)
                dist = np.hypot(bx, by)
                if not abs(bx * tx[g, p] + by * ty[g, p]) < near_m:
                    continue
                if dist < near_m:
                    in_place[g, p] = True
                elif dist < reach_m and dist < shortest:
                    shortest = dist
                    displaced[g, p] = True
                    out[g, p, 0] = bx
                    out[g, p, 1] = by
    return in_place, displaced, out


def shift_votes_reference(px: F64, py: F64, tx: F64, ty: F64, boxes: F64, first: NDArray[np.intp],
                          last: NDArray[np.intp], line_boxes: F64, gap: float, sx: F64, sy: F64, vx: F64,
                          vy: F64, den: F64, near_m: float,
                          reach_m: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_], F64]:
    """:func:`shift_votes_compiled` in numpy, row by row through :func:`displaced_reference`."""
    in_place = np.zeros(px.shape, dtype=bool)
    displaced = np.zeros(px.shape, dtype=bool)
    out = np.zeros((*px.shape, 2))
    for g in range(len(px)):
        own = line_boxes[first[g]:last[g]]
        sep_x = np.maximum(boxes[g, 0] - own[:, 2], own[:, 0] - boxes[g, 2])
        sep_y = np.maximum(boxes[g, 1] - own[:, 3], own[:, 1] - boxes[g, 3])
        lines = first[g] + np.flatnonzero((sep_x <= gap) & (sep_y <= gap))
        if len(lines) == 0:
            continue
        segments = (sx[lines], sy[lines], vx[lines], vy[lines], den[lines])
        in_place[g], displaced[g], out[g] = displaced_reference(px[g], py[g], tx[g], ty[g], *segments, near_m,
                                                                reach_m)
    return in_place, displaced, out


@numba.njit(cache=True, nogil=True)
def grouped_distances_compiled(px: F64, py: F64, row_boxes: F64, first: NDArray[np.intp],
                               last: NDArray[np.intp], boxes: F64, units: int, unit_boxes: F64, gap: float,
                               sx: F64, sy: F64, vx: F64, vy: F64, den: F64) -> F64:
    """``(G, P)``: the distance (``hypot``) of point ``p`` of row ``g`` to its nearest segment among
    the polylines ``first[g] .. last[g] - 1`` (units ``(U, C)``, polyline ``b`` holding units
    ``b * units ...``) whose box lies within ``gap`` of the row's box ``row_boxes[g]``
    (``box_pairs_compiled``), in the units whose box and their polyline's, widened by ``gap``,
    hold the point (``kernels.nearest_among_reference`` of those pairs); inf where none does."""
    n_rows, n_points = px.shape[0], px.shape[1]
    out = np.full((n_rows, n_points), np.inf)
    near = np.zeros(boxes.shape[0], dtype=np.bool_)
    for g in range(n_rows):
        mark_near_lines(row_boxes, g, boxes, first, last, gap, near)
        for p in range(n_points):
            found, _, ox, oy, _ = nearest_unit_in_lines(px[g, p], py[g, p], first[g], last[g], near, boxes,
                                                        units, unit_boxes, gap, sx, sy, vx, vy, den, -1.0)
            if found:
                out[g, p] = np.hypot(ox, oy)
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def nearest_unit_in_lines(x: float, y: float, lo: int, hi: int, near: NDArray[np.bool_], boxes: F64,
                          units: int, unit_boxes: F64, gap: float, sx: F64, sy: F64, vx: F64, vy: F64,
                          den: F64, stop: float) -> tuple[bool, bool, float, float, int]:
    """``(found, close, ox, oy, unit)``: the offset of ``(x, y)`` to its nearest segment among the
    units of the polylines ``lo .. hi - 1`` marked ``near`` whose box, and the unit's, widened
    by ``gap``, hold the point (of equally near, the first unit), and that unit (-1 if none);
    ``close`` when the search stopped at a squared distance under ``stop`` (never for a negative
    ``stop``), at ``unit``."""
    low, pick, ox, oy, found = np.inf, -1, 0.0, 0.0, False
    for b in range(lo, hi):
        if not (near[b] and holds_point(boxes, b, x, y, gap)):
            continue
        for u in range(b * units, b * units + units):
            if not holds_point(unit_boxes, u, x, y, gap):
                continue
            best, bx, by = nearest_on_line(x, y, sx, sy, vx, vy, den, u)
            if best < low or (best == low and not found):
                low, pick, ox, oy, found = best, u, bx, by, True
            if low < stop:
                return found, True, ox, oy, pick
    return found, False, ox, oy, pick


def grouped_distances_reference(px: F64, py: F64, row_boxes: F64, first: NDArray[np.intp],
                                last: NDArray[np.intp], boxes: F64, units: int, unit_boxes: F64, gap: float,
                                sx: F64, sy: F64, vx: F64, vy: F64, den: F64) -> F64:
    """:func:`grouped_distances_compiled` in numpy: the box pairs, then every point of a pair
    against the units of its polyline whose boxes hold it (``kernels.nearest_among_reference``)."""
    group, line = box_pairs_reference(row_boxes, first, last, boxes, gap)
    m = px.shape[1]
    point = (group[:, None] * m + np.arange(m)[None, :]).ravel()
    line = np.repeat(line, m)
    x, y = px.ravel(), py.ravel()
    near = _holds(boxes[line], x[point], y[point], gap)
    point, line = point[near], line[near]
    unit = (line[:, None] * units + np.arange(units)[None, :]).ravel()
    point = np.repeat(point, units)
    near = _holds(unit_boxes[unit], x[point], y[point], gap)
    ox, oy, found = nearest_among_reference(x, y, point[near], unit[near], sx, sy, vx, vy, den)
    return np.where(found, np.hypot(ox, oy), np.inf).reshape(px.shape)


def _holds(boxes: F64, x: F64, y: F64, gap: float) -> NDArray[np.bool_]:
    """Whether each box ``[xmin, ymin, xmax, ymax]``, widened by ``gap``, holds its point."""
    return ((x >= boxes[:, 0] - gap) & (x <= boxes[:, 2] + gap)
            & (y >= boxes[:, 1] - gap) & (y <= boxes[:, 3] + gap))


@numba.njit(cache=True, nogil=True)
def masked_median_compiled(values: F64, mask: NDArray[np.bool_]) -> F64:
    """``(G, C)``: per row ``g``, the median of ``values[g, mask[g]]`` ``(G, P, C)`` along its
    points, column by column, as ``np.median`` takes it (the middle value, or the mean of the two
    middle ones); nan where a row selects nothing."""
    n_rows, n_points, n_cols = values.shape
    out = np.full((n_rows, n_cols), np.nan)
    picked = np.empty(n_points)
    for g in range(n_rows):
        for c in range(n_cols):
            count = 0
            for p in range(n_points):
                if mask[g, p]:
                    picked[count] = values[g, p, c]
                    count += 1
            if count == 0:
                continue
            ordered = np.sort(picked[:count])
            half = count // 2
            out[g, c] = ordered[half] if count % 2 == 1 else (ordered[half - 1] + ordered[half]) / 2.0
    return out


def masked_median_reference(values: F64, mask: NDArray[np.bool_]) -> F64:
    """:func:`masked_median_compiled` in numpy."""
    out = np.full((values.shape[0], values.shape[2]), np.nan)
    for g in range(len(values)):
        if mask[g].any():
            out[g] = np.median(values[g][mask[g]], axis=0)
    return out


#: What :func:`explained_in_order_compiled` decides for each item, in the updater's terms.
REMOVED, MERGED, UNCHANGED, FRAGMENT, HELD, ADDED = range(6)


@numba.njit(cache=True, nogil=True)
def explained_in_order_compiled(px: F64, py: F64, lines: tuple[F64, F64, F64, F64, F64],
                                rings: tuple[F64, F64, F64, F64, F64], kept_rows: NDArray[np.intp],
                                kept_class: NDArray[np.intp], item_rows: NDArray[np.intp],
                                item_class: NDArray[np.intp], item_ring: NDArray[np.bool_],
                                item_candidate: NDArray[np.bool_], item_gate: NDArray[np.bool_],
                                radius: float, candidate_radius: float, share: float,
                                merge_share: float) -> NDArray[np.int64]:
    """The items in order, each against the rows kept before it: a previous element
    (``item_candidate`` False) is ``REMOVED`` unless ``item_gate`` (its test keeps it), else
    ``MERGED`` when explained at ``merge_share`` within ``radius``, else ``UNCHANGED`` and kept;
    a candidate is ``FRAGMENT`` when explained at ``share`` within ``candidate_radius``, else
    ``HELD`` unless ``item_gate`` (its test adds it), else ``ADDED`` and kept. Explained at a
    share within a radius: that share of the row's points (``px[row]``, ``py[row]``) have their
    nearest point on the kept rows of the item's class (segments ``rings`` or ``lines`` of
    every row, the first of equally near rows in kept order, as :func:`near_count_compiled`)
    closer than the radius. The segments are the rows' own (``px``, ``py``): a kept row whose
    box lies further than the larger radius from a point (with ``boxes.radius_gap``'s slack)
    is not measured, as its every segment is further than any that counts, and so neither the
    nearest counted nor a tie with it."""
    n_points = px.shape[1]
    reach = max(radius, candidate_radius)
    gap = reach * (1.0 + 1e-9) + 1e-9  # boxes.radius_gap(reach)
    row_boxes = _row_boxes(px, py)
    kept = np.empty(len(kept_rows) + len(item_rows), dtype=np.intp)
    classes = np.empty(len(kept), dtype=np.intp)
    n_kept = len(kept_rows)
    kept[:n_kept] = kept_rows
    classes[:n_kept] = kept_class
    out = np.empty(len(item_rows), dtype=np.int64)
    for k in range(len(item_rows)):
        if not item_candidate[k] and not item_gate[k]:
            out[k] = REMOVED
            continue
        row, cls = item_rows[k], item_class[k]
        sx, sy, vx, vy, den = rings if item_ring[k] else lines
        within = candidate_radius if item_candidate[k] else radius
        count = 0
        for p in range(n_points):
            best, bx, by = np.inf, 0.0, 0.0
            x, y = px[row, p], py[row, p]
            for q in range(n_kept):
                if classes[q] != cls or not holds_point(row_boxes, kept[q], x, y, gap):
                    continue
                d2, ox, oy = nearest_on_line(x, y, sx, sy, vx, vy, den, kept[q])
                if d2 < best:
                    best, bx, by = d2, ox, oy
            if best < np.inf and np.hypot(bx, by) < within:
                count += 1
        if count / n_points >= (share if item_candidate[k] else merge_share):
            out[k] = FRAGMENT if item_candidate[k] else MERGED
        elif item_candidate[k] and not item_gate[k]:
            out[k] = HELD
        else:
            out[k] = ADDED if item_candidate[k] else UNCHANGED
            kept[n_kept], classes[n_kept] = row, cls
            n_kept += 1
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def mark_near_lines(row_boxes: F64, g: int, boxes: F64, first: NDArray[np.intp], last: NDArray[np.intp],
                    gap: float, near: NDArray[np.bool_]) -> None:
    """``near[b]``, for the polylines ``first[g] .. last[g] - 1``: whether polyline ``b``'s box lies
    within ``gap`` of row ``g``'s box (both ``[xmin, ymin, xmax, ymax]``)."""
    for b in range(first[g], last[g]):
        sep_x = max(row_boxes[g, 0] - boxes[b, 2], boxes[b, 0] - row_boxes[g, 2])
        sep_y = max(row_boxes[g, 1] - boxes[b, 3], boxes[b, 1] - row_boxes[g, 3])
        near[b] = sep_x <= gap and sep_y <= gap


@numba.njit(cache=True, nogil=True, inline="always")
def holds_point(boxes: F64, b: int, x: float, y: float, gap: float) -> bool:
    """Whether box ``b`` ``[xmin, ymin, xmax, ymax]``, widened by ``gap``, holds ``(x, y)``."""
    return (x >= boxes[b, 0] - gap and x <= boxes[b, 2] + gap
            and y >= boxes[b, 1] - gap and y <= boxes[b, 3] + gap)


@numba.njit(cache=True, nogil=True)
def _row_boxes(px: F64, py: F64) -> F64:
    """``(R, 4)`` boxes ``[xmin, ymin, xmax, ymax]`` of rows of points; a row with a NaN gets a box
    that holds every point, so nothing is skipped for it."""
    out = np.empty((px.shape[0], 4))
    for r in range(px.shape[0]):
        x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
        for p in range(px.shape[1]):
            x, y = px[r, p], py[r, p]
            if x != x or y != y:
                x0, y0, x1, y1 = -np.inf, -np.inf, np.inf, np.inf
                break
            x0, x1 = min(x0, x), max(x1, x)
            y0, y1 = min(y0, y), max(y1, y)
        out[r, 0], out[r, 1], out[r, 2], out[r, 3] = x0, y0, x1, y1
    return out


def explained_in_order_reference(px: F64, py: F64, lines: tuple[F64, F64, F64, F64, F64],
                                 rings: tuple[F64, F64, F64, F64, F64], kept_rows: NDArray[np.intp],
                                 kept_class: NDArray[np.intp], item_rows: NDArray[np.intp],
                                 item_class: NDArray[np.intp], item_ring: NDArray[np.bool_],
                                 item_candidate: NDArray[np.bool_], item_gate: NDArray[np.bool_],
                                 radius: float, candidate_radius: float, share: float,
                                 merge_share: float) -> NDArray[np.int64]:
    """:func:`explained_in_order_compiled` item by item through :func:`near_count_reference`."""
    kept, classes = list(kept_rows.tolist()), list(kept_class.tolist())
    out = np.empty(len(item_rows), dtype=np.int64)
    for k, (row, cls) in enumerate(zip(item_rows.tolist(), item_class.tolist(), strict=True)):
        candidate, gate = bool(item_candidate[k]), bool(item_gate[k])
        if not candidate and not gate:
            out[k] = REMOVED
            continue
        same = np.array([r for r, c in zip(kept, classes, strict=True) if c == cls], dtype=np.intp)
        count = near_count_reference(px[row], py[row], *(rings if item_ring[k] else lines), same,
                                     candidate_radius if candidate else radius)
        if count / px.shape[1] >= (share if candidate else merge_share):
            out[k] = FRAGMENT if candidate else MERGED
        elif candidate and not gate:
            out[k] = HELD
        else:
            out[k] = ADDED if candidate else UNCHANGED
            kept.append(row)
            classes.append(cls)
    return out


def warm_up() -> None:
    """Compile (or load from the cache) every row kernel."""
    one, row, index = np.zeros((1, 1)), np.zeros(1), np.zeros(1, dtype=np.intp)
    nearest_rows_compiled(one, one, one, one, one, one, np.ones((1, 1)), index)
    near_count_compiled(row, row, one, one, one, one, np.ones((1, 1)), index, 1.0)
    shift_votes_compiled(one, one, one, one, np.zeros((1, 4)), index, index + 1, np.zeros((1, 4)), 1.0,
                         one, one, one, one, np.ones((1, 1)), 1.0, 2.0)
    masked_median_compiled(np.zeros((1, 1, 2)), np.ones((1, 1), dtype=np.bool_))
    segments = (one, one, one, one, np.ones((1, 1)))
    flag = np.ones(1, dtype=np.bool_)
    explained_in_order_compiled(one, one, segments, segments, index, index, index, index, flag, flag, flag,
                                1.0, 2.0, 0.5, 0.8)
    box_pairs_compiled(np.zeros((1, 4)), index, index + 1, np.zeros((1, 4)), 1.0)
    grouped_distances_compiled(one, one, np.zeros((1, 4)), index, index + 1, np.zeros((1, 4)), 1,
                               np.zeros((1, 4)), 1.0, one, one, one, one, np.ones((1, 1)))
    resample_rows_compiled(np.zeros((1, 2)), index, index + 1, np.zeros(1, dtype=np.bool_), 2, DUPLICATE_EPS)


@numba.njit(cache=True, nogil=True)
def box_pairs_compiled(boxes: F64, first: NDArray[np.intp], last: NDArray[np.intp], others: F64,
                       gap: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The pairs ``(a, b)``, ``b`` in ``first[a] .. last[a] - 1``, of boxes ``[xmin, ymin, xmax, ymax]``
    whose separation is at most ``gap`` on both axes (``boxes_within``), by ``a`` then ``b``."""
    room = 0
    for a in range(boxes.shape[0]):
        room += max(last[a] - first[a], 0)
    rows, cols = np.empty(room, dtype=np.intp), np.empty(room, dtype=np.intp)
    count = 0
    for a in range(boxes.shape[0]):
        for b in range(first[a], last[a]):
            sep_x = max(boxes[a, 0] - others[b, 2], others[b, 0] - boxes[a, 2])
            sep_y = max(boxes[a, 1] - others[b, 3], others[b, 1] - boxes[a, 3])
            if sep_x <= gap and sep_y <= gap:
                rows[count], cols[count] = a, b
                count += 1
    return rows[:count].copy(), cols[:count].copy()


def box_pairs_reference(boxes: F64, first: NDArray[np.intp], last: NDArray[np.intp], others: F64,
                        gap: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """:func:`box_pairs_compiled` in numpy."""
    b = np.arange(len(others))
    in_range = (b[None, :] >= first[:, None]) & (b[None, :] < last[:, None])
    sep_x = np.maximum(boxes[:, None, 0] - others[None, :, 2], others[None, :, 0] - boxes[:, None, 2])
    sep_y = np.maximum(boxes[:, None, 1] - others[None, :, 3], others[None, :, 1] - boxes[:, None, 3])
    rows, cols = np.nonzero(in_range & (sep_x <= gap) & (sep_y <= gap))
    return rows.astype(np.intp), cols.astype(np.intp)


def resample_rows(lines: Sequence[F64], closed: Sequence[bool], n: int) -> tuple[F64, NDArray[np.int64]]:
    """``geometry.resample_many`` in one compiled pass: ``(E, n, 2)`` and each line's number of
    distinct points, bit for bit. Empty lines raise ``ValueError``."""
    sizes = np.array([p.shape[0] for p in lines], dtype=np.intp)
    if len(sizes) == 0:
        return np.zeros((0, n, 2)), np.zeros(0, dtype=np.int64)
    if n < 1 or sizes.min() == 0:
        raise ValueError("cannot resample an empty point set" if n >= 1 else "n must be >= 1")
    flat = np.ascontiguousarray(np.concatenate(lines), dtype=np.float64)
    rings = np.asarray(closed, dtype=np.bool_)
    return resample_rows_compiled(flat, np.cumsum(sizes) - sizes, sizes, rings, n,
                                  DUPLICATE_EPS)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def resample_rows_compiled(flat: F64, first: NDArray[np.intp], sizes: NDArray[np.intp],
                           closed: NDArray[np.bool_], n: int, eps: float) -> tuple[F64, NDArray[np.int64]]:
    """Row ``r`` (points ``flat[first[r]:first[r] + sizes[r]]``, a ring when ``closed[r]``) resampled
    to ``n`` points by arc length with the float operations of ``resample_stack_counted``."""
    count = len(sizes)
    out = np.empty((count, n, 2))
    distinct = np.empty(count, dtype=np.int64)
    width = 2
    for r in range(count):
        width = max(width, sizes[r] + 1)
    px, py, cum = np.empty(width), np.empty(width), np.empty(width)
    for r in range(count):
        base, ring = first[r], closed[r]
        kept = 0
        for k in range(sizes[r]):  # consecutive duplicates: within eps of the point before
            x, y = flat[base + k, 0], flat[base + k, 1]
            if k > 0:
                dx, dy = x - flat[base + k - 1, 0], y - flat[base + k - 1, 1]
                if not np.sqrt(dx * dx + dy * dy) > eps:
                    continue
            px[kept], py[kept] = x, y
            kept += 1
        if ring:  # and a ring's trailing run of points within eps of its first
            last_far = -1
            for k in range(kept):
                dx, dy = px[k] - px[0], py[k] - py[0]
                if not np.sqrt(dx * dx + dy * dy) <= eps:
                    last_far = k
            kept = max(last_far + 1, min(kept, 1))
        distinct[r] = kept
        if kept == 1:
            for i in range(n):
                out[r, i, 0], out[r, i, 1] = px[0], py[0]
            continue
        if ring:
            px[kept], py[kept] = px[0], py[0]
            kept += 1
        cum[0] = 0.0
        for k in range(kept - 1):
            dx, dy = px[k + 1] - px[k], py[k + 1] - py[k]
            cum[k + 1] = cum[k] + np.sqrt(dx * dx + dy * dy)
        total = cum[kept - 1]
        for i in range(n):
            if ring:
                t = float(i) * (total / n)
            elif n > 1:
                t = total if i == n - 1 else float(i) * (total / (n - 1))
            else:
                t = 0.0
            j = -1  # np.interp: the last knot at or before t
            for k in range(kept):
                if cum[k] <= t:
                    j += 1
            if j >= kept - 1:
                out[r, i, 0], out[r, i, 1] = px[kept - 1], py[kept - 1]
                continue
            x0, x1 = cum[j], cum[j + 1]
            for axis in range(2):
                fp = px if axis == 0 else py
                y0, y1 = fp[j], fp[j + 1]
                out[r, i, axis] = y0 if t == x0 else (y1 - y0) / (x1 - x0) * (t - x0) + y0
        if not ring and n > 1:
            out[r, n - 1, 0], out[r, n - 1, 1] = px[kept - 1], py[kept - 1]
    return out, distinct


def resample_rows_reference(flat: F64, first: NDArray[np.intp], sizes: NDArray[np.intp],
                            closed: NDArray[np.bool_], n: int, eps: float) -> tuple[F64, NDArray[np.int64]]:
    """:func:`resample_rows_compiled` in numpy (``eps`` is ``DUPLICATE_EPS``)."""
    assert eps == DUPLICATE_EPS, "the numpy resampling deduplicates at DUPLICATE_EPS"
    out = np.zeros((len(sizes), n, 2))
    distinct = np.zeros(len(sizes), dtype=np.int64)
    for ring in (False, True):
        rows = np.flatnonzero(closed == ring)
        if len(rows):
            lines = [flat[first[r]:first[r] + sizes[r]] for r in rows.tolist()]
            out[rows], distinct[rows] = resample_stack_counted(lines, n, ring)
    return out, distinct
