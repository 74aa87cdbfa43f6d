"""Decoding the model's predictions: duplicate lines are ranked below what they copy."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.model.inference import DUPLICATE_FACTOR, DUPLICATE_RADIUS_M, suppress_duplicates

DIV = ElementClass.LANE_DIVIDER


def _line(y: float, score: float, x0: float = -20.0, x1: float = 20.0, cls: ElementClass = DIV) -> MapElement:
    return MapElement(cls, np.array([[x0, y], [0.5 * (x0 + x1), y], [x1, y]]), score, None, 3)


def test_a_copy_of_a_better_scored_line_is_ranked_below_it() -> None:
    out = suppress_duplicates([_line(0.0, 0.9), _line(0.4, 0.8), _line(3.5, 0.7)])
    assert [e.score for e in out] == pytest.approx([0.9, 0.8 * DUPLICATE_FACTOR, 0.7])
    # geometry, class and support are untouched
    assert np.array_equal(out[1].points, _line(0.4, 0.8).points) and out[1].support == 3


def test_the_order_of_the_input_does_not_decide_which_one_is_the_copy() -> None:
    out = suppress_duplicates([_line(0.4, 0.8), _line(0.0, 0.9)])
    assert [e.score for e in out] == pytest.approx([0.8 * DUPLICATE_FACTOR, 0.9])


def test_a_piece_along_a_longer_line_is_a_copy_but_not_the_other_way_round() -> None:
    long, piece = _line(0.0, 0.6), _line(0.3, 0.9, x0=-5.0, x1=5.0)
    out = suppress_duplicates([long, piece])
    assert [e.score for e in out] == pytest.approx([0.6, 0.9])  # the long line is no copy of the piece
    out = suppress_duplicates([_line(0.0, 0.9), _line(0.3, 0.6, x0=-5.0, x1=5.0)])
    assert [e.score for e in out] == pytest.approx([0.9, 0.6 * DUPLICATE_FACTOR])


def test_lines_further_apart_than_the_radius_classes_and_crosswalks_are_left_alone() -> None:
    far = DUPLICATE_RADIUS_M + 0.2
    stop = _line(0.2, 0.5, -3.0, 3.0, ElementClass.STOP_LINE)
    ring = MapElement(ElementClass.CROSSWALK, np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]), 0.8)
    ring_copy = MapElement(ElementClass.CROSSWALK, ring.points + 0.1, 0.7)
    elements = [_line(0.0, 0.9), _line(far, 0.8), stop, ring, ring_copy]
    assert [e.score for e in suppress_duplicates(elements)] == [e.score for e in elements]


def test_a_copy_does_not_suppress_further_copies_a_kept_line_does() -> None:
    # b copies a; c lies within the radius of b only: b is no reference, so c stays
    out = suppress_duplicates([_line(0.0, 0.9), _line(1.2, 0.8), _line(2.4, 0.7)])
    assert [e.score for e in out] == pytest.approx([0.9, 0.8 * DUPLICATE_FACTOR, 0.7])


def test_the_learned_fuser_down_scores_duplicates_and_names_it_in_its_model_id() -> None:
    from egcvmap_stream.domain import TileExtent
    from egcvmap_stream.fusers import load_learned_fuser
    from egcvmap_stream.sim import SimConfig, simulate_scene

    plain, deduped = load_learned_fuser(duplicate_factor=1.0), load_learned_fuser()
    assert "+dup" not in plain.model_id
    assert f"+dup{DUPLICATE_RADIUS_M:g}x{DUPLICATE_FACTOR:g}(" in deduped.model_id
    extent = TileExtent()
    lowered = 0
    for seed in (850_003, 850_007):
        trips = simulate_scene(seed, SimConfig(n_trips=10)).trips
        a = sorted(plain.fuse(trips, extent), key=lambda e: e.points.tobytes())
        b = sorted(deduped.fuse(trips, extent), key=lambda e: e.points.tobytes())
        assert [e.points.tobytes() for e in a] == [e.points.tobytes() for e in b]  # same elements
        for x, y in zip(a, b, strict=True):
            assert y.score == pytest.approx(x.score) or y.score == pytest.approx(x.score * DUPLICATE_FACTOR)
            lowered += y.score < x.score - 1e-12
    assert lowered > 0
    with pytest.raises(ValueError, match="duplicate_factor"):
        load_learned_fuser(duplicate_factor=1.5)


def _reference_suppression(elements: list[MapElement]) -> list[float]:
    """Soft NMS written plainly: per open class, best first, each line against every kept one
    (no box prefilter, no batching), the mean over its resampled points of the nearest distance."""
    from egcvmap_stream.geometry import resample

    scores = [1.0 if e.score is None else e.score for e in elements]
    out = list(scores)
    for cls in {e.cls for e in elements if not e.cls.is_closed}:
        rows = sorted((i for i, e in enumerate(elements) if e.cls is cls), key=lambda i: -scores[i])
        kept: list[np.ndarray] = []
        for i in rows:
            pts = resample(elements[i].points, 20)
            along = [np.sqrt(((pts[:, None] - k[None]) ** 2).sum(-1)).min(axis=1).mean() for k in kept]
            if any(d <= DUPLICATE_RADIUS_M for d in along):
                out[i] = scores[i] * DUPLICATE_FACTOR
            else:
                kept.append(pts)
    return out


def test_random_lines_of_two_open_classes_and_rings_are_suppressed_as_the_plain_rule_does() -> None:
    rng = np.random.default_rng(7)
    classes = [DIV, ElementClass.STOP_LINE, ElementClass.CROSSWALK]
    suppressed = 0
    for _ in range(40):
        elements = []
        for _ in range(int(rng.integers(2, 14))):
            start = rng.uniform(-25.0, 25.0, 2)
            pts = start + np.cumsum(rng.normal(0.0, 3.0, (int(rng.integers(3, 6)), 2)), axis=0)
            elements.append(MapElement(classes[int(rng.integers(0, 3))], pts, float(rng.uniform()), None, 1))
        got = [e.score for e in suppress_duplicates(elements)]
        assert got == pytest.approx(_reference_suppression(elements), rel=1e-12)
        suppressed += sum(g != e.score for g, e in zip(got, elements, strict=True))
    assert suppressed > 0  # the draws do hold duplicates
