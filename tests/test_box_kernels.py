"""Boxes of a stack in one compiled pass: the same as numpy's minimum and maximum per stack."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.geometry import bounding_boxes
from egcvmap_stream.geometry.box_kernels import stack_boxes, stack_boxes_compiled


@pytest.mark.parametrize("seed", range(30))
def test_stack_boxes_are_numpy_s(seed: int) -> None:
    rng = np.random.default_rng(seed)
    e, p = int(rng.integers(0, 12)), int(rng.integers(1, 30))
    stack = rng.normal(0.0, float(rng.choice([1e-3, 1.0, 1e4])), (e, p, 2))
    if e and rng.random() < 0.5:
        stack[int(rng.integers(e))] = stack[int(rng.integers(e)), :1]  # a degenerate line: one point
    want = bounding_boxes(stack)
    got = stack_boxes_compiled(np.ascontiguousarray(stack))
    assert got.shape == want.shape == (e, 4) and got.dtype == want.dtype
    assert got.tobytes() == want.tobytes()
    assert stack_boxes(stack[:, ::-1]).tobytes() == bounding_boxes(stack[:, ::-1]).tobytes()  # any layout


def test_a_hand_made_box() -> None:
    stack = np.array([[[1.0, 5.0], [-2.0, 7.0], [3.0, 6.0]]])
    assert stack_boxes(stack).tolist() == [[-2.0, 5.0, 3.0, 7.0]]
    assert stack_boxes(np.zeros((0, 4, 2))).shape == (0, 4)
