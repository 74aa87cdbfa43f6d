"""Line-cluster fusion of a whole class in one compiled pass (numba).

Every line cluster of a class is fused by the same few steps (members densified by arc
length, projected onto a reference, per-bin offsets averaged per trip, trimmed, smoothed and
put back on the reference; fused again on the first fusion when it ran past the reference);
per cluster in numpy that is a hundred small array calls. :func:`fuse_lines_compiled` runs
the steps for all clusters of a class over ragged arrays, performing exactly the float
operations of the numpy code (``fusion.cluster_fusion.fuse_line``, its reference): the same
sequential sums and cumulative sums, numpy's pairwise summation where numpy sums a
contiguous row, ``np.interp``'s formula, ties broken the same way. The two agree bit for
bit (``tests/test_fusion_kernels.py``). The lengths and end tangents of many trips' lines
(each trip measured on its own axis, as ``resampling.concat_axis`` measures it) are made
the same way. Cached on disk (``cache=True``) and compiled by :func:`warm_up` before a
service starts (``kernels.warm_up`` calls it; it also warms the clustering's ``box_kernels``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.geometry import box_kernels
from egcvmap_stream.geometry.kernels import project_compiled

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: Consecutive fused points closer than this are one (``points.DUPLICATE_EPS``).
_DUPLICATE_EPS = 1e-9


@numba.njit(cache=True, nogil=True)
def pairwise_sum(a: F64) -> float:
    """``a.sum()`` of a contiguous 1-D array as numpy adds it (pairwise: eight accumulators
    per block of up to 128 elements, longer stretches halved)."""
    return _pairwise(a, 0, len(a))


@numba.njit(cache=True, nogil=True)
def _pairwise_block(a: F64, first: int, n: int) -> float:
    if n < 8:
        res = 0.0
        for i in range(first, first + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[first], a[first + 1], a[first + 2], a[first + 3]
    r4, r5, r6, r7 = a[first + 4], a[first + 5], a[first + 6], a[first + 7]
    i = 8
    while i < n - (n % 8):
        k = first + i
        r0 += a[k]
        r1 += a[k + 1]
        r2 += a[k + 2]
        r3 += a[k + 3]
        r4 += a[k + 4]
        r5 += a[k + 5]
        r6 += a[k + 6]
        r7 += a[k + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[first + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise(a: F64, first: int, n: int) -> float:
    """numpy's pairwise sum of ``a[first:first + n]``: blocks of up to 128 summed directly,
    longer stretches split in halves (multiples of 8) and the halves' sums added. Walked
    with an explicit stack: numba's on-disk cache cannot hold recursive functions."""
    if n <= 128:
        return _pairwise_block(a, first, n)
    depth = 2 * (64 + 1)
    start, size, stage = np.empty(depth, np.int64), np.empty(depth, np.int64), np.empty(depth, np.int64)
    sums = np.empty(depth)
    top, n_sums = 0, 0
    start[0], size[0], stage[0] = first, n, 0
    while top >= 0:
        f, m = start[top], size[top]
        if m <= 128:
            sums[n_sums] = _pairwise_block(a, f, m)
            n_sums += 1
            top -= 1
            continue
        half = m // 2
        half -= half % 8
        if stage[top] == 2:
            sums[n_sums - 2] = sums[n_sums - 2] + sums[n_sums - 1]
            n_sums -= 1
            top -= 1
            continue
        stage[top] += 1
        child_first = f if stage[top] == 1 else f + half
        child_size = half if stage[top] == 1 else m - half
        top += 1
        start[top], size[top], stage[top] = child_first, child_size, 0
    return sums[0]


@numba.njit(cache=True, nogil=True)
def path_length_compiled(x: F64, y: F64) -> float:
    """``geometry.path_length`` of an open polyline given by its coordinates."""
    n = len(x)
    if n < 2:
        return 0.0
    step = np.empty(n - 1)
    for i in range(n - 1):
        dx = x[i + 1] - x[i]
        dy = y[i + 1] - y[i]
        step[i] = np.sqrt(dx * dx + dy * dy)
    return pairwise_sum(step)


@numba.njit(cache=True, nogil=True)
def interp_compiled(at: float, xp: F64, fp: F64) -> float:
    """``np.interp`` of one value (``xp`` increasing, no NaN): the last knot at or below it,
    then ``slope * (at - xp[j]) + fp[j]``."""
    n = len(xp)
    j = np.searchsorted(xp, at, side="right") - 1
    if j < 0:
        return fp[0]
    if j >= n - 1:
        return fp[n - 1]
    if xp[j] == at:
        return fp[j]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    return slope * (at - xp[j]) + fp[j]


@numba.njit(cache=True, nogil=True)
def _concat_axis(pts: F64, line_start: I64, lines: I64,
                 closed: bool) -> tuple[F64, F64, F64, F64, I64, I64]:
    """``resampling.concat_axis`` of the listed lines: their points one after another (rings
    closed by their first point), the cumulative length (no step between lines), the axis
    (line ``k`` shifted by ``k``), and where each line's points begin and how many."""
    m = len(lines)
    total = 0
    for k in range(m):
        total += line_start[lines[k] + 1] - line_start[lines[k]] + closed
    xs, ys = np.empty(total), np.empty(total)
    first = np.empty(m, dtype=np.int64)
    size = np.empty(m, dtype=np.int64)
    at = 0
    for k in range(m):
        a, b = line_start[lines[k]], line_start[lines[k] + 1]
        first[k], size[k] = at, b - a + closed
        for i in range(a, b):
            xs[at], ys[at] = pts[i, 0], pts[i, 1]
            at += 1
        if closed:
            xs[at], ys[at] = pts[a, 0], pts[a, 1]
            at += 1
    starts_line = np.zeros(total, dtype=np.bool_)
    starts_line[first] = True
    cum = np.zeros(total)
    acc = 0.0
    for i in range(1, total):
        dx = xs[i] - xs[i - 1]
        dy = ys[i] - ys[i - 1]
        acc += 0.0 if starts_line[i] else np.sqrt(dx * dx + dy * dy)  # no step between lines
        cum[i] = acc
    axis = np.empty(total)
    for k in range(m):
        for i in range(first[k], first[k] + size[k]):
            axis[i] = cum[i] + float(k)
    return xs, ys, cum, axis, first, size


@numba.njit(cache=True, nogil=True)
def _resample_cluster(pts: F64, line_start: I64, lines: I64, n: int) -> F64:
    """``resample_batch`` of the listed open lines to ``n`` points each: ``(m, n, 2)``, the
    lines laid on one arc-length axis and sampled by ``np.interp``."""
    xs, ys, cum, axis, first, size = _concat_axis(pts, line_start, lines, False)
    m = len(lines)
    step_frac = 1.0 / (n - 1)
    out = np.empty((m, n, 2))
    for k in range(m):
        start = axis[first[k]]
        length = cum[first[k] + size[k] - 1] - cum[first[k]]
        for i in range(n):
            frac = 1.0 if i == n - 1 else i * step_frac
            target = start + length * frac
            out[k, i, 0] = interp_compiled(target, axis, xs)
            out[k, i, 1] = interp_compiled(target, axis, ys)
    return out


@numba.njit(cache=True, nogil=True)
def resample_lines_compiled(pts: F64, line_start: I64, n: int, closed: bool) -> tuple[F64, F64]:
    """``resampling.resample_batch`` of all the lines (rings when ``closed``) to ``n >= 2``
    points each, bit for bit: ``(E, n, 2)`` and the lengths (perimeters) ``(E,)``; the lines
    laid on one arc-length axis and sampled by ``np.interp``."""
    m = len(line_start) - 1
    xs, ys, cum, axis, first, size = _concat_axis(pts, line_start, np.arange(m), closed)
    out = np.empty((m, n, 2))
    length = np.empty(m)
    step_frac = 1.0 / (n - 1)  # ``np.linspace(0, 1, n)``'s step
    for k in range(m):
        start = axis[first[k]]
        length[k] = cum[first[k] + size[k] - 1] - cum[first[k]]
        for i in range(n):
            frac = i / n if closed else (1.0 if i == n - 1 else i * step_frac)
            target = start + length[k] * frac
            out[k, i, 0] = interp_compiled(target, axis, xs)
            out[k, i, 1] = interp_compiled(target, axis, ys)
    return out, length


@numba.njit(cache=True, nogil=True)
def line_lengths_compiled(pts: F64, line_start: I64, group_start: I64, closed: bool) -> F64:
    """Each line's length (ring's perimeter) as ``resampling.concat_axis`` of its group's
    lines measures it: groups are ``group_start[g]:group_start[g + 1]`` of the lines."""
    out = np.empty(len(line_start) - 1)
    for g in range(len(group_start) - 1):
        lines = np.arange(group_start[g], group_start[g + 1])
        if len(lines) == 0:
            continue
        _, _, cum, _, first, size = _concat_axis(pts, line_start, lines, closed)
        for k in range(len(lines)):
            out[lines[k]] = cum[first[k] + size[k] - 1] - cum[first[k]]
    return out


@numba.njit(cache=True, nogil=True)
def end_tangents_compiled(pts: F64, line_start: I64, group_start: I64, reach_m: float) -> F64:
    """``(E, 2, 2)``: ``polylines.end_tangents`` of each group's open lines (groups as in
    :func:`line_lengths_compiled`), bit for bit."""
    out = np.empty((len(line_start) - 1, 2, 2))
    for g in range(len(group_start) - 1):
        lines = np.arange(group_start[g], group_start[g + 1])
        if len(lines) == 0:
            continue
        xs, ys, cum, axis, first, size = _concat_axis(pts, line_start, lines, False)
        for k in range(len(lines)):
            start = axis[first[k]]
            length = cum[first[k] + size[k] - 1] - cum[first[k]]
            reach = reach_m if reach_m <= length else length
            ends = (first[k], first[k] + size[k] - 1)
            targets = (start + reach, start + length - reach)
            for side in range(2):
                vx = xs[ends[side]] - interp_compiled(targets[side], axis, xs)
                vy = ys[ends[side]] - interp_compiled(targets[side], axis, ys)
                norm = np.sqrt(vx * vx + vy * vy)
                scale = norm if norm > 1e-9 else 1e-9
                out[lines[k], side, 0] = vx / scale if norm > 1e-9 else 0.0
                out[lines[k], side, 1] = vy / scale if norm > 1e-9 else 0.0
    return out


@numba.njit(cache=True, nogil=True)
def _every_other(line: F64) -> F64:
    n = len(line)
    if n <= 3:
        return line
    keep = n // 2  # vertices 0, 2, ... before the last
    out = np.empty((keep + 1, 2))
    for i in range(keep):
        out[i] = line[2 * i]
    out[keep] = line[n - 1]
    return out


@numba.njit(cache=True, nogil=True)
def _segments(ref: F64) -> tuple[F64, F64, F64, F64]:
    """Per segment of ``ref``: direction ``(vx, vy)``, length (floored at 1e-9) and the
    cumulative length at each vertex."""
    ns = len(ref) - 1
    vx, vy, seg_len = np.empty(ns), np.empty(ns), np.empty(ns)
    cum = np.zeros(ns + 1)
    acc = 0.0
    for i in range(ns):
        vx[i] = ref[i + 1, 0] - ref[i, 0]
        vy[i] = ref[i + 1, 1] - ref[i, 1]
        seg_len[i] = np.sqrt(max(vx[i] * vx[i] + vy[i] * vy[i], 1e-18))
        acc += seg_len[i]
        cum[i + 1] = acc
    return vx, vy, seg_len, cum


@numba.njit(cache=True, nogil=True)
def _column_median(values: F64, col: int) -> float:
    """``polylines.column_median`` of one column: NaN ignored (NaN if all are)."""
    m = values.shape[0]
    finite = np.empty(m)
    count = 0
    for r in range(m):
        v = values[r, col]
        if np.isfinite(v):
            finite[count] = v
            count += 1
    if count == 0:
        return np.nan
    ordered = np.sort(finite[:count])
    return (ordered[(count - 1) // 2] + ordered[count // 2]) / 2.0


@numba.njit(cache=True, nogil=True)
def _fuse_offsets(dense: F64, ref: F64, bin_m: float, trim_m: float) -> tuple[F64, NDArray[np.bool_]]:
    """``cluster_fusion._fuse_offsets`` with one trip needed per bin: the fused line (no rows
    when nothing is kept) and, per member, whether it runs the same way as ``ref``."""
    m, n = dense.shape[0], dense.shape[1]
    vx, vy, seg_len, cum = _segments(ref)
    flat = dense.reshape(m * n, 2)
    s, off = project_compiled(np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1]),
                              np.ascontiguousarray(ref[:-1, 0]), np.ascontiguousarray(ref[:-1, 1]),
                              vx, vy, seg_len, cum)
    forward = np.empty(m, dtype=np.bool_)
    for k in range(m):
        forward[k] = s[k * n + n - 1] >= s[k * n]
    s0 = math.floor(s.min() / bin_m) * bin_m
    nb = math.floor((s.max() - s0) / bin_m) + 1
    b = np.empty(m * n, dtype=np.int64)
    cnt = np.zeros((m, nb), dtype=np.int64)
    tot = np.zeros((m, nb))
    for i in range(m * n):
        b[i] = min(int((s[i] - s0) / bin_m), nb - 1)
        cnt[i // n, b[i]] += 1
        tot[i // n, b[i]] += off[i]
    lo, hi = -1, -1
    for j in range(nb):
        for k in range(m):
            if cnt[k, j] > 0:
                if lo < 0:
                    lo = j
                hi = j
                break
    if lo < 0:
        return np.empty((0, 2)), forward
    width = hi - lo + 1
    values = np.empty((m, width))
    for k in range(m):
        for j in range(width):
            c = cnt[k, lo + j]
            values[k, j] = tot[k, lo + j] / max(c, 1) if c > 0 else np.nan
    fused = np.empty(width)
    for j in range(width):
        med = _column_median(values, j)
        acc, n_in = 0.0, 0
        for k in range(m):
            v = values[k, j]
            inlier = abs(v - med) <= trim_m
            w = v if inlier else 0.0
            acc = w if k == 0 else acc + w
            n_in += inlier
        fused[j] = acc / max(n_in, 1) if n_in > 0 else med
    # bins inside the kept stretch nobody saw: np.interp over the finite ones
    n_good = 0
    for j in range(width):
        n_good += np.isfinite(fused[j])
    if n_good < width:
        xp, fp = np.empty(n_good), np.empty(n_good)
        g = 0
        for j in range(width):
            if np.isfinite(fused[j]):
                xp[g], fp[g] = float(j), fused[j]
                g += 1
        for j in range(width):
            if not np.isfinite(fused[j]):
                fused[j] = interp_compiled(float(j), xp, fp)
    if width >= 3:  # the moving mean over three bins, ends padded by repetition
        third = 1.0 / 3.0
        padded = np.empty(width + 2)
        padded[0], padded[width + 1] = fused[0], fused[width - 1]
        padded[1:width + 1] = fused
        for j in range(width):
            fused[j] = padded[j] * third + padded[j + 1] * third + padded[j + 2] * third
    at = np.empty(width)
    for j in range(width):
        at[j] = s0 + (float(lo + j) + 0.5) * bin_m
    first_s, last_s = np.inf, -np.inf
    for i in range(m * n):
        if b[i] == lo and s[i] < first_s:
            first_s = s[i]
        if b[i] == hi and s[i] > last_s:
            last_s = s[i]
    low = at[0] - 0.5 * bin_m
    at[0] = first_s if first_s > low else low
    high = at[width - 1] + 0.5 * bin_m
    at[width - 1] = last_s if last_s < high else high
    line = np.empty((width, 2))
    ns = len(vx)
    for j in range(width):
        seg = min(max(np.searchsorted(cum, at[j], side="right") - 1, 0), ns - 1)
        ux, uy = vx[seg] / seg_len[seg], vy[seg] / seg_len[seg]
        along = at[j] - cum[seg]
        line[j, 0] = (ref[seg, 0] + ux * along) + (-uy) * fused[j]
        line[j, 1] = (ref[seg, 1] + uy * along) + ux * fused[j]
    keep = np.ones(width, dtype=np.bool_)
    for j in range(1, width):
        dx = line[j, 0] - line[j - 1, 0]
        dy = line[j, 1] - line[j - 1, 1]
        keep[j] = np.sqrt(dx * dx + dy * dy) > _DUPLICATE_EPS
    return line[keep], forward


@numba.njit(cache=True, nogil=True)
def fuse_lines_compiled(
    pts: F64, line_start: I64, line_length: F64, members: I64, cluster_start: I64,
    bin_m: float, trim_m: float, num_points: int, max_dense: int, refuse_extension_m: float,
) -> tuple[F64, I64, NDArray[np.bool_], F64]:
    """Fuse every line cluster of a class (one trip per bin suffices).

    ``pts`` ``(N, 2)``: the class's polylines one after another, line ``e`` at rows
    ``line_start[e]:line_start[e + 1]``, of length ``line_length[e]``; cluster ``c``'s
    members (ordered by trip) are ``members[cluster_start[c]:cluster_start[c + 1]]``.
    Returns the fused lines (cluster ``c`` at rows ``fused_start[c]:fused_start[c + 1]``),
    whether each cluster fused to a line (else it is dropped), and each member resampled to
    ``num_points`` points, oriented like its cluster's fusion ``(M, num_points, 2)``.
    """
    n_clusters = len(cluster_start) - 1
    ok = np.zeros(n_clusters, dtype=np.bool_)
    fused_start = np.zeros(n_clusters + 1, dtype=np.int64)
    out = np.empty((max(16, len(pts)), 2))
    member_pts = np.zeros((len(members), num_points, 2))
    used = 0
    for c in range(n_clusters):
        lines = members[cluster_start[c]:cluster_start[c + 1]]
        m = len(lines)
        longest, longest_at = -np.inf, 0
        for k in range(m):
            if line_length[lines[k]] > longest:
                longest, longest_at = line_length[lines[k]], k
        bin_c = bin_m if not longest / (max_dense - 1) > bin_m else longest / (max_dense - 1)
        n = min(max_dense, max(3, math.ceil(longest / bin_c) + 1))
        dense = _resample_cluster(pts, line_start, lines, n)
        reference = _every_other(dense[longest_at])
        line = np.empty((0, 2))
        forward = np.ones(m, dtype=np.bool_)
        for _ in range(2):
            ref_length = path_length_compiled(np.ascontiguousarray(reference[:, 0]),
                                              np.ascontiguousarray(reference[:, 1]))
            line, forward = _fuse_offsets(dense, reference, bin_c, trim_m)
            if len(line) < 2:
                break
            if path_length_compiled(np.ascontiguousarray(line[:, 0]),
                                    np.ascontiguousarray(line[:, 1])) < ref_length + refuse_extension_m:
                break
            reference = _every_other(line)
        fused_start[c + 1] = used
        if len(line) < 2:
            continue
        ok[c] = True
        if used + len(line) > len(out):
            grown = np.empty((2 * (used + len(line)), 2))
            grown[:used] = out[:used]
            out = grown
        out[used:used + len(line)] = line
        used += len(line)
        fused_start[c + 1] = used
        # ``dense`` is uniform by arc length: resampling it is interpolation by index
        # (``np.linspace(0, n - 1, num_points)``).
        step = (n - 1.0) / max(num_points - 1, 1)
        for i in range(num_points):
            where = n - 1.0 if i == num_points - 1 and num_points > 1 else i * step
            left = min(int(where), n - 2)
            frac = where - left
            for k in range(m):
                r = i if forward[k] else num_points - 1 - i
                for d in range(2):
                    member_pts[cluster_start[c] + k, r, d] = (dense[k, left, d] * (1.0 - frac)
                                                              + dense[k, left + 1, d] * frac)
    return out[:used].copy(), fused_start, ok, member_pts


def warm_up() -> None:
    """Compile (or load from the cache) the fusion kernel with the types fusion passes."""
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 1.0], [4.0, 1.0]])
    fuse_lines_compiled(pts, np.array([0, 2, 4]), np.array([4.0, 4.0]), np.array([0, 1]), np.array([0, 2]),
                        1.0, 1.0, 3, 512, 3.0)
    for closed in (False, True):
        line_lengths_compiled(pts, np.array([0, 2, 4]), np.array([0, 2]), closed)
        resample_lines_compiled(pts, np.array([0, 2, 4]), 3, closed)
    end_tangents_compiled(pts, np.array([0, 2, 4]), np.array([0, 2]), 3.0)
    box_kernels.warm_up()  # the clustering's candidate pairs
