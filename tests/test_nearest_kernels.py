"""The compiled mean nearest-point distances of line pairs equal their numpy reference bit for bit."""

from __future__ import annotations

import numpy as np

from egcvmap_stream.geometry.nearest_kernels import (
    mean_nearest_pairs,
    mean_nearest_pairs_compiled,
    mean_nearest_pairs_reference,
)


def test_random_pairs_are_the_reference_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        p, q = int(rng.integers(1, 30)), int(rng.integers(1, 30))
        a = rng.normal(size=(int(rng.integers(1, 8)), p, 2)) * 10
        b = rng.normal(size=(int(rng.integers(1, 8)), q, 2)) * 10
        k = int(rng.integers(0, 40))
        aa, bb = rng.integers(0, len(a), k).astype(np.intp), rng.integers(0, len(b), k).astype(np.intp)
        want = mean_nearest_pairs_reference(a, b, aa, bb)
        assert np.array_equal(mean_nearest_pairs_compiled(a, b, aa, bb), want)
        assert np.array_equal(mean_nearest_pairs(a, b, aa, bb), want)


def test_degenerate_pairs() -> None:
    """A line against itself (0), repeated points, ties, more pairs than one reference chunk."""
    line = np.column_stack([np.arange(20.0), np.zeros(20)])
    stack = np.stack([line, line[::-1], np.zeros((20, 2)), np.round(line / 3)])
    aa = np.repeat(np.arange(4, dtype=np.intp), 700)
    bb = np.tile(np.arange(4, dtype=np.intp), 700)
    got = mean_nearest_pairs(stack, stack, aa, bb)
    assert np.array_equal(got, mean_nearest_pairs_reference(stack, stack, aa, bb))
    # against itself and its reverse (the same points) 0; against the origin repeated, its mean 9.5
    assert got[:3].tolist() == [0.0, 0.0, 9.5]
    assert mean_nearest_pairs(stack, stack, aa[:0], bb[:0]).shape == (0,)


def test_hand_computed_distances() -> None:
    a = np.array([[[0.0, 0.0], [3.0, 4.0]]])
    b = np.array([[[0.0, 1.0], [3.0, 0.0]]])
    pairs = np.zeros(1, dtype=np.intp)
    # (0, 0) is 1 from (0, 1); (3, 4) is 4 from (3, 0): mean 2.5
    assert mean_nearest_pairs(a, b, pairs, pairs).tolist() == [2.5]
