"""Checkpoints round-trip through weights-only loading; the learned fuser honours the Fuser contract."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from model_scenes import EXTENT, ground_truth, noisy_trips, tiny

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.errors import ModelError
from egcvmap_stream.fusers import load_learned_fuser
from egcvmap_stream.model.checkpoint import (
    from_bytes,
    make_payload,
    model_from_payload,
    to_bytes,
    weights_hash,
)
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.training import build_model
from egcvmap_stream.weights import write_checkpoint


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    model = build_model(tiny(ModelConfig.anchored()), seed=0)
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    write_checkpoint(make_payload(model, "anchored", {"note": "untrained"}), path)
    return path


def test_payload_round_trips_with_weights_only(checkpoint: Path) -> None:
    payload = torch.load(checkpoint, weights_only=True)
    model = model_from_payload(payload)
    again = model_from_payload(from_bytes(to_bytes(payload)))
    assert weights_hash(model) == weights_hash(again)
    assert payload["card"] == {"note": "untrained"}
    with pytest.raises(ModelError):
        model_from_payload({"format": "something-else"})
    with pytest.raises(ModelError):
        from_bytes(b"not a checkpoint")


def test_learned_fuser_follows_the_fuser_contract(checkpoint: Path) -> None:
    fuser = load_learned_fuser(checkpoint, num_threads=1)
    assert fuser.name == "learned"
    assert weights_hash(fuser.model) in fuser.model_id
    trips = noisy_trips(ground_truth(), 5, seed=4)
    out = fuser.fuse(trips, EXTENT)
    assert out == fuser.fuse(trips, EXTENT)  # deterministic
    assert {e.cls for e in out} == set(ElementClass)
    lo, _, hi, _ = EXTENT.bounds_m
    for e in out:
        assert e.score is not None and 0.0 <= e.score <= 1.0
        assert e.support == 5 and e.element_id is None
        assert e.points.min() >= lo - 1e-9 and e.points.max() <= hi + 1e-9
        if e.cls.is_closed:
            assert len(e.points) == 4 and not np.allclose(e.points[0], e.points[-1])
    assert fuser.fuse([], EXTENT) == []
    confident = load_learned_fuser(checkpoint, score_threshold=0.99, top_k=2)
    assert len(confident.fuse(trips, EXTENT)) <= 2
    batched = fuser.fuse_many([trips, trips[:2]], EXTENT)
    assert len(batched[0]) == len(out)
    for a, b in zip(batched[0], out, strict=True):
        np.testing.assert_allclose(a.points, b.points, atol=1e-4)


def test_missing_checkpoint_is_a_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError):
        load_learned_fuser(tmp_path / "absent.pt")
