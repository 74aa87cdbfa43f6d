"""Point-to-segment geometry: compiled kernels against their numpy references (bit for bit), and
the package's distances against brute force (one point, one segment at a time, in plain Python)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from egcvmap_stream.geometry.boxes import boxes_near, points_near_boxes
from egcvmap_stream.geometry.kernels import (
    displaced_compiled,
    displaced_reference,
    min_distances_compiled,
    min_distances_f32_compiled,
    min_distances_f32_reference,
    min_distances_reference,
    min_distances_within_compiled,
    min_distances_within_reference,
    near_along_compiled,
    near_along_reference,
    nearest_each_compiled,
    nearest_each_reference,
    project_compiled,
    project_reference,
    warm_up,
)
from egcvmap_stream.geometry.projection import point_at, project_onto
from egcvmap_stream.geometry.segments import (
    SegmentIndex,
    nearest_vectors,
    nearest_vectors_each,
    pairwise_polyline_mean,
    point_segment_distances,
    point_to_polyline_mean,
    point_to_polylines_min,
)

coords = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False, width=64)
# coarse coordinates make exact ties (equally near segments, points on a segment) common
grid = st.integers(-6, 6).map(float)
values = st.one_of(coords, grid)


def stacks(count: tuple[int, int], points: tuple[int, int]) -> st.SearchStrategy[np.ndarray]:
    return st.tuples(st.integers(*count), st.integers(*points)).flatmap(
        lambda shape: arrays(np.float64, (*shape, 2), elements=values))


def _brute_nearest(p: np.ndarray, line: np.ndarray, closed: bool) -> tuple[float, float, float]:
    """The nearest point of ``line`` to ``p``: ``(distance, dx, dy)``, one segment at a time."""
    best = (math.inf, 0.0, 0.0)
    n = len(line)
    for s in range(n if closed else n - 1):
        (ax, ay), (bx, by) = line[s], line[(s + 1) % n]
        vx, vy = bx - ax, by - ay
        den = vx * vx + vy * vy
        t = 0.0 if den == 0 else min(max(((p[0] - ax) * vx + (p[1] - ay) * vy) / den, 0.0), 1.0)
        qx, qy = ax + t * vx, ay + t * vy
        d = math.hypot(qx - p[0], qy - p[1])
        if d < best[0]:
            best = (d, qx - p[0], qy - p[1])
    return best


# ---------------------------------------------------------------- compiled == reference


def _segment_arrays(lines: np.ndarray, closed: bool) -> tuple[np.ndarray, ...]:
    ends = np.roll(lines, -1, axis=1) if closed else lines[:, 1:]
    starts = lines if closed else lines[:, :-1]
    v = ends - starts
    len2 = v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1]
    return tuple(np.ascontiguousarray(a) for a in
                 (starts[..., 0], starts[..., 1], v[..., 0], v[..., 1], np.where(len2 > 0, len2, 1.0)))


def test_warm_up_compiles_every_kernel() -> None:
    warm_up()
    for kernel in (nearest_each_compiled, min_distances_compiled, min_distances_f32_compiled,
                   project_compiled, displaced_compiled, near_along_compiled):
        assert kernel.signatures, kernel


@settings(max_examples=150, deadline=None)
@given(stacks((1, 6), (1, 8)), stacks((1, 5), (2, 7)), st.booleans())
def test_nearest_each_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray,
                                                          closed: bool) -> None:
    pts = points.reshape(-1, 2)
    args = (np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]), *_segment_arrays(lines, closed))
    np.testing.assert_array_equal(nearest_each_compiled(*args), nearest_each_reference(*args), strict=True)


@settings(max_examples=150, deadline=None)
@given(stacks((1, 6), (1, 8)), stacks((1, 5), (2, 7)), st.booleans())
def test_min_distances_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray,
                                                           closed: bool) -> None:
    line_of = np.array([k % len(lines) for k in range(len(points))], dtype=np.intp)[::-1].copy()
    args = (np.ascontiguousarray(points[..., 0]), np.ascontiguousarray(points[..., 1]),
            *_segment_arrays(lines, closed), line_of)
    np.testing.assert_array_equal(min_distances_compiled(*args), min_distances_reference(*args), strict=True)


@settings(max_examples=150, deadline=None)
@given(stacks((1, 6), (1, 8)), stacks((1, 5), (2, 7)), st.booleans(), st.floats(0.0, 8.0))
def test_min_distances_within_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray,
                                                                  closed: bool, limit: float) -> None:
    line_of = np.array([k % len(lines) for k in range(len(points))], dtype=np.intp)
    args = (np.ascontiguousarray(points[..., 0]), np.ascontiguousarray(points[..., 1]),
            *_segment_arrays(lines, closed), line_of)
    got = min_distances_within_compiled(*args, limit)
    np.testing.assert_array_equal(got, min_distances_within_reference(*args, limit), strict=True)
    # rows measured whole are exact; rows given up on lie further than the limit on average
    full = min_distances_compiled(*args)
    whole = np.isfinite(got).all(axis=1)
    np.testing.assert_array_equal(got[whole], full[whole], strict=True)
    assert (np.isinf(got[~whole]).all() and (full[~whole].mean(axis=1) > limit).all())


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 40), st.booleans(), st.floats(0.0, 3.0))
def test_min_distances_on_long_lines_is_its_reference_bit_for_bit(seed: int, n_vertices: int, closed: bool,
                                                                  noise: float) -> None:
    """Rows running along long polylines (many runs of segments, so runs are passed over), some
    points off to the side or on a vertex (ties), as the updater's rows are."""
    rng = np.random.default_rng(seed)
    turns = rng.normal(scale=0.8, size=(4, n_vertices)).cumsum(axis=1)
    steps = rng.uniform(0.0, 3.0, size=(4, n_vertices, 1)) * np.stack([np.cos(turns), np.sin(turns)], axis=2)
    lines = rng.uniform(-20.0, 20.0, size=(4, 1, 2)) + steps.cumsum(axis=1)
    line_of = rng.integers(0, 4, size=9).astype(np.intp)
    picks = rng.integers(0, n_vertices, size=(9, 20))
    points = lines[line_of[:, None], picks] + rng.normal(scale=noise, size=(9, 20, 2))
    points[rng.random((9, 20)) < 0.1] += 25.0
    args = (np.ascontiguousarray(points[..., 0]), np.ascontiguousarray(points[..., 1]),
            *_segment_arrays(lines, closed), line_of)
    np.testing.assert_array_equal(min_distances_compiled(*args), min_distances_reference(*args), strict=True)
    limit = float(rng.uniform(0.0, 4.0))
    np.testing.assert_array_equal(min_distances_within_compiled(*args, limit),
                                  min_distances_within_reference(*args, limit), strict=True)


@settings(max_examples=150, deadline=None)
@given(stacks((3, 3), (1, 8)), stacks((3, 3), (2, 7)))
def test_float32_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray) -> None:
    pts, ln = points.astype(np.float32), lines.astype(np.float32)
    sx, sy = ln[:, :-1, 0], ln[:, :-1, 1]
    vx, vy = ln[:, 1:, 0] - sx, ln[:, 1:, 1] - sy
    inv = 1.0 / np.maximum(vx * vx + vy * vy, 1e-12)
    args = tuple(np.ascontiguousarray(a) for a in (pts[..., 0], pts[..., 1], sx, sy, vx, vy, inv))
    out = min_distances_f32_compiled(*args)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, min_distances_f32_reference(*args), strict=True)


@settings(max_examples=150, deadline=None)
@given(stacks((1, 1), (1, 10)), stacks((1, 1), (2, 9)))
def test_projection_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray) -> None:
    pts, line = points[0], lines[0]
    vx, vy = np.diff(line[:, 0]), np.diff(line[:, 1])
    seg_len = np.sqrt(np.maximum(vx * vx + vy * vy, 1e-18))
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    args = (pts[:, 0].copy(), pts[:, 1].copy(), line[:-1, 0].copy(), line[:-1, 1].copy(),
            vx, vy, seg_len, cum)
    for got, want in zip(project_compiled(*args), project_reference(*args), strict=True):
        np.testing.assert_array_equal(got, want, strict=True)


def test_projection_of_hand_placed_points() -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    s, off = project_onto(np.array([[3.0, 2.0], [12.0, 5.0], [-4.0, -1.0], [11.0, 14.0]]), line)
    # along the first leg (left of it), along the second (right of it), before the start
    # (extrapolated backwards), past the end (extrapolated upwards)
    np.testing.assert_allclose(s, [3.0, 15.0, -4.0, 24.0])
    np.testing.assert_allclose(off, [2.0, -2.0, -1.0, -1.0])
    back, normal = point_at(line, s)
    np.testing.assert_allclose(back + normal * off[:, None], [[3.0, 2.0], [12.0, 5.0], [-4.0, -1.0],
                                                              [11.0, 14.0]], atol=1e-12)


@settings(max_examples=150, deadline=None)
@given(stacks((1, 1), (2, 10)), stacks((1, 5), (2, 7)), st.booleans(), st.floats(0.1, 5.0),
       st.floats(1.0, 4.0))
def test_displacement_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray, closed: bool,
                                                          near: float, factor: float) -> None:
    pts = points[0]
    tangent = np.gradient(pts, axis=0)
    tangent = tangent / np.maximum(np.hypot(*tangent.T), 1e-12)[:, None]
    args = (pts[:, 0].copy(), pts[:, 1].copy(), tangent[:, 0].copy(), tangent[:, 1].copy(),
            *_segment_arrays(lines, closed), near, near * factor)
    for got, want in zip(displaced_compiled(*args), displaced_reference(*args), strict=True):
        np.testing.assert_array_equal(got, want, strict=True)


@settings(max_examples=150, deadline=None)
@given(stacks((1, 1), (1, 9)), stacks((1, 5), (2, 7)), st.floats(0.1, 10.0), st.floats(0.0, 1.0))
def test_near_along_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray, radius: float,
                                                        min_cos: float) -> None:
    pts = points[0]
    angle = np.arange(len(pts), dtype=np.float64)
    sx, sy = lines[:, :-1, 0].copy(), lines[:, :-1, 1].copy()
    vx, vy = lines[:, 1:, 0] - sx, lines[:, 1:, 1] - sy
    args = (pts[:, 0].copy(), pts[:, 1].copy(), np.cos(angle), np.sin(angle), sx, sy, vx, vy,
            np.maximum(vx * vx + vy * vy, 1e-12), radius, min_cos)
    for got, want in zip(near_along_compiled(*args), near_along_reference(*args), strict=True):
        np.testing.assert_array_equal(got, want, strict=True)


# ---------------------------------------------------------------- distances == brute force


@settings(max_examples=100, deadline=None)
@given(stacks((1, 4), (1, 6)), stacks((1, 4), (2, 6)), st.booleans())
def test_point_to_polyline_mean_is_the_mean_of_brute_force_distances(points: np.ndarray, lines: np.ndarray,
                                                                      closed: bool) -> None:
    got = point_to_polyline_mean(points, lines, closed)
    want = np.array([[np.mean([_brute_nearest(p, line, closed)[0] for p in pts]) for line in lines]
                     for pts in points])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
    if len(points) == len(lines):  # the pairwise form is its diagonal, bit for bit
        np.testing.assert_array_equal(pairwise_polyline_mean(points, lines, closed), np.diagonal(got))


@settings(max_examples=100, deadline=None)
@given(stacks((1, 1), (1, 9)), stacks((1, 5), (2, 6)), st.booleans())
def test_nearest_vectors_reach_the_nearest_point_of_any_polyline(points: np.ndarray, lines: np.ndarray,
                                                                 closed: bool) -> None:
    pts = points[0]
    each = nearest_vectors_each(pts, lines, closed)
    for p, point in enumerate(pts):
        for b, line in enumerate(lines):
            d, dx, dy = _brute_nearest(point, line, closed)
            assert math.isclose(math.hypot(*each[p, b]), d, rel_tol=1e-9, abs_tol=1e-9)
            # the very vector, unless two segments are equally near (either one may be taken)
            same = np.allclose(each[p, b], [dx, dy], atol=1e-7)
            assert same or ties(point, line, closed, d)
    near = point_to_polylines_min(pts, lines, closed)
    want = [min(_brute_nearest(p, line, closed)[0] for line in lines) for p in pts]
    np.testing.assert_allclose(near, want, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.hypot(*nearest_vectors(pts, lines, closed).T), want, rtol=1e-9, atol=1e-9)


def ties(point: np.ndarray, line: np.ndarray, closed: bool, d: float) -> bool:
    """Whether two segments of ``line`` are (nearly) equally near ``point``: the vector may be either."""
    n = len(line)
    count = 0
    for s in range(n if closed else n - 1):
        seg = np.stack([line[s], line[(s + 1) % n]])
        count += math.isclose(_brute_nearest(point, seg, False)[0], d, rel_tol=1e-7, abs_tol=1e-7)
    return count >= 2


def test_no_polyline_is_infinitely_far() -> None:
    pts = np.zeros((3, 2))
    assert np.isinf(point_to_polylines_min(pts, np.zeros((0, 4, 2)), False)).all()
    assert np.isinf(nearest_vectors(pts, np.zeros((0, 4, 2)), True)).all()
    assert point_to_polyline_mean(np.zeros((0, 5, 2)), np.zeros((2, 4, 2)), False).shape == (0, 2)


def test_hand_computed_distances() -> None:
    square = np.array([[[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]])
    points = np.array([[[2.0, 1.0], [5.0, 2.0], [2.0, 5.0]]])
    # open: the left side is no segment, so (2, 5) is 1 m from the top; closed: the same
    np.testing.assert_allclose(point_to_polyline_mean(points, square, True), [[(1.0 + 1.0 + 1.0) / 3]])
    left = np.array([[-1.0, 2.0]])
    np.testing.assert_allclose(point_to_polylines_min(left, square, False), [math.hypot(1, 2)])
    np.testing.assert_allclose(point_to_polylines_min(left, square, True), [1.0])
    np.testing.assert_allclose(nearest_vectors(np.array([[5.0, 2.0]]), square, False), [[-1.0, 0.0]])


@settings(max_examples=100, deadline=None)
@given(stacks((1, 4), (1, 6)), stacks((1, 4), (2, 6)))
def test_float32_point_segment_distances_are_within_centimetres_of_brute_force(points: np.ndarray,
                                                                               lines: np.ndarray) -> None:
    k = min(len(points), len(lines))
    got = point_segment_distances(points[:k], lines[:k])
    assert got.dtype == np.float64
    want = [[_brute_nearest(p, lines[i], False)[0] for p in points[i]] for i in range(k)]
    np.testing.assert_allclose(got, want, atol=1e-3)


# ---------------------------------------------------------------- the box-pruned index


@settings(max_examples=100, deadline=None)
@given(stacks((1, 1), (1, 12)), stacks((1, 4), (2, 14)), st.booleans(), st.floats(0.5, 30.0))
def test_the_pruned_index_finds_what_measuring_every_segment_finds(points: np.ndarray, lines: np.ndarray,
                                                                   closed: bool, radius: float) -> None:
    pts = points[0]
    index = SegmentIndex.of(lines, closed)
    x, y = pts[:, 0].copy(), pts[:, 1].copy()
    point, line = np.nonzero(points_near_boxes(x[:, None], y[:, None], index.boxes[None], radius))
    ox, oy, found = index.nearest(x, y, point, line, radius)
    full = nearest_vectors(pts, lines, closed)
    close = np.hypot(*full.T) < radius
    # every point with a segment within the radius is found, with the very same vector
    assert found[close].all()
    np.testing.assert_array_equal(np.stack([ox, oy], axis=1)[close], full[close])


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, (5, 4), elements=coords), arrays(np.float64, (4, 4), elements=coords),
       st.floats(0.0, 20.0))
def test_box_prefilter_keeps_every_pair_within_the_radius(a: np.ndarray, b: np.ndarray,
                                                          radius: float) -> None:
    boxes_a = np.concatenate([np.minimum(a[:, :2], a[:, 2:]), np.maximum(a[:, :2], a[:, 2:])], axis=1)
    boxes_b = np.concatenate([np.minimum(b[:, :2], b[:, 2:]), np.maximum(b[:, :2], b[:, 2:])], axis=1)
    near = boxes_near(boxes_a, boxes_b, radius)
    for i, p in enumerate(boxes_a):
        for j, q in enumerate(boxes_b):
            gap_x = max(p[0] - q[2], q[0] - p[2], 0.0)
            gap_y = max(p[1] - q[3], q[1] - p[3], 0.0)
            if math.hypot(gap_x, gap_y) <= radius:
                assert near[i, j]
            if max(gap_x, gap_y) > radius * 1.001 + 1e-6:
                assert not near[i, j]
