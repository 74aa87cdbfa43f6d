"""Hierarchical matching: instance-level Hungarian assignment, point-level best permutation.

Costs are computed for the whole batch in tensor operations: for every (prediction, ground
truth) pair the L1 distance to each equivalent ordering of the ground truth (both directions
of a polyline; every start point in both directions of a closed ring), its minimum (the
position cost) and the focal classification cost. Only
``scipy.optimize.linear_sum_assignment`` runs per sample.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from egcvmap_stream.model.features import CROSSWALK_INDEX

_UNREACHABLE = 1e6


class Assignment(NamedTuple):
    """Matched pairs, flattened over the batch: sample ``batch[i]``, query ``pred[i]``,
    ground truth ``gt[i]``; ``points`` (K, P, 2) the best-permuted ground-truth points."""

    batch: torch.Tensor
    pred: torch.Tensor
    gt: torch.Tensor
    points: torch.Tensor


def orderings(points: torch.Tensor, closed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Equivalent orderings of (..., P, 2) elements: (..., 2P, P, 2) and a validity mask (..., 2P).

    Rings: start ``k`` forward at ``k``, reversed at ``P + k``. Polylines: forward at 0,
    reversed at ``P``, the other slots repeat the forward ordering and are invalid.
    """
    p = points.shape[-2]
    idx = torch.arange(p, device=points.device)
    shifts = (idx[:, None] + idx[None, :]) % p  # (P starts, P)
    forward = points[..., shifts, :]  # (..., P, P, 2)
    backward = points.flip(-2)[..., shifts, :]
    ring = torch.cat([forward, backward], dim=-3)
    line = torch.cat(
        [points.unsqueeze(-3).expand_as(forward), points.flip(-2).unsqueeze(-3).expand_as(forward)], dim=-3
    )
    c = closed[..., None, None, None]
    out = torch.where(c, ring, line)
    slot = torch.arange(2 * p, device=points.device)
    valid = closed[..., None] | (slot % p == 0)
    return out, valid


def focal_cost(logits: torch.Tensor, classes: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """(B, Q, K) logits, (B, G) classes -> (B, Q, G) focal classification cost (DETR form)."""
    prob = logits.sigmoid()
    neg = (1 - alpha) * prob.pow(gamma) * -(1 - prob + 1e-8).log()
    pos = alpha * (1 - prob).pow(gamma) * -(prob + 1e-8).log()
    diff = pos - neg
    return diff.gather(-1, classes[:, None, :].expand(-1, logits.shape[1], -1))


def position_costs(
    pred_points: torch.Tensor, gt_points: torch.Tensor, closed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, Q, P, 2) predictions, (B, G, P, 2) ground truth, (B, G) closed -> the mean L1 per
    point of the best ordering (B, Q, G) and that ordering's index (see :func:`orderings`).

    Both directions are tried for every element; all starts only for the rings, gathered
    into a padded (B, R) stack so the cost stays small when rings are few.
    """
    p = gt_points.shape[2]
    fwd = (pred_points[:, :, None] - gt_points[:, None]).abs().sum(-1).mean(-1)  # (B, Q, G)
    bwd = (pred_points[:, :, None] - gt_points.flip(-2)[:, None]).abs().sum(-1).mean(-1)
    position = torch.minimum(fwd, bwd)
    best = torch.where(bwd < fwd, p, 0)
    r_max = int(closed.sum(dim=1).max()) if closed.numel() else 0
    if r_max == 0:
        return position, best
    b_idx, g_idx = torch.nonzero(closed, as_tuple=True)
    slot = torch.cumsum(closed.long(), dim=1)[b_idx, g_idx] - 1
    rings = gt_points.new_zeros((gt_points.shape[0], r_max, p, 2))
    rings[b_idx, slot] = gt_points[b_idx, g_idx]
    perms, _ = orderings(rings, torch.ones(rings.shape[:2], dtype=torch.bool))  # (B, R, 2P, P, 2)
    d = (pred_points[:, :, None, None] - perms[:, None]).abs().sum(-1).mean(-1)  # (B, Q, R, 2P)
    ring_pos, ring_best = d.min(dim=-1)
    position = position.clone()
    best = best.clone()
    position[b_idx, :, g_idx] = ring_pos[b_idx, :, slot]
    best[b_idx, :, g_idx] = ring_best[b_idx, :, slot]
    return position, best


def cost_matrix(
    pred_points: torch.Tensor,
    logits: torch.Tensor,
    gt_points: torch.Tensor,
    gt_classes: torch.Tensor,
    cls_weight: float,
    position_weight: float,
    alpha: float,
    gamma: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched costs. Returns total cost (B, Q, G), position cost (B, Q, G) (mean L1 per point,
    normalised units), best ordering index (B, Q, G) and the orderings (B, G, 2P, P, 2)."""
    closed = gt_classes == CROSSWALK_INDEX
    position, best = position_costs(pred_points, gt_points, closed)
    perms, _ = orderings(gt_points, closed)
    total = cls_weight * focal_cost(logits, gt_classes, alpha, gamma) + position_weight * position
    return total, position, best, perms


def hungarian_match(
    pred_points: torch.Tensor,
    logits: torch.Tensor,
    query_mask: torch.Tensor,
    gt_points: torch.Tensor,
    gt_classes: torch.Tensor,
    gt_mask: torch.Tensor,
    cls_weight: float = 2.0,
    position_weight: float = 5.0,
    alpha: float = 0.25,
    gamma: float = 2.0,
    gate: float | None = None,
) -> Assignment:
    """Instance-level Hungarian matching, then the best point ordering of each matched pair.

    ``gate`` (normalised units): pairs whose position cost exceeds it are dropped, i.e. such a
    query is trained as background rather than pulled towards a far ground truth.
    """
    with torch.no_grad():
        total, position, best, perms = cost_matrix(
            pred_points, logits, gt_points, gt_classes, cls_weight, position_weight, alpha, gamma
        )
        unreachable = ~(query_mask[:, :, None] & gt_mask[:, None, :])
        total = total.masked_fill(unreachable, _UNREACHABLE)
        batches, preds, gts = [], [], []
        cost_np = total.cpu().numpy()
        pos_np = position.cpu().numpy()
        for b in range(total.shape[0]):
            q_idx = np.flatnonzero(query_mask[b].cpu().numpy())
            g_idx = np.flatnonzero(gt_mask[b].cpu().numpy())
            if len(q_idx) == 0 or len(g_idx) == 0:
                continue
            rows, cols = linear_sum_assignment(cost_np[b][np.ix_(q_idx, g_idx)])
            r, c = q_idx[rows], g_idx[cols]
            if gate is not None:
                keep = pos_np[b, r, c] <= gate
                r, c = r[keep], c[keep]
            batches.append(np.full(len(r), b))
            preds.append(r)
            gts.append(c)
        if not batches:
            empty = torch.zeros(0, dtype=torch.long)
            return Assignment(empty, empty, empty, gt_points.new_zeros((0, *gt_points.shape[2:])))
        bi = torch.as_tensor(np.concatenate(batches), dtype=torch.long)
        pi = torch.as_tensor(np.concatenate(preds), dtype=torch.long)
        gi = torch.as_tensor(np.concatenate(gts), dtype=torch.long)
        points = perms[bi, gi, best[bi, pi, gi]]
    return Assignment(bi, pi, gi, points)


def corner_orderings(corners: torch.Tensor) -> torch.Tensor:
    """(K, 4, 2) -> (K, 8, 4, 2): four starts in each direction."""
    idx = torch.arange(4)
    shifts = (idx[:, None] + idx[None, :]) % 4
    return torch.cat([corners[:, shifts], corners.flip(-2)[:, shifts]], dim=1)


def best_corner_ordering(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """For each pair, the ordering of ``gt`` corners (K, 4, 2) closest to ``pred`` in L1."""
    options = corner_orderings(gt)
    d = (options - pred[:, None]).abs().sum((-1, -2))
    return options[torch.arange(len(gt)), d.argmin(dim=1)]
