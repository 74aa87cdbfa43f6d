"""The compiled point-in-ring kernels against their numpy references and against GEOS.

GEOS is the oracle: ``shapely.contains_xy(make_valid(Polygon(ring)), x, y)``. The kernels
must agree with it bit for bit once their ``AMBIGUOUS`` points (and the rings they cannot
prove simple) are asked of it, on convex, star-shaped, concave, self-crossing and degenerate
rings, and on points exactly on edges and vertices.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from egcvmap_stream.coverage import ring_contains, ring_polygon
from egcvmap_stream.geometry.ring_inside_kernels import (
    AMBIGUOUS,
    inside_grid_compiled,
    inside_grid_reference,
    inside_points_compiled,
    inside_points_reference,
    ring_grid_compiled,
    ring_points_compiled,
    rings_points_compiled,
    rings_points_reference,
    simple_vertices_compiled,
    simple_vertices_reference,
)


def _star(rng: np.random.Generator, n: int, r0: float, r1: float) -> np.ndarray:
    angles = np.sort(rng.uniform(0.0, 2.0 * np.pi, n))
    radii = rng.uniform(r0, r1, n)
    return np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1) + rng.uniform(-5, 5, 2)


def _convex(rng: np.random.Generator, n: int) -> np.ndarray:
    hull = shapely.convex_hull(shapely.multipoints(rng.uniform(-30, 30, (n, 2))))
    return np.asarray(hull.exterior.coords)[:-1]


def _concave(rng: np.random.Generator) -> np.ndarray:
    """A comb: a rectangle with rectangular notches cut from its top (integer corners)."""
    teeth = int(rng.integers(2, 6))
    top: list[tuple[float, float]] = []
    for k in range(teeth):
        top += [(4.0 * k, 10.0), (4.0 * k + 2.0, 10.0), (4.0 * k + 2.0, 4.0), (4.0 * k + 4.0, 4.0)]
    return np.array([(0.0, 0.0), (4.0 * teeth, 0.0), *top[::-1]]) - 7.0


def _crossing(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(-30, 30, (n, 2))  # random order: mostly self-crossing


def _degenerate(rng: np.random.Generator) -> np.ndarray:
    base = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    cases = [
        np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0]]),  # too few distinct points
        np.array([[0.0, 0.0], [5.0, 5.0], [10.0, 10.0]]),  # collinear: zero area
        np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0], [5.0, 8.0]]),  # folds back on itself
        np.vstack([base, base[:1]]),  # explicitly closed
        np.repeat(base, 2, axis=0),  # every point twice
        np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [5.0, 0.0], [0.0, 10.0]]),  # touches itself
        np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [0.0, 0.0], [-5.0, -5.0], [-5.0, 0.0]]),
        # a repeated point and a straight run
        np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [0.0, 5.0]]),
        np.array([[0.0, 0.0], [np.nan, 0.0], [10.0, 10.0], [0.0, 10.0]]),
    ]
    return cases[int(rng.integers(len(cases)))] + rng.integers(-3, 4, 2)


def _rings(seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = [_convex(rng, int(rng.integers(3, 20))), _star(rng, int(rng.integers(3, 40)), 5.0, 30.0),
           _concave(rng), _crossing(rng, int(rng.integers(4, 12))), _degenerate(rng)]
    return out + [np.round(r) for r in out[:3]]  # integer vertices: cell centres on their edges


def _points(ring: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random points, the vertices, points exactly on edges (halves, integer steps) and a lattice."""
    finite = ring[np.isfinite(ring).all(axis=1)]
    nxt = np.roll(finite, -1, axis=0)
    halves = (finite + nxt) / 2.0
    steps = np.arange(-35.0, 36.0, 0.5)
    grid = np.stack(np.meshgrid(steps, steps), axis=-1).reshape(-1, 2)
    return np.concatenate([rng.uniform(-40, 40, (800, 2)), finite, halves, grid])


def _geos(ring: np.ndarray, points: np.ndarray) -> np.ndarray:
    polygon = shapely.make_valid(shapely.Polygon(ring))
    return np.asarray(shapely.contains_xy(polygon, points[..., 0], points[..., 1]))


@pytest.mark.parametrize("seed", range(12))
def test_kernels_match_their_references_and_geos(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    for ring in _rings(seed):
        vertices = simple_vertices_compiled(ring)
        assert np.array_equal(vertices, simple_vertices_reference(ring))
        points = _points(ring, rng)
        want = _geos(ring, points)
        assert np.array_equal(ring_contains(ring, points), want)
        centres = -30.0 + (np.arange(60) + 0.5) * 1.0  # integer rings put centres on edges
        flags, grid = ring_points_compiled(ring, points), ring_grid_compiled(ring, centres)
        if not len(vertices):
            assert (flags == AMBIGUOUS).all() and (grid == AMBIGUOUS).all()  # all asked of GEOS
            continue
        assert shapely.is_valid(shapely.Polygon(ring))  # proved simple: GEOS agrees it is valid
        assert np.array_equal(flags, inside_points_compiled(vertices, points))
        assert np.array_equal(flags, inside_points_reference(vertices, points))
        decided = flags != AMBIGUOUS
        assert np.array_equal(flags[decided] == 1, want[decided])
        assert np.array_equal(grid, inside_grid_compiled(vertices, centres))
        assert np.array_equal(grid, inside_grid_reference(vertices, centres))
        geos_grid = _geos(ring, np.stack(np.meshgrid(centres, centres), axis=-1))
        assert np.array_equal((grid == 1)[grid != AMBIGUOUS], geos_grid[grid != AMBIGUOUS])


def test_points_on_the_boundary_are_ambiguous_or_outside_never_inside() -> None:
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
    on_edges = np.array([[2.0, 0.0], [4.0, 2.0], [2.0, 4.0], [0.0, 2.0], [0.0, 0.0], [4.0, 4.0], [4.0, 0.0]])
    assert inside_points_compiled(square, on_edges).tolist() == [AMBIGUOUS] * len(on_edges)
    inner = np.array([[2.0, 2.0], [1e-3, 1e-3], [3.999, 2.0]])
    assert inside_points_compiled(square, inner).tolist() == [1, 1, 1]
    outer = np.array([[-1e-3, 2.0], [4.001, 2.0], [2.0, 5.0], [5.0, 5.0]])
    assert inside_points_compiled(square, outer).tolist() == [0, 0, 0, 0]
    assert ring_contains(square, on_edges).tolist() == [False] * len(on_edges)
    # a grid of unit cells over [0, 4]: centres at .5, none on the boundary; four by four inside
    grid = inside_grid_compiled(square, np.arange(-2.0, 6.0) + 0.5)
    assert grid.sum() == 16 and not (grid == AMBIGUOUS).any()
    # centres on the edges: the rows and columns 0 and 4 are the boundary
    on = inside_grid_compiled(square, np.arange(-1.0, 6.0))
    assert (on == 1).sum() == 9 and set(np.unique(on[on != 1])) <= {0, AMBIGUOUS}


def test_only_rings_proved_simple_get_vertices() -> None:
    bowtie = np.array([[0.0, 0.0], [2.0, 2.0], [2.0, 0.0], [0.0, 2.0]])
    spike = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [2.0, 4.0], [2.0, 6.0], [2.0, 4.0], [0.0, 4.0]])
    triangle = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [0.0, 0.0], [0.0, 0.0]])
    assert len(simple_vertices_compiled(bowtie)) == 0 and not shapely.is_valid(shapely.Polygon(bowtie))
    assert len(simple_vertices_compiled(spike)) == 0 and not shapely.is_valid(shapely.Polygon(spike))
    assert simple_vertices_compiled(triangle).tolist() == [[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]]


def test_ring_contains_keeps_the_shape_of_its_points() -> None:
    ring = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
    pts = np.random.default_rng(3).uniform(-1, 5, (3, 7, 2))
    got = ring_contains(ring, pts)
    assert got.shape == (3, 7)
    assert np.array_equal(got, shapely.contains_xy(ring_polygon(ring), pts[..., 0], pts[..., 1]))


@pytest.mark.parametrize("seed", range(12))
def test_every_ring_at_once_is_each_ring_alone(seed: int) -> None:
    """All of a seed's rings (simple, self-crossing, degenerate) in one call, each with its own
    points: ring by ring ``ring_points_compiled``, and the numpy reference, bit for bit."""
    rng = np.random.default_rng(300 + seed)
    rings = [np.ascontiguousarray(r, dtype=np.float64) for r in _rings(seed)]
    points = np.stack([rng.choice(_points(ring, rng), 500) for ring in rings])
    flat, ends = np.concatenate(rings), np.cumsum([len(r) for r in rings])
    got = rings_points_compiled(flat, ends, points)
    want = np.stack([ring_points_compiled(ring, pts) for ring, pts in zip(rings, points, strict=True)])
    assert got.dtype == np.int8 and np.array_equal(got, want)
    assert np.array_equal(rings_points_reference(flat, ends, points), want)
