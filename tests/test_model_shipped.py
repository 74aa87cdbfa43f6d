"""Every shipped checkpoint loads weights-only, carries its card, and reaches its documented mAP."""

from __future__ import annotations

from importlib import resources

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from egcvmap_stream.domain import TileExtent
from egcvmap_stream.errors import ModelError
from egcvmap_stream.evaluation import evaluate
from egcvmap_stream.fusers import load_learned_fuser, make_fuser
from egcvmap_stream.fusion.clustering import cluster_elements
from egcvmap_stream.fusion.learned import cluster_config_from
from egcvmap_stream.model.checkpoint import model_from_payload, weights_hash
from egcvmap_stream.model.features import collate, tile_features
from egcvmap_stream.sim import SimConfig, simulate_scene
from egcvmap_stream.weights import (
    DEFAULT_CHECKPOINT,
    PACKAGE_PREFIX,
    SHIPPED_CHECKPOINTS,
    SIMULATOR_NOISE_CHECKPOINT,
    SMALL_CHECKPOINT,
    read_checkpoint,
    shipped_checkpoint_with_weights,
)


@pytest.mark.parametrize("name", SHIPPED_CHECKPOINTS)
def test_shipped_checkpoint_loads_with_weights_only(name: str) -> None:
    ref = resources.files("egcvmap_stream.weights").joinpath(name)
    with resources.as_file(ref) as path:
        payload = torch.load(path, weights_only=True)
        assert path.stat().st_size < 8_000_000
    card = payload["card"]
    for key in ("command", "seed", "step", "training_data", "metrics", "ci_check"):
        assert key in card, key
    assert payload["model_config"]["query_mode"] == "anchored"


@pytest.mark.parametrize("name", SHIPPED_CHECKPOINTS)
def test_shipped_model_reaches_its_documented_map_on_a_small_fixed_set(name: str) -> None:
    fuser = make_fuser("learned") if name == DEFAULT_CHECKPOINT else load_learned_fuser(PACKAGE_PREFIX + name)
    check = fuser.card["ci_check"]  # type: ignore[attr-defined]
    scenes = [simulate_scene(seed, SimConfig(n_trips=10)) for seed in check["seeds"]]
    extent = TileExtent()
    result = evaluate([s.ground_truth for s in scenes], [fuser.fuse(s.trips, extent) for s in scenes])
    assert result.mean_ap == pytest.approx(check["mAP"], abs=0.5)


def test_an_unknown_shipped_name_is_refused_naming_the_shipped_ones() -> None:
    with pytest.raises(ModelError, match=r"no shipped checkpoint 'nope\.pt'.*trip_aware_anchored\.pt"):
        read_checkpoint(PACKAGE_PREFIX + "nope.pt")


def test_the_default_is_the_checkpoint_fine_tuned_on_the_noise_mixture() -> None:
    default, where = read_checkpoint(None)
    assert where == PACKAGE_PREFIX + DEFAULT_CHECKPOINT
    card = default["card"]
    assert card["noise"] == "mixture" and "few-vehicles held out" in card["note"]
    simulator_noise, _ = read_checkpoint(PACKAGE_PREFIX + SIMULATOR_NOISE_CHECKPOINT)
    assert "noise" not in simulator_noise["card"]  # trained on the standard model alone
    # fine-tuned from the other shipped checkpoint, whose weights the card names
    assert card["init_from"]["weights_hash"] == simulator_noise["card"]["weights_hash"]
    assert make_fuser("learned").model_id.startswith(f"learned/anchored/{card['weights_hash']}+")


@pytest.mark.parametrize("name", SHIPPED_CHECKPOINTS)
def test_a_shipped_checkpoint_is_found_by_the_weights_its_card_names(name: str) -> None:
    payload, _ = read_checkpoint(PACKAGE_PREFIX + name)
    recorded = weights_hash(model_from_payload(payload))  # what a recording stores
    assert payload["card"]["weights_hash"] == recorded
    assert shipped_checkpoint_with_weights(recorded) == PACKAGE_PREFIX + name


def test_weights_no_shipped_checkpoint_holds_are_not_found() -> None:
    assert shipped_checkpoint_with_weights("000000000000") is None
    assert shipped_checkpoint_with_weights("none") is None


def test_the_small_checkpoint_is_a_network_of_far_less_work_trained_from_scratch_on_the_mixture() -> None:
    small, _ = read_checkpoint(PACKAGE_PREFIX + SMALL_CHECKPOINT)
    default, _ = read_checkpoint(None)
    card = small["card"]
    assert card["noise"] == "mixture" and "few-vehicles held out" in card["note"]
    assert card["init_from"] is None  # its own training run, not a fine-tune of the others
    config = small["model_config"]
    assert (config["d_model"], config["decoder_layers"]) == (32, 1)
    small_model, default_model = model_from_payload(small), model_from_payload(default)
    counts = [sum(p.numel() for p in m.parameters()) for m in (small_model, default_model)]
    assert counts[0] < counts[1] / 3
    # the arithmetic of one forward on the same ten-trip tile, counted (not timed)
    scene = simulate_scene(1_000_000, SimConfig(n_trips=10))
    extent = TileExtent()
    clusters = cluster_elements(scene.trips, extent, cluster_config_from(small))
    assert cluster_config_from(small) == cluster_config_from(default)  # the same anchors for both
    flops = []
    for model in (small_model, default_model):
        cfg = model.config
        features = tile_features(scene.trips, clusters, extent, cfg.n_points, cfg.max_trips, cfg.max_elements,
                                 cfg.max_members)
        counter = FlopCounterMode(display=False)
        with counter, torch.inference_mode():
            model(collate([features], cfg.n_points, True))
        flops.append(counter.get_total_flops())
    assert 0 < flops[0] < flops[1] / 3
