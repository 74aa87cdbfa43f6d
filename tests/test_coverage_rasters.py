"""Coverage rasters of trips' rings: exactly the cells whose centres GEOS puts inside the ring."""

from __future__ import annotations

import numpy as np
import shapely
from baseline_scenes import EXTENT

from egcvmap_stream.coverage import Coverage
from egcvmap_stream.domain import LocalTrip, frozen_points
from egcvmap_stream.sim import SimConfig, simulate_scene

CELL, DILATE = 2.0, 6.0


def ring_trip(k: int, ring: np.ndarray) -> LocalTrip:
    return LocalTrip(f"v{k}", f"t{k}", k, (), coverage_m=ring)


def square(half: float, dx: float = 0.0) -> np.ndarray:
    return np.array([[-half + dx, -half], [half + dx, -half], [half + dx, half], [-half + dx, half]])


def build(trips: list[LocalTrip]) -> Coverage:
    return Coverage.build(trips, [], EXTENT, CELL, DILATE)


def geos_rasters(coverage: Coverage, rings: list[np.ndarray]) -> np.ndarray:
    """The rasterisation by GEOS alone: every cell centre tested against the repaired polygon."""
    centres = coverage.origin + (np.arange(coverage.grids.shape[1]) + 0.5) * coverage.cell
    x, y = np.meshgrid(centres, centres)
    return np.stack([shapely.contains_xy(shapely.make_valid(shapely.Polygon(r)), x, y) for r in rings])


def test_a_square_ring_covers_the_cell_centres_strictly_inside_it() -> None:
    # Cell centres sit at even metres (origin -41, cell 2): a 10 m half side puts centres on
    # the boundary, which contains_xy leaves out (-8 .. 8); an 11 m one holds -10 .. 10.
    for half, inside in ((10.0, 9), (11.0, 11)):
        grid = build([ring_trip(0, square(half))])
        centres = grid.origin + (np.arange(grid.grids.shape[1]) + 0.5) * CELL
        x, y = np.meshgrid(centres, centres)
        expected = (np.abs(x) < half) & (np.abs(y) < half)
        assert np.array_equal(grid.grids[0], expected)
        assert expected.sum() == inside * inside


def test_rings_of_every_kind_rasterise_as_geos_rasterises_them() -> None:
    rng = np.random.default_rng(11)
    star = np.array([[r * np.cos(a), r * np.sin(a)] for a, r in zip(
        np.linspace(0, 2 * np.pi, 15)[:-1], [36.0, 14.0] * 7, strict=True)])
    rings = [
        square(10.0), square(12.0, 3.5), np.array([[0.0, 0.0], [20.0, 1.0], [5.0, 17.0]]),
        star, np.round(star), np.array([[-25.0, -25.0], [25.0, 25.0], [25.0, -25.0], [-25.0, 25.0]]),
        np.array([[-20.0, -20.0], [20.0, -20.0], [20.0, -20.0], [20.0, 20.0], [-20.0, 20.0], [-20.0, -20.0]]),
        rng.uniform(-45.0, 45.0, (9, 2)), np.array([[0.0, 0.0], [10.0, 10.0], [20.0, 20.0]]),
    ]
    rings = [frozen_points(r) for r in rings]  # as a trip's rings come: read-only
    coverage = build([ring_trip(k, r) for k, r in enumerate(rings)])
    want = geos_rasters(coverage, rings)
    assert np.array_equal(coverage.grids, want)
    assert want[:5].any(axis=(1, 2)).all()


def test_simulated_trips_rings_rasterise_as_geos_rasterises_them() -> None:
    rings = [t.coverage_m for seed in range(6) for t in simulate_scene(300 + seed, SimConfig(n_trips=4)).trips
             if t.coverage_m is not None and len(t.coverage_m) >= 3]
    assert len(rings) >= 12
    coverage = build([ring_trip(k, r) for k, r in enumerate(rings)])
    assert np.array_equal(coverage.grids, geos_rasters(coverage, rings))
    assert coverage.grids.any(axis=(1, 2)).all()
