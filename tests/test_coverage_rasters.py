"""The fuser's memo of rasterised coverage rings: a hit is what a miss computes."""

from __future__ import annotations

import numpy as np
import pytest
from baseline_scenes import EXTENT, road_scene

from egcvmap_stream.coverage import Coverage, RingRasters
from egcvmap_stream.domain import LocalTrip
from egcvmap_stream.fusion.classical import ClassicalFuser

CELL, DILATE = 2.0, 6.0


def ring_trip(k: int, ring: np.ndarray) -> LocalTrip:
    return LocalTrip(f"v{k}", f"t{k}", k, (), coverage_m=ring)


def square(half: float, dx: float = 0.0) -> np.ndarray:
    return np.array([[-half + dx, -half], [half + dx, -half], [half + dx, half], [-half + dx, half]])


def build(trips: list[LocalTrip], rasters: RingRasters | None) -> Coverage:
    return Coverage.build(trips, [], EXTENT, CELL, DILATE, rasters)


def test_a_square_ring_covers_the_cell_centres_strictly_inside_it() -> None:
    # Cell centres sit at even metres (origin -41, cell 2): a 10 m half side puts centres on
    # the boundary, which contains_xy leaves out (-8 .. 8); an 11 m one holds -10 .. 10.
    for half, inside in ((10.0, 9), (11.0, 11)):
        grid = build([ring_trip(0, square(half))], RingRasters())
        centres = grid.origin + (np.arange(grid.grids.shape[1]) + 0.5) * CELL
        x, y = np.meshgrid(centres, centres)
        expected = (np.abs(x) < half) & (np.abs(y) < half)
        assert np.array_equal(grid.grids[0], expected)
        assert expected.sum() == inside * inside


def test_a_hit_gives_what_a_miss_and_no_memo_give() -> None:
    rings = [square(10.0), square(12.0, 3.5), np.array([[0.0, 0.0], [20.0, 1.0], [5.0, 17.0]])]
    trips = [ring_trip(k, r) for k, r in enumerate(rings)]
    rasters = RingRasters()
    plain = build(trips, None).grids
    miss = build(trips, rasters).grids
    assert len(rasters) == 3
    copies = [ring_trip(k, r.copy()) for k, r in enumerate(rings)]  # equal content, new arrays
    hit = build(copies[::-1], rasters).grids[::-1]
    assert len(rasters) == 3
    assert np.array_equal(plain, miss) and np.array_equal(plain, hit)
    assert plain.any(axis=(1, 2)).all()


def test_keyed_by_content_not_by_array() -> None:
    ring = square(10.0)
    rasters = RingRasters()
    before = rasters.raster(ring, -41.0, CELL, 41)
    ring[:, 0] += 8.0  # the same array, other content
    after = rasters.raster(ring, -41.0, CELL, 41)
    assert np.array_equal(after, RingRasters().raster(ring, -41.0, CELL, 41))
    assert not np.array_equal(before, after) and len(rasters) == 2
    # float32 rings of the same values and other grids are other inputs: their own entries
    rasters.raster(ring.astype(np.float32), -41.0, CELL, 41)
    rasters.raster(ring, -40.0, CELL, 40)
    assert len(rasters) == 4


def test_bounded_least_recently_used_first() -> None:
    rasters = RingRasters(capacity=2)
    a, b, c = square(5.0), square(6.0), square(7.0)
    for ring in (a, b, a, c):  # a is used again after b, so b goes when c comes
        rasters.raster(ring, -41.0, CELL, 41)
    assert len(rasters) == 2
    hit_a = rasters.raster(a, -41.0, CELL, 41)
    assert len(rasters) == 2
    rasters.raster(b, -41.0, CELL, 41)  # a miss: c goes (a was used last)
    assert len(rasters) == 2
    assert hit_a is rasters.raster(a, -41.0, CELL, 41)
    assert not hit_a.flags.writeable


def test_capacity_must_be_positive() -> None:
    with pytest.raises(ValueError, match="capacity"):
        RingRasters(capacity=0)


def test_a_fuser_fusing_again_gives_what_a_fresh_fuser_gives() -> None:
    _, trips = road_scene(3, n_trips=8)
    ringed = [LocalTrip(t.vehicle_id, t.trip_id, t.captured_at_ns, t.elements,
                        coverage_m=square(30.0 + k, 2.0 * k - 6.0)) for k, t in enumerate(trips)]
    warm = ClassicalFuser()
    windows = [ringed[a : a + 5] for a in range(4)]
    for window in windows:  # overlapping windows: later fusions hit the memo
        got = warm.fuse(window, EXTENT)
        want = ClassicalFuser().fuse(window, EXTENT)
        assert len(got) == len(want) > 0
        for g, w in zip(got, want, strict=True):
            assert g.cls is w.cls and g.score == w.score and g.support == w.support
            assert np.array_equal(g.points, w.points)
