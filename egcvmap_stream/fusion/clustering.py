"""Cross-trip clustering of map elements: which observations of different trips are one element.

Pure and deterministic. Used by the classical fuser (which outputs each cluster's fused
geometry) and by learned fusers that anchor their queries on clusters.

Per class:

* **Lines** (lane dividers, stop lines). Within each trip, collinear fragments of one line
  (an occlusion or a worn stretch cut it) are first joined end to end. Two lines of
  different trips *link* when they run along each other: enough of each lies within
  ``link_radius`` of the other (point-to-segment distances, so lines of different extents
  link by their overlap). Their distance is the mean offset over the overlap.
* **Crosswalks** (rings) link by Chamfer distance of rings resampled evenly around.

Links are taken shortest first and merge two clusters only if they share no trip (single
linkage under a trip-exclusivity constraint), so a cluster holds at most one observation
per trip. Candidate pairs are prefiltered by bounding boxes.

A line cluster is fused by projecting every member onto a reference (the longest member,
then the first fusion) to arc length and signed offset, taking per 1 m bin the trimmed mean
of the per-trip offsets, and keeping the stretch that enough trips support: the fused line
covers the union of the members' extents where they agree, not only the reference. A ring
cluster is fused by the per-point median of its members aligned to the medoid (best start
point and direction), outliers trimmed.

*Coverage*: a trip that observed the area of a cluster but has no member in it is
evidence against the cluster; ``observed_by`` counts those trips (members' trips
included). A trip's coverage is its ``coverage_m`` ring when known, else estimated from
where its own elements lie, dilated by ``coverage_dilate_m`` (:mod:`.coverage`). The batched
array work lives in :mod:`.polylines`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.coverage import Coverage
from egcvmap_stream.domain import ELEMENT_CLASSES, ElementClass, FloatArray, LocalTrip, TileExtent
from egcvmap_stream.fusion.cluster_fusion import Groups, Member, fuse_lines, fuse_rings
from egcvmap_stream.fusion.polylines import end_tangents
from egcvmap_stream.geometry import dedupe_consecutive
from egcvmap_stream.geometry.box_kernels import bounding_boxes_compiled, candidate_pairs
from egcvmap_stream.geometry.chamfer import paired_chamfer
from egcvmap_stream.geometry.fragment_kernels import chain_pieces_compiled, fragment_joins_compiled
from egcvmap_stream.geometry.fusion_kernels import (
    end_tangents_compiled,
    line_lengths_compiled,
    resample_lines_compiled,
)
from egcvmap_stream.geometry.link_kernels import link_roots_compiled
from egcvmap_stream.geometry.overlap_kernels import line_overlaps
from egcvmap_stream.geometry.points import dedupe_consecutive_flat, gather_runs, run_starts, split_rows
from egcvmap_stream.geometry.segments import near_and_along

#: Points per line in the link computation (point-to-segment, so curves are approximated by
#: chords of a few metres).
_LINK_POINTS = 16
#: How far line ends are extrapolated for projection, metres.
_EXTEND_M = 500.0
_CHUNK = 256
#: Over how much of its ends a fragment's direction is taken, metres.
_TANGENT_REACH_M = 3.0
#: How far inside each fragment the evidence for joining it across a gap is probed, metres.
_FRAGMENT_PROBE_M = 3.0
#: More than float32 rounding of a tile's coordinates, metres.
_FLOAT32_SLACK_M = 0.01


@dataclass(frozen=True, slots=True)
class ClusterConfig:
    """Parameters of :func:`cluster_elements` (metres unless noted).

    The defaults were chosen on validation scenes (simulator seeds 900000+, never the test
    seeds); see docs/RESULTS.md.
    """

    num_points: int = 30  # points per member and fused element
    lane_link_radius_m: float = 1.0  # a lane-divider point lies "on" another line within this
    stop_link_radius_m: float = 1.5  # the same for stop lines
    min_overlap_m: float = 3.0  # lines link if they overlap by this much ...
    min_overlap_fraction: float = 0.6  # ... or by this share of the shorter line
    crosswalk_link_m: float = 1.5  # Chamfer distance under which two crosswalks link
    fragment_gap_m: float = 8.0  # join a trip's collinear fragments across gaps up to this ...
    fragment_free_gap_m: float = 1.0  # ... and beyond this only where another trip saw a line
    fragment_lateral_m: float = 0.7  # lateral misfit allowed when joining fragments
    fragment_min_cos: float = 0.96  # direction agreement of joined fragments (cos ~16 deg)
    lane_bin_m: float = 1.0  # arc-length bin of line fusion
    stop_bin_m: float = 0.5
    lane_end_support: int = 1  # fused lines extend where at least this many members agree
    stop_end_support: int = 1
    trim_m: float = 1.0  # members further than this from the bin median are left out
    crosswalk_trim_m: float = 1.0  # ring members further than this (mean) from the median
    coverage_cell_m: float = 2.0  # raster cell of the coverage estimate
    coverage_dilate_m: float = 6.0  # an estimated coverage reaches this far from the trip's elements
    coverage_min_fraction: float = 0.5  # a trip observed a cluster if it covers this share of it


@dataclass(frozen=True, slots=True)
class Cluster:
    """Observations of one element by different trips, in tile-local metres.

    ``fused_points`` ``(P, 2)``: the robust fusion of the members (not clipped to the tile);
    ``support`` the number of member trips; ``observed_by`` the trips whose coverage
    contains the cluster (members' trips included), or all trips without coverage.
    """

    cls: ElementClass
    members: tuple[Member, ...]
    fused_points: FloatArray
    support: int
    observed_by: int


def cluster_elements(
    trips: Sequence[LocalTrip], extent: TileExtent, config: ClusterConfig = ClusterConfig(),
) -> list[Cluster]:
    """Cluster the trips' elements per class; deterministic, ordered by class then position.

    Elements beyond ``extent.context_bounds_m`` take part as given (they are not clipped).
    """
    lines = _observations(trips, config)
    samples = [(obs.trip, obs.stack) for obs in lines.values()]
    coverage = Coverage.build(trips, samples, extent, config.coverage_cell_m, config.coverage_dilate_m)
    clusters: list[Cluster] = []
    for cls, obs in lines.items():
        if len(obs.trip) == 0:
            continue
        if cls.is_closed:
            groups = _link_clusters(obs, _ring_links(obs, config.crosswalk_link_m))
            fused, aligned = fuse_rings(obs, groups, config)
            sizes = groups.start[1:] - groups.start[:-1]
            clusters.extend(_with_observers(cls, fused, obs.trip[groups.members], sizes, aligned, coverage,
                                            config))
        else:
            clusters.extend(_line_clusters(cls, obs, coverage, config))
    return clusters


def _line_clusters(cls: ElementClass, obs: _Observations, coverage: Coverage,
                   config: ClusterConfig) -> list[Cluster]:
    """A line class's clusters: a lone observation is its own fused element, the others fused
    in one pass (those that fuse to no line are dropped); every fused line resampled to
    ``num_points``."""
    lane = cls is ElementClass.LANE_DIVIDER
    radius = config.lane_link_radius_m if lane else config.stop_link_radius_m
    bin_m = config.lane_bin_m if lane else config.stop_bin_m
    end_support = config.lane_end_support if lane else config.stop_end_support
    groups = _link_clusters(obs, _line_links(obs, radius, config))
    sizes = groups.start[1:] - groups.start[:-1]
    multi = sizes > 1
    fusion = fuse_lines(obs, Groups(*gather_runs(groups.members, groups.start[:-1][multi], sizes[multi])),
                        coverage, bin_m, end_support, config)
    kept = ~multi
    kept[multi] = fusion.ok
    # Each kept cluster's line: a lone member's own rows, or its fusion's (after the class's points).
    first_member = groups.members[groups.start[:-1]]
    begin = obs.line_start[first_member]
    size = obs.line_start[first_member + 1] - begin
    begin[multi] = len(obs.points) + fusion.start[:-1]
    size[multi] = fusion.start[1:] - fusion.start[:-1]
    fused_pts, fused_start = gather_runs(np.concatenate([obs.points, fusion.points]), begin[kept], size[kept])
    if len(fused_start) == 1:
        return []
    fused = resample_lines_compiled(fused_pts, fused_start, config.num_points, False)[0]
    # A lone member is its fused element; the fused clusters' members come from the fusion.
    kept_sizes = sizes[kept]
    member_pts = np.empty((int(kept_sizes.sum()), config.num_points, 2))
    lone = ~multi[kept]
    member_pts[run_starts(kept_sizes)[:-1][lone]] = fused[lone]
    member_pts[(~lone).repeat(kept_sizes)] = fusion.member_points[fusion.ok.repeat(sizes[multi])]
    member_trip = obs.trip[groups.members[kept.repeat(sizes)]]
    return _with_observers(cls, fused, member_trip, kept_sizes, member_pts, coverage, config)


def _with_observers(
    cls: ElementClass,
    stack: FloatArray,
    member_trip: NDArray[np.intp],
    sizes: NDArray[np.int64],
    member_pts: FloatArray,
    coverage: Coverage,
    config: ClusterConfig,
) -> list[Cluster]:
    """Clusters of the fused elements ``stack`` ``(C, P, 2)`` with their ``observed_by``: trips
    covering ``coverage_min_fraction`` of the fused element, and every member's trip; one
    raster lookup for all of a class. Cluster ``c`` has ``sizes[c]`` members, one after another
    in ``member_trip`` ``(M,)`` and ``member_pts`` ``(M, P, 2)``."""
    if len(stack) == 0:
        return []
    c, p = stack.shape[:2]
    seen = (
        coverage.covered(stack.reshape(-1, 2)).reshape(-1, c, p).mean(axis=2) >= config.coverage_min_fraction
    )
    seen[member_trip, np.arange(c).repeat(sizes)] = True
    observed = seen.sum(axis=0).tolist()
    trips = member_trip.tolist()
    bounds = run_starts(sizes).tolist()
    return [Cluster(cls, tuple(map(Member, trips[a:b], member_pts[a:b])), f, b - a, o)
            for f, a, b, o in zip(stack, bounds[:-1], bounds[1:], observed, strict=True)]


# ---------------------------------------------------------------------------- observations


@dataclass(frozen=True, slots=True)
class _Observations:
    """One class's observations (fragments joined), one after another: observation ``e`` is
    ``points[line_start[e] : line_start[e + 1]]``, of trip ``trip[e]``, resampled ``stack[e]``
    and of length ``length[e]``."""

    cls: ElementClass
    points: FloatArray  # (N, 2)
    line_start: NDArray[np.int64]  # (E + 1,)
    trip: NDArray[np.intp]  # (E,), non-decreasing
    stack: FloatArray  # (E, L, 2): lines by arc length, rings evenly around
    length: FloatArray  # (E,)

    @property
    def polylines(self) -> list[FloatArray]:
        """The observations one by one (views of ``points``)."""
        return split_rows(self.points, np.diff(self.line_start))


def _observations(trips: Sequence[LocalTrip], config: ClusterConfig) -> dict[ElementClass, _Observations]:
    """Each class's observations: every element of the trips read once, then each class's
    taken from them as runs of rows."""
    elements = [(t, e.cls, e.points) for t, trip in enumerate(trips) for e in trip.elements]
    element_trip, classes, points = zip(*elements, strict=True) if elements else ((), (), ())
    n = len(elements)
    sizes = np.fromiter(map(len, points), np.int64, n)
    begin = run_starts(sizes)[:-1]
    kind = np.fromiter(map(ELEMENT_CLASSES.index, classes), np.int64, n)
    all_pts = np.ascontiguousarray(np.concatenate(points) if n else np.zeros((0, 2)), dtype=np.float64)
    trip_of = np.fromiter(element_trip, np.intp, n)
    trip_bounds = np.arange(len(trips) + 1)
    out = {}
    for k, cls in enumerate(ELEMENT_CLASSES):
        closed = cls.is_closed
        seen = ((kind == k) & (sizes >= cls.min_points)).nonzero()[0]
        pts, line_start = gather_runs(all_pts, begin[seen], sizes[seen])
        # each trip's lines measured together, as one concat_axis of them measures them
        group_start = trip_of[seen].searchsorted(trip_bounds).astype(np.int64)
        usable = seen[line_lengths_compiled(pts, line_start, group_start, closed) > 0.2]
        pts, line_start = gather_runs(all_pts, begin[usable], sizes[usable])
        trip = trip_of[usable]
        if cls is ElementClass.LANE_DIVIDER:
            group_start = trip.searchsorted(trip_bounds).astype(np.int64)
            pts, line_start, trip = _joined(pts, line_start, group_start, trip, config)
        stack, length = _resampled(pts, line_start, config.num_points if closed else _LINK_POINTS, closed)
        out[cls] = _Observations(cls, pts, line_start, trip, stack, length)
    return out


def _resampled(pts: FloatArray, line_start: NDArray[np.int64], n: int,
               closed: bool) -> tuple[FloatArray, FloatArray]:
    """``resample_batch`` (bit for bit) of the lines ``pts`` holds one after another, in one
    compiled pass: ``(E, n, 2)`` and their lengths."""
    if len(line_start) == 1:
        return np.zeros((0, n, 2)), np.zeros(0)
    return resample_lines_compiled(pts, line_start, n, closed)


def _joined(
    pts: FloatArray, line_start: NDArray[np.int64], group_start: NDArray[np.int64], trip: NDArray[np.intp],
    config: ClusterConfig,
) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.intp]]:
    """Each trip's lines (the trips' groups of the lines ``pts`` holds one after another, of
    trip ``trip``) with its collinear fragments joined (:func:`join_fragments`, the gaps
    probed against the other trips' lines), one compiled pass over all trips; the joined
    lines one after another, where each begins, and the trip of each. Trips whose joins a
    dot product decides too narrowly are joined in numpy."""
    raw_stack = _resampled(pts, line_start, _LINK_POINTS, False)[0]
    tangents = end_tangents_compiled(pts, line_start, group_start, _TANGENT_REACH_M)
    aa, bb, dist, long_gap, probes, directions, pair_start, probe_start, unsure = fragment_joins_compiled(
        pts, line_start, group_start, tangents, config.fragment_gap_m, config.fragment_min_cos,
        config.fragment_lateral_m, config.fragment_free_gap_m, _FRAGMENT_PROBE_M)
    sizes = line_start[1:] - line_start[:-1]
    if unsure:
        lines = split_rows(pts, sizes)
        per_trip = [lines[a:b] for a, b in pairwise(group_start.tolist())]
        joined, joined_trip = _joined_in_numpy(per_trip, raw_stack, trip, tangents, group_start, config)
        return (np.concatenate(joined), run_starts(np.fromiter(map(len, joined), np.int64, len(joined))),
                np.asarray(joined_trip, dtype=np.intp))
    taken = np.ones(len(aa), dtype=bool)
    if len(probes):
        # every trip's long gaps at once, each against the lines of the other trips
        probe_trip = np.arange(len(group_start) - 1).repeat(probe_start[1:] - probe_start[:-1])
        taken[long_gap] = _runs_along(probes, directions, raw_stack, config.fragment_lateral_m,
                                      config.fragment_min_cos, (trip, probe_trip))
    piece_line, piece_reversed, chain_start = chain_pieces_compiled(group_start, aa, bb, dist, taken,
                                                                    pair_start)
    rows, piece_start = gather_runs(pts, line_start[piece_line], sizes[piece_line], piece_reversed)
    chain_rows = piece_start[chain_start]
    # a chain of one line is that line as it was; joined pieces lose their duplicate seam points
    joined_pts, joined_sizes = dedupe_consecutive_flat(rows, chain_rows[1:] - chain_rows[:-1],
                                                       chain_start[1:] - chain_start[:-1] > 1)
    return joined_pts, run_starts(joined_sizes), trip[piece_line[chain_start[:-1]]]


def _joined_in_numpy(
    per_trip: list[list[FloatArray]], raw_stack: FloatArray, raw_trip: NDArray[np.intp], tangents: FloatArray,
    group_start: NDArray[np.int64], config: ClusterConfig,
) -> tuple[list[FloatArray], list[int]]:
    """:func:`_joined` trip by trip in numpy (:func:`fragment_joins`, :func:`join_chains`)."""
    joins = {t: j for t, own in enumerate(per_trip)
             if (j := fragment_joins(own, tangents[group_start[t] : group_start[t + 1]], config)) is not None}
    probing = [t for t, j in joins.items() if len(j.probes)]
    seen: dict[int, NDArray[np.bool_]] = {}
    if probing:
        sizes = [len(joins[t].probes) for t in probing]
        observed = _runs_along(
            np.concatenate([joins[t].probes for t in probing]),
            np.concatenate([joins[t].directions for t in probing]),
            raw_stack, config.fragment_lateral_m, config.fragment_min_cos,
            (raw_trip, np.repeat(probing, sizes)))
        seen = dict(zip(probing, np.split(observed, np.cumsum(sizes)[:-1]), strict=True))
    joined = [join_chains(own, joins[t], seen.get(t)) if t in joins else own
              for t, own in enumerate(per_trip)]
    return [p for own in joined for p in own], [t for t, own in enumerate(joined) for _ in own]


def _runs_along(
    probes: FloatArray, directions: FloatArray, lines: FloatArray, radius: float, min_cos: float,
    trips: tuple[NDArray[np.intp], NDArray[np.intp]] | None = None,
) -> NDArray[np.bool_]:
    """``(K,)``: whether one of the ``(E, L, 2)`` lines passes within ``radius`` of all of a
    gap's ``probes`` (``(K, 3, 2)``: inside the first fragment, the gap's middle, inside the
    second), running along the gap's unit direction (``|cos| >= min_cos``) at its middle.
    ``trips``: the trip of each line and of each gap, when only lines of other trips count.

    A line crossing the gap, or one passing it that is not the same line on both sides (a
    ring road beside an entry's kerb), is no evidence that the gap is painted.
    """
    if len(lines) == 0 or len(probes) == 0:
        return np.zeros(len(probes), dtype=bool)
    # Only a line whose box, widened by the radius, holds a gap's middle probe can pass
    # near it; the others are dropped before the exact test (a hair of slack for rounding).
    reach = radius + 1e-6
    middle_probe = probes[:, 1]
    boxes: FloatArray = bounding_boxes_compiled(np.ascontiguousarray(lines, dtype=np.float64))
    lo, hi = boxes[:, :2] - reach, boxes[:, 2:] + reach
    x, y = middle_probe[None, :, 0], middle_probe[None, :, 1]
    holds = (x >= lo[:, :1]) & (x <= hi[:, :1]) & (y >= lo[:, 1:]) & (y <= hi[:, 1:])  # (E, K)
    other_trip = None if trips is None else trips[0][:, None] != trips[1][None, :]  # (E, K)
    if other_trip is not None:
        holds &= other_trip
    candidates = holds.any(axis=1)
    lines = lines[candidates]
    if len(lines) == 0:
        return np.zeros(len(probes), dtype=bool)
    k = len(probes)
    near, along = near_and_along(probes.reshape(-1, 2), np.repeat(directions, 3, axis=0), lines, radius,
                                 min_cos)  # (E, 3K)
    near, along = near.reshape(len(lines), k, 3), along.reshape(len(lines), k, 3)
    ok = near[:, :, 0] & along[:, :, 1] & near[:, :, 2]
    if other_trip is not None:
        ok &= other_trip[candidates]
    return np.asarray(ok.any(axis=0))


def join_fragments(
    lines: list[FloatArray],
    config: ClusterConfig,
    gap_observed: Callable[[FloatArray, FloatArray], NDArray[np.bool_]] | None = None,
) -> list[FloatArray]:
    """Join one trip's collinear line fragments end to end (closest admissible pairs first).

    Two ends join when they are at most ``fragment_gap_m`` apart, the lines run on in the
    same direction (``fragment_min_cos``) and the gap is along, not across, that direction
    (``fragment_lateral_m``), seen from either end. Gaps longer than
    ``fragment_free_gap_m`` also need ``gap_observed`` (probes ``(K, 3, 2)`` inside the two
    fragments and in the gap, and the gaps' unit directions ``(K, 2)`` -> ``(K,)``) to say
    that another trip saw one line running through them: painted lines do have gaps (at
    crosswalks, junction mouths). Each end joins at most once and no chain closes.
    """
    if len(lines) < 2:
        return list(lines)
    joins = fragment_joins(lines, end_tangents(lines, _TANGENT_REACH_M), config)
    if joins is None:
        return list(lines)
    seen = None
    if gap_observed is not None and len(joins.probes):
        seen = gap_observed(joins.probes, joins.directions)
    return join_chains(lines, joins, seen)


@dataclass(frozen=True, slots=True)
class FragmentJoins:
    """The admissible joins of one trip's fragments (:func:`join_fragments`): end pairs
    ``(a, b)`` (end ``2k`` is line ``k``'s start, ``2k + 1`` its end) and their gaps; for
    the gaps longer than ``fragment_free_gap_m`` (``long_gap``), the probes ``(K, 3, 2)`` and
    unit directions ``(K, 2)`` another trip's line must run along."""

    a: NDArray[np.intp]
    b: NDArray[np.intp]
    dist: FloatArray
    long_gap: NDArray[np.bool_]
    probes: FloatArray
    directions: FloatArray


def fragment_joins(
    lines: list[FloatArray], tangents: FloatArray, config: ClusterConfig
) -> FragmentJoins | None:
    """The joins :func:`join_fragments` may make, before any gap is checked (None: fewer than
    two lines); ``tangents``: the lines' :func:`~.polylines.end_tangents`."""
    n = len(lines)
    if n < 2:
        return None
    t = tangents.reshape(2 * n, 2)  # end 2k is line k's start, 2k + 1 its end
    p = np.array([[ln[0], ln[-1]] for ln in lines]).reshape(2 * n, 2)
    gap = p[None, :, :] - p[:, None, :]  # from end a to end b
    dist = np.sqrt((gap**2).sum(axis=2))
    along = np.einsum("ak,abk->ab", t, gap)
    lateral = np.abs(t[:, None, 0] * gap[:, :, 1] - t[:, None, 1] * gap[:, :, 0])
    facing = -(t @ t.T)  # b's outward tangent points back at a
    owner = np.repeat(np.arange(n), 2)
    ok = (
        (owner[:, None] != owner[None, :])
        & (dist <= config.fragment_gap_m)
        & (facing >= config.fragment_min_cos)
        & (along >= -0.5)
        & (lateral <= config.fragment_lateral_m + 0.05 * dist)
    )
    aa, bb = np.nonzero(np.triu(ok & ok.T, 1))
    long_gap = dist[aa, bb] > config.fragment_free_gap_m
    ea, eb = aa[long_gap], bb[long_gap]
    a, b = p[ea], p[eb]
    inside = _FRAGMENT_PROBE_M
    probes = np.stack([a - inside * t[ea], (a + b) / 2.0, b - inside * t[eb]], axis=1)
    return FragmentJoins(aa, bb, dist[aa, bb], long_gap, probes, (b - a) / dist[ea, eb, None])


def join_chains(
    lines: list[FloatArray], joins: FragmentJoins, long_gap_seen: NDArray[np.bool_] | None
) -> list[FloatArray]:
    """The lines joined along ``joins`` (of the long gaps, those ``long_gap_seen``; all of
    them when None), closest first."""
    aa, bb, dist = joins.a, joins.b, joins.dist
    if long_gap_seen is not None:
        seen = np.ones(len(aa), dtype=bool)
        seen[joins.long_gap] = long_gap_seen
        aa, bb, dist = aa[seen], bb[seen], dist[seen]
    if len(aa) == 0:
        return list(lines)
    n = len(lines)
    partner: dict[int, int] = {}
    chain = list(range(n))

    def root(x: int) -> int:
        while chain[x] != x:
            x = chain[x]
        return x

    for k in np.lexsort((bb, aa, dist)):
        a, b = int(aa[k]), int(bb[k])
        if a in partner or b in partner or root(a // 2) == root(b // 2):
            continue
        partner[a], partner[b] = b, a
        chain[root(b // 2)] = root(a // 2)
    out: list[FloatArray] = []
    done = [False] * n
    for k in range(n):
        if done[k] or (2 * k in partner and 2 * k + 1 in partner):
            continue  # not a chain's first line
        entry = 2 * k + 1 if 2 * k in partner else 2 * k  # enter through the free end
        pieces = []
        while True:
            line = entry // 2
            done[line] = True
            pieces.append(lines[line] if entry % 2 == 0 else lines[line][::-1])
            exit_end = entry ^ 1
            if exit_end not in partner:
                break
            entry = partner[exit_end]
        out.append(dedupe_consecutive(np.vstack(pieces)) if len(pieces) > 1 else pieces[0])
    return out


# ---------------------------------------------------------------------------- links


def _candidate_pairs(obs: _Observations, gap: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Pairs ``i < j`` of different trips whose boxes are within ``gap``."""
    return candidate_pairs(obs.stack, obs.trip, gap)


def _near_pairs(obs: _Observations, radius: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Pairs ``i < j`` of different trips where a point of one may lie within ``radius`` of the
    other: their boxes are within ``radius`` and a centimetre (the float32 distances of the
    link test err by microns), as every point of a line lies in its box."""
    return _candidate_pairs(obs, radius + _FLOAT32_SLACK_M)


def _line_links(
    obs: _Observations, radius: float, config: ClusterConfig
) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp]]:
    ii, jj = _near_pairs(obs, radius)
    dist, ok = line_overlaps(obs.stack, obs.length, ii, jj, radius, config.min_overlap_m,
                             config.min_overlap_fraction)
    return dist[ok], ii[ok], jj[ok]


def _ring_links(
    obs: _Observations, threshold: float
) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp]]:
    ii, jj = _candidate_pairs(obs, 2.0 * threshold)
    keep_d: list[FloatArray] = []
    keep_i: list[NDArray[np.intp]] = []
    keep_j: list[NDArray[np.intp]] = []
    for start in range(0, len(ii), _CHUNK):
        i = ii[start : start + _CHUNK]
        j = jj[start : start + _CHUNK]
        dist = paired_chamfer(obs.stack[i, ::2], obs.stack[j, ::2])  # half the points suffice to link
        ok = dist <= threshold
        keep_d.append(dist[ok])
        keep_i.append(i[ok])
        keep_j.append(j[ok])
    return _concat_links(keep_d, keep_i, keep_j)


def _concat_links(
    d: list[FloatArray], i: list[NDArray[np.intp]], j: list[NDArray[np.intp]]
) -> tuple[FloatArray, NDArray[np.intp], NDArray[np.intp]]:
    if not d:
        return np.zeros(0), np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    return np.concatenate(d), np.concatenate(i), np.concatenate(j)


def _link_clusters(
    obs: _Observations, links: tuple[FloatArray, NDArray[np.intp], NDArray[np.intp]]
) -> Groups:
    """Single linkage, shortest link first, never two observations of one trip in a cluster;
    the clusters in order of their first observation, each's members in order of trip."""
    dist, ii, jj = links
    n = len(obs.trip)
    if n == 0:
        return Groups(np.zeros(0, dtype=np.int64), np.zeros(1, dtype=np.int64))
    trips = obs.trip.astype(np.int64)
    order = np.lexsort((jj, ii, dist)).astype(np.int64)
    roots = link_roots_compiled(order, ii.astype(np.int64), jj.astype(np.int64), trips,
                                int(trips.max()) + 1)
    by_root = np.lexsort((trips, roots))
    in_order = roots[by_root]
    new_cluster = np.ones(n + 1, dtype=bool)  # and the end
    new_cluster[1:n] = in_order[1:] != in_order[:-1]
    return Groups(by_root.astype(np.int64), new_cluster.nonzero()[0].astype(np.int64))
