"""Rows of points against indexed lines: the compiled kernels against their numpy references
(bit for bit), and the whole-tile measurements against measuring one element at a time."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.geometry.boxes import bounding_boxes, box_pairs, boxes_within, radius_gap
from egcvmap_stream.geometry.count_kernels import (
    grouped_near_counts_reference,
    grouped_near_shares_compiled,
    grouped_near_shares_reference,
)
from egcvmap_stream.geometry.kernels import warm_up
from egcvmap_stream.geometry.points import (
    DUPLICATE_EPS,
    dedupe_consecutive,
    dedupe_consecutive_flat,
    gather_runs,
    split_rows,
)
from egcvmap_stream.geometry.resampling import resample
from egcvmap_stream.geometry.row_kernels import (
    box_pairs_compiled,
    box_pairs_reference,
    grouped_distances_compiled,
    grouped_distances_reference,
    masked_median_compiled,
    masked_median_reference,
    near_count_compiled,
    near_count_reference,
    nearest_rows_compiled,
    nearest_rows_reference,
    resample_rows,
    resample_rows_compiled,
    resample_rows_reference,
    shift_votes_compiled,
    shift_votes_reference,
)
from egcvmap_stream.geometry.segments import (
    SegmentIndex,
    count_near,
    displaced_points,
    displaced_rows,
    indexed_distances,
    indexed_nearest_vectors,
    point_to_polyline_mean,
    point_to_polylines_min,
    polyline_segments,
)
from egcvmap_stream.geometry.shift_kernels import shift_rows_compiled, shift_rows_reference
from egcvmap_stream.updater.hashing import quantise_points_m, quantise_score
from egcvmap_stream.updater.identity import ResampleCache, resampled_stack
from egcvmap_stream.updater.inputs import quantise_fused
from egcvmap_stream.updater.tolerance import displacement, displacements

coords = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False, width=64)
grid = st.integers(-6, 6).map(float)  # coarse coordinates: exact ties are common
values = st.one_of(coords, grid)


def stacks(count: tuple[int, int], points: tuple[int, int]) -> st.SearchStrategy[np.ndarray]:
    return st.tuples(st.integers(*count), st.integers(*points)).flatmap(
        lambda shape: arrays(np.float64, (*shape, 2), elements=values))


def _xy(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(points[..., 0]), np.ascontiguousarray(points[..., 1])


def _tangents(points: np.ndarray) -> np.ndarray:
    tangent = np.gradient(points, axis=-2)
    return tangent / np.maximum(np.hypot(tangent[..., 0], tangent[..., 1]), 1e-12)[..., None]


def test_warm_up_compiles_the_row_kernels() -> None:
    warm_up()
    for kernel in (nearest_rows_compiled, near_count_compiled, shift_votes_compiled, masked_median_compiled,
                   box_pairs_compiled, resample_rows_compiled, grouped_distances_compiled):
        assert kernel.signatures, kernel


@settings(max_examples=150, deadline=None)
@given(stacks((1, 6), (1, 8)), stacks((1, 5), (2, 7)), st.booleans())
def test_nearest_rows_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray,
                                                          closed: bool) -> None:
    line_of = np.array([k * 7 % len(lines) for k in range(len(points))], dtype=np.intp)
    args = (*_xy(points), *polyline_segments(lines, closed), line_of)
    np.testing.assert_array_equal(nearest_rows_compiled(*args), nearest_rows_reference(*args), strict=True)


@settings(max_examples=150, deadline=None)
@given(stacks((1, 1), (1, 9)), stacks((1, 5), (2, 7)), st.booleans(), st.floats(0.1, 20.0),
       st.lists(st.integers(0, 4), max_size=5))
def test_near_count_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray, closed: bool,
                                                        radius: float, picked: list[int]) -> None:
    chosen = np.array([k % len(lines) for k in picked], dtype=np.intp)
    args = (*_xy(points[0]), *polyline_segments(lines, closed), chosen, radius)
    assert near_count_compiled(*args) == near_count_reference(*args)


@settings(max_examples=150, deadline=None)
@given(stacks((1, 4), (2, 9)), stacks((1, 6), (2, 7)), st.booleans(), st.floats(0.1, 5.0),
       st.floats(1.0, 4.0), st.data())
def test_shift_votes_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray, closed: bool,
                                                         near: float, factor: float,
                                                         data: st.DataObject) -> None:
    first = np.array([data.draw(st.integers(0, len(lines))) for _ in points], dtype=np.intp)
    last = np.array([data.draw(st.integers(int(a), len(lines))) for a in first], dtype=np.intp)
    tangent = _tangents(points)
    args = (*_xy(points), *_xy(tangent), bounding_boxes(points), first, last, bounding_boxes(lines),
            radius_gap(near * factor), *polyline_segments(lines, closed), near, near * factor)
    for got, want in zip(shift_votes_compiled(*args), shift_votes_reference(*args), strict=True):
        np.testing.assert_array_equal(got, want, strict=True)


def _grouped_case(points: np.ndarray, lines: np.ndarray, closed: bool, radius: float,
                  data: st.DataObject) -> tuple[tuple[object, ...], np.ndarray, np.ndarray]:
    first = np.array([data.draw(st.integers(0, len(lines))) for _ in points], dtype=np.intp)
    last = np.array([data.draw(st.integers(int(a), len(lines))) for a in first], dtype=np.intp)
    index = SegmentIndex.of(lines, closed)
    args = (*_xy(points), bounding_boxes(points), first, last, index.boxes, index.units, index.unit_boxes,
            radius_gap(radius), index.sx, index.sy, index.vx, index.vy, index.den)
    return args, first, last


@settings(max_examples=150, deadline=None)
@given(stacks((1, 5), (1, 9)), stacks((1, 6), (2, 13)), st.booleans(), st.floats(0.1, 8.0), st.data())
def test_grouped_distances_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray,
                                                               closed: bool, radius: float,
                                                               data: st.DataObject) -> None:
    args, _, _ = _grouped_case(points, lines, closed, radius, data)
    np.testing.assert_array_equal(grouped_distances_compiled(*args), grouped_distances_reference(*args),
                                  strict=True)


@settings(max_examples=150, deadline=None)
@given(stacks((1, 5), (1, 9)), stacks((1, 6), (2, 13)), st.booleans(), st.floats(0.1, 8.0), st.data())
def test_grouped_near_shares_kernel_is_its_reference(points: np.ndarray, lines: np.ndarray, closed: bool,
                                                    radius: float, data: st.DataObject) -> None:
    """Some points not taken; one to three radii up to the box gap's, distances exactly at them;
    the answers against the counts of every distance."""
    args, _, _ = _grouped_case(points, lines, closed, radius, data)
    size = points.shape[0] * points.shape[1]
    flags = data.draw(st.lists(st.booleans(), min_size=size, max_size=size))
    taken = np.array(flags, dtype=bool).reshape(points.shape[:2])
    distances = grouped_distances_compiled(*args)
    finite = distances[np.isfinite(distances) & (distances <= radius)]
    picks = data.draw(st.lists(st.floats(0.01, 1.0), min_size=1, max_size=3))
    radii = np.array([radius * f for f in picks] + finite[:1].tolist())  # one radius on a distance
    x, y, *rest = args
    want = grouped_near_counts_reference(x, y, taken, radii, *rest)
    assert np.array_equal(want, np.add.reduce(taken[None] & (distances[None] < radii[:, None, None]), axis=2))
    share = data.draw(st.sampled_from([0.05, 0.3, 1 / 3, 0.5, 0.7, 1.0]))
    answers = grouped_near_shares_compiled(x, y, taken, radii, share, *rest)
    looked = np.maximum(taken.sum(axis=1), 1)
    assert answers.dtype == np.bool_ and np.array_equal(answers, want / looked >= share)
    assert np.array_equal(answers, grouped_near_shares_reference(x, y, taken, radii, share, *rest))


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(2, 40), st.booleans(),
       st.floats(0.05, 1.5), st.floats(0.0, 1.0))
def test_grouped_near_shares_on_rows_that_run_along_the_lines_is_its_reference(
        seed: int, n_lines: int, n_points: int, closed: bool, noise: float, crossing: float) -> None:
    """Rows as an observed element's are: points along one of the lines (its segments' ends, so
    distances tie), scattered off it, some jumping to another line or far away; the search that
    starts where the previous point's ended, and the row that stops once settled, must answer
    what counting every distance answers."""
    rng = np.random.default_rng(seed)
    turns = rng.normal(scale=0.6, size=(n_lines, 12)).cumsum(axis=1)
    steps = rng.uniform(0.5, 4.0, size=(n_lines, 12, 1)) * np.stack([np.cos(turns), np.sin(turns)], axis=2)
    lines = rng.uniform(-10.0, 10.0, size=(n_lines, 1, 2)) + steps.cumsum(axis=1)
    n_rows = 2 * n_lines
    along = rng.integers(0, n_lines, size=n_rows)
    where = rng.uniform(0.0, 11.0, size=n_rows)[:, None] + np.linspace(0.0, rng.uniform(0.5, 8.0), n_points)
    points = np.empty((n_rows, n_points, 2))
    for g in range(n_rows):
        k = np.minimum(where[g].astype(int), 10)
        t = (where[g] - k)[:, None]
        line = lines[along[g]]
        points[g] = line[k] + t * (line[k + 1] - line[k])
    points += rng.normal(scale=noise, size=points.shape)
    jumps = rng.random((n_rows, n_points)) < 0.2 * crossing
    points[jumps] = lines[rng.integers(0, n_lines, size=jumps.sum()), rng.integers(0, 12, size=jumps.sum())]
    points[rng.random((n_rows, n_points)) < 0.1 * crossing] += 30.0
    first = np.zeros(n_rows, dtype=np.intp)
    last = np.full(n_rows, n_lines, dtype=np.intp)
    radii = np.array([0.3, 1.0, 2.0])
    index = SegmentIndex.of(lines, closed)
    taken = rng.random((n_rows, n_points)) < 0.9
    args = (*_xy(points), taken, radii, bounding_boxes(points), first, last, index.boxes, index.units,
            index.unit_boxes, radius_gap(2.0), index.sx, index.sy, index.vx, index.vy, index.den)
    got = grouped_near_counts_reference(*args)
    assert got[0].sum() > 0 or noise > 0.3  # points close enough to stop a search (and so the hint)
    looked = np.maximum(taken.sum(axis=1), 1)
    for share in (0.1, 0.3, 0.5, 0.9, 1.0):  # rows settled early both ways, and some never
        answers = grouped_near_shares_compiled(*args[:4], share, *args[4:])
        assert np.array_equal(answers, got / looked >= share)


def test_grouped_near_shares_by_hand() -> None:
    """One line along y = 0; a row of ten points at heights 0.2, 0.2, 0.2, then 3, and a row
    whose box is far from the line. With share 0.3 the first row needs three of its ten
    points within a radius: within 0.5 it has exactly three (yes), within 0.1 none (no); the
    far row none; a row whose points are not taken has no count and answers no."""
    lines = np.array([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]])
    index = SegmentIndex.of(lines, False)
    points = np.zeros((3, 10, 2))
    points[:, :, 0] = np.linspace(0.5, 9.5, 10)
    points[0, :, 1] = [0.2, 0.2, 0.2] + [3.0] * 7
    points[1, :, 1] = 40.0
    taken = np.ones((3, 10), dtype=bool)
    taken[2] = False
    first, last = np.zeros(3, dtype=np.intp), np.ones(3, dtype=np.intp)
    radii = np.array([0.5, 0.1])
    rest = (bounding_boxes(points), first, last, index.boxes, index.units, index.unit_boxes, radius_gap(0.5),
            index.sx, index.sy, index.vx, index.vy, index.den)
    answers = grouped_near_shares_compiled(*_xy(points), taken, radii, 0.3, *rest)
    assert answers.tolist() == [[True, False, False], [False, False, False]]
    answers = grouped_near_shares_compiled(*_xy(points), taken, radii, 0.31, *rest)
    assert answers.tolist() == [[False, False, False], [False, False, False]]  # 3 / 10 < 0.31


@settings(max_examples=100, deadline=None)
@given(stacks((1, 5), (1, 9)), stacks((1, 6), (2, 13)), st.booleans(), st.floats(0.1, 8.0), st.data())
def test_grouped_distances_within_the_radius_are_those_to_the_nearest_of_the_row_s_lines(
        points: np.ndarray, lines: np.ndarray, closed: bool, radius: float, data: st.DataObject) -> None:
    """Brute force: each row's points against all of its own lines, every segment measured."""
    args, first, last = _grouped_case(points, lines, closed, radius, data)
    got = grouped_distances_compiled(*args)
    for g in range(len(points)):
        want = point_to_polylines_min(points[g], lines[first[g]:last[g]], closed)
        close = want < radius
        np.testing.assert_array_equal(got[g][close], want[close], strict=True)
        assert (got[g][~close] >= radius).all()


@settings(max_examples=200, deadline=None)
@given(stacks((1, 5), (1, 12)), st.data())
def test_masked_median_kernel_is_numpys_median_bit_for_bit(values: np.ndarray, data: st.DataObject) -> None:
    mask = np.array(data.draw(st.lists(st.booleans(), min_size=values.size // 2, max_size=values.size // 2)),
                    dtype=bool).reshape(values.shape[:2])
    np.testing.assert_array_equal(masked_median_compiled(values, mask), masked_median_reference(values, mask),
                                  strict=True)


def test_masked_median_of_hand_picked_values() -> None:
    values = np.array([[[3.0, 0.0], [1.0, 5.0], [2.0, 1.0], [9.0, 9.0]]])
    assert masked_median_compiled(values, np.array([[True, True, True, False]])).tolist() == [[2.0, 1.0]]
    assert masked_median_compiled(values, np.array([[True, True, False, False]])).tolist() == [[2.0, 2.5]]
    assert np.isnan(masked_median_compiled(values, np.zeros((1, 4), dtype=bool))).all()


@settings(max_examples=100, deadline=None)
@given(stacks((1, 4), (2, 9)), stacks((1, 6), (2, 7)), st.booleans(), st.floats(0.1, 5.0),
       st.floats(1.0, 4.0), st.data())
def test_displaced_rows_are_displaced_points_of_each_row(points: np.ndarray, lines: np.ndarray, closed: bool,
                                                         near: float, factor: float,
                                                         data: st.DataObject) -> None:
    """Each row, moved by its offset, against its own lines, far boxes skipped, is ``displaced_points``
    of all of them with the unmoved row's tangents (a ring's: next minus previous point)."""
    tangent = _ring_tangents(points) if closed else _tangents(points)
    offsets = np.array(data.draw(st.lists(st.tuples(grid, grid), min_size=len(points), max_size=len(points))))
    first = np.zeros(len(points), dtype=np.intp)
    last = np.full(len(points), len(lines), dtype=np.intp)
    got = displaced_rows(points, offsets, first, last, lines, closed, near, near * factor)
    for g in range(len(points)):
        want = displaced_points(points[g] - offsets[g], tangent[g], lines, closed, near, near * factor)
        for a, b in zip((x[g] for x in got), want, strict=True):
            np.testing.assert_array_equal(a, b, strict=True)


def _ring_tangents(points: np.ndarray) -> np.ndarray:
    tangent = np.roll(points, -1, axis=-2) - np.roll(points, 1, axis=-2)
    return tangent / np.maximum(np.hypot(tangent[..., 0], tangent[..., 1]), 1e-12)[..., None]


@settings(max_examples=150, deadline=None)
@given(stacks((1, 4), (2, 9)), stacks((1, 6), (2, 7)), st.booleans(), st.floats(0.1, 5.0),
       st.floats(1.0, 4.0), st.data())
def test_shift_rows_kernel_is_its_reference_bit_for_bit(points: np.ndarray, lines: np.ndarray, closed: bool,
                                                        near: float, factor: float,
                                                        data: st.DataObject) -> None:
    first = np.array([data.draw(st.integers(0, len(lines))) for _ in points], dtype=np.intp)
    last = np.array([data.draw(st.integers(int(a), len(lines))) for a in first], dtype=np.intp)
    offsets = np.array(data.draw(st.lists(st.tuples(values, values), min_size=len(points),
                                          max_size=len(points))))
    args = (points, offsets, lines, closed, first, last, radius_gap(near * factor), near, near * factor)
    for got, want in zip(shift_rows_compiled(*args), shift_rows_reference(*args), strict=True):
        np.testing.assert_array_equal(got, want, strict=True)


def test_rows_of_one_point_have_no_tangent() -> None:
    index = np.zeros(1, dtype=np.intp)
    with pytest.raises(ValueError, match="at least 2 points"):
        displaced_rows(np.zeros((1, 1, 2)), np.zeros((1, 2)), index, index + 1, np.zeros((1, 2, 2)), False,
                       1.0, 2.0)


@settings(max_examples=100, deadline=None)
@given(stacks((1, 5), (2, 8)), stacks((1, 5), (2, 8)), st.booleans(), st.floats(0.1, 20.0))
def test_indexed_measurements_are_the_one_by_one_ones(points: np.ndarray, lines: np.ndarray, closed: bool,
                                                      radius: float) -> None:
    segments = polyline_segments(lines, closed)
    line_of = np.array([k % len(lines) for k in range(len(points))], dtype=np.intp)
    dist = indexed_distances(points, segments, line_of).mean(axis=1)
    vectors = indexed_nearest_vectors(points, segments, line_of)
    for k, b in enumerate(line_of.tolist()):
        assert dist[k] == point_to_polyline_mean(points[k:k + 1], lines[b:b + 1], closed)[0, 0]
        one = point_to_polylines_min(points[k], lines[b:b + 1], closed)
        np.testing.assert_array_equal(np.hypot(vectors[k, :, 0], vectors[k, :, 1]), one, strict=True)
    near = (point_to_polylines_min(points[0], lines, closed) < radius).sum()
    assert count_near(points[0], segments, np.arange(len(lines)), radius) == near


def _element(rng: np.random.Generator, cls: ElementClass) -> MapElement:
    start = rng.uniform(-40.0, 40.0, 2)
    if cls.is_closed:
        square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]])
        corners = square @ np.diag(rng.uniform(0.5, 2.0, 2))
        return MapElement(cls, start + corners + rng.normal(0.0, 0.05, (4, 2)))
    steps = np.cumsum(rng.normal([1.0, 0.0], [0.3, 0.4], (int(rng.integers(2, 12)), 2)), axis=0)
    return MapElement(cls, start + 3.0 * steps)


def test_displacements_of_many_pairs_are_each_pairs_displacement() -> None:
    rng = np.random.default_rng(5)
    classes = [ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE, ElementClass.CROSSWALK]
    a = [_element(rng, classes[k % 3]) for k in range(60)]
    b = [e.with_points(e.points + rng.normal(0.0, 0.4, e.points.shape)) if k % 4 else _element(rng, e.cls)
         for k, e in enumerate(a)]
    cache = ResampleCache()
    got = displacements(a, b, 20, cache)
    assert got == [displacement(x, y, 20) for x, y in zip(a, b, strict=True)]
    rings = [g for g, e in zip(got, a, strict=True) if e.cls.is_closed]
    lines = [g for g, e in zip(got, a, strict=True) if not e.cls.is_closed]
    assert rings and lines and all(g[1] >= 0 and g[2] >= 0 for g in got)
    assert any(g[1] > 0 for g in rings) and any(g[1] > 0 for g in lines)  # both grow and shrink
    # the cache's rows are the elements resampled one by one
    np.testing.assert_array_equal(cache.stack(a, 20), resampled_stack(a, 20), strict=True)
    renamed = cache.alias(MapElement(a[3].cls, a[3].points, 0.5, "x"), a[3])
    assert cache.rows([renamed], 20).tolist() == cache.rows([a[3]], 20).tolist()


@settings(max_examples=150, deadline=None)
@given(st.lists(arrays(np.float64, st.tuples(st.integers(0, 6), st.just(2)), elements=grid), max_size=6))
def test_flat_deduplication_is_each_lines_deduplication(lines: list[np.ndarray]) -> None:
    sizes = np.array([len(p) for p in lines], dtype=np.int64)
    flat = np.concatenate(lines) if lines else np.zeros((0, 2))
    kept, counts = dedupe_consecutive_flat(flat, sizes)
    for got, line in zip(split_rows(kept, counts), lines, strict=True):
        np.testing.assert_array_equal(got, dedupe_consecutive(line), strict=True)


@settings(max_examples=150, deadline=None)
@given(st.lists(arrays(np.float64, st.tuples(st.integers(0, 6), st.just(2)), elements=grid), max_size=6),
       st.lists(st.booleans(), min_size=6, max_size=6))
def test_flat_deduplication_of_some_lines_leaves_the_others_as_they_are(
    lines: list[np.ndarray], only: list[bool]
) -> None:
    sizes = np.array([len(p) for p in lines], dtype=np.int64)
    flat = np.concatenate(lines) if lines else np.zeros((0, 2))
    kept, counts = dedupe_consecutive_flat(flat, sizes, np.array(only[: len(lines)], dtype=bool))
    for got, line, dedupe in zip(split_rows(kept, counts), lines, only, strict=False):
        np.testing.assert_array_equal(got, dedupe_consecutive(line) if dedupe else line, strict=True)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 9), st.integers(0, 4), st.booleans()), max_size=8))
def test_gathered_runs_are_the_slices_one_after_another(runs: list[tuple[int, int, bool]]) -> None:
    rows = np.arange(26, dtype=np.float64).reshape(13, 2)
    begin = np.array([b for b, _, _ in runs], dtype=np.int64)
    sizes = np.array([n for _, n, _ in runs], dtype=np.int64)
    reverse = np.array([r for _, _, r in runs], dtype=bool)
    expected = [rows[b : b + n][::-1] if r else rows[b : b + n] for b, n, r in runs]
    for backwards in (reverse, None):
        got, start = gather_runs(rows, begin, sizes, backwards)
        assert start.tolist() == np.cumsum([0, *sizes.tolist()]).tolist()
        want = expected if backwards is not None else [rows[b : b + n] for b, n, _ in runs]
        for piece, ref in zip(split_rows(got, sizes), want, strict=True):
            np.testing.assert_array_equal(piece, ref, strict=True)


def test_quantising_a_fused_map_at_once_is_quantising_each_element() -> None:
    rng = np.random.default_rng(11)
    classes = [ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE, ElementClass.CROSSWALK]
    fused = []
    for k in range(80):
        e = _element(rng, classes[k % 3])
        pts = np.repeat(e.points, rng.integers(1, 3, len(e.points)), axis=0)  # duplicates to drop
        pts = np.round(pts, int(rng.integers(0, 4))) if k % 5 == 0 else pts  # some collapse to a point
        fused.append(MapElement(e.cls, pts, float(rng.uniform()) if k % 2 else None, "id", k))
    want = []
    for e in fused:
        q = dedupe_consecutive(quantise_points_m(e.points), e.cls.is_closed)
        if len(q) >= e.cls.min_points:
            want.append(MapElement(e.cls, q, quantise_score(e.score), None, e.support))
    got = quantise_fused(fused)
    assert len(got) == len(want) and all(a.same_as(b) for a, b in zip(got, want, strict=True))


@settings(max_examples=150, deadline=None)
@given(stacks((0, 6), (1, 4)), stacks((0, 8), (1, 4)), st.floats(0.0, 3.0), st.data())
def test_box_pairs_kernel_is_its_reference_and_the_box_filter(a: np.ndarray, b: np.ndarray, gap: float,
                                                              data: st.DataObject) -> None:
    boxes, others = bounding_boxes(a), bounding_boxes(b)
    first = np.array([data.draw(st.integers(0, len(b))) for _ in a], dtype=np.intp)
    last = np.array([data.draw(st.integers(int(f), len(b))) for f in first], dtype=np.intp)
    for got, want in zip(box_pairs_compiled(boxes, first, last, others, gap),
                         box_pairs_reference(boxes, first, last, others, gap), strict=True):
        np.testing.assert_array_equal(got, want, strict=True)
    rows, cols = box_pairs(boxes, others, gap)  # every pair: the (A, B) filter's pairs
    want_rows, want_cols = np.nonzero(boxes_within(boxes, others, gap))
    assert rows.tolist() == want_rows.tolist() and cols.tolist() == want_cols.tolist()


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(arrays(np.float64, st.tuples(st.integers(1, 9), st.just(2)), elements=values),
                          st.booleans()), min_size=1, max_size=6),
       st.integers(1, 25))
def test_resample_rows_kernel_is_its_reference_and_resample_bit_for_bit(
        lines: list[tuple[np.ndarray, bool]], n: int) -> None:
    points = [p for p, _ in lines]
    closed = np.array([c for _, c in lines], dtype=np.bool_)
    sizes = np.array([len(p) for p in points], dtype=np.intp)
    first = np.cumsum(sizes) - sizes
    flat = np.concatenate(points)
    got, distinct = resample_rows_compiled(flat, first, sizes, closed, n, DUPLICATE_EPS)
    want, want_distinct = resample_rows_reference(flat, first, sizes, closed, n, DUPLICATE_EPS)
    assert np.array_equal(got, want) and np.array_equal(distinct, want_distinct)
    wrapped, _ = resample_rows(points, closed.tolist(), n)
    assert np.array_equal(wrapped, got)
    for k, (line, ring) in enumerate(lines):  # the independent oracle: one line at a time
        assert np.array_equal(got[k], resample(line, n, ring))
        assert distinct[k] == len(dedupe_consecutive(line, ring))


def test_resample_rows_of_hand_computed_lines() -> None:
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0], [0.0, 0.0]])  # closing point given
    line = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 0.0]])  # a duplicate first point
    out, distinct = resample_rows([square, line], [True, False], 4)
    assert np.array_equal(out[0], [[0, 0], [2, 0], [2, 2], [0, 2]])
    assert np.array_equal(out[1], [[0, 0], [1, 0], [2, 0], [3, 0]])
    assert distinct.tolist() == [4, 2]
