"""Turn a training checkpoint into the shipped weights: drop optimiser state, write the model card.

    .venv/bin/python tools/ship_checkpoint.py runs/mixture_ft/best.pt \
        [--out egcvmap_stream/weights/trip_aware_anchored_mixture.pt] [--metrics CARD.json] \
        [--note "..."]

``--metrics`` is a JSON object of measured test figures (from experiments/experiments.py, or
experiments/baseline_tables.py for the mixture one) that the card carries verbatim; the card
also keeps the training command, seed, steps and minutes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import SCRATCH, add_smoke_flag, parse_args

from egcvmap_stream import weights
from egcvmap_stream.domain import TileExtent
from egcvmap_stream.evaluation import evaluate
from egcvmap_stream.fusers import load_learned_fuser
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.model.checkpoint import make_payload, model_from_payload, weights_hash
from egcvmap_stream.sim import SimConfig, simulate_scene
from egcvmap_stream.weights import read_checkpoint, write_checkpoint

#: The default shipped checkpoint (``--out`` names another, e.g. ``trip_aware_anchored.pt``).
SHIPPED = Path(weights.__file__).parent / weights.DEFAULT_CHECKPOINT
#: Scenes of the CI check (test range, ten trips, normal condition, crowdsourced).
CI_SEEDS = tuple(range(1_500_000, 1_500_020))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", type=Path, nargs="?", default=None, help="a training run's best.pt")
    parser.add_argument("--out", type=Path, default=Path("egcvmap_stream", "weights", SHIPPED.name))
    parser.add_argument("--metrics", type=Path, default=None)
    parser.add_argument("--note", default="")
    add_smoke_flag(parser, checkpoint=SHIPPED, out=SCRATCH)
    args = parse_args(parser)
    if args.checkpoint is None:
        parser.error("the checkpoint to ship is required")
    if args.out.is_dir():
        args.out = args.out / SHIPPED.name
    state, _ = read_checkpoint(args.checkpoint)
    model = model_from_payload(state)
    card = dict(state["card"])
    card["loss_config"] = state.get("loss_config", {})
    card["train_config"] = state.get("train_config", {})
    if args.metrics is not None:
        card["metrics"] = json.loads(args.metrics.read_text())
    if args.note:
        card["note"] = args.note
    card["weights_hash"] = weights_hash(model)
    payload = make_payload(
        model, str(state.get("name", "anchored")), card, {"cluster_config": state.get("cluster_config", {})}
    )
    write_checkpoint(payload, args.out)
    # the figure the CI test checks: mAP on a small fixed simulated set, through the real fuser
    scenes = [simulate_scene(seed, SimConfig(n_trips=10)) for seed in CI_SEEDS]
    fuser = load_learned_fuser(args.out)
    extent = TileExtent()
    result = evaluate([s.ground_truth for s in scenes], [fuser.fuse(s.trips, extent) for s in scenes])
    classical = ClassicalFuser()
    baseline = evaluate([s.ground_truth for s in scenes], [classical.fuse(s.trips, extent) for s in scenes])
    card["ci_check"] = {"seeds": list(CI_SEEDS), "mAP": result.mean_ap, "classical_mAP": baseline.mean_ap}
    write_checkpoint(
        make_payload(
            model,
            str(state.get("name", "anchored")),
            card,
            {"cluster_config": state.get("cluster_config", {})},
        ),
        args.out,
    )
    print(
        f"CI check on {len(CI_SEEDS)} scenes: learned {result.mean_ap:.2f}, classical {baseline.mean_ap:.2f}"
    )
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB), weights {card['weights_hash']}")


if __name__ == "__main__":
    main()
