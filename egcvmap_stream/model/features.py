"""Feature extraction: domain objects -> padded, normalised tensors with masks.

Every element is resampled uniformly by arc length to N_p points (rings evenly around the
ring) and normalised by the tile's fixed extent to [0, 1] (context margin maps slightly
outside). Per tile the features are numpy arrays (:class:`TileFeatures`); :func:`collate`
pads a list of them into typed tensors whose masks mark real trips, elements, clusters and
members (``True`` = real).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
import torch
from numpy.typing import NDArray

from egcvmap_stream.domain import ELEMENT_CLASSES, ElementClass, FloatArray, LocalTrip, MapElement, TileExtent
from egcvmap_stream.geometry import (
    Box,
    clip_polygon,
    clip_polylines,
    dedupe_consecutive,
    normalise,
    resample,
)
from egcvmap_stream.geometry.length_kernels import path_lengths
from egcvmap_stream.geometry.row_kernels import resample_rows
from egcvmap_stream.model.anchor_geometry import AnchorCluster, ring_corners

CLASS_INDEX: dict[ElementClass, int] = {c: i for i, c in enumerate(ELEMENT_CLASSES)}
CROSSWALK_INDEX = CLASS_INDEX[ElementClass.CROSSWALK]
#: Whether the class of each index is a closed ring.
CLOSED_CLASS = np.array([c.is_closed for c in ELEMENT_CLASSES], dtype=bool)
F32 = NDArray[np.float32]
#: Pieces of a clipped line anchor shorter than this (metres) are dropped.
MIN_PIECE_M = 0.5
#: The corners of a line anchor (lines have none); read-only, as every line anchor shares it.
NO_CORNERS = np.zeros((4, 2))
NO_CORNERS.setflags(write=False)


class TripTensors(NamedTuple):
    """The encoder's input. ``points`` (B, T, E, P, 2) normalised; ``classes`` (B, T, E) long;
    ``element_mask`` (B, T, E) bool."""

    points: torch.Tensor
    classes: torch.Tensor
    element_mask: torch.Tensor


class AnchorTensors(NamedTuple):
    """Classical clusters the anchored decoder refines (C clusters, M members each).

    ``points`` (B, C, P, 2) fused points (crosswalks: the ring through ``corners``);
    ``corners`` (B, C, 4, 2); ``classes`` (B, C) long; ``support`` / ``observed`` (B, C)
    trips that saw / could have seen the cluster; ``n_trips`` (B,); ``mask`` (B, C);
    ``member_points`` (B, C, M, P, 2); ``member_trips`` (B, C, M) long; ``member_mask`` (B, C, M).
    """

    points: torch.Tensor
    corners: torch.Tensor
    classes: torch.Tensor
    support: torch.Tensor
    observed: torch.Tensor
    n_trips: torch.Tensor
    mask: torch.Tensor
    member_points: torch.Tensor
    member_trips: torch.Tensor
    member_mask: torch.Tensor


class ModelInputs(NamedTuple):
    trips: TripTensors
    anchors: AnchorTensors | None


class TargetTensors(NamedTuple):
    """Ground truth. ``points`` (B, G, P, 2) normalised; ``classes`` (B, G); ``mask`` (B, G);
    ``corners`` (B, G, 4, 2) for rings of exactly four vertices (``has_corners``);
    ``seg`` (B, S, S) foreground mask (row = y, column = x)."""

    points: torch.Tensor
    classes: torch.Tensor
    mask: torch.Tensor
    corners: torch.Tensor
    has_corners: torch.Tensor
    seg: torch.Tensor


@dataclass(frozen=True, slots=True)
class TileFeatures:
    """One tile's features as numpy arrays (normalised units)."""

    trip_points: list[F32]  # per trip (E_t, P, 2)
    trip_classes: list[NDArray[np.int64]]  # per trip (E_t,)
    anchor_points: F32  # (C, P, 2)
    anchor_corners: F32  # (C, 4, 2)
    anchor_classes: NDArray[np.int64]  # (C,)
    anchor_support: F32  # (C,)
    anchor_observed: F32  # (C,)
    member_points: list[F32]  # per cluster (M_c, P, 2)
    member_trips: list[NDArray[np.int64]]  # per cluster (M_c,)


@dataclass(frozen=True, slots=True)
class TileTargets:
    points: F32  # (G, P, 2)
    classes: NDArray[np.int64]  # (G,)
    corners: F32  # (G, 4, 2)
    has_corners: NDArray[np.bool_]  # (G,)
    seg: F32  # (S, S)


def element_points(element: MapElement, n_points: int, extent: TileExtent) -> F32:
    pts = resample(element.points, n_points, closed=element.cls.is_closed)
    return normalise(pts, extent.size_m).astype(np.float32)


def tile_features(
    trips: Sequence[LocalTrip],
    clusters: Sequence[AnchorCluster],
    extent: TileExtent,
    n_points: int,
    max_trips: int,
    max_elements: int,
    max_members: int,
) -> TileFeatures:
    """Resample and normalise one tile's trips (the newest ``max_trips``) and clusters.

    Line clusters become one anchor per piece inside the tile (the fused map is clipped to
    it); crosswalk clusters one anchor of four corners if any part lies in the tile.
    """
    kept = list(trips)[-max_trips:]
    offset = len(trips) - len(kept)
    size = extent.size_m
    elements = [e for trip in kept for e in trip.elements]

    # Which clusters make anchors, and from which geometry; resampling follows in one batch.
    chosen: list[tuple[AnchorCluster, list[tuple[int, FloatArray]]]] = []
    # (cluster, line piece or None for a ring, corners)
    anchor_specs: list[tuple[int, FloatArray | None, FloatArray]] = []
    seen = []
    for cluster in clusters:
        members = [(m.trip_index - offset, m.points) for m in cluster.members if m.trip_index >= offset]
        if members:
            seen.append((cluster, members[:max_members]))
    # the rings deduplicated one by one (wrap-around duplicates); the open lines as they are:
    # clipping deduplicates them itself
    candidates = [
        (cluster, members, dedupe_consecutive(cluster.fused_points, closed=True) if cluster.cls.is_closed
         else cluster.fused_points)
        for cluster, members in seen
    ]
    # every open line's pieces inside the tile, and their lengths, in one pass each
    clipped = clip_polylines([f for c, _, f in candidates if not c.cls.is_closed], extent.bounds_m)
    long_enough = iter(path_lengths([piece for pieces in clipped for piece in pieces]) > MIN_PIECE_M)
    line_pieces = iter(clipped)
    for cluster, members, fused_m in candidates:
        specs: list[tuple[int, FloatArray | None, FloatArray]]
        if cluster.cls.is_closed:
            if not ring_in_box(fused_m, extent.bounds_m):
                continue
            # corners from the full-resolution ring: resampling first would cut them
            specs = [(len(chosen), None, ring_corners(fused_m))]
        else:
            # one anchor per piece inside the tile, as the output is clipped to it
            specs = [
                (len(chosen), piece, NO_CORNERS)
                for piece in next(line_pieces)
                if next(long_enough)
            ]
        if specs:
            anchor_specs.extend(specs)
            chosen.append((cluster, members))
    member_lines = [p for _, members in chosen for _, p in members]
    member_closed = [cluster.cls.is_closed for cluster, members in chosen for _ in members]
    pieces = [piece for _, piece, _ in anchor_specs if piece is not None]
    # Trip elements, members and anchor pieces resampled in one batch (each row as alone).
    element_classes = np.array([CLASS_INDEX[e.cls] for e in elements], dtype=np.int64)
    stack, distinct = resample_rows(
        [e.points for e in elements] + member_lines + pieces,
        CLOSED_CLASS[element_classes].tolist() + member_closed + [False] * len(pieces),
        n_points,
    )
    n_elements, n_members = len(elements), len(member_lines)
    # normalised once, element by element the same values as trip by trip
    unit_stack = normalise(stack[: n_elements + n_members], size).astype(np.float32)
    # degenerate trip elements (under two distinct points) are dropped before the per-trip
    # cap, as one by one
    trip_points: list[F32] = []
    trip_classes: list[NDArray[np.int64]] = []
    start = 0
    for trip in kept:
        end = start + len(trip.elements)
        rows = start + np.flatnonzero(distinct[start:end] >= 2)[:max_elements]
        trip_points.append(unit_stack[rows])
        trip_classes.append(element_classes[rows])
        start = end
    member_stack = unit_stack[n_elements:]
    is_ring = np.array([piece is None for _, piece, _ in anchor_specs], dtype=bool)
    corner_stack = np.array([corners for _, _, corners in anchor_specs], dtype=np.float64).reshape(-1, 4, 2)
    fused_stack = np.empty((len(anchor_specs), n_points, 2), dtype=np.float64)
    fused_stack[~is_ring] = stack[n_elements + n_members :]
    fused_stack[is_ring] = ring_from_corners_np(corner_stack[is_ring], n_points)  # one batch
    member_start = np.concatenate([[0], np.cumsum([len(m) for _, m in chosen])]).astype(np.int64)
    clusters_of = [chosen[k] for k, _, _ in anchor_specs]
    return TileFeatures(
        trip_points=trip_points,
        trip_classes=trip_classes,
        anchor_points=normalise(fused_stack, size).astype(np.float32),
        anchor_corners=normalise(corner_stack, size).astype(np.float32),
        anchor_classes=np.array([CLASS_INDEX[c.cls] for c, _ in clusters_of], np.int64),
        anchor_support=np.array([float(c.support) for c, _ in clusters_of], np.float32),
        anchor_observed=np.array([float(max(c.observed_by, c.support)) for c, _ in clusters_of], np.float32),
        member_points=[member_stack[member_start[k] : member_start[k + 1]] for k, _, _ in anchor_specs],
        member_trips=[np.array([t for t, _ in members], dtype=np.int64) for _, members in clusters_of],
    )


def tile_targets(
    ground_truth: Sequence[MapElement], extent: TileExtent, n_points: int, seg_cells: int, seg_radius_m: float
) -> TileTargets:
    """Resampled, normalised ground truth plus its rasterised foreground mask."""
    gts = [g for g in ground_truth if len(dedupe_consecutive(g.points, g.cls.is_closed)) >= 2]
    pts = np.array([element_points(g, n_points, extent) for g in gts], np.float32).reshape(-1, n_points, 2)
    corners = np.zeros((len(gts), 4, 2), np.float32)
    has = np.zeros(len(gts), bool)
    for i, g in enumerate(gts):
        ring = dedupe_consecutive(g.points, closed=True)
        if g.cls.is_closed and len(ring) == 4:
            corners[i] = normalise(ring, extent.size_m)
            has[i] = True
    seg = foreground_mask(
        pts, np.array([g.cls.is_closed for g in gts], bool), seg_cells, seg_radius_m / extent.size_m
    )
    return TileTargets(pts, np.array([CLASS_INDEX[g.cls] for g in gts], np.int64), corners, has, seg)


def foreground_mask(points: F32, closed: NDArray[np.bool_], cells: int, radius: float) -> F32:
    """(S, S) mask of cells whose centre lies within ``radius`` (normalised) of an element."""
    centres = (np.arange(cells, dtype=np.float32) + 0.5) / cells
    grid = np.stack(np.meshgrid(centres, centres, indexing="xy"), axis=-1).reshape(-1, 2)  # row = y
    if len(points) == 0:
        return np.zeros((cells, cells), np.float32)
    starts = [p for p in points]
    ends = [np.roll(p, -1, axis=0) if c else p[1:] for p, c in zip(points, closed, strict=True)]
    a = np.concatenate([s[: len(e)] for s, e in zip(starts, ends, strict=True)])
    b = np.concatenate(ends)
    ab = b - a
    t = ((grid[:, None, :] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)[None]
    proj = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    dist = np.linalg.norm(grid[:, None, :] - proj, axis=-1).min(axis=1)
    return (dist <= radius).astype(np.float32).reshape(cells, cells)


def ring_in_box(ring: FloatArray, bounds: Box) -> bool:
    """Whether :func:`clip_polygon` of ``ring`` keeps any part of it: without clipping where
    every point lies in the box and the ring encloses area (a shoelace area over 1e-9, so it
    is a polygon whatever its validity), by clipping otherwise."""
    pts = np.asarray(ring, dtype=np.float64)
    x, y = pts[:, 0], pts[:, 1]
    inside = bool(((x >= bounds[0]) & (x <= bounds[2]) & (y >= bounds[1]) & (y <= bounds[3])).all())
    if inside and len(pts) >= 3 and abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))) > 2e-9:
        return True
    return bool(clip_polygon(pts, bounds))


def ring_from_corners_np(corners: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """The quadrilateral through ``corners`` (..., 4, 2) resampled by arc length to ``n`` points
    (a batch of rings at once: the same operations per ring, the same points bit for bit)."""
    return ring_from_corners(torch.as_tensor(corners, dtype=torch.float64), n).numpy()


def ring_from_corners(corners: torch.Tensor, n: int) -> torch.Tensor:
    """(..., K, 2) polygon corners -> (..., n, 2) points evenly by arc length from corner 0.

    Differentiable in the corners; the same rule :func:`geometry.resample` applies to rings.
    """
    nxt = torch.roll(corners, -1, dims=-2)
    side = nxt - corners
    length = side.norm(dim=-1).clamp_min(1e-9)  # (..., K)
    ends = torch.cumsum(length, dim=-1)
    starts = ends - length
    total = ends[..., -1:]
    s = torch.arange(n, dtype=corners.dtype, device=corners.device) / n * total  # (..., n)
    idx = (s.unsqueeze(-1) >= starts.unsqueeze(-2)).sum(-1).clamp(1, corners.shape[-2]) - 1
    t = (s - starts.gather(-1, idx)) / length.gather(-1, idx)
    base = corners.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, 2))
    step = side.gather(-2, idx.unsqueeze(-1).expand(*idx.shape, 2))
    return base + t.unsqueeze(-1) * step


def dihedral(
    features: TileFeatures, targets: TileTargets, k: int, flip: bool, trip_order: NDArray[np.int64]
) -> tuple[TileFeatures, TileTargets]:
    """Rotate by ``k`` quarter turns about the tile centre, optionally mirror x, and reorder trips.

    The eight symmetries of the square map the tile (and its margin) onto itself exactly.
    ``trip_order[i]`` is the old index of the trip placed at position ``i``.
    """

    def tf(p: NDArray[np.float32]) -> NDArray[np.float32]:
        q = p - 0.5
        if flip:
            q = q * np.array([-1.0, 1.0], np.float32)
        for _ in range(k % 4):
            q = np.stack([-q[..., 1], q[..., 0]], axis=-1)
        return (q + 0.5).astype(np.float32)

    new_index = np.empty_like(trip_order)
    new_index[trip_order] = np.arange(len(trip_order))
    feats = replace(
        features,
        trip_points=[tf(features.trip_points[i]) for i in trip_order],
        trip_classes=[features.trip_classes[i] for i in trip_order],
        anchor_points=tf(features.anchor_points),
        anchor_corners=tf(features.anchor_corners),
        member_points=[tf(m) for m in features.member_points],
        member_trips=[new_index[m] for m in features.member_trips],
    )
    seg = targets.seg
    if flip:
        seg = seg[:, ::-1]
    seg = np.rot90(seg, k=k % 4, axes=(1, 0)) if k % 4 else seg
    tgts = replace(
        targets, points=tf(targets.points), corners=tf(targets.corners), seg=np.ascontiguousarray(seg)
    )
    return feats, tgts


def _pad(arrays: Sequence[NDArray[np.generic]], shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    out = torch.zeros((len(arrays), *shape), dtype=dtype)
    filled = out.numpy()  # the same memory, filled by numpy's cheaper slicing
    for i, a in enumerate(arrays):
        if a.size:
            filled[i][tuple(slice(0, s) for s in a.shape)] = a
    return out


RaggedIndex = tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]


def _ragged_index(groups: Sequence[Sequence[NDArray[np.generic]]]) -> tuple[RaggedIndex, int]:
    """Per tile a list of arrays (K_j, ...): where each row lands in a (B, lists, slots, ...)
    padding, [tile, j, :K_j], as (tile, list, slot) indices for the whole batch, and the
    largest number of lists a tile has (at least 1)."""
    lengths = [[len(a) for a in arrays] for arrays in groups]
    counts = np.array([n for tile in lengths for n in tile], dtype=np.int64)
    lists = np.array([len(tile) for tile in lengths], dtype=np.int64)
    tile = np.repeat(np.repeat(np.arange(len(groups), dtype=np.int64), lists), counts)
    first_list = np.repeat(np.cumsum(lists) - lists, lists)
    list_index = np.repeat(np.arange(len(counts), dtype=np.int64) - first_list, counts)
    slot = np.arange(len(tile), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
    return (tile, list_index, slot), max([len(tile) for tile in lengths] + [1])


def _pad_ragged(
    groups: Sequence[Sequence[NDArray[np.generic]]], index: RaggedIndex, shape: tuple[int, int, int],
    item: tuple[int, ...], dtype: type,
) -> NDArray[np.generic]:
    """``groups`` (as :func:`_ragged_index` placed them) in zeros of ``shape`` + ``item``:
    every tile's arrays in one copy for the whole batch."""
    out: NDArray[np.generic] = np.zeros((*shape, *item), dtype=dtype)
    parts = [a for arrays in groups for a in arrays if len(a)]
    if parts:
        out[index] = np.concatenate(parts)
    return out


def _ragged_mask(index: RaggedIndex, shape: tuple[int, int, int]) -> torch.Tensor:
    mask = np.zeros(shape, dtype=bool)
    mask[index] = True
    return torch.from_numpy(mask)


def collate(features: Sequence[TileFeatures], n_points: int, with_anchors: bool) -> ModelInputs:
    """Pad tiles into batched tensors; padded entries are zero and masked out."""
    b = len(features)
    e_max = max([len(p) for f in features for p in f.trip_points] + [1])
    trip_points = [f.trip_points for f in features]
    at, trips_max = _ragged_index(trip_points)
    shape = (b, trips_max, e_max)
    trips = TripTensors(
        torch.from_numpy(_pad_ragged(trip_points, at, shape, (n_points, 2), np.float32)),
        torch.from_numpy(_pad_ragged([f.trip_classes for f in features], at, shape, (), np.int64)),
        _ragged_mask(at, shape),
    )
    if not with_anchors:
        return ModelInputs(trips, None)
    c_max = max([len(f.anchor_classes) for f in features] + [1])
    m_max = max([len(mt) for f in features for mt in f.member_trips] + [1])
    member_points = [f.member_points for f in features]
    at, clusters_max = _ragged_index(member_points)
    shape = (b, clusters_max, m_max)
    anchors = AnchorTensors(
        points=_pad([f.anchor_points for f in features], (c_max, n_points, 2), torch.float32),
        corners=_pad([f.anchor_corners for f in features], (c_max, 4, 2), torch.float32),
        classes=_pad([f.anchor_classes for f in features], (c_max,), torch.long),
        support=_pad([f.anchor_support for f in features], (c_max,), torch.float32),
        observed=_pad([f.anchor_observed for f in features], (c_max,), torch.float32),
        n_trips=torch.tensor([float(len(f.trip_points)) for f in features]),
        mask=_pad([np.ones(len(f.anchor_classes), bool) for f in features], (c_max,), torch.bool),
        member_points=torch.from_numpy(_pad_ragged(member_points, at, shape, (n_points, 2), np.float32)),
        member_trips=torch.from_numpy(
            _pad_ragged([f.member_trips for f in features], at, shape, (), np.int64)
        ),
        member_mask=_ragged_mask(at, shape),
    )
    return ModelInputs(trips, anchors)


def collate_targets(targets: Sequence[TileTargets], n_points: int) -> TargetTensors:
    g_max = max([len(t.classes) for t in targets] + [1])
    s = targets[0].seg.shape[0] if targets else 1
    return TargetTensors(
        points=_pad([t.points for t in targets], (g_max, n_points, 2), torch.float32),
        classes=_pad([t.classes for t in targets], (g_max,), torch.long),
        mask=_pad([np.ones(len(t.classes), bool) for t in targets], (g_max,), torch.bool),
        corners=_pad([t.corners for t in targets], (g_max, 4, 2), torch.float32),
        has_corners=_pad([t.has_corners for t in targets], (g_max,), torch.bool),
        seg=_pad([t.seg for t in targets], (s, s), torch.float32),
    )
