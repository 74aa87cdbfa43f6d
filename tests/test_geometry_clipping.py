"""``clip_elements``, the fuser's one clipping pass: each line as ``clip_polyline`` clips it alone,
each ring as ``clip_polygon`` does unless it lies inside the box (then it comes back as it is);
and the compiled line clipping against its numpy reference, bit for bit."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from egcvmap_stream.geometry import clip_elements, clip_polygon, clip_polyline
from egcvmap_stream.geometry.clipping import clip_polylines_flat, clip_polylines_reference
from egcvmap_stream.geometry.points import split_rows

BOX = (-10.0, -10.0, 10.0, 10.0)
coords = st.floats(-25.0, 25.0, allow_nan=False, allow_infinity=False)
element = st.integers(2, 9).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords))


def _clipped(points: list[np.ndarray], closed: list[bool]) -> list[list[np.ndarray]]:
    """``clip_elements`` of the elements laid one after another, its pieces per element."""
    sizes = np.array([len(p) for p in points], dtype=np.int64)
    flat = np.concatenate(points) if points else np.zeros((0, 2))
    pieces, piece_sizes, owner = clip_elements(flat, sizes, np.array(closed, dtype=bool), BOX)
    assert np.all(np.diff(owner) >= 0)  # the pieces in the elements' order
    out: list[list[np.ndarray]] = [[] for _ in points]
    for k, piece in zip(owner.tolist(), split_rows(pieces, piece_sizes), strict=True):
        out[k].append(piece)
    return out


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(element, st.booleans()), max_size=6))
def test_one_pass_clips_each_element_as_alone(elements: list[tuple[np.ndarray, bool]]) -> None:
    points = [p if not closed or len(p) >= 3 else np.vstack([p, p[:1] + 1.0]) for p, closed in elements]
    closed = [c for _, c in elements]
    got = _clipped(points, closed)
    assert len(got) == len(points)
    for pieces, p, c in zip(got, points, closed, strict=True):
        inside = ((p >= [BOX[0], BOX[1]]) & (p <= [BOX[2], BOX[3]])).all()
        want = ([p] if inside else clip_polygon(p, BOX)) if c else clip_polyline(p, BOX)
        assert len(pieces) == len(want)
        for a, b in zip(pieces, want, strict=True):
            np.testing.assert_array_equal(a, b)


def test_hand_clipped_line_and_rings() -> None:
    line = np.array([[-20.0, 0.0], [0.0, 0.0], [0.0, 20.0]])
    ring_inside = np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 2.0]])
    ring_across = np.array([[5.0, 5.0], [15.0, 5.0], [15.0, 8.0], [5.0, 8.0]])
    line_pieces, inside, across = _clipped([line, ring_inside, ring_across], [False, True, True])
    np.testing.assert_array_equal(line_pieces[0], [[-10.0, 0.0], [0.0, 0.0], [0.0, 10.0]])
    np.testing.assert_array_equal(inside[0], ring_inside)
    (ring,) = across
    assert np.isclose(ring[:, 0].max(), 10.0) and np.isclose(ring[:, 0].min(), 5.0)
    assert len(ring) == 4


def _same_as_reference(lines: list[np.ndarray], box: tuple[float, float, float, float],
                       min_points: int) -> None:
    sizes = np.array([len(p) for p in lines], dtype=np.int64)
    flat = np.concatenate(lines) if lines else np.zeros((0, 2))
    got = clip_polylines_flat(flat, sizes, box, min_points)
    want = clip_polylines_reference(flat, sizes, box, min_points)
    for a, b in zip(got, want, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


grid_coords = st.sampled_from([-12.0, -10.0, -9.5, -1e-12, 0.0, 3.0, 10.0, 10.0 + 1e-12, 14.0])
line_of_grid = st.integers(0, 7).flatmap(lambda n: arrays(np.float64, (n, 2), elements=grid_coords))
line_anywhere = st.integers(0, 9).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(line_of_grid, line_anywhere), max_size=7), st.integers(1, 3))
def test_compiled_clipping_is_the_numpy_clipping(lines: list[np.ndarray], min_points: int) -> None:
    # on the box's edges, along them, through its corners, repeated points, lines of 0-1 points
    _same_as_reference(lines, BOX, min_points)


def test_compiled_clipping_is_the_numpy_clipping_on_awkward_lines() -> None:
    rng = np.random.default_rng(5)
    lines = [np.cumsum(rng.normal(0.0, 4.0, (int(rng.integers(1, 40)), 2)), axis=0) for _ in range(200)]
    lines[3][2] = lines[3][1]  # a repeated point
    lines[7] = np.array([[-10.0, -20.0], [-10.0, 20.0]])  # along the box's side
    lines[8] = np.array([[-20.0, -20.0], [20.0, 20.0], [20.0, 20.0], [-20.0, -20.0]])  # through corners, back
    lines[9] = np.array([[np.nan, 0.0], [1.0, 1.0], [2.0, np.inf], [3.0, 3.0], [4.0, 4.0]])
    lines[10] = np.array([[-5.0, 0.0], [5.0, 0.0], [15.0, 0.0], [5.0, 0.0], [-5.0, 0.0]])  # out and back in
    for box in (BOX, (-3.0, -3.0, 3.0, 3.0), (0.0, 0.0, 0.0, 0.0)):
        with np.errstate(invalid="ignore"):  # numpy's clipping multiplies the infinite point through
            _same_as_reference(lines, box, 2)
    assert len(clip_polylines_flat(np.concatenate(lines), np.array([len(p) for p in lines]), BOX)[1]) > 100
