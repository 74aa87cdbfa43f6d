"""The compiled polyline clipping (``clip_polylines``) against the numpy clipping
(``clipping.clip_polylines_reference``), bit for bit: random lines crossing the box, lines
along its edges and through its corners, repeated points, points within rounding of each
other, lines of one point, and no lines at all."""

from __future__ import annotations

import numpy as np
import pytest
from clipping_reference import numpy_clipped
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from egcvmap_stream.geometry import clip_polylines
from egcvmap_stream.geometry.points import DUPLICATE_EPS

BOX = (-10.0, -10.0, 10.0, 10.0)
coords = st.floats(-25.0, 25.0, allow_nan=False, allow_infinity=False)
# coordinates on the box's edges and corners, and within rounding of each other
snapped = st.sampled_from([-25.0, -10.0, -10.0 + 1e-12, -3.0, 0.0, DUPLICATE_EPS / 3, 10.0, 10.0 - 5e-10,
                           17.0])
line = st.integers(0, 9).flatmap(lambda n: arrays(np.float64, (n, 2), elements=st.one_of(coords, snapped)))


def _same(got: list[list[np.ndarray]], want: list[list[np.ndarray]]) -> None:
    assert len(got) == len(want)
    for pieces, expected in zip(got, want, strict=True):
        assert len(pieces) == len(expected)
        for a, b in zip(pieces, expected, strict=True):
            assert a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


@settings(max_examples=300, deadline=None)
@given(st.lists(line, max_size=8), st.integers(1, 3))
def test_compiled_is_the_numpy_clipping_bit_for_bit(lines: list[np.ndarray], min_points: int) -> None:
    _same(clip_polylines(lines, BOX, min_points), numpy_clipped(lines, BOX, min_points))


@pytest.mark.parametrize("seed", range(20))
def test_random_walks_through_a_small_box(seed: int) -> None:
    rng = np.random.default_rng(seed)
    lines = [np.cumsum(rng.normal(0.0, 4.0, (int(rng.integers(1, 40)), 2)), axis=0)
             for _ in range(int(rng.integers(0, 12)))]
    box = (-5.0, -3.0, 4.0, 6.0)
    _same(clip_polylines(lines, box), numpy_clipped(lines, box))


def test_a_line_leaving_and_coming_back_by_hand() -> None:
    """Out through x = 10 and back: two pieces, the crossings on the edge."""
    line = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 5.0], [0.0, 5.0]])
    (pieces,) = clip_polylines([line], BOX)
    assert [p.tolist() for p in pieces] == [[[0.0, 0.0], [10.0, 0.0]], [[10.0, 5.0], [0.0, 5.0]]]
