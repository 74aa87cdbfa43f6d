"""Chamfer-distance average precision of vectorized maps (the StreamMapNet protocol).

Pure: elements in, numbers out. Each scene is a pair (ground truth, predictions) in the
same local metric frame, centred on the scene.

Conventions, each with where it comes from (StreamMapNet, ``plugin/datasets/evaluation/``
``vector_eval.py`` and ``AP.py``; the paper evaluates with that protocol):

* **Range.** Ground truth is clipped to x, y in [-30, 30] m around the scene centre
  (StreamMapNet's 60 m ROI, applied when its dataset builds the local map; the paper
  uses a square one); a map tile's figures clip it to the tile's own bounds instead
  (``EvalConfig.for_tiles``), the area its fuser fills. A piece of an element inside
  the box stays, an element wholly outside is dropped; an element the box cuts into
  several pieces contributes each piece. Predictions are scored as given, unclipped
  (``vector_eval.py`` resamples them directly): geometry a method draws beyond the area
  counts against it, so a fuser clips its own output to its tile.
* **Resampling.** Every element is resampled uniformly by arc length to 200 points,
  both ends included (``INTERP_NUM = 200``, ``interp_fixed_num``). Crosswalk rings are
  resampled as their closed outline, first point repeated at the end, as StreamMapNet
  evaluates polygons through their exterior ``LineString``.
* **Chamfer distance.** ``(mean_a min_b d + mean_b min_a d) / 2`` with Euclidean ``d``
  (``distance.chamfer_distance``), so point order and direction do not matter.
* **Matching** (``AP.instance_match``), per scene and class: predictions in descending
  score; each prediction looks only at its *nearest* ground truth; it is a true positive
  if that distance is within the threshold and that ground truth is not yet taken,
  otherwise a false positive (it does not fall back to its second-nearest).
* **Precision-recall** over the whole dataset per class and threshold, predictions of all
  scenes sorted by descending score; recall = TP / max(#GT, eps), precision =
  TP / max(TP + FP, eps) (``VectorEvaluate.evaluate``).
* **AP** is the area under the interpolated precision-recall curve: precision made
  monotone from the right, summed over the recall steps (mmdet's ``average_precision``
  in ``'area'`` mode, copied into StreamMapNet's ``AP.py``).
* **Thresholds** {0.5, 1.0, 1.5} m for the 60 m range (StreamMapNet's ``roi_size ==
  (60, 30)`` branch); a class's AP is the mean over thresholds and mAP the mean over
  ``lane_divider``, ``stop_line`` and ``crosswalk``. Reported in percent.
* **A class without ground truth** has recall 0 everywhere, so its AP is 0 and it still
  counts in mAP (what the ``max(#GT, eps)`` denominator does in StreamMapNet).
* **Tied scores.** StreamMapNet sorts with ``np.argsort``, whose order among equal scores
  is arbitrary and changes the AP (a fuser without confidences gives all elements the
  same score). Here the precision-recall curve is only evaluated where the score changes
  (as scikit-learn's ``average_precision_score`` does), so tied predictions form one step
  and the result does not depend on their order; with distinct scores the two coincide.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from egcvmap_stream.domain import ELEMENT_CLASSES, ElementClass, FloatArray, MapElement
from egcvmap_stream.geometry import Box, chamfer_pairs, clip_element, resample

#: StreamMapNet's ``INTERP_NUM``.
EVAL_POINTS = 200
#: StreamMapNet's thresholds for a 60 m range, metres.
EVAL_THRESHOLDS_M: tuple[float, ...] = (0.5, 1.0, 1.5)
_EPS = float(np.finfo(np.float32).eps)


@dataclass(frozen=True, slots=True)
class EvalConfig:
    """What is evaluated: the box ground truth is clipped to, points, thresholds, classes.

    The box is ``half_range_m`` around ``centre_m`` (a simulator scene's 60 m square), or
    ``bounds_m`` where given: a map tile's own bounds in its frame (``for_tiles``), since a
    tile's fuser fills that tile, which is not 60 m across.
    """

    half_range_m: float = 30.0
    centre_m: tuple[float, float] = (0.0, 0.0)
    num_points: int = EVAL_POINTS
    thresholds_m: tuple[float, ...] = EVAL_THRESHOLDS_M
    classes: tuple[ElementClass, ...] = ELEMENT_CLASSES
    bounds_m: Box | None = None

    @property
    def box(self) -> Box:
        if self.bounds_m is not None:
            return self.bounds_m
        cx, cy = self.centre_m
        h = self.half_range_m
        return (cx - h, cy - h, cx + h, cy + h)

    @classmethod
    def for_tiles(cls, bounds_m: Sequence[Box]) -> EvalConfig:
        """The box holding every one of ``bounds_m`` (each tile's bounds in its own frame,
        ``TileFrame.bounds_m``): the tile's own box for one tile. For several tiles scored
        together, each tile's ground truth must already be clipped to its own tile
        (``District.ground_truth_tile`` does), so that this box clips none of it further."""
        if not bounds_m:
            raise ValueError("for_tiles: no tile bounds")
        return cls(bounds_m=(min(b[0] for b in bounds_m), min(b[1] for b in bounds_m),
                             max(b[2] for b in bounds_m), max(b[3] for b in bounds_m)))


@dataclass(frozen=True, slots=True)
class EvalResult:
    """AP per class (wire name -> percent), mAP, AP per class and threshold, counts."""

    ap: dict[str, float]
    mean_ap: float
    ap_at: dict[str, dict[float, float]]
    num_gt: dict[str, int] = field(default_factory=dict)
    num_pred: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, object]:
        return {
            "AP": dict(self.ap),
            "mAP": self.mean_ap,
            "AP_at": {cls: {str(float(t)): v for t, v in by_t.items()} for cls, by_t in self.ap_at.items()},
            "num_gt": dict(self.num_gt),
            "num_pred": dict(self.num_pred),
        }


def evaluate(
    ground_truths: Sequence[Sequence[MapElement]],
    predictions: Sequence[Sequence[MapElement]],
    config: EvalConfig = EvalConfig(),
) -> EvalResult:
    """Chamfer AP of ``predictions`` against ``ground_truths``, one entry per scene.

    A prediction without a score counts as score 1.0.
    """
    if len(ground_truths) != len(predictions):
        raise ValueError(f"{len(ground_truths)} ground-truth scenes but {len(predictions)} prediction scenes")
    ap: dict[str, float] = {}
    ap_at: dict[str, dict[float, float]] = {}
    num_gt: dict[str, int] = {}
    num_pred: dict[str, int] = {}
    for cls in config.classes:
        tps: list[list[NDArray[np.bool_]]] = [[] for _ in config.thresholds_m]
        scores: list[FloatArray] = []
        n_gt = 0
        for gt_scene, pred_scene in zip(ground_truths, predictions, strict=True):
            gt_lines, _ = _prepare(gt_scene, cls, config, clip=True)
            pred_lines, pred_scores = _prepare(pred_scene, cls, config, clip=False)
            n_gt += len(gt_lines)
            scores.append(pred_scores)
            for k, tp in enumerate(match_scene(pred_lines, pred_scores, gt_lines, config.thresholds_m)):
                tps[k].append(tp)
        all_scores = np.concatenate(scores) if scores else np.zeros(0)
        by_t = {
            thr: 100.0 * average_precision_from_matches(np.concatenate(tps[k]), all_scores, n_gt)
            if tps[k]
            else 0.0
            for k, thr in enumerate(config.thresholds_m)
        }
        ap_at[cls.value] = by_t
        ap[cls.value] = float(np.mean(list(by_t.values())))
        num_gt[cls.value] = n_gt
        num_pred[cls.value] = len(all_scores)
    mean_ap = float(np.mean(list(ap.values()))) if ap else 0.0
    return EvalResult(ap=ap, mean_ap=mean_ap, ap_at=ap_at, num_gt=num_gt, num_pred=num_pred)


def _prepare(
    elements: Sequence[MapElement], cls: ElementClass, config: EvalConfig, clip: bool
) -> tuple[FloatArray, FloatArray]:
    """One scene's elements of ``cls``, clipped to the box if ``clip``, resampled:
    ``(E, P, 2)``, scores ``(E,)``."""
    box = config.box
    lines: list[FloatArray] = []
    scores: list[float] = []
    for element in elements:
        if element.cls is not cls or len(element.points) == 0:
            continue
        pts = element.points
        pieces = [pts]
        if clip:
            lo = pts.min(axis=0)
            hi = pts.max(axis=0)
            if hi[0] < box[0] or hi[1] < box[1] or lo[0] > box[2] or lo[1] > box[3]:
                continue
            inside = lo[0] >= box[0] and lo[1] >= box[1] and hi[0] <= box[2] and hi[1] <= box[3]
            if not inside:
                pieces = clip_element(pts, cls.is_closed, box)
        score = 1.0 if element.score is None else float(element.score)
        for piece in pieces:
            outline = np.vstack([piece, piece[:1]]) if cls.is_closed else piece
            lines.append(resample(outline, config.num_points))
            scores.append(score)
    if not lines:
        return np.zeros((0, config.num_points, 2)), np.zeros(0)
    return np.stack(lines), np.asarray(scores, dtype=np.float64)


def nearest_chamfer(
    pred: FloatArray, gt: FloatArray, max_distance: float
) -> tuple[FloatArray, NDArray[np.intp]]:
    """For each prediction, its nearest ground truth and the Chamfer distance to it.

    ``pred`` ``(M, P, 2)``, ``gt`` ``(N, P, 2)``. Pairs whose bounding boxes are further
    apart than ``2 * max_distance`` cannot be within ``max_distance`` and are skipped, so
    a distance above ``max_distance`` is reported as ``inf`` (index of the first ground
    truth). Ties go to the lower ground-truth index, as ``argmin`` does.
    """
    m, n = len(pred), len(gt)
    dist = np.full((m, n), np.inf)
    if m and n:
        lo_p, hi_p = pred.min(axis=1), pred.max(axis=1)
        lo_g, hi_g = gt.min(axis=1), gt.max(axis=1)
        gap = np.maximum(lo_p[:, None, :] - hi_g[None, :, :], lo_g[None, :, :] - hi_p[:, None, :]).max(axis=2)
        ii, jj = np.nonzero(gap <= 2.0 * max_distance)
        if len(ii):
            dist[ii, jj] = chamfer_pairs(pred, gt, ii, jj)
    if n == 0:
        return np.full(m, np.inf), np.zeros(m, dtype=np.intp)
    nearest = np.argmin(dist, axis=1)
    return dist[np.arange(m), nearest], nearest


def match_scene(
    pred: FloatArray, scores: FloatArray, gt: FloatArray, thresholds_m: Sequence[float]
) -> list[NDArray[np.bool_]]:
    """True-positive flags of one scene's predictions (one class), one array per threshold.

    Greedy by descending score (stable among ties), each prediction against its nearest
    ground truth only, each ground truth taken at most once. Flags are in input order.
    """
    m = len(pred)
    if m == 0 or len(gt) == 0:
        return [np.zeros(m, dtype=bool) for _ in thresholds_m]
    dist, nearest = nearest_chamfer(pred, gt, max(thresholds_m))
    order = np.argsort(-scores, kind="stable")
    out: list[NDArray[np.bool_]] = []
    for thr in thresholds_m:
        candidate = order[dist[order] <= thr]
        # The first candidate (in score order) aiming at each ground truth takes it.
        _, first = np.unique(nearest[candidate], return_index=True)
        tp = np.zeros(m, dtype=bool)
        tp[candidate[first]] = True
        out.append(tp)
    return out


def average_precision_from_matches(tp: NDArray[np.bool_], scores: FloatArray, num_gt: int) -> float:
    """Area under the interpolated precision-recall curve, in [0, 1].

    ``tp`` flags and ``scores`` of every prediction of one class over the dataset. The
    curve is evaluated at each distinct score (tied predictions form one step).
    """
    if len(tp) == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    sorted_scores = scores[order]
    tp_cum = np.cumsum(tp[order])
    fp_cum = np.cumsum(~tp[order])
    # Keep the last prediction of each run of equal scores.
    last = np.nonzero(np.append(sorted_scores[1:] != sorted_scores[:-1], True))[0]
    tp_cum = tp_cum[last].astype(np.float64)
    fp_cum = fp_cum[last].astype(np.float64)
    recalls = tp_cum / max(float(num_gt), _EPS)
    precisions = tp_cum / np.maximum(tp_cum + fp_cum, _EPS)
    return area_under_pr(recalls, precisions)


def area_under_pr(recalls: FloatArray, precisions: FloatArray) -> float:
    """mmdet's ``'area'`` AP: pad, make precision monotone from the right, sum over recall steps."""
    mrec = np.concatenate([[0.0], recalls, [1.0]])
    mpre = np.concatenate([[0.0], precisions, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))
