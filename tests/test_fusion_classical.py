"""Classical fusion and the reusable cross-trip clustering."""

from __future__ import annotations

import numpy as np
import pytest
from baseline_scenes import CROSS, EXTENT, LANE, STOP, road_scene

from egcvmap_stream.domain import LocalTrip, MapElement
from egcvmap_stream.evaluation import evaluate
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.fusion.classical import ClassicalConfig, ClassicalFuser
from egcvmap_stream.fusion.clustering import ClusterConfig, cluster_elements, join_fragments
from egcvmap_stream.fusion.polylines import align_ring
from egcvmap_stream.fusion.single_trip import SingleTripFuser
from egcvmap_stream.geometry import resample, resample_batch


def trip(k: int, elements: list[MapElement], coverage: list[list[float]] | None = None) -> LocalTrip:
    return LocalTrip(f"v{k}", f"t{k}", k, tuple(elements), coverage_m=coverage)


def lane(x0: float, x1: float, y: float) -> MapElement:
    xs = np.linspace(x0, x1, 12)
    return MapElement(LANE, np.stack([xs, np.full_like(xs, y)], axis=1))


def test_identical_trips_fuse_to_the_same_map_with_full_support() -> None:
    gt, _ = road_scene(1)
    same = [trip(k, list(gt)) for k in range(4)]
    out = ClassicalFuser().fuse(same, EXTENT)
    assert len(out) == len(gt) and all(e.support == 4 for e in out)
    assert all(e.score == pytest.approx(4 / 5 * (1 - 0.5**4)) for e in out)
    assert evaluate([gt], [out]).mean_ap == pytest.approx(100.0)


def test_classical_beats_single_trip_on_noisy_partial_trips() -> None:
    scenes = [road_scene(seed, n_trips=8) for seed in range(8)]
    gts = [gt for gt, _ in scenes]
    classical = evaluate(gts, [ClassicalFuser().fuse(trips, EXTENT) for _, trips in scenes])
    single = evaluate(gts, [SingleTripFuser().fuse(trips, EXTENT) for _, trips in scenes])
    assert classical.mean_ap > single.mean_ap + 20.0
    assert classical.ap["lane_divider"] > 80.0


def test_partial_views_extend_each_other() -> None:
    # Trip 0 saw x in [-30, 5], trip 1 x in [-5, 30]; each covered only its half.
    cover0 = [[-35, -15], [5, -15], [5, 15], [-35, 15]]
    cover1 = [[-5, -15], [35, -15], [35, 15], [-5, 15]]
    trips = [trip(0, [lane(-30, 5, 0.1)], cover0), trip(1, [lane(-5, 30, -0.1)], cover1)]
    (cluster,) = cluster_elements(trips, EXTENT)
    assert cluster.support == 2 and cluster.observed_by == 2
    xs = cluster.fused_points[:, 0]
    assert xs.min() == pytest.approx(-30, abs=0.6) and xs.max() == pytest.approx(30, abs=0.6)
    assert np.abs(cluster.fused_points[:, 1]).max() < 0.15


def test_a_stretch_others_looked_at_needs_their_support() -> None:
    # Both trips covered the whole tile; only one saw the line beyond x = 0.
    everywhere = [[-35, -35], [35, -35], [35, 35], [-35, 35]]
    trips = [trip(0, [lane(-30, 30, 0.0)], everywhere), trip(1, [lane(-30, 0, 0.0)], everywhere)]
    config = ClusterConfig(lane_end_support=2)
    (cluster,) = cluster_elements(trips, EXTENT, config)
    assert cluster.fused_points[:, 0].max() == pytest.approx(0.0, abs=1.0)
    # By default a line extends as far as any member saw it (observations are cut short far
    # more often than they overshoot).
    (cluster,) = cluster_elements(trips, EXTENT)
    assert cluster.fused_points[:, 0].max() == pytest.approx(30.0, abs=0.5)


def test_an_element_missing_inside_coverage_counts_against_it() -> None:
    everywhere = [[-35, -35], [35, -35], [35, 35], [-35, 35]]
    trips = [trip(k, [lane(-20, 20, 0.0)] if k == 0 else [], everywhere) for k in range(4)]
    (cluster,) = cluster_elements(trips, EXTENT)
    assert (cluster.support, cluster.observed_by) == (1, 4)
    assert ClassicalFuser(ClassicalConfig(min_support=2)).fuse(trips, EXTENT) == []  # 1 < min(2, 4)
    (kept,) = ClassicalFuser().fuse(trips, EXTENT)
    assert kept.score == pytest.approx(1 / 5 * 0.5)


def test_clusters_hold_one_member_per_trip_aligned_like_the_fusion() -> None:
    _, trips = road_scene(5, n_trips=6)
    clusters = cluster_elements(trips, EXTENT, ClusterConfig(num_points=20))
    assert {c.cls for c in clusters} == {LANE, STOP, CROSS}
    for c in clusters:
        indices = [m.trip_index for m in c.members]
        assert len(indices) == len(set(indices)) == c.support
        assert c.fused_points.shape == (20, 2)
        assert c.support <= c.observed_by <= len(trips)
        for m in c.members:
            assert m.points.shape == (20, 2)
            if c.cls is LANE and c.support > 1:
                # Same direction as the fusion: start nearer the fused start than the end.
                d = m.points[-1] - m.points[0]
                assert float(d @ (c.fused_points[-1] - c.fused_points[0])) > 0


def test_parallel_lanes_stay_apart() -> None:
    trips = [trip(k, [lane(-30, 30, 0.0 + 0.2 * k), lane(-30, 30, 3.0 + 0.2 * k)]) for k in range(3)]
    clusters = cluster_elements(trips, EXTENT)
    assert len(clusters) == 2 and all(c.support == 3 for c in clusters)


def test_join_fragments_joins_collinear_pieces_only() -> None:
    a = lane(-30, -5, 0.0).points
    b = lane(-2, 30, 0.1).points  # 3 m gap, collinear
    c = lane(-30, 30, 3.5).points  # a parallel line
    d = np.array([[0.0, -10.0], [0.0, -20.0]])  # perpendicular
    joined = join_fragments([a, b, c, d], ClusterConfig())
    assert len(joined) == 3
    longest = max(joined, key=len)
    assert longest[0, 0] == pytest.approx(-30) and longest[-1, 0] == pytest.approx(30)


def test_resample_batch_matches_resample() -> None:
    rng = np.random.default_rng(0)
    lines = [np.cumsum(rng.normal(size=(n, 2)), axis=0) for n in (2, 5, 9)]
    for closed in (False, True):
        stack, length = resample_batch(lines, 13, closed)
        for line, got in zip(lines, stack, strict=True):
            np.testing.assert_allclose(got, resample(line, 13, closed), atol=1e-9)
        assert length.shape == (3,)


def test_align_ring_undoes_rotation_and_reversal() -> None:
    ring = resample(np.array([[0, 0], [4, 0], [4, 10], [0, 10]], dtype=float), 16, closed=True)
    moved = np.roll(ring[::-1], 5, axis=0)
    np.testing.assert_allclose(align_ring(moved, ring), ring)


def test_deterministic_and_clipped_to_the_tile() -> None:
    _, trips = road_scene(7, n_trips=6)
    a = ClassicalFuser().fuse(trips, EXTENT)
    b = ClassicalFuser().fuse(list(trips), EXTENT)
    assert len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b, strict=True))
    for e in a:
        assert np.abs(e.points).max() <= 30.0 + 1e-9
        assert 0.0 < e.score <= 1.0 and e.element_id is None


def test_no_trips_no_elements() -> None:
    assert ClassicalFuser().fuse([], EXTENT) == []


def test_factory_passes_the_config() -> None:
    fuser = make_fuser("classical", config=ClassicalConfig(min_support=3))
    assert fuser.name == "classical" and "min_support=3" in fuser.model_id
    with pytest.raises(ValueError, match="unknown fuser"):
        make_fuser("nope")


def test_a_leftover_piece_lying_on_a_fused_line_is_dropped() -> None:
    # Trip 0 reported the line twice, in overlapping pieces (not joinable end to end): one
    # piece cannot join the cluster (one member per trip) and would be a duplicate.
    trips = [trip(0, [lane(-30, 5, 0.0), lane(-5, 30, 0.2)])] + [
        trip(k, [lane(-30, 30, 0.0)]) for k in (1, 2)
    ]
    out = ClassicalFuser().fuse(trips, EXTENT)
    assert len(out) == 1 and out[0].support == 3
    assert len(ClassicalFuser(ClassicalConfig(drop_duplicates=False)).fuse(trips, EXTENT)) == 2


def test_fragments_join_across_a_gap_only_where_another_trip_saw_the_same_line() -> None:
    pieces = [lane(-30, -3, 0.0), lane(2, 30, 0.0)]  # a 5 m gap at x in (-3, 2)
    along = trip(1, [lane(-30, 30, 0.1)])
    crossing = trip(1, [MapElement(LANE, [[0.0, -20.0], [0.0, 20.0]])])
    joined = cluster_elements([trip(0, pieces), along], EXTENT)
    assert [c.support for c in joined] == [2]
    apart = cluster_elements([trip(0, pieces), crossing], EXTENT)
    assert sum(1 for c in apart for m in c.members if m.trip_index == 0) == 2
