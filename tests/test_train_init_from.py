"""``egcvmap train --init-from``: fine-tuning starts from the given weights, never ends below them."""

from __future__ import annotations

from pathlib import Path

import torch

from egcvmap_stream.cli import main
from egcvmap_stream.model.checkpoint import model_from_payload, weights_hash
from egcvmap_stream.weights import read_checkpoint


def test_fine_tuning_starts_from_the_shipped_weights_and_keeps_them_unless_validation_improves(
    tmp_path: Path,
) -> None:
    shipped, _ = read_checkpoint(None)
    shipped_hash = weights_hash(model_from_payload(shipped))
    out = tmp_path / "run"
    args = ["train", "--init-from", "shipped", "--out", str(out), "--steps", "2", "--pool", "4",
            "--fresh", "1", "--val-scenes", "2", "--val-every", "2", "--log-every", "1", "--lr", "1e-3"]
    assert main(args) == 0

    last = torch.load(out / "last.pt", weights_only=True)
    best = torch.load(out / "best.pt", weights_only=True)
    assert last["card"]["init_from"]["weights_hash"] == shipped_hash
    assert last["model_config"] == shipped["model_config"]
    history = last["card"]["validation"]
    assert [h["step"] for h in history] == [0, 2]  # the starting point is validated first
    assert weights_hash(model_from_payload(last)) != shipped_hash  # two steps trained it
    if history[1]["val_map"] > history[0]["val_map"]:
        assert weights_hash(model_from_payload(best)) == weights_hash(model_from_payload(last))
    else:  # not better on validation: the best checkpoint is the starting point itself
        assert weights_hash(model_from_payload(best)) == shipped_hash


def test_a_fresh_model_takes_the_sizes_asked_and_a_fine_tune_refuses_them(tmp_path: Path) -> None:
    out = tmp_path / "small"
    args = ["train", "--out", str(out), "--steps", "1", "--pool", "2", "--fresh", "1", "--val-scenes", "1",
            "--val-every", "1", "--d-model", "32", "--ffn-dim", "48", "--encoder-layers", "1",
            "--decoder-layers", "1"]
    assert main(args) == 0
    last = torch.load(out / "last.pt", weights_only=True)
    sizes = {k: last["model_config"][k] for k in ("d_model", "ffn_dim", "encoder_layers", "decoder_layers")}
    assert sizes == {"d_model": 32, "ffn_dim": 48, "encoder_layers": 1, "decoder_layers": 1}
    model = model_from_payload(last)
    assert model.encoder.null.shape[-1] == 32 and len(model.decoder.layers) == 1

    refused = [
        ["--init-from", "shipped", "--d-model", "32"],  # a checkpoint keeps its own sizes
        ["--d-model", "30"],  # not shared evenly by the 4 heads
        ["--decoder-layers", "0"],
    ]
    for extra in refused:
        assert main(["train", "--out", str(tmp_path / "refused"), "--steps", "1", *extra]) == 2
    assert not (tmp_path / "refused" / "last.pt").exists()
