"""``egcvmap train``: train the Trip-Aware Transformer on freshly simulated scenes.

    egcvmap train --config anchored --out runs/anchored [--minutes M] [--steps N] [--seed S] [--resume]

Scenes come from the simulator with every condition and fleet mode, 1-10 trips and
occasional map changes, over all layout families but one (``HELD_OUT_FAMILY``, kept for
testing). Scene seeds stay below ``VALIDATION_SEED`` (validation 800000+, evaluation sets
900000+ and 1000000+ are never trained on). A pool of samples is refreshed with fresh
scenes every step; batches are drawn from it with a random symmetry of the tile and a
random trip order. Given the seed and ``--steps`` the run is deterministic; ``--minutes``
only stops it early (and, without ``--steps``, sizes the schedule from the measured speed).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import shlex
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

HELD_OUT_FAMILY = "skewed_junction"
VALIDATION_SEED = 800_000
TRAIN_SEED_LIMIT = 800_000


def _anchored_loss() -> Any:
    from egcvmap_stream.model.config import LossConfig

    # residual refinement: point terms weigh more than for learned queries, far pairs are
    # background, and scores learn localisation quality (what AP ranks by)
    return LossConfig(p2p=15.0, corner=5.0, match_gate_m=2.0, quality_thresholds_m=(0.5, 1.0, 1.5))


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", help="train the Trip-Aware Transformer on simulated scenes",
        description="Train the Trip-Aware Transformer on freshly simulated scenes (every condition and "
        f"fleet mode, 1 to --max-trips trips, occasional map changes; the {HELD_OUT_FAMILY} family and "
        f"seeds from {VALIDATION_SEED} on are never trained on). Writes OUT/last.pt, OUT/best.pt (best "
        "validation mAP) and a log. Deterministic given --seed and --steps.")
    p.add_argument("--config", choices=("paper", "anchored"), default="anchored",
                   help="model: the paper's learned queries, or anchored residual refinement (shipped)")
    p.add_argument("--out", type=Path, required=True, help="run directory (checkpoints, log)")
    p.add_argument("--minutes", type=float, default=None, help="wall-clock budget")
    p.add_argument("--steps", type=int, default=None, help="schedule length (default: from --minutes)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene stream and the initial weights")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument(
        "--init-from",
        type=Path,
        default=None,
        metavar="CHECKPOINT",
        help="start from this checkpoint's weights and configuration (fine-tuning; a fresh optimiser "
        "and schedule); 'shipped' names the default shipped checkpoint, package:NAME another shipped one",
    )
    p.add_argument(
        "--reset-best",
        action="store_true",
        help="on resume, forget the best validation mAP so far (after the anchors' code changed)",
    )
    p.add_argument("--batch-size", type=int, default=8, help="samples per optimiser step")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate (default: 5e-4)")
    p.add_argument("--pool", type=int, default=384, help="samples kept for batching")
    p.add_argument("--fresh", type=int, default=2, help="fresh scenes simulated per step")
    p.add_argument("--val-scenes", type=int, default=48, help="validation scenes (seeds from "
                   f"{VALIDATION_SEED})")
    p.add_argument("--val-every", type=int, default=150, metavar="STEPS", help="validate every STEPS steps")
    p.add_argument("--log-every", type=int, default=10, metavar="STEPS", help="log a line every STEPS steps")
    p.add_argument("--max-trips", type=int, default=10, help="most trips per training scene")
    p.add_argument("--no-trip-encoding", action="store_true", help="ablation: no trip-aware embeddings")
    p.add_argument("--no-segmentation", action="store_true", help="ablation: no segmentation branch")
    p.add_argument("--segmentation", action="store_true", help="add the segmentation branch (anchored)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--d-model", type=int, default=None, metavar="WIDTH",
                   help="token width of a fresh model (default: the configuration's, 64)")
    p.add_argument("--ffn-dim", type=int, default=None,
                   help="feed-forward width of a fresh model (default 128)")
    p.add_argument("--encoder-layers", type=int, default=None,
                   help="encoder layers of a fresh model (default 2)")
    p.add_argument("--decoder-layers", type=int, default=None,
                   help="decoder layers of a fresh model (default: 2 anchored, 6 paper)")
    p.add_argument(
        "--noise",
        choices=("standard", "whole-line", "fragmented", "mixture"),
        default="standard",
        help="perception-noise model of the training and validation scenes (the held-out one is not offered)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from egcvmap_stream.commands.train_data import SampleSource, validation_set
    from egcvmap_stream.evaluation import evaluate
    from egcvmap_stream.fusion.clustering import ClusterConfig
    from egcvmap_stream.model.checkpoint import make_payload, model_from_payload, weights_hash
    from egcvmap_stream.model.config import LossConfig, ModelConfig, TrainConfig
    from egcvmap_stream.model.inference import decode_batch
    from egcvmap_stream.model.training import augment, build_model, make_batch, make_optimizer, train_step
    from egcvmap_stream.weights import read_checkpoint, write_checkpoint

    torch.set_num_threads(args.threads)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    command = (
        shlex.join(["egcvmap", *sys.argv[1:]])
        if sys.argv[0].endswith("egcvmap")
        else shlex.join(["egcvmap", "train", *sys.argv[2:]])
    )
    state: dict[str, Any] | None = None
    initial: dict[str, Any] | None = None
    if args.init_from is not None and args.resume and (out / "last.pt").is_file():
        pass  # the run's own state already holds the fine-tuned weights
    elif args.init_from is not None:
        initial, _ = read_checkpoint(None if str(args.init_from) == "shipped" else args.init_from)
    if args.resume and (out / "last.pt").is_file():
        state, _ = read_checkpoint(out / "last.pt")
        model_cfg = ModelConfig.from_dict(state["model_config"])
        loss_cfg = LossConfig.from_dict(state["loss_config"])
        train_cfg = TrainConfig.from_dict(state["train_config"])
        run_args = state["run_args"]
    else:
        if initial is not None:
            model_cfg = ModelConfig.from_dict(initial["model_config"])
        else:
            model_cfg = ModelConfig.anchored() if args.config == "anchored" else ModelConfig.paper()
        if args.no_trip_encoding:
            model_cfg = replace(model_cfg, trip_encoding=False)
        if args.no_segmentation:
            model_cfg = replace(model_cfg, segmentation=False)
        if args.segmentation:
            model_cfg = replace(model_cfg, segmentation=True)
        sizes = {
            "d_model": args.d_model,
            "ffn_dim": args.ffn_dim,
            "encoder_layers": args.encoder_layers,
            "decoder_layers": args.decoder_layers,
        }
        sizes = {name: value for name, value in sizes.items() if value is not None}
        if sizes and initial is not None:
            print("egcvmap train: --d-model, --ffn-dim, --encoder-layers and --decoder-layers size a fresh "
                  "model; --init-from keeps its checkpoint's sizes", file=sys.stderr)
            return 2
        if any(value < 1 for value in sizes.values()):
            print("egcvmap train: --d-model, --ffn-dim, --encoder-layers and --decoder-layers must be at "
                  "least 1", file=sys.stderr)
            return 2
        multiple = math.lcm(4, model_cfg.n_heads)
        if sizes.get("d_model", multiple) % multiple:
            print(f"egcvmap train: --d-model must be a multiple of {multiple} (its {model_cfg.n_heads} heads "
                  "share it; the trip and element embeddings take a quarter)", file=sys.stderr)
            return 2
        model_cfg = replace(model_cfg, **sizes)
        loss_cfg = _anchored_loss() if model_cfg.query_mode == "anchored" else LossConfig()
        lr = args.lr if args.lr is not None else 5e-4
        train_cfg = TrainConfig(lr=lr, batch_size=args.batch_size, steps=args.steps or 0)
        run_args = {
            "config": args.config,
            "seed": args.seed,
            "pool": args.pool,
            "fresh": args.fresh,
            "max_trips": args.max_trips,
            "val_scenes": args.val_scenes,
            "command": command,
            "held_out_family": HELD_OUT_FAMILY,
            "noise": args.noise,
        }
        if initial is not None:
            init_model = model_from_payload(initial)
            run_args["init_from"] = {
                "path": str(args.init_from),
                "weights_hash": weights_hash(init_model),
                "step": int(initial.get("card", {}).get("step", 0)),
            }
    noise = str(run_args.get("noise", "standard"))
    source = SampleSource(
        seed=run_args["seed"],
        model_config=model_cfg,
        pool_size=run_args["pool"],
        fresh_per_step=run_args["fresh"],
        max_trips=run_args["max_trips"],
        held_out_family=HELD_OUT_FAMILY,
        seed_limit=TRAIN_SEED_LIMIT,
        noise=noise,
    )
    def fresh_model() -> Any:
        if initial is None:
            return build_model(model_cfg, seed=run_args["seed"])
        return model_from_payload(initial).train()

    model = fresh_model()
    optimizer = make_optimizer(model, train_cfg)
    step, best_map, history = 0, -1.0, []
    minutes_before = 0.0
    if state is not None:
        model = model_from_payload(state)
        optimizer = make_optimizer(model, train_cfg)
        optimizer.load_state_dict(state["optimizer"])
        step, best_map, history = int(state["step"]), float(state["best_map"]), list(state["history"])
        minutes_before = float(state["card"].get("minutes", 0.0))
        if args.reset_best:
            best_map = -1.0
    clock = time.monotonic
    started = clock()
    deadline = started + args.minutes * 60.0 if args.minutes else None
    print(f"building the sample pool ({run_args['pool']} scenes) ...", file=sys.stderr, flush=True)
    source.fill(until_step=step)
    val = validation_set(VALIDATION_SEED, run_args["val_scenes"], model_cfg, HELD_OUT_FAMILY, noise=noise)
    print(
        f"pool ready in {clock() - started:.0f} s; validation classical mAP {val.classical_map:.2f}",
        file=sys.stderr,
        flush=True,
    )

    def validate() -> float:
        model.eval()
        with torch.inference_mode():
            preds = [
                decode_batch(
                    model(make_batch(chunk, model_cfg).inputs), [s.features for s in chunk], val.extent
                )
                for chunk in (val.samples[i : i + 16] for i in range(0, len(val.samples), 16))
            ]
        flat = [m for chunk in preds for m in chunk]
        return float(evaluate(val.ground_truths, flat).mean_ap)

    def save(name: str) -> None:
        card = {
            "command": run_args["command"],
            "seed": run_args["seed"],
            "step": step,
            "validation": history,
            "held_out_family": HELD_OUT_FAMILY,
            "noise": noise,
            "train_seeds": f"< {TRAIN_SEED_LIMIT}",
            "validation_seeds": f"{VALIDATION_SEED}+",
            "minutes": round(minutes_before + (clock() - started) / 60.0, 1),
            "classical_val_map": val.classical_map,
            "init_from": run_args.get("init_from"),
            "training_data": (
                f"simulated scenes (seeds < {TRAIN_SEED_LIMIT}), every family but {HELD_OUT_FAMILY}, "
                "normal/rain/night, crowdsourced and ego fleets, 1-10 trips, 15 % with a map change; "
                "dihedral augmentation and shuffled trip order"
            ),
        }
        payload = make_payload(
            model,
            run_args["config"],
            card,
            {
                "loss_config": loss_cfg.to_dict(),
                "train_config": train_cfg.to_dict(),
                "run_args": run_args,
                "optimizer": optimizer.state_dict(),
                "step": step,
                "best_map": best_map,
                "history": history,
                "cluster_config": asdict(ClusterConfig()),
            },
        )
        write_checkpoint(payload, out / name)

    if train_cfg.steps == 0:  # size the schedule from the measured speed
        probe_start = clock()
        for k in range(5):
            batch = make_batch(
                [augment(s, np.random.default_rng([run_args["seed"], 10**9 + k])) for s in source.draw(k)],
                model_cfg,
            )
            train_step(model, optimizer, batch, loss_cfg, train_cfg, 0, 60.0)
        per_step = (clock() - probe_start) / 5
        remaining = (deadline - clock()) if deadline else 3600.0
        total = max(int(0.92 * remaining / per_step), 50)
        train_cfg = replace(train_cfg, steps=total)
        model = fresh_model()  # the probe's updates are discarded
        optimizer = make_optimizer(model, train_cfg)
        print(f"schedule: {total} steps at {per_step:.2f} s/step", file=sys.stderr, flush=True)
    run_args["command"] = (
        run_args["command"]
        if "--steps" in run_args["command"]
        else (f"{run_args['command']} --steps {train_cfg.steps}")
    )
    if initial is not None and step == 0:  # the starting point is the score to beat
        m = validate()
        history.append({"step": 0, "val_map": m})
        print(f"validation mAP {m:.2f} of the initial weights (classical {val.classical_map:.2f})",
              file=sys.stderr, flush=True)
        best_map = m
        save("best.pt")
    window_start, window_steps = clock(), 0
    while step < train_cfg.steps:
        rng = np.random.default_rng([run_args["seed"], step])
        batch = make_batch([augment(s, rng) for s in source.draw(step)], model_cfg)
        parts = train_step(model, optimizer, batch, loss_cfg, train_cfg, step, 60.0)
        step += 1
        window_steps += 1
        source.refresh(step)
        if step % args.log_every == 0 or step == train_cfg.steps:
            rate = window_steps / max(clock() - window_start, 1e-9)
            f = parts.as_floats()
            print(
                f"step {step}/{train_cfg.steps} loss {f['total']:.4f} cls {f['cls']:.4f} p2p {f['p2p']:.4f} "
                f"dir {f['direction']:.4f} corner {f['corner']:.4f} seg {f['seg']:.4f} "
                f"| {rate:.2f} steps/s {rate * train_cfg.batch_size:.1f} tiles/s "
                f"| {(clock() - started) / 60:.1f} min",
                file=sys.stderr,
                flush=True,
            )
            window_start, window_steps = clock(), 0
        last = step == train_cfg.steps or (deadline is not None and clock() > deadline)
        if step % args.val_every == 0 or last:
            m = validate()
            history.append({"step": step, "val_map": m})
            print(
                f"validation mAP {m:.2f} at step {step} (classical {val.classical_map:.2f})",
                file=sys.stderr,
                flush=True,
            )
            if m > best_map:
                best_map = m
                save("best.pt")
            save("last.pt")
        if last:
            break
    (out / "summary.json").write_text(
        json.dumps(
            {
                "steps": step,
                "best_val_map": best_map,
                "classical_val_map": val.classical_map,
                "history": history,
                "command": run_args["command"],
            },
            indent=2,
        )
    )
    print(f"done: {step} steps, best validation mAP {best_map:.2f}", file=sys.stderr, flush=True)
    return 0
