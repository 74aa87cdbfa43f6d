"""Property tests of resampling, Chamfer distance, clipping and normalisation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from egcvmap_stream.geometry import (
    chamfer_distance,
    chamfer_matrix,
    clip_polygon,
    clip_polyline,
    dedupe_consecutive,
    denormalise,
    normalise,
    path_length,
    resample,
)

coords = st.floats(-100.0, 100.0, allow_nan=False, allow_infinity=False)


def polylines(min_size: int = 2, max_size: int = 12) -> st.SearchStrategy[np.ndarray]:
    return st.integers(min_size, max_size).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords))


def _distinct(points: np.ndarray, closed: bool = False) -> np.ndarray:
    return dedupe_consecutive(points, closed)


def _segment_lengths(points: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(points, axis=0), axis=1)


# ---------------------------------------------------------------------------- resampling


@given(polylines(), st.integers(2, 60))
def test_resampling_keeps_endpoints(points: np.ndarray, n: int) -> None:
    assume(len(_distinct(points)) >= 2)
    out = resample(points, n)
    assert out.shape == (n, 2)
    np.testing.assert_array_equal(out[0], points[0])
    np.testing.assert_array_equal(out[-1], _distinct(points)[-1])


@given(polylines())
def test_resampled_length_within_one_percent(points: np.ndarray) -> None:
    """Holds once the samples are dense enough to catch every vertex's corner.

    Resampling cuts each corner; the loss at a vertex is at most a chord of two sample
    steps. With ``n`` chosen so that the step is below a fifth of the shortest segment and
    the total length over 1000 steps, the loss stays below 1 %.
    """
    pts = _distinct(points)
    assume(len(pts) >= 2)
    length = path_length(pts)
    shortest = _segment_lengths(pts).min()
    assume(shortest > 1e-3 * length)
    n = int(min(20_000, max(1000, 5 * length / shortest))) + 1
    out = resample(points, n)
    assert path_length(out) <= length * (1 + 1e-9)
    assert path_length(out) >= 0.99 * length


@given(polylines(3, 8), st.integers(4, 6))
def test_resampled_ring_perimeter_within_one_percent(points: np.ndarray, factor: int) -> None:
    """Rings: same corner argument, for ``n`` of many times the vertices (step < shortest / 5)."""
    ring = _distinct(points, closed=True)
    assume(len(ring) >= 3)
    closed = np.vstack([ring, ring[:1]])
    perimeter = path_length(ring, closed=True)
    shortest = _segment_lengths(closed).min()
    assume(shortest > 1e-3 * perimeter)
    n = max(factor * len(ring), int(5 * perimeter / shortest), 1000)
    out = resample(ring, n, closed=True)
    assert out.shape == (n, 2)
    np.testing.assert_array_equal(out[0], ring[0])
    assert 0.99 * perimeter <= path_length(out, closed=True) <= perimeter * (1 + 1e-9)


def test_square_ring_resampled_at_the_corners_is_exact() -> None:
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]])
    out = resample(square, 16, closed=True)
    assert path_length(out, closed=True) == pytest.approx(16.0)
    np.testing.assert_allclose(out[::4], square)


@given(polylines(), st.integers(2, 40), st.data(), st.booleans())
def test_resampling_ignores_duplicated_points(
    points: np.ndarray, n: int, data: st.DataObject, closed: bool
) -> None:
    assume(len(_distinct(points, closed)) >= (3 if closed else 2))
    repeats = data.draw(arrays(np.int64, len(points), elements=st.integers(1, 3)))
    doubled = np.repeat(points, repeats, axis=0)
    if closed:
        doubled = np.vstack([doubled, doubled[:1]])  # an explicit closing point is a duplicate too
    np.testing.assert_allclose(resample(doubled, n, closed), resample(points, n, closed), atol=1e-9)


def test_resampling_degenerate_input() -> None:
    np.testing.assert_array_equal(resample(np.array([[1.0, 2.0], [1.0, 2.0]]), 3), [[1.0, 2.0]] * 3)
    with pytest.raises(ValueError):
        resample(np.zeros((0, 2)), 3)
    with pytest.raises(ValueError):
        resample(np.zeros((2, 2)), 0)


# ---------------------------------------------------------------------------- Chamfer


@given(polylines(1, 10), polylines(1, 10))
def test_chamfer_is_symmetric_and_order_free(a: np.ndarray, b: np.ndarray) -> None:
    d = chamfer_distance(a, b)
    assert d >= 0.0
    assert d == pytest.approx(chamfer_distance(b, a), rel=1e-12, abs=1e-12)
    assert d == pytest.approx(chamfer_distance(a[::-1], b), rel=1e-12, abs=1e-12)
    assert d == pytest.approx(chamfer_distance(a, b[::-1]), rel=1e-12, abs=1e-12)
    assert chamfer_distance(a, a) == 0.0


def test_chamfer_of_parallel_lines_is_their_offset() -> None:
    a = resample(np.array([[0.0, 0.0], [10.0, 0.0]]), 11)
    assert chamfer_distance(a, a + np.array([0.0, 1.5])) == pytest.approx(1.5)


@given(
    st.integers(0, 4).flatmap(lambda n: arrays(np.float64, (n, 5, 2), elements=coords)),
    st.integers(0, 4).flatmap(lambda n: arrays(np.float64, (n, 7, 2), elements=coords)),
)
def test_chamfer_matrix_equals_pairwise_distances(a: np.ndarray, b: np.ndarray) -> None:
    matrix = chamfer_matrix(a, b)
    assert matrix.shape == (len(a), len(b))
    expected = np.array([[chamfer_distance(x, y) for y in b] for x in a]).reshape(len(a), len(b))
    np.testing.assert_allclose(matrix, expected, rtol=1e-9, atol=1e-9)


# ---------------------------------------------------------------------------- clipping

boxes = st.tuples(coords, coords, st.floats(0.5, 80.0), st.floats(0.5, 80.0)).map(
    lambda t: (t[0], t[1], t[0] + t[2], t[1] + t[3])
)


def _inside(points: np.ndarray, box: tuple[float, float, float, float]) -> bool:
    xmin, ymin, xmax, ymax = box
    x, y = points[:, 0], points[:, 1]
    return bool(((x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)).all())


@given(polylines(2, 15), boxes)
def test_clipped_polylines_stay_inside(points: np.ndarray, box: tuple[float, float, float, float]) -> None:
    for piece in clip_polyline(points, box):
        assert len(piece) >= 2
        assert _inside(piece, box)


@given(polylines(2, 15), boxes)
def test_clipping_keeps_the_length_inside(points: np.ndarray, box: tuple[float, float, float, float]) -> None:
    """Cutting the plane into the box and its outside loses no length (backtracking too)."""
    xmin, ymin, xmax, ymax = box
    pts = _distinct(points)
    for axis, edge in ((0, xmin), (0, xmax), (1, ymin), (1, ymax)):
        on_edge = pts[:, axis] == edge
        assume(not (on_edge[:-1] & on_edge[1:]).any())  # such a segment is in two boxes at once
    inside = sum(path_length(p) for p in clip_polyline(points, box))
    big = 1e4
    around = [
        (-big, -big, xmin, big), (xmax, -big, big, big), (xmin, -big, xmax, ymin), (xmin, ymax, xmax, big)
    ]
    outside = sum(path_length(p) for b in around for p in clip_polyline(points, b))
    total = path_length(pts)
    assert inside + outside == pytest.approx(total, rel=1e-9, abs=1e-6)


@given(polylines(2, 10))
def test_a_polyline_inside_the_box_comes_back_unchanged(points: np.ndarray) -> None:
    pts = _distinct(points)
    assume(len(pts) >= 2)
    # dedupe compares input neighbours, so points a nanometre from a dropped neighbour can
    # fall in a second pass (the clip dedupes its pieces again); no real line is like that
    assume(len(_distinct(pts)) == len(pts))
    (piece,) = clip_polyline(points, (-100.0, -100.0, 100.0, 100.0))
    np.testing.assert_array_equal(piece, pts)


def test_clipping_a_polyline_that_leaves_and_returns() -> None:
    u_turn = np.array([[0.0, 1.0], [20.0, 1.0], [20.0, 5.0], [0.0, 5.0]])
    pieces = clip_polyline(u_turn, (-10.0, -10.0, 10.0, 10.0))
    assert len(pieces) == 2
    np.testing.assert_allclose(pieces[0], [[0.0, 1.0], [10.0, 1.0]])
    np.testing.assert_allclose(pieces[1], [[10.0, 5.0], [0.0, 5.0]])
    assert clip_polyline(np.array([[20.0, 0.0], [30.0, 0.0]]), (-10.0, -10.0, 10.0, 10.0)) == []


@given(polylines(3, 12), boxes)
def test_clipped_polygons_stay_inside(ring: np.ndarray, box: tuple[float, float, float, float]) -> None:
    """Random rings are often self-intersecting: they are repaired, then clipped."""
    for piece in clip_polygon(ring, box):
        assert len(piece) >= 3
        assert _inside(piece, box)
        assert not np.array_equal(piece[0], piece[-1])  # no closing point


def test_clipping_a_bow_tie_polygon() -> None:
    bow_tie = np.array([[-5.0, -5.0], [5.0, 5.0], [5.0, -5.0], [-5.0, 5.0]])
    pieces = clip_polygon(bow_tie, (-2.0, -10.0, 10.0, 10.0))
    assert pieces
    for piece in pieces:
        assert _inside(piece, (-2.0, -10.0, 10.0, 10.0))


# ---------------------------------------------------------------------------- normalisation


@given(arrays(np.float64, st.tuples(st.integers(0, 5), st.just(2)), elements=coords), st.floats(1.0, 200.0))
def test_normalise_inverts(points: np.ndarray, extent_m: float) -> None:
    np.testing.assert_allclose(denormalise(normalise(points, extent_m), extent_m), points, atol=1e-9)


def test_normalise_maps_the_tile_to_the_unit_square() -> None:
    corners = np.array([[-30.0, -30.0], [30.0, 30.0], [0.0, 0.0]])
    np.testing.assert_allclose(normalise(corners, 60.0), [[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]])
