"""Latency and throughput of the learned fuser, with the classical fuser in the same run.

    .venv/bin/python bench/bench_learned.py [--tiles 60] [--seed 1000000] [--trips 10]
        [--checkpoint PATH] [--batch 16] [--clock wall|cpu]

Single-tile fusion on one CPU thread, end to end (clustering, features, network,
decoding) and each part alone: median and p99 over the tiles; batched throughput (tiles/s) with
``LearnedFuser.fuse_many``; the network's FLOPs per tile (``FlopCounterMode``) and the
fraction of this machine's measured single-thread matmul GFLOP/s the network reaches.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from smoke import add_smoke_flag, parse_args
from torch.utils.flop_counter import FlopCounterMode

from egcvmap_stream.domain import TileExtent
from egcvmap_stream.fusers import load_learned_fuser
from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.fusion.clustering import cluster_elements
from egcvmap_stream.model.features import collate, tile_features
from egcvmap_stream.model.inference import decode_tile
from egcvmap_stream.sim import SimConfig, simulate_scene

#: The clock every figure is read from: wall time by default; ``--clock cpu`` reads this
#: thread's CPU time instead, which a machine shared with other jobs disturbs far less
#: (the work is single-threaded, so on an idle machine the two agree).
now = time.perf_counter


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def time_fuser(fuse, tiles, extent, repeats: int = 1) -> list[float]:  # type: ignore[no-untyped-def]
    out = []
    for trips in tiles:
        best = float("inf")
        for _ in range(repeats):
            start = now()
            fuse(trips, extent)
            best = min(best, now() - start)
        out.append(best * 1e3)
    return out


def matmul_gflops(n: int = 512, repeats: int = 20) -> float:
    a = torch.randn(n, n)
    b = torch.randn(n, n)
    torch.mm(a, b)
    start = now()
    for _ in range(repeats):
        torch.mm(a, b)
    return 2 * n**3 * repeats / (now() - start) / 1e9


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
    add_smoke_flag(parser, tiles=2, trips=3, batch=2)
    args = parse_args(parser)
    global now
    now = time.thread_time if args.clock == "cpu" else time.perf_counter
    torch.set_num_threads(1)
    extent = TileExtent()
    scenes = [simulate_scene(args.seed + i, SimConfig(n_trips=args.trips)) for i in range(args.tiles)]
    tiles = [s.trips for s in scenes]
    learned = load_learned_fuser(args.checkpoint, num_threads=1)
    classical = ClassicalFuser()
    for trips in tiles[:3]:  # warm-up
        learned.fuse(trips, extent)
    t_classical = time_fuser(classical.fuse, tiles, extent)
    t_learned = time_fuser(learned.fuse, tiles, extent)
    t_cluster = time_fuser(
        lambda trips, ext: cluster_elements(trips, ext, learned.cluster_config), tiles, extent
    )

    start = now()
    for i in range(0, len(tiles), args.batch):
        learned.fuse_many(tiles[i : i + args.batch], extent)
    batched = len(tiles) / (now() - start)

    cfg = learned.config
    anchored = cfg.query_mode == "anchored"
    flops, net_ms, feature_ms, decode_ms = [], [], [], []
    for trips in tiles:
        clusters = cluster_elements(trips, extent, learned.cluster_config) if anchored else []
        start = now()
        f = tile_features(
            trips, clusters, extent, cfg.n_points, cfg.max_trips, cfg.max_elements, cfg.max_members
        )
        inputs = collate([f], cfg.n_points, anchored)
        feature_ms.append((now() - start) * 1e3)
        with torch.inference_mode():
            counter = FlopCounterMode(display=False)
            with counter:
                learned.model(inputs)
            flops.append(counter.get_total_flops())
            start = now()
            preds = learned.model(inputs)
            net_ms.append((now() - start) * 1e3)
        start = now()
        decode_tile(preds, 0, f, extent, learned.score_threshold, learned.top_k)
        decode_ms.append((now() - start) * 1e3)
    gflops = matmul_gflops()
    achieved = sum(flops) / (sum(net_ms) / 1e3) / 1e9

    print(f"## Learned fusion latency ({args.tiles} tiles, {args.trips} trips, 1 thread, seed {args.seed})\n")
    print(f"model: {learned.model_id}; clock: {args.clock}\n")
    print("| fuser | median ms | p99 ms | mean ms |")
    print("|---|---|---|---|")
    for name, t in (
        ("classical", t_classical),
        ("learned (end to end)", t_learned),
        ("  of which clustering", t_cluster),
        ("  of which features and collation", feature_ms),
        ("  of which network forward", net_ms),
        ("  of which decoding", decode_ms),
    ):
        print(f"| {name} | {statistics.median(t):.1f} | {percentile(t, 99):.1f} | {statistics.mean(t):.1f} |")
    print(f"\nbatched learned throughput: {batched:.1f} tiles/s (batches of {args.batch}, 1 thread)")
    print(
        f"network FLOPs per tile: median {statistics.median(flops) / 1e6:.1f} MFLOP "
        f"(max {max(flops) / 1e6:.1f})"
    )
    print(
        f"single-thread matmul: {gflops:.1f} GFLOP/s; network reaches {achieved:.2f} GFLOP/s "
        f"= {100 * achieved / gflops:.1f} % of it"
    )


if __name__ == "__main__":
    main()
