"""The compiled boxes and candidate pairs against numpy: boxes bit for bit, pairs pair for pair."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.geometry.box_kernels import (
    bounding_boxes_compiled,
    candidate_pairs,
    candidate_pairs_reference,
    stack_boxes,
)
from egcvmap_stream.geometry.boxes import bounding_boxes


def test_boxes_are_numpys_min_and_max() -> None:
    rng = np.random.default_rng(5)
    stack = rng.normal(0.0, 20.0, (40, 16, 2))
    assert np.array_equal(bounding_boxes_compiled(stack), bounding_boxes(stack))
    stack[3, 7, 0] = np.nan  # a NaN side, as numpy's reductions make it
    stack[4, 0, 1] = np.nan
    assert np.array_equal(bounding_boxes_compiled(stack), bounding_boxes(stack), equal_nan=True)
    assert np.isnan(bounding_boxes_compiled(stack)[[3, 3, 4, 4], [0, 2, 1, 3]]).all()


def test_pairs_are_the_references_in_its_order() -> None:
    rng = np.random.default_rng(11)
    for n, trips, spread in ((1, 1, 10.0), (2, 2, 1.0), (30, 4, 20.0), (120, 10, 40.0)):
        starts = rng.uniform(-spread, spread, (n, 1, 2))
        stack = starts + np.cumsum(rng.normal(0.0, 1.5, (n, 16, 2)), axis=1)
        trip = rng.integers(0, trips, n).astype(np.intp)
        for gap in (0.0, 1.01, 3.0):
            got, want = candidate_pairs(stack, trip, gap), candidate_pairs_reference(stack, trip, gap)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
            assert got[0].dtype == want[0].dtype == np.intp


def test_boxes_exactly_gap_apart_pair_and_a_hair_further_do_not() -> None:
    # boxes [0, 1] and [1 + gap, 2 + gap] on x, sharing y: separation exactly gap (0.5 is exact)
    a = np.array([[0.0, 0.0], [1.0, 1.0]])
    stack = np.stack([a, a + np.array([1.5, 0.0]), a + np.array([np.nextafter(1.5, 2.0), 0.0]), a])
    trip = np.array([0, 1, 2, 0], dtype=np.intp)
    ii, jj = candidate_pairs(stack, trip, 0.5)
    assert list(zip(ii.tolist(), jj.tolist(), strict=True)) == [(0, 1), (1, 2), (1, 3)]
    want = candidate_pairs_reference(stack, trip, 0.5)
    assert np.array_equal(ii, want[0]) and np.array_equal(jj, want[1])
    # a NaN box pairs with nothing, in both
    stack[2, 1, 0] = np.nan
    got, want = candidate_pairs(stack, trip, 0.5), candidate_pairs_reference(stack, trip, 0.5)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    assert 2 not in got[0] and 2 not in got[1] and len(got[0]) == 2


@pytest.mark.parametrize("seed", range(30))
def test_stack_boxes_are_numpy_s(seed: int) -> None:
    rng = np.random.default_rng(seed)
    e, p = int(rng.integers(0, 12)), int(rng.integers(1, 30))
    stack = rng.normal(0.0, float(rng.choice([1e-3, 1.0, 1e4])), (e, p, 2))
    if e and rng.random() < 0.5:
        stack[int(rng.integers(e))] = stack[int(rng.integers(e)), :1]  # a degenerate line: one point
    want = bounding_boxes(stack)
    got = bounding_boxes_compiled(np.ascontiguousarray(stack))
    assert got.shape == want.shape == (e, 4) and got.dtype == want.dtype
    assert got.tobytes() == want.tobytes()
    assert stack_boxes(stack[:, ::-1]).tobytes() == bounding_boxes(stack[:, ::-1]).tobytes()  # any layout


def test_a_hand_made_box() -> None:
    stack = np.array([[[1.0, 5.0], [-2.0, 7.0], [3.0, 6.0]]])
    assert stack_boxes(stack).tolist() == [[-2.0, 5.0, 3.0, 7.0]]
    assert stack_boxes(np.zeros((0, 4, 2))).shape == (0, 4)
