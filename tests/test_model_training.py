"""A tiny model of each configuration overfits a handful of scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from model_scenes import EXTENT, ground_truth, sample, tiny

from egcvmap_stream.geometry import chamfer_distance, resample
from egcvmap_stream.model.config import LossConfig, ModelConfig, TrainConfig
from egcvmap_stream.model.inference import decode_batch
from egcvmap_stream.model.training import build_model, learning_rate, make_batch, make_optimizer, train

CASES = {
    "paper": (
        tiny(ModelConfig.paper(n_points=8, num_instance_queries=6, seg_grid=4)),
        TrainConfig(lr=5e-3, steps=300, warmup_steps=10),
        LossConfig(),
    ),
    "anchored": (
        tiny(ModelConfig.anchored()),
        TrainConfig(lr=4e-3, steps=80, warmup_steps=5),
        LossConfig(p2p=15.0, corner=5.0, match_gate_m=3.0),
    ),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_tiny_model_overfits_a_few_scenes(name: str) -> None:
    cfg, train_cfg, loss_cfg = CASES[name]
    shifts = [0.0, 1.5, -2.0]
    sigma = 0.4 if cfg.query_mode == "anchored" else 0.15  # anchors start close: give them room
    samples = [sample(cfg, seed=i, n_trips=4, shift=s, sigma=sigma) for i, s in enumerate(shifts)]
    batch = make_batch(samples, cfg)
    model = build_model(cfg, seed=0)
    optimizer = make_optimizer(model, train_cfg)
    losses: list[float] = []

    def record(step: int, parts) -> bool:  # type: ignore[no-untyped-def]
        losses.append(float(parts.total.detach()))
        return True

    steps = train(
        model, optimizer, iter([batch] * train_cfg.steps), loss_cfg, train_cfg, EXTENT.size_m, on_step=record
    )
    assert steps == train_cfg.steps
    assert np.mean(losses[-5:]) < 0.3 * losses[0]
    model.eval()
    with torch.no_grad():
        preds = model(batch.inputs)
    maps = decode_batch(preds, [s.features for s in samples], EXTENT, score_threshold=0.5)
    for shift, elements in zip(shifts, maps, strict=True):
        gt = ground_truth(shift)
        assert len(elements) == len(gt)
        for g in gt:
            closed = g.cls.is_closed
            d = min(
                chamfer_distance(resample(e.points, 60, closed), resample(g.points, 60, closed))
                for e in elements
                if e.cls is g.cls
            )
            assert d < 0.5, (g.cls, d)


def test_learning_rate_warms_up_then_decays() -> None:
    cfg = TrainConfig(lr=1.0, steps=100, warmup_steps=10, min_lr_ratio=0.1)
    assert learning_rate(0, cfg) == pytest.approx(0.1)
    assert learning_rate(9, cfg) == pytest.approx(1.0)
    assert learning_rate(100, cfg) == pytest.approx(0.1)
    assert learning_rate(50, cfg) < learning_rate(20, cfg)
