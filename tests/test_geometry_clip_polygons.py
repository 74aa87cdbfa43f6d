"""``clip_polygons``, the rings of many elements clipped to the box by one vectorised shapely
call per step: each ring's pieces as ``clip_polygon`` makes them alone."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from egcvmap_stream.geometry import clip_polygon, clip_polygons

BOX = (-10.0, -10.0, 10.0, 10.0)
coords = st.floats(-25.0, 25.0, allow_nan=False, allow_infinity=False)
element = st.integers(2, 9).flatmap(lambda n: arrays(np.float64, (n, 2), elements=coords))

def _assert_same_pieces(got: list[list[np.ndarray]], want: list[list[np.ndarray]]) -> None:
    assert len(got) == len(want)
    for pieces, expected in zip(got, want, strict=True):
        assert len(pieces) == len(expected)
        for a, b in zip(pieces, expected, strict=True):
            np.testing.assert_array_equal(a, b)


@settings(max_examples=80, deadline=None)
@given(st.lists(element, max_size=6))
def test_rings_clipped_in_one_batch_as_each_alone(rings: list[np.ndarray]) -> None:
    _assert_same_pieces(clip_polygons(rings, BOX), [clip_polygon(r, BOX) for r in rings])


def test_degenerate_rings_clipped_in_one_batch_as_each_alone() -> None:
    """A bow tie (repaired), rings under three distinct points, outside, around and on the box,
    a ring closed explicitly, and none at all."""
    rings = [
        np.array([[0.0, 0.0], [5.0, 5.0], [5.0, 0.0], [0.0, 5.0]]),
        np.array([[1.0, 1.0], [1.0, 1.0], [2.0, 2.0]]),
        np.array([[1.0, 1.0]]),
        np.array([[20.0, 20.0], [21.0, 20.0], [21.0, 21.0]]),
        np.array([[-20.0, -20.0], [20.0, -20.0], [20.0, 20.0], [-20.0, 20.0]]),
        np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0], [-10.0, -10.0]]),
        np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]),
    ]
    _assert_same_pieces(clip_polygons(rings, BOX), [clip_polygon(r, BOX) for r in rings])
    assert clip_polygons([], BOX) == []


