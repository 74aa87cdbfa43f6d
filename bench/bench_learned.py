"""Latency and throughput of the learned fuser, with the classical fuser in the same run.

    .venv/bin/python bench/bench_learned.py [--tiles 60] [--seed 1000000] [--trips 10]
        [--checkpoint PATH] [--batch 16] [--clock wall|cpu] [--repeats 1] [--base DIR [--rounds 2]]

Single-tile fusion on one CPU thread, end to end (clustering, features, network,
decoding) and each part alone: median and p99 over the tiles (per tile the fastest of
``--repeats`` runs); batched throughput (tiles/s) with
``LearnedFuser.fuse_many``; the network's FLOPs per tile (``FlopCounterMode``) and the
fraction of this machine's measured single-thread matmul GFLOP/s the network reaches.

``--base DIR`` (a directory holding another commit of the package, e.g. ``git worktree add
/tmp/base 0ddc683``) measures that checkout and this one side by side: each in its own
subprocess (``PYTHONPATH`` set to it), the two alternating ``--rounds`` times; prints each
one's table (medians over all its rounds), the ratios base / current of every part, and
whether both made the same predictions (the network's final points, logits and corners) and
the same fused elements, tile by tile.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from smoke import add_smoke_flag, parse_args
from torch.utils.flop_counter import FlopCounterMode

from egcvmap_stream.domain import MapElement, TileExtent
from egcvmap_stream.fusers import load_learned_fuser
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.clustering import cluster_elements
from egcvmap_stream.model.features import collate, tile_features
from egcvmap_stream.model.inference import decode_tile
from egcvmap_stream.sim import SimConfig, simulate_scene

HERE = Path(__file__).resolve().parents[1]
#: The parts every run times, in the order the tables show them.
PARTS = (
    ("classical", "classical"),
    ("learned", "learned (end to end)"),
    ("clustering", "  of which clustering"),
    ("features", "  of which features and collation"),
    ("network", "  of which network forward"),
    ("decoding", "  of which decoding"),
)

#: The clock every figure is read from: wall time by default; ``--clock cpu`` reads this
#: thread's CPU time instead, which a machine shared with other jobs disturbs far less
#: (the work is single-threaded, so on an idle machine the two agree).
now = time.perf_counter


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


#: Runs of each timed call; the fastest counts (``--repeats``).
REPEATS = [1]


def best_ms(call: Callable[[], Any]) -> tuple[float, Any]:
    """The fastest of ``REPEATS`` runs of ``call`` in milliseconds, and its result."""
    best = float("inf")
    for _ in range(REPEATS[0]):
        start = now()
        result = call()
        best = min(best, (now() - start) * 1e3)
    return best, result


def time_fuser(
    fuse: Callable[[Any, TileExtent], Any],
    tiles: list[Any],
    extent: TileExtent,
    outputs: list[Any] | None = None,
) -> list[float]:
    """Milliseconds of ``fuse(trips, extent)`` per tile; its results appended to ``outputs``."""
    out = []
    for trips in tiles:
        ms, result = best_ms(lambda: fuse(trips, extent))  # noqa: B023 (called at once)
        out.append(ms)
        if outputs is not None:
            outputs.append(result)
    return out


def matmul_gflops(n: int = 512, repeats: int = 20) -> float:
    a = torch.randn(n, n)
    b = torch.randn(n, n)
    torch.mm(a, b)
    start = now()
    for _ in range(repeats):
        torch.mm(a, b)
    return 2 * n**3 * repeats / (now() - start) / 1e9


def digest(*arrays: np.ndarray) -> str:
    out = hashlib.sha256()
    for array in arrays:
        out.update(np.ascontiguousarray(array).tobytes())
    return out.hexdigest()[:16]


def elements_digest(elements: list[MapElement]) -> str:
    scores = np.array([e.score or 0.0 for e in elements])
    classes = np.frombuffer("".join(e.cls.value for e in elements).encode(), np.uint8)
    return digest(scores, classes, *(np.asarray(e.points) for e in elements))


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """One checkout's figures: milliseconds per part and tile, throughput, FLOPs, digests."""
    torch.set_num_threads(1)
    extent = TileExtent()
    scenes = [simulate_scene(args.seed + i, SimConfig(n_trips=args.trips)) for i in range(args.tiles)]
    tiles = [s.trips for s in scenes]
    learned = load_learned_fuser(args.checkpoint, num_threads=1)
    classical = ClassicalFuser()
    for trips in tiles[:3]:  # warm-up
        learned.fuse(trips, extent)
    fused: list[list[MapElement]] = []
    ms = {
        "classical": time_fuser(classical.fuse, tiles, extent),
        "learned": time_fuser(learned.fuse, tiles, extent, fused),
        "clustering": time_fuser(
            lambda trips, ext: cluster_elements(trips, ext, learned.cluster_config), tiles, extent
        ),
        "features": [],
        "network": [],
        "decoding": [],
    }

    start = now()
    for i in range(0, len(tiles), args.batch):
        learned.fuse_many(tiles[i : i + args.batch], extent)
    batched = len(tiles) / (now() - start)

    cfg = learned.config
    anchored = cfg.query_mode == "anchored"

    def features_of(trips: Any, clusters: Any) -> tuple[Any, Any]:
        f = tile_features(
            trips, clusters, extent, cfg.n_points, cfg.max_trips, cfg.max_elements, cfg.max_members
        )
        return f, collate([f], cfg.n_points, anchored)

    flops, predictions, all_inputs = [], [], []
    for trips in tiles:
        clusters = cluster_elements(trips, extent, learned.cluster_config) if anchored else []
        t, (f, inputs) = best_ms(lambda: features_of(trips, clusters))  # noqa: B023 (called at once)
        ms["features"].append(t)
        all_inputs.append(inputs)
        with torch.inference_mode():
            counter = FlopCounterMode(display=False)
            with counter:
                learned.model(inputs)
            flops.append(counter.get_total_flops())
            t, preds = best_ms(lambda: learned.model(inputs))  # noqa: B023 (called at once)
            ms["network"].append(t)
        final = [preds.final.points.numpy(), preds.final.logits.numpy()]
        predictions.append(digest(*final, *([] if preds.corners is None else [preds.corners.numpy()])))
        t, _ = best_ms(lambda: decode_tile(preds, 0, f, extent, learned.score_threshold, learned.top_k))  # noqa: B023
        ms["decoding"].append(t)
    if args.profile:
        profile_network(learned.model, all_inputs)
    gflops = matmul_gflops()
    achieved = sum(flops) / (sum(ms["network"]) / 1e3) / 1e9
    return {"ms": ms, "batched": batched, "flops": flops, "gflops": gflops, "achieved": achieved,
            "model_id": learned.model_id, "predictions": predictions,
            "fused": [elements_digest(elements) for elements in fused]}


def profile_network(model: Any, inputs: list[Any], rows: int = 15) -> None:
    """``torch.profiler`` over one forward per tile: events per forward and self time by op."""
    from torch.profiler import ProfilerActivity, profile

    with torch.inference_mode(), profile(activities=[ProfilerActivity.CPU]) as prof:
        for x in inputs:
            model(x)
    events = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    total = sum(e.self_cpu_time_total for e in events)
    print(f"network profile: {sum(e.count for e in events) / len(inputs):.0f} aten events per forward "
          f"over {len(inputs)} tiles\n")
    print("| op | calls per forward | self time share |")
    print("|---|---|---|")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:rows]:
        print(f"| {e.key} | {e.count / len(inputs):.0f} | {100 * e.self_cpu_time_total / total:.1f} % |")
    print()


def print_table(result: dict[str, Any], args: argparse.Namespace, where: str = "") -> None:
    print(f"## Learned fusion latency ({args.tiles} tiles, {args.trips} trips, 1 thread, seed {args.seed})"
          f"{where}\n")
    print(f"model: {result['model_id']}; clock: {args.clock}\n")
    print("| fuser | median ms | p99 ms | mean ms |")
    print("|---|---|---|---|")
    for key, name in PARTS:
        t = result["ms"][key]
        print(f"| {name} | {statistics.median(t):.1f} | {percentile(t, 99):.1f} | {statistics.mean(t):.1f} |")
    flops, gflops, achieved = result["flops"], result["gflops"], result["achieved"]
    print(f"\nbatched learned throughput: {result['batched']:.1f} tiles/s "
          f"(batches of {args.batch}, 1 thread)")
    print(f"network FLOPs per tile: median {statistics.median(flops) / 1e6:.1f} MFLOP "
          f"(max {max(flops) / 1e6:.1f})")
    print(f"single-thread matmul: {gflops:.1f} GFLOP/s; network reaches {achieved:.2f} GFLOP/s "
          f"= {100 * achieved / gflops:.1f} % of it\n")


def run_tree(tree: Path, args: argparse.Namespace) -> dict[str, Any]:
    """``measure`` in a subprocess importing the package of ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--measure", "--tiles", str(args.tiles),
           "--seed", str(args.seed), "--trips", str(args.trips), "--batch", str(args.batch),
           "--clock", args.clock, "--repeats", str(args.repeats)] + (["--profile"] if args.profile else [])
    if args.checkpoint is not None:
        cmd += ["--checkpoint", str(args.checkpoint)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise SystemExit(f"error: measuring {tree} failed:\n{out.stderr.strip()}")
    *printed, last = out.stdout.strip().splitlines()
    result: dict[str, Any] = json.loads(last)
    result["printed"] = printed  # the profile, where asked for
    return result


def compare(args: argparse.Namespace) -> None:
    """Both checkouts' tables (medians over all rounds) and the ratios base / current."""
    if not (args.base / "egcvmap_stream").is_dir():
        raise SystemExit(f"error: --base: {args.base} holds no egcvmap_stream/ package")
    trees = {"base": args.base.resolve(), "current": HERE}
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
    for _ in range(args.rounds):
        for name, tree in trees.items():
            runs[name].append(run_tree(tree, args))
    merged = {}
    for name, tree in trees.items():
        rs = runs[name]
        merged[name] = dict(rs[-1], ms={key: [x for r in rs for x in r["ms"][key]] for key, _ in PARTS},
                            batched=statistics.median(r["batched"] for r in rs))
        where = "this checkout" if tree == HERE else str(tree)
        print_table(merged[name], args, f": {name} ({where}), {args.rounds} rounds")
        print("\n".join(rs[-1]["printed"]))
    b, c = merged["base"], merged["current"]
    print(f"ratio base / current of the medians ({args.rounds} alternating rounds, clock {args.clock}):\n")
    print("| part | base ms | current ms | base / current |")
    print("|---|---|---|---|")
    for key, name in PARTS:
        mb, mc = statistics.median(b["ms"][key]), statistics.median(c["ms"][key])
        print(f"| {name.strip()} | {mb:.2f} | {mc:.2f} | {mb / mc:.2f}x |")
    print(f"| batched throughput (tiles/s) | {b['batched']:.1f} | {c['batched']:.1f} | "
          f"{c['batched'] / b['batched']:.2f}x |")
    same = all(r["predictions"] == runs["base"][0]["predictions"] for rs in runs.values() for r in rs)
    same_fused = all(r["fused"] == runs["base"][0]["fused"] for rs in runs.values() for r in rs)
    print(f"\npredictions identical (final points, logits, corners; {args.tiles} tiles, every round): "
          f"{'yes' if same else 'NO'}")
    print(f"fused elements identical (classes, points, scores): {'yes' if same_fused else 'NO'}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tiles", type=int, default=60)
    parser.add_argument("--seed", type=int, default=1_000_000)
    parser.add_argument("--trips", type=int, default=10)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="wall time, or this thread's CPU time (steadier on a shared machine)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs of each timed call per tile; the fastest counts")
    parser.add_argument("--profile", action="store_true",
                        help="also profile the network (one forward per tile): op counts, time per op")
    parser.add_argument("--base", type=Path, help="a checkout of the commit to compare with")
    parser.add_argument("--rounds", type=int, default=2, help="alternating runs of each checkout (--base)")
    parser.add_argument("--measure", action="store_true", help=argparse.SUPPRESS)
    add_smoke_flag(parser, tiles=2, trips=3, batch=2, base=HERE, rounds=1, profile=True)
    args = parse_args(parser)
    global now
    now = time.thread_time if args.clock == "cpu" else time.perf_counter
    REPEATS[0] = args.repeats
    if args.measure:
        print(json.dumps(measure(args)))
    elif args.base is not None:
        compare(args)
    else:
        print_table(measure(args), args)


if __name__ == "__main__":
    main()
