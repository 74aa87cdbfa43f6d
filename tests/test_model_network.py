"""Shapes and masking of both configurations: padding changes nothing."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from model_scenes import sample, tiny

from egcvmap_stream.model.anchors import MEMBER_BUCKETS, MemberAttention, member_groups, member_keys
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.features import collate
from egcvmap_stream.model.training import build_model

CONFIGS = {"paper": tiny(ModelConfig.paper()), "anchored": tiny(ModelConfig.anchored(segmentation=True))}


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_output_shapes(name: str) -> None:
    cfg = CONFIGS[name]
    model = build_model(cfg, seed=0).eval()
    s = sample(cfg, seed=0, n_trips=3)
    preds = model(collate([s.features, s.features], cfg.n_points, cfg.query_mode == "anchored"))
    q = cfg.num_instance_queries if name == "paper" else 5
    assert preds.final.points.shape == (2, q, cfg.n_points, 2)
    assert preds.final.logits.shape == (2, q, 3)
    assert len(preds.layers) == cfg.decoder_layers
    assert preds.seg_logits is not None and preds.seg_logits.shape == (2, cfg.seg_cells, cfg.seg_cells)
    assert (preds.corners is None) == (name == "paper")


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_padding_changes_nothing(name: str) -> None:
    """A tile batched with a bigger one (more trips, elements, clusters, members) and a tile
    with an extra empty trip give the same predictions as the tile alone."""
    cfg = CONFIGS[name]
    anchored = cfg.query_mode == "anchored"
    model = build_model(cfg, seed=1).eval()
    small = sample(cfg, seed=2, n_trips=2).features
    big = sample(cfg, seed=3, n_trips=6, shift=3.0).features
    padded = replace(
        small,
        trip_points=[*small.trip_points, np.zeros((0, cfg.n_points, 2), np.float32)],
        trip_classes=[*small.trip_classes, np.zeros(0, np.int64)],
    )
    with torch.no_grad():
        alone = model(collate([small], cfg.n_points, anchored))
        batched = model(collate([small, big], cfg.n_points, anchored))
        empty_trip = model(collate([padded], cfg.n_points, anchored))
    n = alone.final.points.shape[1]
    for other in (batched, empty_trip):
        torch.testing.assert_close(other.final.points[0, :n], alone.final.points[0], atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(other.final.logits[0, :n], alone.final.logits[0], atol=1e-4, rtol=1e-4)
        assert other.seg_logits is not None and alone.seg_logits is not None
        torch.testing.assert_close(other.seg_logits[0], alone.seg_logits[0], atol=1e-4, rtol=1e-4)


def test_anchored_model_starts_at_its_anchors() -> None:
    cfg = CONFIGS["anchored"]
    model = build_model(cfg, seed=0).eval()
    s = sample(cfg, seed=0, n_trips=4)
    inputs = collate([s.features], cfg.n_points, True)
    assert inputs.anchors is not None
    with torch.no_grad():
        preds = model(inputs)
    torch.testing.assert_close(preds.final.points, inputs.anchors.points, atol=1e-5, rtol=0)
    # the score starts as the classical fuser's: support / (observed_by + 1)
    expected = inputs.anchors.support / (inputs.anchors.observed + 1)
    torch.testing.assert_close(preds.final.logits.sigmoid().max(-1).values, expected, atol=1e-4, rtol=0)


def test_same_seed_same_weights_and_global_rng_untouched() -> None:
    state = torch.random.get_rng_state()
    a = build_model(CONFIGS["paper"], seed=5)
    b = build_model(CONFIGS["paper"], seed=5)
    assert torch.equal(torch.random.get_rng_state(), state)
    for pa, pb in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(pa, pb)


def test_member_buckets_match_one_padded_bucket() -> None:
    """Member attention per member-count bucket equals attention over every cluster padded
    to the largest (one bucket), outputs and gradients, whatever the member counts."""
    cfg = CONFIGS["anchored"]
    torch.manual_seed(0)
    attention = MemberAttention(cfg)
    n, m, k, p, d = 9, 7, 3, cfg.n_points, cfg.d_model
    counts = torch.tensor([1, 7, 2, 0, 5, 3, 6, 1, 4])  # 0: a padded cluster
    mask = torch.arange(m)[None, :] < counts[:, None]
    points = torch.rand(n, m, k, 2)
    q = torch.randn(n, p, d)
    ref = torch.rand(n, p, 2)
    outputs, grads = [], []
    for bounds in (MEMBER_BUCKETS, ()):
        real, groups = member_groups(points, mask, bounds)
        tokens = torch.randn(int(real.sum()) * k, d, generator=torch.Generator().manual_seed(1))
        tokens.requires_grad_(True)
        out = attention(q, ref, member_keys(tokens, groups))
        out.sum().backward()
        assert tokens.grad is not None
        outputs.append(out.detach())
        grads.append(tokens.grad)
    assert len(member_groups(points, mask)[1]) == 3
    torch.testing.assert_close(outputs[0], outputs[1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(grads[0], grads[1], atol=1e-5, rtol=1e-5)


def test_member_attention_gradients_are_finite_with_padding_keys() -> None:
    """Padding keys weigh nothing in training too: every parameter's gradient (the distance
    scales' included) stays finite when buckets hold clusters with fewer members."""
    cfg = CONFIGS["anchored"]
    torch.manual_seed(0)
    attention = MemberAttention(cfg)
    n, m, k, p, d = 6, 4, 3, cfg.n_points, cfg.d_model
    counts = torch.tensor([1, 4, 2, 3, 1, 2])
    mask = torch.arange(m)[None, :] < counts[:, None]
    real, groups = member_groups(torch.rand(n, m, k, 2), mask)
    assert any(not bool(group.mask.all()) for group in groups)  # some bucket is padded
    tokens = torch.randn(int(real.sum()) * k, d)
    attention(torch.randn(n, p, d), torch.rand(n, p, 2), member_keys(tokens, groups)).sum().backward()
    for name, parameter in attention.named_parameters():
        assert parameter.grad is not None and bool(torch.isfinite(parameter.grad).all()), name
