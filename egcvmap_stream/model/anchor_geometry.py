"""Geometry of anchors: what a classical cluster must offer, and crosswalk corners from a ring.

A fused ring of N_p points cuts every corner of a crosswalk; the anchored model refines
four corners instead, recovered here by reducing the ring to its four most significant
vertices (Visvalingam) and intersecting straight lines fitted to the points of each side.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from egcvmap_stream.domain import ElementClass, FloatArray
from egcvmap_stream.geometry.vertex_kernels import significant_vertices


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


def _fit_line(points: FloatArray) -> tuple[FloatArray, FloatArray]:
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre)
    return centre, vt[0]


#: Corner k joins side k - 1 (ending at it) to side k (starting at it).
_SIDE_BEFORE = np.array([3, 0, 1, 2])
_NEXT_CORNER = np.array([1, 2, 3, 0])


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
    # side k runs from vertex idx[k] to idx[k + 1] around the ring; its interior points
    # (all of them where it has at most four) fit its line
    lines = []
    for a, b in zip(idx.tolist(), idx[_NEXT_CORNER].tolist(), strict=True):
        span = (a + np.arange((b - a) % n + 1)) % n
        lines.append(_fit_line(ring[span[1:-1] if len(span) > 4 else span]))
    centre = np.array([c for c, _ in lines])
    direction = np.array([d for _, d in lines])
    corners = ring[idx]
    scale = max(float(np.linalg.norm(ring.max(0) - ring.min(0))), 1e-9)
    # the four 2x2 systems determined and solved in one batch each
    p1, d1 = centre[_SIDE_BEFORE], direction[_SIDE_BEFORE]
    systems = np.stack([d1, -direction], axis=-1)  # row k: the matrix [d1, -d2].T
    solvable = np.flatnonzero(~(np.abs(np.linalg.det(systems)) < 0.2))  # else nearly parallel: the vertex
    if len(solvable) == 0:
        return corners
    t = np.linalg.solve(systems[solvable], (centre - p1)[solvable, :, None])[:, :, 0]
    for k, candidate in zip(solvable.tolist(), p1[solvable] + t[:, :1] * d1[solvable], strict=True):
        if np.linalg.norm(candidate - corners[k]) <= 0.25 * scale:
            corners[k] = candidate
    return corners
