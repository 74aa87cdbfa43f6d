"""Memory a worker holds per tile, and what holds it: tracemalloc over a worker loop's tiles.

The worker loop runs in this process (inline classical fusion, no zenoh) over simulated
districts until every tile's window is full (10 trips) and published; then prints the
Python-allocated memory held per tile (tracemalloc, numpy's buffers included; what
imports and numba's compiling allocate once per process left out), the resident memory
added per tile (one-off costs included), and the allocation sites holding the most,
by ``file:line``.

Run: ``.venv/bin/python bench/bench_tile_memory.py [--districts 2] [--trips 20]``.
"""

from __future__ import annotations

import argparse
import gc
import os
import time
import tracemalloc

from bench_worker import districts, encoded_batches, interleave
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import TriggerConfig, WindowConfig
from egcvmap_stream.updater.tile_updater import UpdaterConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop
from egcvmap_stream.worker.outbox import list_outbox


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--districts", type=int, default=2)
    parser.add_argument("--trips", type=int, default=20, help="trips per district (over 10 fills windows)")
    parser.add_argument("--top", type=int, default=12, help="allocation sites listed")
    add_smoke_flag(parser, districts=1, trips=2, top=3)
    args = parse_args(parser)
    stream = encoded_batches(interleave(districts(args.districts, 1, args.trips)))
    fuser = make_fuser("classical")
    codec.decode_trip_batch(stream[0][1])  # compiled code loaded before measuring
    outbox, sent = list_outbox()
    config = UpdaterConfig(window=WindowConfig(max_trips=10), triggers=TriggerConfig(debounce_ns=0))
    gc.collect()
    rss_before = _rss_bytes()
    tracemalloc.start(1)
    before = tracemalloc.take_snapshot()
    loop = WorkerLoop(WorkerConfig("mem", metrics_interval_s=0.0, queue_capacity=10**6), config, fuser,
                      outbox, inline_fusion=True)
    for key, payload, _ in stream:
        loop.offer(Received(key, payload, None, time.time_ns()))
        while loop.inbox.depth() or not loop.idle():
            loop.step(0.0)
    sent.clear()  # the published payloads are the network's, not the tile's
    gc.collect()
    # What imports and compiling allocate once per process is not the tiles'
    one_off = [tracemalloc.Filter(False, pattern) for pattern in
               ("<frozen *>", "*/numba/*", "*/llvmlite/*", "*/linecache.py", "*/importlib/*", "*/abc.py")]
    after = tracemalloc.take_snapshot().filter_traces(one_off)
    before = before.filter_traces(one_off)
    rss_held = _rss_bytes() - rss_before
    tiles = len(loop.tiles())
    stats = after.compare_to(before, "lineno")
    held = sum(s.size_diff for s in stats)
    print(f"{tiles} tiles, {len(stream)} batches, 10-trip windows: "
          f"traced {held / tiles / 2**10:.0f} KiB per tile "
          f"(resident +{rss_held / tiles / 2**10:.0f} KiB per tile, allocator and code pages included)")
    print("largest allocation sites held (KiB per tile, blocks per tile):")
    for s in sorted(stats, key=lambda s: -s.size_diff)[: args.top]:
        frame = s.traceback[0]
        where = f"{os.path.relpath(frame.filename)}:{frame.lineno}"
        print(f"  {s.size_diff / tiles / 2**10:7.1f} KiB {s.count_diff / tiles:7.0f}  {where}")
    tracemalloc.stop()
    loop.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
