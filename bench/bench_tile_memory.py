"""Memory a worker holds per tile, and what holds it: tracemalloc over a worker loop's tiles.

The worker loop runs in this process (inline classical fusion, no zenoh) over simulated
districts until every tile's window is full (10 trips) and published; then prints the
Python-allocated memory held per tile (tracemalloc, numpy's buffers included; what
imports and numba's compiling allocate once per process left out), the resident memory
added per tile (one-off costs included), and the allocation sites holding the most,
by ``file:line``. Then what each remembered trip key costs (``WindowConfig.seen_capacity``
of them per tile in a long run): one tile offered ``--keys`` decoded batches of 40
vehicles, tracemalloc over what it holds once its remembered keys are at capacity.

Run: ``.venv/bin/python bench/bench_tile_memory.py [--districts 2] [--trips 20] [--keys 4200]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import time
import tracemalloc

import numpy as np
from bench_worker import districts, encoded_batches, interleave
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement, TripBatch
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.tiles import TileFrame, tile_xy_to_quadkey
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
    parser.add_argument("--keys", type=int, default=4200, help="batches offered to the remembered-key tile")
    add_smoke_flag(parser, districts=1, trips=2, top=3, keys=50)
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
    remembered_key_bytes(args.keys)
    return 0


def remembered_key_bytes(n_batches: int) -> None:
    """Bytes held per remembered trip key: one tile offered ``n_batches`` decoded batches (its
    window of 10 one-element trips counted too)."""
    tile = tile_xy_to_quadkey(279_040 + 96, 181_600)
    frame = TileFrame(tile)
    line = MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(np.array([[-20.0, 0.0], [20.0, 1.0]])))
    now = time.time_ns()
    template = TripBatch("v", "t", tile, 0, (line,))
    payloads = [codec.encode_trip_batch(dataclasses.replace(
        template, vehicle_id=f"vehicle-{k % 40:04d}", trip_id=f"trip-{k:08d}-2026-12-17",
        captured_at_ns=now - 10**12 + k * 10**6)) for k in range(n_batches)]
    no_fusion = TriggerConfig(debounce_ns=3_600 * 10**9)
    config = UpdaterConfig(window=WindowConfig(max_trips=10), triggers=no_fusion)
    updater = config.build(tile)
    codec.decode_trip_batch(payloads[0])  # compiled decoding loaded before measuring
    gc.collect()
    tracemalloc.start(1)
    before = tracemalloc.take_snapshot()
    for payload in payloads:
        updater.on_batch(codec.decode_trip_batch(payload), now)
    gc.collect()
    held = sum(s.size_diff for s in tracemalloc.take_snapshot().compare_to(before, "filename"))
    tracemalloc.stop()
    keys = updater.snapshot().seen
    print(f"remembered keys: {len(keys)} (seen_capacity {config.window.seen_capacity}) after {n_batches} "
          f"batches: {held / 2**10:.0f} KiB held by the tile = {held / len(keys):.0f} B per remembered key")


if __name__ == "__main__":
    raise SystemExit(main())
