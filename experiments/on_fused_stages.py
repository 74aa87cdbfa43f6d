"""Where the updater's ``on_fused`` spends its time, stage by stage, with the window full.

Streams simulated single-tile scenes trip by trip through a ``TileUpdater`` (default
configuration, 10-trip window, classical fuser) as ``bench/bench_hotpaths.py`` does, and
times each full-window ``on_fused`` (thread CPU time) and, inside it, the stages of
``hysteresis.reconcile`` (each wrapped where ``hysteresis`` calls it; a stage's time includes
the stages it calls). Also counts the fusions that measured every trip's offset afresh (the
published map changed since the fusion before) against those that measured the newest
trip's alone (``evidence.remembered_trip_offsets``).

    .venv/bin/python experiments/on_fused_stages.py [--scenes 4] [--trips 24] [--seed 1000000]
"""

from __future__ import annotations

import argparse
import collections
import functools
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
# first: it pins numpy's and numba's thread pools to one thread before numpy is imported
from bench_hotpaths import fusion_requests, scene_batches  # isort: skip
from smoke import add_smoke_flag, parse_args

from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.geometry.kernels import warm_up
from egcvmap_stream.tiles import tile_of
from egcvmap_stream.updater import UpdaterConfig, evidence, hysteresis

#: The stages of ``reconcile`` timed, as ``hysteresis`` names them.
STAGES = ("_measure", "evidence_and_weights", "remembered_trip_offsets", "standard_errors",
          "match_one_to_one", "recent_verdicts", "_existence_tests", "_measure_matched", "_taking_over",
          "_explained_in_order")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--trips", type=int, default=24)
    parser.add_argument("--seed", type=int, default=1_000_000)
    add_smoke_flag(parser, scenes=1, trips=12)
    args = parse_args(parser)
    warm_up()
    timing = [False]
    spent: collections.Counter[str] = collections.Counter()
    fresh_offsets: collections.Counter[int] = collections.Counter()

    def timed(name: str, function: Any) -> Any:
        @functools.wraps(function)
        def run(*a: Any, **k: Any) -> Any:
            started = time.thread_time()
            try:
                return function(*a, **k)
            finally:
                if timing[0]:
                    spent[name] += time.thread_time() - started
        return run

    for name in STAGES:
        setattr(hysteresis, name, timed(name, getattr(hysteresis, name)))
    measure_offsets = evidence.trip_offsets

    def counted_offsets(observations: Any, *a: Any, **k: Any) -> Any:
        if timing[0]:
            fresh_offsets[len(observations)] += 1
        return measure_offsets(observations, *a, **k)

    evidence.trip_offsets = counted_offsets  # type: ignore[assignment]

    tile = tile_of(-122.42, 37.77)
    config = UpdaterConfig()
    fuser = make_fuser("classical")
    full = config.window.max_trips
    streams = scene_batches(tile, args.scenes, args.trips, args.seed)

    def stream(timed_run: bool) -> list[float]:
        ms = []
        for batches in streams:
            updater = config.build(tile)
            for i, request, deadline in fusion_requests(updater, batches):
                fused = fuser.fuse(request.trips, request.extent)
                name, model_id = fuser.name, fuser.model_id
                timing[0] = timed_run and i >= full
                started = time.thread_time()
                updater.on_fused(request, fused, deadline, name, model_id)
                if timing[0]:
                    ms.append((time.thread_time() - started) * 1e3)
                timing[0] = False
        return ms

    stream(False)  # warm: imports, caches
    ms = stream(True)
    if not ms:
        print("no fusion with the window full (more --trips)")
        return
    print(f"on_fused, window full: median {statistics.median(ms):.2f} ms, mean {statistics.mean(ms):.2f} ms "
          f"over {len(ms)} fusions ({args.scenes} scenes, seeds {args.seed}+)")
    print("| stage | mean ms per fusion |")
    print("|---|---|")
    for name in STAGES:
        print(f"| {name} | {spent[name] / len(ms) * 1e3:.2f} |")
    print("trips whose offset was measured afresh, per fusion: "
          + ", ".join(f"{k} in {v} fusions" for k, v in sorted(fresh_offsets.items())))


if __name__ == "__main__":
    main()
