"""The shipped checkpoint loads weights-only, carries its card, and reaches its documented mAP."""

from __future__ import annotations

from importlib import resources

import pytest
import torch

from egcvmap_stream.domain import TileExtent
from egcvmap_stream.evaluation import evaluate
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.sim import SimConfig, simulate_scene
from egcvmap_stream.weights import DEFAULT_CHECKPOINT


def test_shipped_checkpoint_loads_with_weights_only() -> None:
    ref = resources.files("egcvmap_stream.weights").joinpath(DEFAULT_CHECKPOINT)
    with resources.as_file(ref) as path:
        payload = torch.load(path, weights_only=True)
        assert path.stat().st_size < 8_000_000
    card = payload["card"]
    for key in ("command", "seed", "step", "training_data", "metrics", "ci_check"):
        assert key in card, key
    assert payload["model_config"]["query_mode"] == "anchored"


def test_shipped_model_reaches_its_documented_map_on_a_small_fixed_set() -> None:
    fuser = make_fuser("learned")
    check = fuser.card["ci_check"]  # type: ignore[attr-defined]
    scenes = [simulate_scene(seed, SimConfig(n_trips=10)) for seed in check["seeds"]]
    extent = TileExtent()
    result = evaluate([s.ground_truth for s in scenes], [fuser.fuse(s.trips, extent) for s in scenes])
    assert result.mean_ap == pytest.approx(check["mAP"], abs=0.5)
