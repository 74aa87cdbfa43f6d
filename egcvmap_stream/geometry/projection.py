"""Points projected onto one polyline: arc length and signed offset, and back."""

from __future__ import annotations

import numpy as np

from egcvmap_stream.domain import FloatArray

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
