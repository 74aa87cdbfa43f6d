"""Geometry of anchors: what a classical cluster must offer, and crosswalk corners from a ring.

A fused ring of N_p points cuts every corner of a crosswalk; the anchored model refines
four corners instead, recovered here by reducing the ring to its four most significant
vertices (Visvalingam) and intersecting straight lines fitted to the points of each side.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ElementClass, FloatArray


class AnchorMember(Protocol):
    """One trip's observation in a cluster, oriented like the fused element."""

    @property
    def trip_index(self) -> int: ...

    @property
    def points(self) -> FloatArray: ...


class AnchorCluster(Protocol):
    """A classical-fusion cluster in tile-local metres
    (what :func:`egcvmap_stream.fusion.clustering.cluster_elements` returns).

    ``support``: trips that observed it; ``observed_by``: trips whose coverage includes it.
    """

    @property
    def cls(self) -> ElementClass: ...

    @property
    def members(self) -> Sequence[AnchorMember]: ...

    @property
    def fused_points(self) -> FloatArray: ...

    @property
    def support(self) -> int: ...

    @property
    def observed_by(self) -> int: ...


def _triangle_areas(ring: FloatArray) -> NDArray[np.float64]:
    prev = np.roll(ring, 1, axis=0)
    nxt = np.roll(ring, -1, axis=0)
    return 0.5 * np.abs(
        (prev[:, 0] - ring[:, 0]) * (nxt[:, 1] - ring[:, 1])
        - (nxt[:, 0] - ring[:, 0]) * (prev[:, 1] - ring[:, 1])
    )


def significant_vertices(ring: FloatArray, keep: int = 4) -> NDArray[np.int64]:
    """Indices (in ring order) of the ``keep`` vertices Visvalingam's reduction retains.

    Removing a vertex changes only its two neighbours' triangles, so only those are
    recomputed (with the same arithmetic as :func:`_triangle_areas`, hence the same ties).
    """
    idx = list(range(len(ring)))
    if len(idx) <= keep:
        return np.asarray(idx, dtype=np.int64)
    xs = [float(v) for v in ring[:, 0]]
    ys = [float(v) for v in ring[:, 1]]

    def area(k: int) -> float:
        n = len(idx)
        p, c, q = idx[k - 1], idx[k], idx[(k + 1) % n]
        return 0.5 * abs((xs[p] - xs[c]) * (ys[q] - ys[c]) - (xs[q] - xs[c]) * (ys[p] - ys[c]))

    areas = [float(a) for a in _triangle_areas(ring)]
    while len(idx) > keep:
        k = min(range(len(areas)), key=areas.__getitem__)  # the first smallest, as argmin
        del idx[k]
        del areas[k]
        n = len(idx)
        areas[(k - 1) % n] = area((k - 1) % n)
        areas[k % n] = area(k % n)
    return np.asarray(idx, dtype=np.int64)


def _fit_line(points: FloatArray) -> tuple[FloatArray, FloatArray]:
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre)
    return centre, vt[0]


def ring_corners(ring: FloatArray) -> FloatArray:
    """Four corners (4, 2) of a quadrilateral-like ring (P, 2), in the ring's order.

    Each corner is the intersection of the lines fitted to the interior points of its two
    sides; where that is ill-conditioned, the retained ring vertex itself.
    """
    ring = np.asarray(ring, dtype=np.float64)
    n = len(ring)
    if n < 4:
        return np.vstack([ring, np.repeat(ring[-1:], 4 - n, axis=0)])
    idx = significant_vertices(ring)
    lines = []
    for k in range(4):
        a, b = idx[k], idx[(k + 1) % 4]
        span = np.arange(a, b + 1) if b > a else np.concatenate([np.arange(a, n), np.arange(0, b + 1)])
        inner = span[1:-1] if len(span) > 4 else span
        lines.append(_fit_line(ring[inner]))
    corners = ring[idx].copy()
    scale = max(float(np.linalg.norm(ring.max(0) - ring.min(0))), 1e-9)
    for k in range(4):
        (p1, d1), (p2, d2) = lines[k - 1], lines[k]
        m = np.array([d1, -d2]).T
        if abs(np.linalg.det(m)) < 0.2:  # sides nearly parallel: keep the vertex
            continue
        t = np.linalg.solve(m, p2 - p1)
        candidate = p1 + t[0] * d1
        if np.linalg.norm(candidate - corners[k]) <= 0.25 * scale:
            corners[k] = candidate
    return corners
