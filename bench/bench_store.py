"""Tile store costs: acknowledged writes with synchronous=FULL, group commits, open-time checks.

Prints, on a temporary directory of the disk given (default: the system's temp dir):

* ``save`` of one new trip per commit (a window of 10, as an unbatched acknowledgement), p50/p90/max;
* the high-water mark's share of it: recording one commit in ``state.sqlite3.hwm``
  (``pwrite`` + ``fdatasync``) alone, p50/p90/max;
* ``save(snapshot)`` latency per accepted trip (window of 10, 4096 remembered keys);
* trips per second when ``transaction()`` groups 1, 16 and 256 writes per commit;
* open time (lock, ``integrity_check``, every row's checksum) of a store holding ``--tiles``
  tiles with full windows and remembered keys.

Run: ``.venv/bin/python bench/bench_store.py [--dir DIR] [--tiles 200]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement, TripBatch, TripKey
from egcvmap_stream.store import TileStore
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_of, tile_xy_to_quadkey
from egcvmap_stream.updater import UpdaterConfig, WindowConfig
from egcvmap_stream.updater.state import UpdaterState

TILE = tile_of(11.5755, 48.1372)
T0 = 1_767_225_600 * 1_000_000_000


def batch(tile: str, i: int, rng: np.random.Generator) -> TripBatch:
    """A realistic batch: 30 elements of 20 points (about 10 KB encoded)."""
    frame = TileFrame(tile)
    elements = []
    for _ in range(30):
        y = rng.uniform(-25, 25)
        pts = np.column_stack([np.linspace(-28, 28, 20), np.full(20, y)]) + rng.normal(0, 0.05, (20, 2))
        elements.append(MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(pts), 0.9))
    return TripBatch(f"v{i % 40}", f"t{i:07d}", tile, T0 + i * 1_000_000_000, tuple(elements))


def save_trip(store: TileStore, tile: str, window: list[TripBatch], seen: list[TripKey], new: TripBatch,
              payload: bytes, now_ns: int) -> None:
    """Admit ``new`` to a window of at most 10 trips (all remembered) and save the tile."""
    window.append(new)
    del window[:-10]
    seen.append(new.key)
    store.save(tile, UpdaterState(tile, tuple(window), tuple(seen)), now_ns,
               payloads={new.key: (payload, now_ns)})


def quantiles_ms(samples: list[float]) -> str:
    ms = sorted(s * 1e3 for s in samples)
    return (f"p50 {statistics.median(ms):.2f} ms, p90 {ms[int(0.9 * len(ms))]:.2f} ms, "
            f"max {ms[-1]:.2f} ms (n={len(ms)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", default=None, help="where the temporary stores go")
    parser.add_argument("--tiles", type=int, default=200, help="tiles in the open-time store")
    parser.add_argument("--n", type=int, default=300, help="writes per measurement")
    parser.add_argument("--remembered", type=int, default=4096, help="trip keys the saved tile remembers")
    add_smoke_flag(parser, tiles=3, n=10, remembered=64)
    args = parse_args(parser)
    rng = np.random.default_rng(0)
    batches = [batch(TILE, i, rng) for i in range(args.n)]
    payloads = [codec.encode_trip_batch(b) for b in batches]
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        root = Path(tmp)
        print(f"payload {len(payloads[0])} bytes; stores under {root}")
        with TileStore.in_dir(root / "put") as store:
            samples = []
            window: list[TripBatch] = []
            seen: list[TripKey] = []
            for i, payload in enumerate(payloads):
                start = time.perf_counter()
                save_trip(store, TILE, window, seen, batches[i], payload, T0 + i)
                samples.append(time.perf_counter() - start)
            print(f"save of one new trip, one commit each (synchronous=FULL): {quantiles_ms(samples)}")
        with TileStore.in_dir(root / "mark") as store:
            mark = store._opened.mark
            samples = []
            for _ in payloads:
                start = time.perf_counter()
                mark.record(mark.commit_seq + 1)
                samples.append(time.perf_counter() - start)
            print(f"high-water mark record alone (pwrite + fdatasync): {quantiles_ms(samples)}")

        config = UpdaterConfig(window=WindowConfig(max_trips=10, seen_capacity=args.remembered))
        updater = config.build(TILE)
        prefill = [batch(TILE, i, rng) for i in range(args.remembered)]
        for b in prefill:
            updater.on_batch(b, b.captured_at_ns + 1)
        with TileStore.in_dir(root / "save") as store:
            store.save(TILE, updater.snapshot(), T0)
            samples = []
            for i in range(args.n):
                b = batch(TILE, 5000 + i, rng)
                updater.on_batch(b, b.captured_at_ns + 1)
                payload = codec.encode_trip_batch(b)
                start = time.perf_counter()
                store.save(TILE, updater.snapshot(), b.captured_at_ns + 1, payloads={b.key: (payload, T0)})
                samples.append(time.perf_counter() - start)
            print(f"save(snapshot) per accepted trip, {args.remembered} remembered keys: "
                  f"{quantiles_ms(samples)}")

        for group in (1, 16, 256):
            with TileStore.in_dir(root / f"group{group}") as store:
                window, seen = [], []
                start = time.perf_counter()
                for first in range(0, args.n, group):
                    with store.transaction():
                        for i in range(first, min(first + group, args.n)):
                            save_trip(store, TILE, window, seen, batches[i], payloads[i], T0 + i)
                elapsed = time.perf_counter() - start
            print(f"group commit of {group:3d}: {args.n / elapsed:8.0f} trips/s")

        x, y, _ = quadkey_to_tile_xy(TILE)
        with TileStore.in_dir(root / "big") as store, store.transaction():
            for t in range(args.tiles):
                tile = tile_xy_to_quadkey(x + t, y)
                trips = tuple(TripBatch("v", f"w{i}", tile, T0 + i, ()) for i in range(10))
                seen = (*(TripKey("v", f"s{i}", tile) for i in range(1000)), *(b.key for b in trips))
                store.save(tile, UpdaterState(tile, trips, seen), T0,
                           payloads={b.key: (payloads[i], T0 + i) for i, b in enumerate(trips)})
        size_mb = (root / "big" / "state.sqlite3").stat().st_size / 1e6
        for full in (True, False):
            start = time.perf_counter()
            with TileStore.in_dir(root / "big", full_check=full):
                pass
            check = "integrity_check" if full else "quick_check"
            print(f"open with {check} + row checksums, {args.tiles} tiles x (10 trips, 1010 keys), "
                  f"{size_mb:.0f} MB: {time.perf_counter() - start:.2f} s")


if __name__ == "__main__":
    main()
