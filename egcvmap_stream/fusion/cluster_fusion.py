"""Fusing one cluster of trip observations into one element: a line's members densified
along a reference and their offsets trimmed, a ring's members aligned and averaged (pure)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import pairwise
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.coverage import Coverage
from egcvmap_stream.domain import FloatArray
from egcvmap_stream.fusion.polylines import align_rings, column_median, every_other
from egcvmap_stream.geometry import dedupe_consecutive, path_length, resample_batch
from egcvmap_stream.geometry.chamfer import paired_chamfer
from egcvmap_stream.geometry.fusion_kernels import fuse_lines_compiled
from egcvmap_stream.geometry.points import run_starts
from egcvmap_stream.geometry.projection import point_at, project_onto
from egcvmap_stream.geometry.ring_kernels import fuse_rings_compiled

if TYPE_CHECKING:
    from egcvmap_stream.fusion.clustering import ClusterConfig, _Observations

#: A fused line this much longer than its reference was extrapolated; it is fused again
#: with itself as the reference.
_REFUSE_EXTENSION_M = 3.0
#: The fused offsets are smoothed by a moving mean over three bins.
_SMOOTH = np.ones(3) / 3.0
#: Most points a line cluster's members are densified to. A line longer than this many
#: bins (hundreds of metres; no honest element inside a tile is) is binned coarser, so one
#: hostile element cannot make a fusion's arrays grow with its length.
MAX_DENSE_POINTS = 512


@dataclass(frozen=True, slots=True)
class Member:
    """One trip's observation in a cluster: ``points`` ``(P, 2)``, resampled and oriented like
    the cluster's ``fused_points`` (rings: same start point and direction)."""

    trip_index: int
    points: FloatArray


class Groups(NamedTuple):
    """Clusters of a class's observations: cluster ``c``'s members (ordered by trip) are the
    observations ``members[start[c] : start[c + 1]]``."""

    members: NDArray[np.int64]  # (M,)
    start: NDArray[np.int64]  # (C + 1,)

    def lists(self) -> list[list[int]]:
        """Each cluster's members as a list."""
        members, bounds = self.members.tolist(), self.start.tolist()
        return [members[a:b] for a, b in pairwise(bounds)]


class LineFusion(NamedTuple):
    """The fusions of a class's line clusters: cluster ``c`` fused to the line
    ``points[start[c] : start[c + 1]]`` where ``ok[c]`` (else to none, and it is dropped), its
    members (as :class:`Groups` orders them) resampled and oriented like it in
    ``member_points`` ``(M, P, 2)``."""

    points: FloatArray  # (F, 2)
    start: NDArray[np.int64]  # (C + 1,)
    ok: NDArray[np.bool_]  # (C,)
    member_points: FloatArray  # (M, P, 2)


def _fuse_offsets(
    member_pts: FloatArray,
    trips: list[int],
    reference: FloatArray,
    coverage: Coverage,
    bin_m: float,
    end_support: int,
    config: ClusterConfig,
) -> tuple[FloatArray, list[bool]] | None:
    """One fusion pass: per-bin trimmed mean of per-member offsets from ``reference``.

    ``member_pts`` ``(m, n, 2)``: the members densely resampled. Returns the fused line and,
    per member, whether it runs the same way as the reference.
    """
    m, n = member_pts.shape[:2]
    s, off = project_onto(member_pts.reshape(-1, 2), reference)
    owner = np.repeat(np.arange(m), n)
    s0 = math.floor(s.min() / bin_m) * bin_m
    nb = math.floor((s.max() - s0) / bin_m) + 1
    b = np.minimum(((s - s0) / bin_m).astype(int), nb - 1)
    flat = owner * nb + b
    cnt = np.bincount(flat, minlength=m * nb).reshape(m, nb)
    tot = np.bincount(flat, weights=off, minlength=m * nb).reshape(m, nb)
    present = cnt > 0
    values = np.where(present, tot / np.maximum(cnt, 1), np.nan)
    support = present.sum(axis=0)
    all_centres = s0 + (np.arange(nb) + 0.5) * bin_m
    if min(end_support, m) > 1:
        # A stretch only one trip saw is kept if no other trip covered it; where several
        # trips looked, ``end_support`` of them must agree (fewer if fewer members).
        looked = coverage.covered(point_at(reference, all_centres)[0])
        looked[trips] |= present  # a member trip looked wherever it saw the element
        need = np.minimum(min(end_support, m), np.maximum(looked.sum(axis=0), 1))
        kept = np.nonzero((support > 0) & (support >= need))[0]
    else:
        kept = np.nonzero(support > 0)[0]
    if len(kept) == 0:
        return None
    lo, hi = kept[0], kept[-1]
    values = values[:, lo : hi + 1]
    med = column_median(values)
    inlier = np.abs(values - med[None]) <= config.trim_m  # False where absent (NaN)
    n_in = inlier.sum(axis=0)
    fused = np.where(n_in > 0, np.where(inlier, values, 0.0).sum(axis=0) / np.maximum(n_in, 1), med)
    idx = np.arange(len(fused))
    good = np.isfinite(fused)
    fused = np.interp(idx, idx[good], fused[good])  # bins inside the kept stretch nobody saw
    if len(fused) >= 3:
        fused = np.convolve(np.concatenate([fused[:1], fused, fused[-1:]]), _SMOOTH, mode="valid")
    # The end points sit where the outermost supporting observations end, not at bin centres.
    at = all_centres[lo : hi + 1].copy()
    at[0] = max(at[0] - 0.5 * bin_m, s[b == lo].min())
    at[-1] = min(at[-1] + 0.5 * bin_m, s[b == hi].max())
    base, normal = point_at(reference, at)
    line = base + normal * fused[:, None]
    per_member = s.reshape(m, n)
    return dedupe_consecutive(line), list(per_member[:, -1] >= per_member[:, 0])


def fuse_line(
    obs: _Observations,
    group: list[int],
    coverage: Coverage,
    bin_m: float,
    end_support: int,
    config: ClusterConfig,
) -> tuple[FloatArray, tuple[Member, ...]] | None:
    """Fuse a line cluster of two or more members: the fused polyline and the members."""
    group = sorted(group, key=lambda k: int(obs.trip[k]))
    polylines = obs.polylines
    lines = [polylines[k] for k in group]
    p = config.num_points
    # Every member sampled at least every ``bin_m`` (shorter ones denser; bins average per trip).
    lengths = obs.length[group]
    bin_m = max(bin_m, float(lengths.max()) / (MAX_DENSE_POINTS - 1))
    n = min(MAX_DENSE_POINTS, max(3, math.ceil(float(lengths.max()) / bin_m) + 1))
    dense = resample_batch(lines, n, False)[0]
    # The longest member is the first reference; a vertex every ~2 m is plenty to project on.
    reference = every_other(dense[int(np.argmax(lengths))])
    trips = [int(obs.trip[k]) for k in group]
    result = None
    for _ in range(2):
        ref_length = path_length(reference)
        result = _fuse_offsets(dense, trips, reference, coverage, bin_m, end_support, config)
        if result is None or len(result[0]) < 2:
            return None
        if path_length(result[0]) < ref_length + _REFUSE_EXTENSION_M:
            break  # the fusion stayed on the reference: projecting again changes little
        reference = every_other(result[0])
    assert result is not None
    fused_line, forward = result
    # ``dense`` is uniform by arc length already: resampling it is interpolation by index.
    where = np.linspace(0.0, n - 1.0, p)
    left = np.minimum(where.astype(int), n - 2)
    frac = (where - left)[None, :, None]
    stack = dense[:, left] * (1.0 - frac) + dense[:, left + 1] * frac
    members = tuple(
        Member(int(obs.trip[k]), pts if fwd else pts[::-1].copy())
        for k, pts, fwd in zip(group, stack, forward, strict=True)
    )
    return fused_line, members


def fuse_lines(
    obs: _Observations,
    groups: Groups,
    coverage: Coverage,
    bin_m: float,
    end_support: int,
    config: ClusterConfig,
) -> LineFusion:
    """:func:`fuse_line` of each of a class's line clusters (two or more members each), bit
    for bit. Where one trip suffices at the ends (``end_support`` 1, the default) all clusters
    are fused in one compiled pass (``geometry.fusion_kernels``); otherwise each on its own,
    as the coverage of every bin is needed.
    """
    if end_support > 1:
        return _line_fusion([fuse_line(obs, g, coverage, bin_m, end_support, config) for g in groups.lists()],
                            np.diff(groups.start), config.num_points)
    fused, fused_start, ok, member_pts = fuse_lines_compiled(
        obs.points, obs.line_start, np.ascontiguousarray(obs.length, dtype=np.float64), groups.members,
        groups.start, float(bin_m), float(config.trim_m), int(config.num_points), MAX_DENSE_POINTS,
        _REFUSE_EXTENSION_M)
    return LineFusion(fused, fused_start, ok, member_pts)


def _line_fusion(
    results: list[tuple[FloatArray, tuple[Member, ...]] | None], sizes: NDArray[np.int64], num_points: int
) -> LineFusion:
    """The per-cluster results of :func:`fuse_line` (clusters of ``sizes`` members) as one
    :class:`LineFusion`."""
    lines = [r[0] for r in results if r is not None]
    members = [np.stack([m.points for m in r[1]]) if r is not None else np.zeros((n, num_points, 2))
               for r, n in zip(results, sizes.tolist(), strict=True)]
    lengths = np.array([0 if r is None else len(r[0]) for r in results], dtype=np.int64)
    return LineFusion(np.concatenate(lines) if lines else np.zeros((0, 2)), run_starts(lengths),
                      np.array([r is not None for r in results], dtype=bool),
                      np.concatenate(members) if members else np.zeros((0, num_points, 2)))


def fuse_ring(
    obs: _Observations, group: list[int], config: ClusterConfig
) -> tuple[FloatArray, tuple[Member, ...]]:
    """Fuse a ring cluster: the fused ring ``(P, 2)`` and the members aligned to it."""
    group = sorted(group, key=lambda k: int(obs.trip[k]))
    rings = obs.stack[group]
    if len(group) > 2:
        # Chamfer distance is symmetric (bit for bit), so each pair is measured once.
        a, b = np.triu_indices(len(group), 1)
        pair = np.zeros((len(group), len(group)))
        pair[a, b] = paired_chamfer(rings[a], rings[b])
        pair[b, a] = pair[a, b]
        medoid = int(np.argmin(pair.sum(axis=1)))
    else:
        medoid = 0
    aligned = align_rings(rings, rings[medoid])
    fused = np.median(aligned, axis=0)
    if len(group) > 2:
        spread = np.linalg.norm(aligned - fused[None], axis=2).mean(axis=1)
        inlier = spread <= max(config.crosswalk_trim_m, 2.0 * float(np.median(spread)))
        fused = np.median(aligned[inlier], axis=0)
    return fused, tuple(Member(int(obs.trip[k]), pts) for k, pts in zip(group, aligned, strict=True))


def fuse_rings(obs: _Observations, groups: Groups, config: ClusterConfig) -> tuple[FloatArray, FloatArray]:
    """:func:`fuse_ring` of each of a class's ring clusters, bit for bit, in one compiled pass
    (``geometry.ring_kernels``): the fused rings ``(C, P, 2)`` and the members aligned to
    them, as ``groups`` orders them ``(M, P, 2)``."""
    stack = np.ascontiguousarray(obs.stack, dtype=np.float64)
    return fuse_rings_compiled(stack, groups.members, groups.start, float(config.crosswalk_trim_m))
