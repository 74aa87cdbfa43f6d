"""Multi-task loss: focal classification, L1 point-to-point, edge direction, corners, segmentation.

``L = a_c L_cls + a_p L_p2p + a_d L_dir + a_k L_corner + a_s (BCE + a_dice dice)``, averaged
over decoder layers (deep supervision). Point terms are normalised by the number of ground
truth elements in the batch; every term is zero for a perfect prediction.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from egcvmap_stream.model.config import LossConfig
from egcvmap_stream.model.decoder import LayerPrediction, Predictions
from egcvmap_stream.model.features import CROSSWALK_INDEX, TargetTensors, ring_from_corners
from egcvmap_stream.model.matching import Assignment, best_corner_ordering, hungarian_match


class LossParts(NamedTuple):
    total: torch.Tensor
    cls: torch.Tensor
    p2p: torch.Tensor
    direction: torch.Tensor
    corner: torch.Tensor
    seg: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {k: float(v.detach()) for k, v in self._asdict().items()}


def focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, alpha: float, gamma: float
) -> torch.Tensor:
    """Sigmoid focal loss summed over (B, Q, K) entries of real queries (``mask`` (B, Q))."""
    prob = logits.sigmoid()
    ce = nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    weight = (alpha * targets + (1 - alpha) * (1 - targets)) * (1 - p_t).pow(gamma)
    return (weight * ce * mask[..., None]).sum()


def quality_focal_loss(
    logits: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, beta: float
) -> torch.Tensor:
    """Quality focal loss (soft targets in [0, 1]) summed over entries of real queries."""
    prob = logits.sigmoid()
    ce = nn.functional.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    return ((targets - prob).abs().pow(beta) * ce * mask[..., None]).sum()


def densify(points: torch.Tensor, closed: torch.Tensor, factor: int = 4) -> torch.Tensor:
    """(K, P, 2) -> (K, factor * P, 2): points interpolated along each edge (rings closed)."""
    nxt = torch.where(
        closed[:, None, None], points.roll(-1, dims=1), torch.cat([points[:, 1:], points[:, -1:]], 1)
    )
    t = torch.arange(factor, dtype=points.dtype) / factor
    return (points[:, :, None] + t[None, None, :, None] * (nxt - points)[:, :, None]).flatten(1, 2)


def localisation_quality(
    pred: torch.Tensor,
    target: torch.Tensor,
    closed: torch.Tensor,
    thresholds_m: tuple[float, ...],
    extent_m: float,
) -> torch.Tensor:
    """(K,) share of the thresholds the Chamfer distance of each pair (in metres) meets."""
    if len(pred) == 0:
        return pred.new_zeros(0)
    with torch.no_grad():
        a, b = densify(pred, closed) * extent_m, densify(target, closed) * extent_m
        d = torch.cdist(a, b)
        chamfer = (d.min(dim=2).values.mean(-1) + d.min(dim=1).values.mean(-1)) / 2
        th = torch.tensor(thresholds_m, dtype=pred.dtype)
        return (chamfer[:, None] <= th[None]).to(pred.dtype).mean(-1)


def edge_direction_loss(pred: torch.Tensor, target: torch.Tensor, closed: torch.Tensor) -> torch.Tensor:
    """Sum over pairs of the mean ``1 - cos`` between predicted and target edges (K, P, 2)."""
    if len(pred) == 0:
        return pred.sum()
    nxt_p = torch.where(
        closed[:, None, None], pred.roll(-1, dims=1), torch.cat([pred[:, 1:], pred[:, -1:]], 1)
    )
    nxt_t = torch.where(
        closed[:, None, None], target.roll(-1, dims=1), torch.cat([target[:, 1:], target[:, -1:]], 1)
    )
    e_p, e_t = nxt_p - pred, nxt_t - target
    valid = (e_t.norm(dim=-1) > 1e-6).to(pred.dtype)
    if not closed.all():
        valid = valid * torch.where(
            closed[:, None], 1.0, (torch.arange(pred.shape[1]) < pred.shape[1] - 1).to(pred.dtype)[None]
        )
    cos = nn.functional.cosine_similarity(e_p, e_t, dim=-1, eps=1e-8)
    return (((1 - cos) * valid).sum(-1) / valid.sum(-1).clamp_min(1)).sum()


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor, dice_weight: float) -> torch.Tensor:
    bce = nn.functional.binary_cross_entropy_with_logits(logits, target)
    prob = logits.sigmoid().flatten(1)
    t = target.flatten(1)
    dice = 1 - (2 * (prob * t).sum(-1) + 1e-6) / (prob.sum(-1) + t.sum(-1) + 1e-6)
    return bce + dice_weight * dice.mean()


def layer_losses(
    layer: LayerPrediction,
    query_mask: torch.Tensor,
    corners: torch.Tensor | None,
    targets: TargetTensors,
    config: LossConfig,
    gate: float | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, Assignment]:
    """(cls, p2p, direction, corner) of one layer, and its assignment."""
    a = hungarian_match(
        layer.points,
        layer.logits,
        query_mask,
        targets.points,
        targets.classes,
        targets.mask,
        config.match_cls,
        config.match_position,
        config.focal_alpha,
        config.focal_gamma,
        gate,
    )
    n_gt = targets.mask.sum().clamp_min(1).to(layer.points.dtype)
    cls_target = torch.zeros_like(layer.logits)
    cls_target[a.batch, a.pred, targets.classes[a.batch, a.gt]] = 1.0
    cls = (
        focal_loss(
            layer.logits,
            cls_target,
            query_mask.to(layer.logits.dtype),
            config.focal_alpha,
            config.focal_gamma,
        )
        / n_gt
    )
    pred = layer.points[a.batch, a.pred]
    target = a.points
    corner = pred.sum() * 0.0
    if corners is not None and len(a.batch):
        is_cw = targets.classes[a.batch, a.gt] == CROSSWALK_INDEX
        use = is_cw & targets.has_corners[a.batch, a.gt]
        if use.any():
            pc = corners[a.batch[use], a.pred[use]]
            gc = best_corner_ordering(pc, targets.corners[a.batch[use], a.gt[use]])
            corner = (pc - gc).abs().sum(-1).mean(-1).sum() / n_gt
            target = target.clone()
            target[use] = ring_from_corners(gc, target.shape[1])
    p2p = (pred - target).abs().sum(-1).mean(-1).sum() / n_gt
    closed = targets.classes[a.batch, a.gt] == CROSSWALK_INDEX
    cls_target = torch.zeros_like(layer.logits)
    qmask = query_mask.to(layer.logits.dtype)
    if config.quality_thresholds_m is None:
        cls_target[a.batch, a.pred, targets.classes[a.batch, a.gt]] = 1.0
        cls = focal_loss(layer.logits, cls_target, qmask, config.focal_alpha, config.focal_gamma) / n_gt
    else:
        quality = localisation_quality(pred, target, closed, config.quality_thresholds_m, config.extent_m)
        cls_target[a.batch, a.pred, targets.classes[a.batch, a.gt]] = quality
        cls = quality_focal_loss(layer.logits, cls_target, qmask, config.focal_gamma) / n_gt
    direction = edge_direction_loss(pred, target, closed) / n_gt
    return cls, p2p, direction, corner, a


def compute_losses(
    preds: Predictions, targets: TargetTensors, config: LossConfig, gate: float | None = None
) -> LossParts:
    """The training loss; ``gate`` in normalised units (see ``hungarian_match``)."""
    parts = [
        layer_losses(
            layer,
            preds.query_mask,
            preds.corners if i == len(preds.layers) - 1 else None,
            targets,
            config,
            gate,
        )
        for i, layer in enumerate(preds.layers)
    ]
    n = len(parts)
    cls = sum((p[0] for p in parts), torch.zeros(())) / n
    p2p = sum((p[1] for p in parts), torch.zeros(())) / n
    direction = sum((p[2] for p in parts), torch.zeros(())) / n
    corner = parts[-1][3]
    seg = torch.zeros(())
    if preds.seg_logits is not None:
        seg = segmentation_loss(preds.seg_logits, targets.seg, config.seg_dice)
    total = (
        config.cls * cls
        + config.p2p * p2p
        + config.direction * direction
        + config.corner * corner
        + config.seg * seg
    )
    return LossParts(total, cls, p2p, direction, corner, seg)
