"""Points projected onto one polyline: arc length and signed offset, and back."""

from __future__ import annotations

import numpy as np

from egcvmap_stream.geometry.kernels import project_compiled
from egcvmap_stream.geometry.points import FloatArray


def project_onto(points: FloatArray, line: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Arc length along ``line`` (ends extrapolated) and signed left offset of each point.

    Each point goes to its nearest segment (the first of equally near ones), clipped to the
    segment except before the first and past the last one; compiled
    (``kernels.project_compiled``), in constant memory however many points and segments.
    """
    pts = np.asarray(points, dtype=np.float64)
    ln = np.asarray(line, dtype=np.float64)
    vx = ln[1:, 0] - ln[:-1, 0]
    vy = ln[1:, 1] - ln[:-1, 1]
    seg_len = np.sqrt(np.maximum(vx * vx + vy * vy, 1e-18))
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    c = np.ascontiguousarray
    return project_compiled(c(pts[:, 0]), c(pts[:, 1]), c(ln[:-1, 0]), c(ln[:-1, 1]), vx, vy, seg_len, cum)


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
