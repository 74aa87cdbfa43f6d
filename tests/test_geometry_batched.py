"""The batched geometry kernels give bit-identical results to their one-by-one references.

Fusion, features and replay determinism rest on these being *equal*, not close: a
vectorised kernel that rounds differently would change content hashes of published tiles.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from egcvmap_stream.geometry import (
    _clamp,
    clip_polylines,
    dedupe_consecutive,
    resample,
    resample_many,
    resample_stack,
    resample_stack_counted,
)
from egcvmap_stream.model.anchor_geometry import _triangle_areas, significant_vertices

BOX = (-10.0, -10.0, 10.0, 10.0)


def _random_lines(rng: np.random.Generator, count: int, max_points: int = 12) -> list[np.ndarray]:
    lines = []
    for _ in range(count):
        m = int(rng.integers(1, max_points))
        points = rng.normal(size=(m, 2)) * rng.choice([0.01, 3.0, 20.0])
        if rng.random() < 0.3:
            points = np.round(points)  # exact ties and duplicates
        if m > 1 and rng.random() < 0.3:
            points[rng.integers(1, m)] = points[rng.integers(0, m)]
        if rng.random() < 0.2:
            points = np.vstack([points, points[:1], points[:1]])  # ring closed explicitly, twice
        if rng.random() < 0.1:
            points = np.repeat(points[:1], m, axis=0)  # one distinct point
        lines.append(points)
    return lines


@pytest.mark.parametrize("closed", [False, True])
@pytest.mark.parametrize("n", [1, 2, 5, 20])
def test_resample_stack_equals_resample_bit_for_bit(closed: bool, n: int) -> None:
    rng = np.random.default_rng(n + 100 * closed)
    for _ in range(300):
        lines = _random_lines(rng, int(rng.integers(1, 8)))
        stack, distinct = resample_stack_counted(lines, n, closed)
        reference = np.stack([resample(p, n, closed) for p in lines])
        assert np.array_equal(stack, reference)
        assert distinct.tolist() == [len(dedupe_consecutive(p, closed)) for p in lines]


def test_resample_many_mixes_lines_and_rings_in_order() -> None:
    rng = np.random.default_rng(11)
    for _ in range(200):
        lines = _random_lines(rng, int(rng.integers(1, 8)))
        closed = [bool(c) for c in rng.integers(0, 2, len(lines))]
        stack, distinct = resample_many(lines, closed, 7)
        pairs = list(zip(lines, closed, strict=True))
        assert np.array_equal(stack, np.stack([resample(p, 7, c) for p, c in pairs]))
        assert distinct.tolist() == [len(dedupe_consecutive(p, c)) for p, c in pairs]
    assert resample_many([], [], 7)[0].shape == (0, 7, 2)


def test_resample_stack_edge_cases() -> None:
    assert resample_stack([], 5, closed=False).shape == (0, 5, 2)
    with pytest.raises(ValueError):
        resample_stack([np.zeros((0, 2))], 5, closed=False)
    with pytest.raises(ValueError):
        resample_stack([np.zeros((2, 2))], 0, closed=True)


def _reference_clip(points: np.ndarray, bounds: tuple[float, float, float, float]) -> list[np.ndarray]:
    """Liang-Barsky one segment at a time, pieces built point by point."""
    pts = dedupe_consecutive(points)
    if len(pts) < 2:
        return []
    pieces: list[np.ndarray] = []
    current: list[np.ndarray] = []
    previous_left_unclipped = False
    for a, b in itertools.pairwise(pts):
        delta = b - a
        t_in, t_out, visible = 0.0, 1.0, True
        for axis, lo, hi in ((0, bounds[0], bounds[2]), (1, bounds[1], bounds[3])):
            for p, q in ((-delta[axis], a[axis] - lo), (delta[axis], hi - a[axis])):
                if p == 0:
                    visible &= bool(q >= 0)
                elif p < 0:
                    t_in = max(t_in, q / p)
                else:
                    t_out = min(t_out, q / p)
        visible &= t_in <= t_out
        if not visible:
            previous_left_unclipped = False
            continue
        enter = a if t_in == 0 else a + t_in * delta
        leave = b if t_out == 1 else a + t_out * delta
        if current and not (t_in == 0 and previous_left_unclipped):
            pieces.append(np.array(current))
            current = []
        if not current:
            current.append(enter)
        current.append(leave)
        previous_left_unclipped = t_out == 1
    if current:
        pieces.append(np.array(current))
    deduped = [dedupe_consecutive(p) for p in pieces]
    return [_clamp(p, bounds) for p in deduped if len(p) >= 2]


def test_clip_polylines_equals_segment_by_segment_reference() -> None:
    rng = np.random.default_rng(7)
    for _ in range(500):
        lines = _random_lines(rng, int(rng.integers(1, 6)))
        for line, pieces in zip(lines, clip_polylines(lines, BOX), strict=True):
            expected = _reference_clip(line, BOX)
            assert len(pieces) == len(expected)
            for got, want in zip(pieces, expected, strict=True):
                assert np.array_equal(got, want)


def test_clip_polylines_of_nothing() -> None:
    assert clip_polylines([], BOX) == []
    assert clip_polylines([np.zeros((1, 2))], BOX) == [[]]


def _reference_significant_vertices(ring: np.ndarray, keep: int = 4) -> np.ndarray:
    idx = np.arange(len(ring))
    while len(idx) > keep:
        idx = np.delete(idx, int(np.argmin(_triangle_areas(ring[idx]))))
    return idx


def test_significant_vertices_equals_full_recomputation() -> None:
    rng = np.random.default_rng(3)
    for _ in range(500):
        ring = rng.normal(size=(int(rng.integers(1, 60)), 2)) * 5
        if rng.random() < 0.3:
            ring = np.round(ring)  # equal areas: the first smallest must go, as argmin
        assert np.array_equal(significant_vertices(ring), _reference_significant_vertices(ring))
