"""Steps 4d and 4e of the updater in one compiled pass: the kernel against its numpy reference
(bit for bit), and against the rule as ``publication.explained`` states it, item by item."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.geometry.kernels import warm_up
from egcvmap_stream.geometry.row_kernels import (
    ADDED,
    FRAGMENT,
    HELD,
    MERGED,
    REMOVED,
    UNCHANGED,
    explained_in_order_compiled,
    explained_in_order_reference,
)
from egcvmap_stream.geometry.segments import polyline_segments
from egcvmap_stream.updater.identity import RINGS, ResampleCache
from egcvmap_stream.updater.publication import PublicationConfig, explained

N = 6  # points per row
CLASSES = (ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE, ElementClass.CROSSWALK)
grid = st.integers(-4, 4).map(float)  # coarse coordinates: exact ties between rows are common
coords = st.one_of(grid, st.floats(-6.0, 6.0, allow_nan=False, width=64))


Scene = tuple[np.ndarray, list[int], list[int], list[int], list[bool], int, list[bool]]


@st.composite
def scenes(draw: st.DrawFn) -> Scene:
    """A table of rows, their classes, the rows kept so far, the items in order, which of them are
    previous elements (the first ones), and each item's gate."""
    rows = draw(st.integers(1, 7))
    table = draw(arrays(np.float64, (rows, N, 2), elements=coords))
    classes = draw(st.lists(st.integers(0, 2), min_size=rows, max_size=rows))
    kept = draw(st.lists(st.integers(0, rows - 1), max_size=4))
    items = draw(st.lists(st.integers(0, rows - 1), max_size=6))
    previous = draw(st.integers(0, len(items)))
    gates = draw(st.lists(st.booleans(), min_size=len(items), max_size=len(items)))
    return table, classes, kept, items, gates, previous, [CLASSES[c] in RINGS for c in classes]


def _arguments(table: np.ndarray, classes: list[int], kept: list[int], items: list[int], gates: list[bool],
               previous: int, ring: list[bool], radius: float, share: float,
               merge_share: float | None = None, candidate_radius: float | None = None) -> tuple[object, ...]:
    def index(values: list[int]) -> np.ndarray:
        return np.array(values, dtype=np.intp)

    px, py = np.ascontiguousarray(table[..., 0]), np.ascontiguousarray(table[..., 1])
    return (px, py, polyline_segments(table, False), polyline_segments(table, True), index(kept),
            index([classes[r] for r in kept]), index(items), index([classes[r] for r in items]),
            np.array([ring[r] for r in items], dtype=bool), np.arange(len(items)) >= previous,
            np.array(gates, dtype=bool), radius, radius if candidate_radius is None else candidate_radius,
            share, share if merge_share is None else merge_share)


def test_warm_up_compiles_the_sequence() -> None:
    warm_up()
    assert explained_in_order_compiled.signatures


@settings(max_examples=200, deadline=None)
@given(scenes(), st.floats(0.05, 4.0), st.sampled_from([0.3, 0.5, 1.0, 1.0 / 6.0]),
       st.sampled_from([0.3, 0.8, 1.0, 0.5]), st.sampled_from([1.0, 2.0, 0.5]))
def test_the_kernel_is_its_reference_bit_for_bit(
        scene: Scene, radius: float, share: float, merge_share: float, widen: float) -> None:
    table, classes, kept, items, gates, previous, ring = scene
    args = _arguments(table, classes, kept, items, gates, previous, ring, radius, share, merge_share,
                      radius * widen)
    np.testing.assert_array_equal(explained_in_order_compiled(*args), explained_in_order_reference(*args),
                                  strict=True)


@settings(max_examples=100, deadline=None)
@given(scenes(), st.floats(0.05, 4.0), st.sampled_from([0.3, 0.5, 1.0 / 6.0]), st.sampled_from([0.5, 0.8]),
       st.sampled_from([1.0, 2.0]))
def test_each_item_is_what_explained_decides_after_the_items_before_it(
        scene: Scene, radius: float, share: float, merge_share: float, widen: float) -> None:
    points, classes, kept, items, gates, previous, ring = scene
    # Elements of those points, resampled into one table as the updater measures them.
    elements = [MapElement(CLASSES[c], points[r]) for r, c in enumerate(classes)]
    cache = ResampleCache()
    rows = cache.rows(elements, N).tolist()
    table = cache.table(N)
    # a candidate is a fragment at share within the candidates' radius
    config = PublicationConfig(explain_distance_m=radius * widen, explain_share=share)
    # a previous element merges at merge_share: what ``explained`` decides at that share
    merging = PublicationConfig(explain_distance_m=radius, explain_share=merge_share)
    codes = explained_in_order_compiled(*_arguments(
        table, [classes[rows.index(r)] for r in range(len(table))], [rows[r] for r in kept],
        [rows[r] for r in items], gates, previous, [ring[rows.index(r)] for r in range(len(table))], radius,
        share, merge_share, radius * widen)).tolist()
    so_far = [elements[r] for r in kept]
    for k, (row, gate, code) in enumerate(zip(items, gates, codes, strict=True)):
        candidate = k >= previous
        if not candidate and not gate:
            assert code == REMOVED
            continue
        if explained(elements[row], so_far, config if candidate else merging, N, cache):
            assert code == (FRAGMENT if candidate else MERGED)
        elif candidate and not gate:
            assert code == HELD
        else:
            assert code == (ADDED if candidate else UNCHANGED)
            so_far.append(elements[row])


def test_a_line_along_a_kept_one_is_merged_and_a_parallel_one_far_away_is_kept() -> None:
    # Three dividers along y = 0, y = 0.5 and y = 3 (hand-picked): with the first kept, the
    # second lies within 1 m of it on every point (merged); the third on none (unchanged, kept);
    # a candidate along y = 3 is then a fragment of the third, a stop line there a new element.
    x = np.linspace(0.0, 10.0, N)
    table = np.stack([np.stack([x, np.full(N, y)], axis=1) for y in (0.0, 0.5, 3.0, 3.2, 3.0)])
    classes = [0, 0, 0, 0, 1]
    ring = [False] * 5
    args = _arguments(table, classes, [0], [1, 2, 3, 4], [True, True, True, True], 2, ring, 1.0, 0.3)
    assert explained_in_order_compiled(*args).tolist() == [MERGED, UNCHANGED, FRAGMENT, ADDED]


def test_a_published_line_partly_along_a_kept_one_stays_unless_the_kept_one_covers_it() -> None:
    # Hand-made: the kept divider runs x 0..10 on y = 0 (N points); published divider A runs
    # x 5..15 on y = 0.2, so 3 of its 6 points (x 5, 7, 9) lie within 1 m of the kept one: a
    # share of 1/2. Divider B runs x 1..9 on y = 0.4: all 6 of its points within 1 m (share 1).
    # At merge_share 0.8, A stays (UNCHANGED, kept) and B merges; at 0.5 both merge. A fused
    # candidate like A is a fragment at explain_share 0.3 either way.
    table = np.stack([
        np.stack([np.linspace(0.0, 10.0, N), np.zeros(N)], axis=1),
        np.stack([np.linspace(5.0, 15.0, N), np.full(N, 0.2)], axis=1),
        np.stack([np.linspace(1.0, 9.0, N), np.full(N, 0.4)], axis=1),
        np.stack([np.linspace(5.0, 15.0, N), np.full(N, -0.2)], axis=1),
    ])
    classes, ring = [0, 0, 0, 0], [False] * 4
    strict = _arguments(table, classes, [0], [1, 2, 3], [True, True, True], 2, ring, 1.0, 0.3, 0.8)
    assert explained_in_order_compiled(*strict).tolist() == [UNCHANGED, MERGED, FRAGMENT]
    loose = _arguments(table, classes, [0], [1, 2, 3], [True, True, True], 2, ring, 1.0, 0.3, 0.5)
    assert explained_in_order_compiled(*loose).tolist() == [MERGED, MERGED, FRAGMENT]
    assert explained_in_order_reference(*strict).tolist() == [UNCHANGED, MERGED, FRAGMENT]


@pytest.mark.parametrize("seed", range(20))
def test_a_tile_of_far_and_near_rows_is_the_reference_s(seed: int) -> None:
    """Many rows of 20 points over 200 m, most far from each item (and skipped), some along it."""
    rng = np.random.default_rng(seed)
    rows = 40
    start = rng.uniform(0.0, 200.0, (rows, 1, 2))
    table = start + np.cumsum(rng.normal(0.0, 2.0, (rows, 20, 2)), axis=1)
    near = rng.random(rows) < 0.3  # a copy of another row, moved a little
    table[near] = table[rng.integers(0, rows, near.sum())] + rng.normal(0.0, 0.5, (near.sum(), 1, 2))
    classes = rng.integers(0, 3, rows).tolist()
    kept = rng.choice(rows, 15, replace=False).tolist()
    items = rng.choice(rows, 20).tolist()
    radius = float(rng.choice([0.5, 1.0, 3.0]))
    args = _arguments(table, classes, kept, items, [bool(g) for g in rng.random(20) < 0.7], 8,
                      [CLASSES[c] in RINGS for c in classes], radius, 0.3, 0.8, 2.0 * radius)
    got, want = explained_in_order_compiled(*args), explained_in_order_reference(*args)
    np.testing.assert_array_equal(got, want, strict=True)


def test_a_parallel_candidate_is_a_fragment_within_the_candidates_radius_alone() -> None:
    # Hand-made: a kept divider on y = 0 (x 0..10) and a fused candidate on y = 1.5 along it: no
    # point within 1 m (explain radius), every point within 2 m. A published line on y = 1.5 is
    # a previous element: it merges only within the previous elements' radius, so it stays.
    x = np.linspace(0.0, 10.0, N)
    table = np.stack([np.stack([x, np.full(N, y)], axis=1) for y in (0.0, 1.5, 1.5)])
    classes, ring = [0, 0, 0], [False] * 3
    narrow = _arguments(table, classes, [0], [1, 2], [True, True], 1, ring, 1.0, 0.3, 0.8, 1.0)
    assert explained_in_order_compiled(*narrow).tolist() == [UNCHANGED, FRAGMENT]  # along the kept y = 1.5
    table = np.stack([np.stack([x, np.full(N, y)], axis=1) for y in (0.0, 1.5)])
    alone = _arguments(table, [0, 0], [0], [1], [True], 0, [False] * 2, 1.0, 0.3, 0.8, 1.0)
    assert explained_in_order_compiled(*alone).tolist() == [ADDED]
    wide = _arguments(table, [0, 0], [0], [1], [True], 0, [False] * 2, 1.0, 0.3, 0.8, 2.0)
    assert explained_in_order_compiled(*wide).tolist() == [FRAGMENT]
    assert explained_in_order_reference(*wide).tolist() == [FRAGMENT]
    previous = _arguments(table, [0, 0], [0], [1], [True], 1, [False] * 2, 1.0, 0.3, 0.8, 2.0)
    assert explained_in_order_compiled(*previous).tolist() == [UNCHANGED]
