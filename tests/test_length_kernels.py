"""The compiled lengths of many polylines equal ``path_length`` of each, bit for bit."""

from __future__ import annotations

import numpy as np

from egcvmap_stream.geometry.length_kernels import path_lengths, path_lengths_reference


def test_random_lines_are_measured_as_path_length_bit_for_bit() -> None:
    """Lengths of 1 to 300 points: every branch of the pairwise summation (under 8 steps,
    up to 128, longer stretches halved)."""
    rng = np.random.default_rng(2)
    for _ in range(40):
        lines = [np.cumsum(rng.normal(size=(int(rng.integers(1, 300)), 2)), axis=0) * 3
                 for _ in range(int(rng.integers(1, 12)))]
        assert np.array_equal(path_lengths(lines), path_lengths_reference(lines))


def test_degenerate_lines() -> None:
    """One point, repeated points, an empty batch; a hand-computed 3-4-5 length."""
    lines = [np.zeros((1, 2)), np.zeros((5, 2)), np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [3.0, 0.0]])]
    assert path_lengths(lines).tolist() == [0.0, 0.0, 9.0]
    assert np.array_equal(path_lengths(lines), path_lengths_reference(lines))
    assert path_lengths([]).shape == (0,)
