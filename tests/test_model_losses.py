"""Each loss is zero for a perfect prediction and positive otherwise."""

from __future__ import annotations

import torch
from model_scenes import sample

from egcvmap_stream.model.config import LossConfig, ModelConfig
from egcvmap_stream.model.decoder import LayerPrediction, Predictions
from egcvmap_stream.model.features import collate_targets
from egcvmap_stream.model.losses import compute_losses, edge_direction_loss, focal_loss, segmentation_loss


def _perfect(targets, n_queries: int, with_corners: bool) -> Predictions:  # type: ignore[no-untyped-def]
    b, g = targets.classes.shape
    points = torch.full((b, n_queries, targets.points.shape[2], 2), 0.9)
    logits = torch.full((b, n_queries, 3), -40.0)
    corners = torch.zeros((b, n_queries, 4, 2))
    for i in range(b):
        for j in range(g):
            if targets.mask[i, j]:
                # a reversed, rotated ordering: matching must find it
                pts = targets.points[i, j].flip(0)
                if targets.classes[i, j] == 2:
                    pts = torch.roll(pts, 3, 0)
                points[i, j + 1] = pts
                logits[i, j + 1, targets.classes[i, j]] = 40.0
                corners[i, j + 1] = targets.corners[i, j]
    if with_corners:
        from egcvmap_stream.model.features import ring_from_corners

        cw = targets.has_corners
        points[:, 1 : g + 1][cw] = ring_from_corners(corners[:, 1 : g + 1][cw], points.shape[2])
    seg = torch.where(targets.seg > 0.5, 40.0, -40.0)
    return Predictions(
        (LayerPrediction(points, logits),),
        torch.ones((b, n_queries), dtype=torch.bool),
        corners if with_corners else None,
        seg,
        None,
    )


def test_perfect_prediction_has_zero_loss_and_perturbations_do_not() -> None:
    cfg = ModelConfig.paper()
    targets = collate_targets(
        [sample(cfg, seed=0).targets, sample(cfg, seed=1, shift=2.0).targets], cfg.n_points
    )
    for with_corners, config in ((False, LossConfig()), (True, LossConfig(quality_thresholds_m=(0.5, 1.0)))):
        preds = _perfect(targets, 8, with_corners)
        parts = compute_losses(preds, targets, config)
        for name, value in parts.as_floats().items():
            assert abs(value) < 1e-4, name
        layer = preds.final
        moved = layer.points.clone()
        moved[:, 1:6] += 0.01 * torch.arange(20.0)[None, None, :, None] / 20
        bad = compute_losses(
            preds._replace(layers=(LayerPrediction(moved, layer.logits),)), targets, LossConfig()
        )
        assert bad.p2p > 0 and bad.direction > 0
        wrong = compute_losses(
            preds._replace(layers=(LayerPrediction(layer.points, -layer.logits),)), targets, config
        )
        assert wrong.cls > 0
        if with_corners:
            assert preds.corners is not None
            shifted = preds._replace(corners=preds.corners + 0.01)
            assert compute_losses(shifted, targets, LossConfig()).corner > 0


def test_individual_losses() -> None:
    t = torch.tensor([[[1.0, 0.0]]])
    assert float(focal_loss(torch.tensor([[[40.0, -40.0]]]), t, torch.ones((1, 1)), 0.25, 2.0)) < 1e-8
    assert float(focal_loss(torch.zeros((1, 1, 2)), t, torch.ones((1, 1)), 0.25, 2.0)) > 0
    line = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    assert float(edge_direction_loss(line, line, torch.tensor([False]))) < 1e-7
    assert float(edge_direction_loss(line.flip(1), line, torch.tensor([False]))) > 1.9
    mask = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    assert float(segmentation_loss(torch.where(mask > 0, 40.0, -40.0), mask, 1.0)) < 1e-6
    assert float(segmentation_loss(torch.zeros((1, 2, 2)), mask, 1.0)) > 0.5


def test_localisation_quality_counts_the_thresholds_met() -> None:
    from egcvmap_stream.model.losses import localisation_quality

    line = torch.stack([torch.linspace(0.2, 0.8, 10), torch.full((10,), 0.5)], dim=-1)[None]
    shifted = line + torch.tensor([0.0, 0.7 / 60.0])
    q = localisation_quality(
        torch.cat([line, shifted]),
        torch.cat([line, line]),
        torch.tensor([False, False]),
        (0.5, 1.0, 1.5),
        60.0,
    )
    torch.testing.assert_close(q, torch.tensor([1.0, 2.0 / 3.0]))
