"""Sums in numpy's order: the compiled pairwise sum and masked sums of squares against numpy's
own reductions, bit for bit, on lengths around every block boundary and values whose order of
addition shows in the last bits."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.geometry.fusion_kernels import pairwise_sum
from egcvmap_stream.geometry.sum_kernels import masked_square_sums_compiled, masked_square_sums_reference


@pytest.mark.parametrize("n", [*range(0, 40), 63, 64, 65, 127, 128, 129, 130, 255, 256, 257, 300, 1000, 1031])
def test_pairwise_sum_is_numpys_reduction(n: int) -> None:
    rng = np.random.default_rng(n)
    for _ in range(20):
        a = rng.random(n + 3) * 10.0 ** rng.integers(-8, 8, n + 3)
        assert (0.0 + pairwise_sum(a[3:])) == np.add.reduce(a[3:])


@pytest.mark.parametrize("seed", range(20))
def test_masked_square_sums_are_one_reduction_per_row(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    rows, cols = int(rng.integers(1, 12)), int(rng.integers(1, 300))
    values = rng.normal(0.0, 1.0, (rows, cols)) * 10.0 ** rng.integers(-4, 4, (rows, cols))
    values[rng.random((rows, cols)) < 0.1] = np.inf  # as an unmeasured entry, always masked out here
    mask = (rng.random((rows, cols)) < rng.random()) & np.isfinite(values)
    picked = rng.integers(0, rows, int(rng.integers(0, 8))).astype(np.intp)
    got = masked_square_sums_compiled(values, mask, picked)
    want = masked_square_sums_reference(values, mask, picked)
    assert got.shape == want.shape and got.tobytes() == want.tobytes()


def test_by_hand() -> None:
    """Squares 9 and 16 of the selected entries; a row selecting nothing sums to 0."""
    values = np.array([[3.0, 5.0, 4.0], [1.0, 1.0, 1.0]])
    mask = np.array([[True, False, True], [False, False, False]])
    assert masked_square_sums_compiled(values, mask, np.array([0, 1], dtype=np.intp)).tolist() == [25.0, 0.0]
