"""Chamfer AP on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from egcvmap_stream.domain import ElementClass, MapElement
from egcvmap_stream.evaluation import (
    EvalConfig,
    area_under_pr,
    evaluate,
    match_scene,
    nearest_chamfer,
)
from egcvmap_stream.geometry import chamfer_distance, resample

LANE = ElementClass.LANE_DIVIDER
STOP = ElementClass.STOP_LINE
CROSS = ElementClass.CROSSWALK


def lane(y: float, x0: float = -20.0, x1: float = 20.0, score: float | None = None) -> MapElement:
    return MapElement(LANE, [[x0, y], [(x0 + x1) / 2, y], [x1, y]], score=score)


def stop(x: float, score: float | None = None) -> MapElement:
    return MapElement(STOP, [[x, -5.0], [x, 5.0]], score=score)


def cross(x: float, y: float, score: float | None = None) -> MapElement:
    return MapElement(CROSS, [[x, y], [x + 4, y], [x + 4, y + 10], [x, y + 10]], score=score)


def scene() -> list[MapElement]:
    return [lane(-6.0), lane(0.0), lane(6.0), stop(22.0), cross(-25.0, -5.0)]


def test_perfect_predictions_give_100() -> None:
    gt = [scene(), scene()]
    result = evaluate(gt, gt)
    assert result.mean_ap == pytest.approx(100.0)
    assert all(v == pytest.approx(100.0) for v in result.ap.values())
    assert result.num_gt == {"lane_divider": 6, "stop_line": 2, "crosswalk": 2}


def test_perpendicular_shift_of_075_m() -> None:
    gt = [[lane(0.0), stop(10.0)]]
    pred = [[lane(0.75), stop(10.75)]]
    result = evaluate(gt, pred, EvalConfig(classes=(LANE, STOP)))
    for cls in ("lane_divider", "stop_line"):
        assert result.ap_at[cls] == pytest.approx({0.5: 0.0, 1.0: 100.0, 1.5: 100.0})
        assert result.ap[cls] == pytest.approx(200.0 / 3.0)


def test_reversed_point_order_changes_nothing() -> None:
    gt = [scene()]
    reversed_pred = [[e.with_points(e.points[::-1]) for e in scene()]]
    assert evaluate(gt, reversed_pred).mean_ap == pytest.approx(100.0)


def test_empty_predictions_give_zero() -> None:
    result = evaluate([scene()], [[]])
    assert result.mean_ap == 0.0
    assert result.num_pred == {"lane_divider": 0, "stop_line": 0, "crosswalk": 0}


def test_class_without_ground_truth_scores_zero_and_counts_in_map() -> None:
    gt = [[lane(0.0)]]
    result = evaluate(gt, [[lane(0.0), stop(3.0)]])
    assert result.ap["lane_divider"] == pytest.approx(100.0)
    assert result.ap["stop_line"] == 0.0
    assert result.ap["crosswalk"] == 0.0
    assert result.mean_ap == pytest.approx(100.0 / 3.0)


def test_higher_scored_duplicate_is_a_false_positive() -> None:
    # Two ground truths; ranked: TP (0.9), duplicate FP (0.8), TP (0.7).
    # PR points (0.5, 1), (0.5, 0.5), (1, 2/3): AP = 0.5 * 1 + 0.5 * 2/3 = 5/6.
    gt = [[lane(0.0), lane(6.0)]]
    pred = [[lane(0.0, score=0.9), lane(0.05, score=0.8), lane(6.0, score=0.7)]]
    result = evaluate(gt, pred, EvalConfig(classes=(LANE,)))
    assert result.ap["lane_divider"] == pytest.approx(100.0 * 5.0 / 6.0)


def test_lower_scored_duplicate_costs_nothing_in_area_ap() -> None:
    gt = [[lane(0.0)]]
    pred = [[lane(0.0, score=0.9), lane(0.0, score=0.5)]]
    assert evaluate(gt, pred, EvalConfig(classes=(LANE,))).ap["lane_divider"] == pytest.approx(100.0)


def test_tied_duplicate_forms_one_step() -> None:
    # One PR point (recall 1, precision 1/2) whatever order the tie is in.
    gt = [[lane(0.0)]]
    for pred in ([[lane(0.0), lane(0.1)]], [[lane(0.1), lane(0.0)]]):
        assert evaluate(gt, pred, EvalConfig(classes=(LANE,))).ap["lane_divider"] == pytest.approx(50.0)


def test_precision_recall_is_accumulated_over_scenes() -> None:
    # Scene 1: a TP at 0.9; scene 2: an FP at 0.8 and a TP at 0.6; 2 GT in all.
    # PR: (0.5, 1), (0.5, 0.5), (1, 2/3) -> AP = 5/6.
    gt = [[lane(0.0)], [lane(0.0)]]
    pred = [[lane(0.0, score=0.9)], [lane(10.0, score=0.8), lane(0.0, score=0.6)]]
    assert evaluate(gt, pred, EvalConfig(classes=(LANE,))).ap["lane_divider"] == pytest.approx(
        100.0 * 5.0 / 6.0
    )


def test_prediction_only_tries_its_nearest_ground_truth() -> None:
    # Both predictions are nearest to the lane at 0; the second does not fall back to 1.2.
    gt = np.stack([resample(lane(0.0).points, 200), resample(lane(1.2).points, 200)])
    pred = np.stack([resample(lane(0.0).points, 200), resample(lane(0.5).points, 200)])
    (tp,) = match_scene(pred, np.array([0.9, 0.8]), gt, [1.5])
    assert tp.tolist() == [True, False]


def test_ground_truth_is_clipped_to_the_range() -> None:
    # A ground truth reaching beyond the box is evaluated on its inside part only, so a
    # prediction covering just that part is perfect; one wholly outside the box is
    # still a prediction (a false positive, here scored below the true one).
    gt = [[lane(0.0, x0=-20.0, x1=50.0)]]
    pred = [[lane(0.0, x0=-20.0, x1=30.0, score=0.9), lane(10.0, x0=31.0, x1=40.0, score=0.5)]]
    result = evaluate(gt, pred, EvalConfig(classes=(LANE,)))
    assert result.ap["lane_divider"] == pytest.approx(100.0)
    assert result.num_pred["lane_divider"] == 2
    assert result.num_gt["lane_divider"] == 1


def test_a_prediction_crossing_the_range_is_scored_as_given() -> None:
    # Ground truth y = 0 from x = 0 to 40 is clipped to x <= 30. The prediction draws all
    # 40 m: a quarter of its points lie beyond the clipped truth, on average 5 m past its
    # end, so prediction->truth averages 1.25 m and truth->prediction 0; Chamfer ~0.625 m.
    # A true positive at 1.0 and 1.5 m, a false positive at 0.5 m: AP = (0+100+100)/3.
    gt = [[lane(0.0, x0=0.0, x1=40.0)]]
    pred = [[lane(0.0, x0=0.0, x1=40.0)]]
    result = evaluate(gt, pred, EvalConfig(classes=(LANE,)))
    assert result.ap_at["lane_divider"] == pytest.approx({0.5: 0.0, 1.0: 100.0, 1.5: 100.0})
    assert result.ap["lane_divider"] == pytest.approx(200.0 / 3.0)
    # Clipped to the range itself, the same prediction is perfect.
    clipped = [[lane(0.0, x0=0.0, x1=30.0)]]
    assert evaluate(gt, clipped, EvalConfig(classes=(LANE,))).ap["lane_divider"] == pytest.approx(100.0)


def test_a_tile_is_scored_within_its_own_bounds() -> None:
    # A z19 tile is about 65 m across. A divider along x = 31.5 lies in the tile but outside
    # the simulator's 60 m box: there its truth is cut away and the exact prediction is a
    # false positive (AP 0, no truth); within the tile's bounds it is a true positive.
    tile = (-32.7, -32.6, 32.7, 32.6)
    edge = MapElement(LANE, [[31.5, -20.0], [31.5, 20.0]])
    only_lanes = EvalConfig(classes=(LANE,))
    assert evaluate([[edge]], [[edge]], only_lanes).num_gt["lane_divider"] == 0
    own = EvalConfig.for_tiles([tile])
    assert own.box == tile
    result = evaluate([[edge]], [[edge]], own)
    assert result.num_gt["lane_divider"] == 1 and result.ap["lane_divider"] == pytest.approx(100.0)
    # Several tiles, each in its own frame: a box that holds each (the truth is cut to each
    # tile beforehand), so none of it is cut further.
    wide = EvalConfig.for_tiles([tile, (-32.8, -32.5, 32.6, 32.5)])
    assert wide.box == (-32.8, -32.6, 32.7, 32.6)
    with pytest.raises(ValueError, match="no tile bounds"):
        EvalConfig.for_tiles([])


def test_a_prediction_wholly_outside_the_range_is_a_false_positive() -> None:
    # Ranked first with no truth near it: PR points (recall 0, precision 0) then (1, 1/2),
    # so AP = 1 * 1/2.
    gt = [[lane(0.0)]]
    pred = [[lane(0.0, score=0.5), lane(0.0, x0=40.0, x1=60.0, score=0.9)]]
    assert evaluate(gt, pred, EvalConfig(classes=(LANE,))).ap["lane_divider"] == pytest.approx(50.0)


def test_shifted_crosswalk_matches_its_chamfer_distance() -> None:
    gt_ring = cross(0.0, 0.0)
    pred_ring = cross(0.8, 0.0)
    closed = [np.vstack([e.points, e.points[:1]]) for e in (gt_ring, pred_ring)]
    d = chamfer_distance(resample(closed[0], 200), resample(closed[1], 200))
    result = evaluate([[gt_ring]], [[pred_ring]], EvalConfig(classes=(CROSS,)))
    expected = {t: (100.0 if d <= t else 0.0) for t in (0.5, 1.0, 1.5)}
    assert result.ap_at["crosswalk"] == pytest.approx(expected)
    assert 0.0 < d < 0.8


def test_nearest_chamfer_agrees_with_the_pairwise_definition() -> None:
    rng = np.random.default_rng(3)
    pred = np.cumsum(rng.normal(size=(7, 50, 2)), axis=1)
    gt = np.cumsum(rng.normal(size=(5, 50, 2)), axis=1)
    dist, nearest = nearest_chamfer(pred, gt, max_distance=1e9)
    full = np.array([[chamfer_distance(p, g) for g in gt] for p in pred])
    np.testing.assert_allclose(dist, full.min(axis=1))
    np.testing.assert_array_equal(nearest, full.argmin(axis=1))


def test_area_under_pr_matches_a_hand_computation() -> None:
    assert area_under_pr(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(5 / 6)
    assert area_under_pr(np.array([]), np.array([])) == 0.0


def test_json_form() -> None:
    out = evaluate([scene()], [scene()]).to_json()
    assert set(out) >= {"AP", "mAP", "AP_at"}
    assert out["AP_at"]["stop_line"] == {"0.5": 100.0, "1.0": 100.0, "1.5": 100.0}


def test_scene_count_mismatch_is_an_error() -> None:
    with pytest.raises(ValueError, match="scenes"):
        evaluate([scene()], [])
