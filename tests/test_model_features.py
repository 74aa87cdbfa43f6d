"""Feature extraction: resampling, normalisation, corners, augmentation, padding."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch
from model_scenes import sample
from numpy.testing import assert_allclose

from egcvmap_stream.geometry import clip_polygon, resample
from egcvmap_stream.model.anchor_geometry import _fit_line, ring_corners, significant_vertices
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.features import (
    collate,
    dihedral,
    foreground_mask,
    ring_from_corners_np,
    ring_in_box,
)
from egcvmap_stream.model.training import augment


def test_features_are_resampled_and_normalised_by_the_fixed_extent() -> None:
    cfg = ModelConfig.anchored()
    s = sample(cfg, seed=0, n_trips=3)
    assert len(s.features.trip_points) == 3
    assert s.features.trip_points[0].shape == (5, cfg.n_points, 2)
    # the lane divider at y = -6 m spans the tile: x from 0 to 1, y = -6 / 60 + 0.5
    lane = s.targets.points[0]
    assert_allclose(lane[[0, -1], 0], [0.0, 1.0], atol=1e-6)
    assert_allclose(lane[:, 1], -6.0 / 60.0 + 0.5, atol=1e-6)
    assert s.targets.has_corners.tolist() == [False, False, False, False, True]
    assert len(s.features.anchor_classes) == 5
    assert s.features.anchor_support.tolist() == [3.0] * 5


def test_ring_from_corners_matches_geometry_resample() -> None:
    corners = np.array([[-6.0, 11.0], [6.0, 11.0], [6.0, 15.0], [-6.0, 15.0]])
    assert_allclose(ring_from_corners_np(corners, 20), resample(corners, 20, closed=True), atol=1e-9)


def test_ring_from_corners_of_a_batch_is_each_ring_alone_bit_for_bit() -> None:
    corners = np.random.default_rng(3).normal(0.0, 10.0, (40, 4, 2))
    batch = ring_from_corners_np(corners, 20)
    assert all(np.array_equal(batch[i], ring_from_corners_np(corners[i], 20)) for i in range(40))
    assert ring_from_corners_np(corners[:0], 20).shape == (0, 20, 2)


def test_a_ring_is_in_the_box_exactly_where_clipping_keeps_part_of_it() -> None:
    rng = np.random.default_rng(5)
    bounds = (-30.0, -30.0, 30.0, 30.0)
    rings = [rng.uniform(-45.0, 45.0, 2) + rng.normal(0.0, 6.0, (int(rng.integers(3, 9)), 2))
             for _ in range(300)]
    rings += [np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]),  # no area: clipping keeps nothing
              np.array([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]]),  # a bow tie of zero net area
              np.array([[29.0, 0.0], [30.0, 0.0], [30.0, 1.0]])]  # touching the edge
    inside = [ring_in_box(r, bounds) for r in rings]
    assert inside == [bool(clip_polygon(r, bounds)) for r in rings]
    assert 0 < sum(inside) < len(rings)


def test_ring_corners_recovers_the_corners_of_a_resampled_quadrilateral() -> None:
    quad = np.array([[-6.0, 11.0], [6.5, 10.0], [7.0, 15.0], [-5.0, 15.5]])
    ring = np.roll(resample(quad, 30, closed=True), 4, axis=0)
    corners = ring_corners(ring)
    d = np.linalg.norm(corners[:, None] - quad[None], axis=-1).min(axis=1)
    assert d.max() < 0.05


def _ring_corners_one_by_one(ring: np.ndarray) -> np.ndarray:
    """ring_corners with every corner's system determined and solved alone."""
    n = len(ring)
    if n < 4:
        return np.vstack([ring, np.repeat(ring[-1:], 4 - n, axis=0)])
    idx = significant_vertices(ring)
    lines = []
    for k in range(4):
        a, b = idx[k], idx[(k + 1) % 4]
        span = np.arange(a, b + 1) if b > a else np.concatenate([np.arange(a, n), np.arange(0, b + 1)])
        lines.append(_fit_line(ring[span[1:-1] if len(span) > 4 else span]))
    corners = ring[idx].copy()
    scale = max(float(np.linalg.norm(ring.max(0) - ring.min(0))), 1e-9)
    for k in range(4):
        (p1, d1), (p2, d2) = lines[k - 1], lines[k]
        m = np.array([d1, -d2]).T
        if abs(np.linalg.det(m)) < 0.2:
            continue
        candidate = p1 + np.linalg.solve(m, p2 - p1)[0] * d1
        if np.linalg.norm(candidate - corners[k]) <= 0.25 * scale:
            corners[k] = candidate
    return corners


def test_ring_corners_solves_the_corners_in_one_batch_as_one_by_one() -> None:
    """Quadrilaterals resampled and jittered, skewed ones (parallel sides), random rings."""
    rng = np.random.default_rng(11)
    for trial in range(300):
        quad = rng.normal(size=(4, 2)) * 5 + (rng.normal(size=(1, 2)) * 20 if trial % 3 else 0.0)
        ring = resample(quad, int(rng.integers(5, 40)), closed=True)
        if trial % 2:
            ring = ring + rng.normal(size=ring.shape) * 0.05
        if trial % 5 == 0:
            ring = rng.normal(size=(int(rng.integers(1, 12)), 2))
        assert np.array_equal(ring_corners(ring), _ring_corners_one_by_one(ring))


def test_foreground_mask_marks_cells_near_elements() -> None:
    line = np.array([[[0.0, 0.5], [1.0, 0.5]]], np.float32)
    mask = foreground_mask(line, np.array([False]), 8, 0.07)
    assert mask[3:5].all() and not mask[:3].any() and not mask[5:].any()


def test_dihedral_augmentation_keeps_inputs_and_targets_consistent() -> None:
    cfg = ModelConfig.anchored()
    s = sample(cfg, seed=1, n_trips=4)
    rng = np.random.default_rng(3)
    for _ in range(4):
        a = augment(s, rng)
        # anchors stay on their ground truth after the same transform: nearest target within 0.5 m
        d = np.abs(a.features.anchor_points[:, None] - a.targets.points[None]).sum(-1).mean(-1).min(1)
        assert d.max() * 60.0 < 1.0
        # members still belong to the trips they came from, under the new order
        for pts, trips in zip(a.features.member_points, a.features.member_trips, strict=True):
            for p, t in zip(pts, trips, strict=True):
                centroids = a.features.trip_points[t].mean(axis=1)
                assert np.linalg.norm(centroids - p.mean(axis=0), axis=1).min() * 60.0 < 0.5
    # the segmentation mask turns with the geometry
    _, turned = dihedral(s.features, s.targets, 1, True, np.arange(4))
    closed = np.array([False, False, False, False, True])
    assert (foreground_mask(turned.points, closed, cfg.seg_cells, 1 / 60) == turned.seg).mean() > 0.97


def test_collate_pads_with_masks() -> None:
    cfg = ModelConfig.anchored()
    a = sample(cfg, seed=0, n_trips=2)
    b = sample(cfg, seed=1, n_trips=5)
    inputs = collate([a.features, b.features], cfg.n_points, True)
    assert inputs.trips.points.shape[:3] == (2, 5, 5)
    assert inputs.trips.element_mask[0].sum() == 10 and inputs.trips.element_mask[1].sum() == 25
    assert inputs.anchors is not None
    assert inputs.anchors.member_mask[0].sum() == 10 and inputs.anchors.member_mask[1].sum() == 25
    assert torch.equal(inputs.anchors.n_trips, torch.tensor([2.0, 5.0]))


def test_collate_places_every_element_and_member_as_one_by_one() -> None:
    """Every trip element and cluster member at [tile, trip or cluster, slot]: an element-by-
    element reference, over ragged tiles (an empty trip, clusters of different sizes)."""
    cfg = ModelConfig.anchored()
    a = sample(cfg, seed=0, n_trips=2).features
    b = sample(cfg, seed=1, n_trips=5, shift=2.0).features
    empty_trip = np.zeros((0, cfg.n_points, 2), np.float32)
    a = replace(
        a, trip_points=[*a.trip_points, empty_trip], trip_classes=[*a.trip_classes, np.zeros(0, np.int64)]
    )
    b = replace(
        b,
        member_points=[m[: 1 + k % 4] for k, m in enumerate(b.member_points)],
        member_trips=[t[: 1 + k % 4] for k, t in enumerate(b.member_trips)],
    )
    inputs = collate([a, b], cfg.n_points, True)
    assert inputs.anchors is not None
    points = torch.zeros_like(inputs.trips.points)
    classes = torch.zeros_like(inputs.trips.classes)
    element_mask = torch.zeros_like(inputs.trips.element_mask)
    member_points = torch.zeros_like(inputs.anchors.member_points)
    member_trips = torch.zeros_like(inputs.anchors.member_trips)
    member_mask = torch.zeros_like(inputs.anchors.member_mask)
    for i, f in enumerate((a, b)):
        for t, (pts, cls) in enumerate(zip(f.trip_points, f.trip_classes, strict=True)):
            for e in range(len(cls)):
                points[i, t, e] = torch.from_numpy(pts[e])
                classes[i, t, e] = int(cls[e])
                element_mask[i, t, e] = True
        for k, (pts, trips) in enumerate(zip(f.member_points, f.member_trips, strict=True)):
            for m in range(len(trips)):
                member_points[i, k, m] = torch.from_numpy(pts[m])
                member_trips[i, k, m] = int(trips[m])
                member_mask[i, k, m] = True
    assert inputs.trips.points.dtype == torch.float32 and inputs.trips.classes.dtype == torch.long
    assert torch.equal(inputs.trips.points, points) and torch.equal(inputs.trips.classes, classes)
    assert torch.equal(inputs.trips.element_mask, element_mask)
    assert inputs.anchors.member_points.shape[1] == max(len(a.anchor_classes), len(b.anchor_classes))
    assert torch.equal(inputs.anchors.member_points, member_points)
    assert torch.equal(inputs.anchors.member_trips, member_trips)
    assert torch.equal(inputs.anchors.member_mask, member_mask)
