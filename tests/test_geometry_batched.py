"""The batched geometry kernels give bit-identical results to their one-by-one references.

Fusion, features and replay determinism rest on these being *equal*, not close: a
vectorised kernel that rounds differently would change content hashes of published tiles.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from clipping_reference import numpy_clipped

from egcvmap_stream.fusion.clustering import _runs_along
from egcvmap_stream.fusion.polylines import align_rings
from egcvmap_stream.geometry import (
    clip_polylines,
    dedupe_consecutive,
    dedupe_consecutive_many,
    resample,
    resample_many,
    resample_stack,
    resample_stack_counted,
)
from egcvmap_stream.geometry.clipping import _clamp
from egcvmap_stream.geometry.points import DUPLICATE_EPS, dedupe_consecutive_mixed_flat, split_rows
from egcvmap_stream.geometry.vertex_kernels import (
    significant_vertices,
    significant_vertices_reference,
    triangle_areas,
)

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


def _same_pieces(got: list[list[np.ndarray]], want: list[list[np.ndarray]]) -> bool:
    return len(got) == len(want) and all(
        len(g) == len(w) and all(np.array_equal(a, b) for a, b in zip(g, w, strict=True))
        for g, w in zip(got, want, strict=True)
    )


def test_clip_polylines_equals_segment_by_segment_reference() -> None:
    rng = np.random.default_rng(7)
    for _ in range(500):
        lines = _random_lines(rng, int(rng.integers(1, 6)))
        clipped = clip_polylines(lines, BOX)
        assert _same_pieces(clipped, numpy_clipped(lines, BOX))
        for line, pieces in zip(lines, clipped, strict=True):
            expected = _reference_clip(line, BOX)
            assert len(pieces) == len(expected)
            for got, want in zip(pieces, expected, strict=True):
                assert np.array_equal(got, want)


def test_clip_polylines_compiled_equals_numpy_on_degenerate_lines() -> None:
    """Points on the box's edges and corners, lines along an edge, through a corner, leaving
    and re-entering, repeated points, single points, empty lines, a min_points of 1 and 3."""
    edge = np.array([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0], [-10.0, -10.0]])
    lines = [
        edge,
        np.array([[-20.0, -20.0], [20.0, 20.0]]),
        np.array([[-20.0, 0.0], [0.0, 0.0], [0.0, 0.0], [20.0, 0.0], [0.0, 15.0], [0.0, 5.0]]),
        np.array([[-10.0, 5.0], [-10.0, 5.0 + 1e-12], [-15.0, 5.0], [-10.0, 5.0]]),
        np.array([[3.0, 3.0]]),
        np.zeros((0, 2)),
        np.array([[0.0, 0.0], [0.0, 0.0]]),
        np.array([[-10.0, -20.0], [-10.0, 20.0]]),
        np.array([[11.0, 0.0], [12.0, 0.0]]),
        np.array([[-30.0, 10.0], [30.0, 10.0], [30.0, -10.0], [-30.0, -10.0]]),
    ]
    rng = np.random.default_rng(13)
    lines += [np.round(rng.normal(size=(int(rng.integers(1, 12)), 2)) * 6) for _ in range(200)]
    for min_points in (1, 2, 3):
        assert _same_pieces(clip_polylines(lines, BOX, min_points),
                            numpy_clipped(lines, BOX, min_points))


def test_clip_polylines_of_nothing() -> None:
    assert clip_polylines([], BOX) == []
    assert clip_polylines([np.zeros((1, 2))], BOX) == [[]]


def _reference_significant_vertices(ring: np.ndarray, keep: int = 4) -> np.ndarray:
    idx = np.arange(len(ring))
    while len(idx) > keep:
        idx = np.delete(idx, int(np.argmin(triangle_areas(ring[idx]))))
    return idx


def test_significant_vertices_equals_full_recomputation() -> None:
    rng = np.random.default_rng(3)
    for _ in range(500):
        ring = rng.normal(size=(int(rng.integers(1, 60)), 2)) * 5
        if rng.random() < 0.3:
            ring = np.round(ring)  # equal areas: the first smallest must go, as argmin
        want = _reference_significant_vertices(ring)
        assert np.array_equal(significant_vertices_reference(ring), want)
        assert np.array_equal(significant_vertices(ring), want)


def test_significant_vertices_of_degenerate_rings() -> None:
    """Repeated, collinear and square rings (all areas tied or zero) and rings of at most four."""
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    rings = [
        np.zeros((7, 2)),
        np.column_stack([np.arange(9.0), np.zeros(9)]),
        np.repeat(square, 3, axis=0),
        np.vstack([square, square * 0.5 + 0.25]),
        square,
        square[:2],
        np.zeros((0, 2)),
    ]
    for ring in rings:
        for keep in (1, 3, 4):
            want = _reference_significant_vertices(ring, keep)
            assert np.array_equal(significant_vertices_reference(ring, keep), want)
            assert np.array_equal(significant_vertices(ring, keep), want)


def _align_one_reference(ring: np.ndarray, reference: np.ndarray) -> np.ndarray:
    p = len(ring)
    idx = (np.arange(p)[None, :] + np.arange(p)[:, None]) % p
    candidates = np.concatenate([ring[idx], ring[::-1][idx]])
    cost = np.abs(candidates - reference[None]).sum(axis=(1, 2))
    return candidates[int(np.argmin(cost))]


def test_align_rings_equals_one_ring_at_a_time() -> None:
    """Near-ties between start points (rectangles, rounded corners) pick the same candidate."""
    rng = np.random.default_rng(7)
    square = resample(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]), 30, closed=True)
    for _ in range(200):
        rings = square[None] + rng.normal(size=(6, 30, 2)) * rng.choice([1e-9, 0.05, 0.5])
        rings = np.round(rings, int(rng.integers(1, 4))) if rng.random() < 0.5 else rings
        rings = np.roll(rings, int(rng.integers(30)), axis=1)
        reference = rings[int(rng.integers(6))]
        expected = np.stack([_align_one_reference(r, reference) for r in rings])
        assert np.array_equal(align_rings(rings, reference), expected)


def _runs_along_unfiltered(probes, directions, lines, radius, min_cos):  # type: ignore[no-untyped-def]
    k = len(probes)
    pts = probes.reshape(-1, 2)
    sx, sy = lines[:, None, :-1, 0], lines[:, None, :-1, 1]
    vx, vy = lines[:, None, 1:, 0] - sx, lines[:, None, 1:, 1] - sy
    len2 = np.maximum(vx * vx + vy * vy, 1e-12)
    rx, ry = pts[None, :, None, 0] - sx, pts[None, :, None, 1] - sy
    t = np.clip((rx * vx + ry * vy) / len2, 0.0, 1.0)
    near = (rx - t * vx) ** 2 + (ry - t * vy) ** 2 <= radius * radius
    dirs = np.repeat(directions, 3, axis=0)
    along = np.abs(vx * dirs[None, :, None, 0] + vy * dirs[None, :, None, 1]) / np.sqrt(len2) >= min_cos
    middle = np.tile([False, True, False], k)
    ok = (near & (along | ~middle[None, :, None])).any(axis=2)
    return ok.reshape(len(lines), k, 3).all(axis=2).any(axis=0)


def test_gap_evidence_box_prefilter_changes_nothing() -> None:
    rng = np.random.default_rng(3)
    seen = 0
    for _ in range(300):
        lines = np.cumsum(rng.normal(size=(25, 16, 2)), axis=1) + rng.uniform(-15, 15, size=(25, 1, 2))
        start = rng.uniform(-15, 15, size=(10, 1, 2))
        direction = rng.normal(size=(10, 2))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        probes = start + direction[:, None] * np.array([0.0, 3.0, 6.0])[None, :, None]
        probes[:5] = lines[:5, 3:6]  # probes on a line, along it: those gaps are observed
        along = lines[:5, 5] - lines[:5, 3]
        direction[:5] = along / np.linalg.norm(along, axis=1, keepdims=True)
        expected = _runs_along_unfiltered(probes, direction, lines, 0.7, 0.9)
        seen += int(expected.sum())
        assert np.array_equal(_runs_along(probes, direction, lines, 0.7, 0.9), expected)
    assert seen > 100  # the comparison covers observed gaps, not only unobserved ones


def test_dedupe_consecutive_many_equals_one_by_one() -> None:
    rng = np.random.default_rng(11)
    for _ in range(300):
        lines = _random_lines(rng, int(rng.integers(1, 8)))
        lines.insert(int(rng.integers(len(lines) + 1)), np.zeros((0, 2)))
        got = dedupe_consecutive_many(lines)
        assert len(got) == len(lines)
        for line, out in zip(lines, got, strict=True):
            assert np.array_equal(out, dedupe_consecutive(line))
    assert dedupe_consecutive_many([]) == []


def _closing_duplicates(rng: np.random.Generator, line: np.ndarray) -> np.ndarray:
    """The line, sometimes ending on points within (or just beyond) DUPLICATE_EPS of its first."""
    if not len(line) or rng.random() < 0.4:
        return line
    steps = rng.choice([0.0, 0.3, 0.9, 1.1, 2.5], (int(rng.integers(1, 4)), 2)) * DUPLICATE_EPS
    return np.concatenate([line, line[:1] + steps])


def test_mixed_flat_dedupe_equals_one_by_one_lines_and_rings() -> None:
    rng = np.random.default_rng(12)
    for _ in range(300):
        lines = [_closing_duplicates(rng, p) for p in _random_lines(rng, int(rng.integers(1, 8)))]
        lines.insert(int(rng.integers(len(lines) + 1)), np.zeros((0, 2)))
        lines.insert(int(rng.integers(len(lines) + 1)), np.zeros((1, 2)))
        closed = rng.random(len(lines)) < 0.5
        sizes = np.array([len(p) for p in lines], dtype=np.int64)
        flat, kept = dedupe_consecutive_mixed_flat(np.concatenate(lines), sizes, closed)
        for line, ring, out in zip(lines, closed.tolist(), split_rows(flat, kept), strict=True):
            assert out.tobytes() == dedupe_consecutive(line, ring).tobytes()


def test_a_ring_closed_within_rounding_drops_its_closing_points() -> None:
    """The last two points lie within DUPLICATE_EPS of the first: both go, from the ring only."""
    near = DUPLICATE_EPS / 4
    ring = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [near, 0.0], [0.0, near]])
    flat, kept = dedupe_consecutive_mixed_flat(np.concatenate([ring, ring]), np.array([5, 5]),
                                               np.array([True, False]))
    assert kept.tolist() == [3, 4]
    assert flat.tolist() == [*ring[:3].tolist(), *ring[:4].tolist()]
