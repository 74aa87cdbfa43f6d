"""The learned fuser's network eager and under ``torch.compile``, one thread, on simulated tiles.

Builds each tile's model inputs as ``LearnedFuser`` does (clustering, features, collation),
times the network's forward pass eagerly (per tile the fastest of ``--repeats``, thread CPU
time), then compiles the model (inductor, dynamic shapes) and reports the first compilation's
wall time, the wall time of the first pass over all tiles (recompilations for new shapes),
the compiled forward's median and the largest difference of its final points (normalised to
the tile) and logits from the eager ones.

    .venv/bin/python experiments/network_compile.py [--tiles 16] [--seed 1000000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.domain import TileExtent
from egcvmap_stream.fusers import load_learned_fuser
from egcvmap_stream.fusion.clustering import cluster_elements
from egcvmap_stream.model.features import collate, tile_features
from egcvmap_stream.sim import SimConfig, simulate_scene


def best_ms(model: Any, inputs: Any, repeats: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.thread_time()
        with torch.inference_mode():
            out = model(inputs)
        best = min(best, time.thread_time() - t0)
    return best * 1e3, out


def network_args(description: str, tiles: int, repeats: int) -> argparse.Namespace:
    """The options both network experiments take (``--tiles``, ``--seed``, ``--repeats``, ``--smoke``)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--tiles", type=int, default=tiles)
    parser.add_argument("--seed", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=repeats)
    add_smoke_flag(parser, tiles=1, repeats=1)
    return parse_args(parser)


def simulated_inputs(tiles: int, seed: int) -> tuple[Any, list[Any]]:
    """The shipped model (eval mode, one thread) and its inputs for ``tiles`` simulated ten-trip
    tiles from ``seed`` on, built as ``LearnedFuser`` builds them."""
    torch.set_num_threads(1)
    extent = TileExtent()
    learned = load_learned_fuser(None, num_threads=1)
    cfg = learned.config
    inputs = []
    for i in range(tiles):
        trips = simulate_scene(seed + i, SimConfig(n_trips=10)).trips
        clusters = cluster_elements(trips, extent, learned.cluster_config)
        f = tile_features(trips, clusters, extent, cfg.n_points, cfg.max_trips, cfg.max_elements,
                          cfg.max_members)
        inputs.append(collate([f], cfg.n_points, True))
    return learned.model.eval(), inputs


def main() -> None:
    args = network_args(__doc__.splitlines()[0], tiles=16, repeats=5)
    model, inputs = simulated_inputs(args.tiles, args.seed)
    eager = [best_ms(model, x, args.repeats) for x in inputs]
    print(f"eager forward: median {statistics.median(t for t, _ in eager):.1f} ms over {args.tiles} tiles")
    if args.smoke:
        return
    compiled = torch.compile(model, dynamic=True)
    t0 = time.time()
    best_ms(compiled, inputs[0], 1)
    print(f"first compilation: {time.time() - t0:.0f} s")
    t0 = time.time()
    timed = [best_ms(compiled, x, args.repeats) for x in inputs]
    print(f"first pass over the tiles (recompiling for new shapes): {time.time() - t0:.0f} s")
    print(f"compiled forward: median {statistics.median(t for t, _ in timed):.1f} ms")
    pairs = [(a, b) for (_, a), (_, b) in zip(eager, timed, strict=True)]
    points = max(float((a.final.points - b.final.points).abs().max()) for a, b in pairs)
    logits = max(float((a.final.logits - b.final.logits).abs().max()) for a, b in pairs)
    print(f"largest difference from eager: points {points:.2e} (normalised), logits {logits:.2e}")


if __name__ == "__main__":
    main()
