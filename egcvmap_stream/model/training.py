"""Training logic (pure: no files, no clocks): model construction, batches, steps, the loop.

Randomness comes only from the generators passed in: model initialisation from a seed
(the global torch state is restored afterwards), augmentation from a ``numpy`` generator.
The caller supplies batches and decides when to stop, validate and save.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from egcvmap_stream.model.config import LossConfig, ModelConfig, TrainConfig
from egcvmap_stream.model.features import (
    ModelInputs,
    TargetTensors,
    TileFeatures,
    TileTargets,
    collate,
    collate_targets,
    dihedral,
)
from egcvmap_stream.model.losses import LossParts, compute_losses
from egcvmap_stream.model.network import TripAwareTransformer


@dataclass(frozen=True, slots=True)
class Sample:
    """One training tile: its features (with cluster anchors) and its ground truth."""

    features: TileFeatures
    targets: TileTargets


class Batch(NamedTuple):
    inputs: ModelInputs
    targets: TargetTensors


def build_model(config: ModelConfig, seed: int) -> TripAwareTransformer:
    """A freshly initialised model; the same seed gives the same weights."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return TripAwareTransformer(config)


def augment(sample: Sample, rng: np.random.Generator) -> Sample:
    """A random symmetry of the square tile and a random order of the trips."""
    k = int(rng.integers(4))
    flip = bool(rng.integers(2))
    order = rng.permutation(len(sample.features.trip_points)).astype(np.int64)
    features, targets = dihedral(sample.features, sample.targets, k, flip, order)
    return Sample(features, targets)


def make_batch(samples: Sequence[Sample], config: ModelConfig) -> Batch:
    anchored = config.query_mode == "anchored"
    return Batch(
        collate([s.features for s in samples], config.n_points, anchored),
        collate_targets([s.targets for s in samples], config.n_points),
    )


def learning_rate(step: int, config: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to ``min_lr_ratio * lr`` at ``config.steps``."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    span = max(config.steps - config.warmup_steps, 1)
    progress = min((step - config.warmup_steps) / span, 1.0)
    cosine = 0.5 * (1.0 + math.cos(math.pi * progress))
    return config.lr * (config.min_lr_ratio + (1.0 - config.min_lr_ratio) * cosine)


def make_optimizer(model: torch.nn.Module, config: TrainConfig) -> torch.optim.AdamW:
    decay: list[torch.nn.Parameter] = []
    plain: list[torch.nn.Parameter] = []
    for name, param in model.named_parameters():
        (plain if param.ndim < 2 or "embedding" in name or "queries" in name else decay).append(param)
    return torch.optim.AdamW(
        [{"params": decay, "weight_decay": config.weight_decay}, {"params": plain, "weight_decay": 0.0}],
        lr=config.lr,
    )


def gate_units(loss_config: LossConfig, extent_m: float) -> float | None:
    return None if loss_config.match_gate_m is None else loss_config.match_gate_m / extent_m


def train_step(
    model: TripAwareTransformer,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    loss_config: LossConfig,
    train_config: TrainConfig,
    step: int,
    extent_m: float,
) -> LossParts:
    """One optimisation step at ``step``'s learning rate; returns the loss parts."""
    model.train()
    for group in optimizer.param_groups:
        group["lr"] = learning_rate(step, train_config)
    preds = model(batch.inputs)
    losses = compute_losses(preds, batch.targets, loss_config, gate_units(loss_config, extent_m))
    optimizer.zero_grad(set_to_none=True)
    losses.total.backward()
    if train_config.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), train_config.grad_clip)
    optimizer.step()
    return losses


def train(
    model: TripAwareTransformer,
    optimizer: torch.optim.Optimizer,
    batches: Iterable[Batch],
    loss_config: LossConfig,
    train_config: TrainConfig,
    extent_m: float,
    start_step: int = 0,
    on_step: Callable[[int, LossParts], bool] | None = None,
) -> int:
    """Run steps from ``start_step`` until ``train_config.steps``, the batches run out, or
    ``on_step(step, losses)`` returns False. Returns the number of steps completed."""
    step = start_step
    for batch in batches:
        if step >= train_config.steps:
            break
        losses = train_step(model, optimizer, batch, loss_config, train_config, step, extent_m)
        step += 1
        if on_step is not None and not on_step(step, losses):
            break
    return step
