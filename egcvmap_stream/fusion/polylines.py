"""Batched array operations on polylines and rings for fusion (pure numpy).

Lines are ``(N, 2)`` float arrays in metres; stacks are ``(E, P, 2)``. Everything here works
on many lines or pairs at once, so that a tile's worth of elements costs a handful of numpy
calls rather than one per element.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from egcvmap_stream.domain import FloatArray


def concat_axis(
    lines: Sequence[FloatArray], closed: bool
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """All lines on one arc-length axis: ``(axis, points, start, length)``.

    Line ``k`` occupies ``[start[k], start[k] + length[k]]`` of ``axis`` (shifted by ``k``
    so that the stretches of consecutive lines never touch), so one ``np.interp`` samples
    every line at once. Rings are closed by repeating their first point.
    """
    parts = [np.vstack([ln, ln[:1]]) for ln in lines] if closed else list(lines)
    pts = np.concatenate(parts)
    sizes = np.array([len(q) for q in parts])
    first = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    step = np.sqrt((np.diff(pts, axis=0) ** 2).sum(axis=1))
    step[first[1:] - 1] = 0.0  # no step between one line and the next
    cum = np.concatenate([[0.0], np.cumsum(step)])
    length = cum[first + sizes - 1] - cum[first]
    axis = cum + np.repeat(np.arange(len(parts), dtype=np.float64), sizes)
    return axis, pts, axis[first], length


def sample_axis(axis: FloatArray, pts: FloatArray, at: FloatArray) -> FloatArray:
    out = np.empty((*at.shape, 2))
    out[..., 0] = np.interp(at, axis, pts[:, 0])
    out[..., 1] = np.interp(at, axis, pts[:, 1])
    return out


def resample_batch(lines: Sequence[FloatArray], n: int, closed: bool) -> tuple[FloatArray, FloatArray]:
    """Resample every line (or ring) uniformly by arc length to ``n`` points in one pass.

    Returns ``(E, n, 2)`` and the lengths (perimeters) ``(E,)``; the same points as
    :func:`geometry.resample` up to rounding. Lines must have at least two points.
    """
    if not lines:
        return np.zeros((0, n, 2)), np.zeros(0)
    axis, pts, start, length = concat_axis(lines, closed)
    frac = np.arange(n) / n if closed else np.linspace(0.0, 1.0, n)
    return sample_axis(axis, pts, start[:, None] + length[:, None] * frac[None, :]), length


def end_tangents(lines: Sequence[FloatArray], reach_m: float = 3.0) -> FloatArray:
    """``(E, 2, 2)``: unit directions pointing out of each line at its start and its end,
    averaged over the last ``reach_m``."""
    axis, pts, start, length = concat_axis(lines, False)
    reach = np.minimum(reach_m, length)
    inner = sample_axis(axis, pts, np.stack([start + reach, start + length - reach], axis=1))
    ends = np.stack([np.stack([ln[0], ln[-1]]) for ln in lines])
    v = ends - inner
    norm = np.sqrt((v**2).sum(axis=2, keepdims=True))
    return np.where(norm > 1e-9, v / np.maximum(norm, 1e-9), 0.0)


def point_segment_distances(points: FloatArray, lines: FloatArray) -> FloatArray:
    """``(K, L, 2)`` points to ``(K, M, 2)`` polylines (pairwise by ``K``) -> ``(K, L)`` distances."""
    points = points.astype(np.float32)  # half the memory traffic; centimetres are plenty
    lines = lines.astype(np.float32)
    sx, sy = lines[:, :-1, 0], lines[:, :-1, 1]
    vx, vy = lines[:, 1:, 0] - sx, lines[:, 1:, 1] - sy  # (K, S)
    inv = 1.0 / np.maximum(vx * vx + vy * vy, 1e-12)
    rx = points[:, :, None, 0] - sx[:, None, :]  # (K, L, S)
    ry = points[:, :, None, 1] - sy[:, None, :]
    t = np.clip((rx * vx[:, None] + ry * vy[:, None]) * inv[:, None], 0.0, 1.0)
    dx = rx - t * vx[:, None]
    dy = ry - t * vy[:, None]
    return np.sqrt((dx * dx + dy * dy).min(axis=2)).astype(np.float64)


def paired_chamfer(a: FloatArray, b: FloatArray) -> FloatArray:
    """Chamfer distance of ``a[k]`` and ``b[k]``: ``(K, P, 2)``, ``(K, Q, 2)`` -> ``(K,)``."""
    d = np.sqrt(((a[:, :, None, :] - b[:, None, :, :]) ** 2).sum(axis=3))
    return (d.min(axis=2).mean(axis=1) + d.min(axis=1).mean(axis=1)) / 2.0


#: Point-segment pairs ``project_onto`` holds at once (a few 2 MiB arrays), however many
#: points and segments it is given: the rows are independent, so chunks give the same result.
PROJECTION_CELLS = 1 << 18


def project_onto(points: FloatArray, line: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Arc length along ``line`` (ends extrapolated) and signed left offset of each point."""
    rows = max(1, PROJECTION_CELLS // max(len(line) - 1, 1))
    if len(points) <= rows:
        return _project_chunk(points, line)
    parts = [_project_chunk(points[i : i + rows], line) for i in range(0, len(points), rows)]
    return np.concatenate([s for s, _ in parts]), np.concatenate([o for _, o in parts])


def _project_chunk(points: FloatArray, line: FloatArray) -> tuple[FloatArray, FloatArray]:
    vx = line[1:, 0] - line[:-1, 0]
    vy = line[1:, 1] - line[:-1, 1]
    seg_len = np.sqrt(np.maximum(vx * vx + vy * vy, 1e-18))
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    rx = points[:, None, 0] - line[None, :-1, 0]  # (N, S)
    ry = points[:, None, 1] - line[None, :-1, 1]
    t = (rx * vx + ry * vy) / (seg_len * seg_len)
    # clipped to each segment, extrapolated before the first and past the last one
    np.maximum(t[:, 1:], 0.0, out=t[:, 1:])
    np.minimum(t[:, :-1], 1.0, out=t[:, :-1])
    fx = rx - t * vx
    fy = ry - t * vy
    seg = (fx * fx + fy * fy).argmin(axis=1)
    rows = np.arange(len(points))
    s = cum[seg] + t[rows, seg] * seg_len[seg]
    cross = vx[seg] * ry[rows, seg] - vy[seg] * rx[rows, seg]
    return s, cross / seg_len[seg]


def point_at(line: FloatArray, s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Points at arc lengths ``s`` along ``line`` (extrapolated beyond its ends) and left normals."""
    vec = line[1:] - line[:-1]
    seg_len = np.sqrt(np.maximum((vec**2).sum(axis=1), 1e-18))
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    seg = np.minimum(np.maximum(np.searchsorted(cum, s, side="right") - 1, 0), len(vec) - 1)
    u = vec[seg] / seg_len[seg, None]
    pts = line[seg] + u * (s - cum[seg])[:, None]
    normal = np.empty_like(u)
    normal[:, 0] = -u[:, 1]
    normal[:, 1] = u[:, 0]
    return pts, normal


def column_median(values: FloatArray) -> FloatArray:
    """Median of each column ignoring NaN (NaN where a column has no value)."""
    ordered = np.sort(values, axis=0)  # NaN last
    count = np.isfinite(values).sum(axis=0)
    cols = np.arange(values.shape[1])
    lo = ordered[np.maximum((count - 1) // 2, 0), cols]
    hi = ordered[np.minimum(count // 2, len(values) - 1), cols]
    return np.where(count > 0, (lo + hi) / 2.0, np.nan)


def every_other(line: FloatArray) -> FloatArray:
    """Every other vertex, always keeping the last."""
    if len(line) <= 3:
        return line
    return np.vstack([line[:-1:2], line[-1:]])


def align_ring(ring: FloatArray, reference: FloatArray) -> FloatArray:
    """The start point and direction of ``ring`` (both ``(P, 2)``) closest to ``reference`` (L1)."""
    return align_rings(ring[None], reference)[0]


def align_rings(rings: FloatArray, reference: FloatArray) -> FloatArray:
    """:func:`align_ring` of each of ``rings`` ``(R, P, 2)`` to one ``reference`` ``(P, 2)``."""
    r, p = rings.shape[:2]
    idx = (np.arange(p)[None, :] + np.arange(p)[:, None]) % p
    candidates = np.concatenate([rings[:, idx], rings[:, ::-1][:, idx]], axis=1)  # (R, 2P, P, 2)
    # summed over each candidate's flattened points, the order one ring alone is summed in
    cost = np.abs(candidates - reference[None, None]).reshape(r, 2 * p, p * 2).sum(axis=2)
    return candidates[np.arange(r), np.argmin(cost, axis=1)]
