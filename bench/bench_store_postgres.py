"""Ingest cost per batch: the PostgreSQL store beside SQLite, with the worker loop's commits.

The worker loop commits once per turn: every trip of the turn is taken in by the updater
and saved (``store.save(snapshot, payloads=...)``) inside one ``transaction()``, and the
turn's acknowledgements go out after that commit. This replays exactly that on both
stores for turns of 1, 16 and 256 trips spread over ``--tiles`` tiles (windows of 10,
10 KB payloads, 1000 remembered keys per tile to start with), timing the store's part
(every ``save`` of the turn and its commit; the updater's work is done beforehand), and prints per
turn size the milliseconds per trip (the turn's time divided by its trips) and per
turn, median over the turns, SQLite and PostgreSQL side by side with their ratio.
PostgreSQL is measured fenced (a lease per tile's region, checked in every commit), as a
worker runs it.

The PostgreSQL server is ``--dsn`` or, by default, a scratch cluster started for the run
(``tests/postgres_cluster.py``: Debian's server binaries, loopback TCP, fsync on, its
data on the system's temp directory, as SQLite's file).

Run: ``.venv/bin/python bench/bench_store_postgres.py [--tiles 16] [--trips 512] [--dsn URI]``.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import TripBatch
from egcvmap_stream.store import TileStore
from egcvmap_stream.store.lease import ShardLeases
from egcvmap_stream.store.postgres import PostgresTileStore
from egcvmap_stream.tiles import quadkey_to_tile_xy, region_of, tile_xy_to_quadkey
from egcvmap_stream.updater import UpdaterConfig, WindowConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bench_store import T0, TILE, batch
from postgres_cluster import ScratchCluster

TURNS = (1, 16, 256)
PREFILL = 1000


def tiles_of(n: int) -> list[str]:
    x, y, _ = quadkey_to_tile_xy(TILE)
    return [tile_xy_to_quadkey(x + t, y) for t in range(n)]


def ingest(store: TileStore, tiles: list[str], trips: int, turn: int, seed: int) -> list[float]:
    """Seconds per turn of ``turn`` trips, round-robin over ``tiles``, as the loop commits them."""
    rng = np.random.default_rng(seed)
    config = UpdaterConfig(window=WindowConfig(max_trips=10, seen_capacity=4096))
    updaters = {tile: config.build(tile) for tile in tiles}
    templates = {tile: batch(tile, 0, rng) for tile in tiles}

    def trip(tile: str, i: int) -> TripBatch:  # distinct keys and times; content is the template's
        template = templates[tile]
        # Batches before the measurement only leave their keys behind: one element keeps them cheap.
        elements = template.elements if i >= 0 else template.elements[:1]
        return replace(template, vehicle_id=f"v{i % 40}", trip_id=f"t{i:08d}",
                       captured_at_ns=T0 + i * 1_000_000, elements=elements)

    with store.transaction():
        for tile, updater in updaters.items():
            for i in range(-PREFILL, 0):
                b = trip(tile, i)
                assert updater.on_batch(b, b.captured_at_ns + 1).accepted
            store.save(tile, updater.snapshot(), 0)
    incoming = [(tiles[i % len(tiles)], trip(tiles[i % len(tiles)], i)) for i in range(trips)]
    samples = []
    for first in range(0, trips, turn):
        saves = []  # the updater's work comes first: only the store's is timed
        for tile, b in incoming[first:first + turn]:
            now = b.captured_at_ns + 1
            assert updaters[tile].on_batch(b, now).accepted
            saves.append((tile, updaters[tile].snapshot(), now, {b.key: (codec.encode_trip_batch(b), now)}))
        start = time.perf_counter()
        with store.transaction():
            for tile, snapshot, now, payloads in saves:
                store.save(tile, snapshot, now, payloads=payloads)
        samples.append(time.perf_counter() - start)
    return samples


@contextlib.contextmanager
def server(dsn: str | None) -> Iterator[tuple[str, ScratchCluster | None]]:
    if dsn is not None:
        yield dsn, None
        return
    cluster = ScratchCluster.start()
    try:
        yield cluster.dsn(), cluster
    finally:
        cluster.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tiles", type=int, default=16)
    parser.add_argument("--trips", type=int, default=512, help="trips per measurement (whole turns)")
    parser.add_argument("--dsn", default=None,
                        help="a PostgreSQL database to use (default: a scratch cluster)")
    add_smoke_flag(parser, tiles=2, trips=16)
    args = parse_args(parser)
    tiles = tiles_of(args.tiles)
    regions = sorted({region_of(t) for t in tiles})
    print(f"{args.tiles} tiles in {len(regions)} region(s), {args.trips} trips per turn size, "
          f"{PREFILL} remembered keys per tile at start")
    print(f"{'trips/turn':>10} | {'SQLite ms/trip':>14} {'ms/turn':>9} | {'PostgreSQL ms/trip':>18} "
          f"{'ms/turn':>9} | ratio")
    with server(args.dsn) as (base_dsn, cluster), tempfile.TemporaryDirectory() as tmp:
        for turn in TURNS:
            trips = max(turn, args.trips // turn * turn)
            with TileStore.in_dir(Path(tmp) / f"sqlite-{turn}") as sqlite_store:
                sqlite = ingest(sqlite_store, tiles, trips, turn, seed=turn)
            dsn = cluster.create_database() if cluster is not None else base_dsn
            leases = ShardLeases(dsn, regions, "bench", timeout_s=30.0)
            leases.acquire(wait_s=0.0)
            try:
                with PostgresTileStore(dsn, shards=regions, fence=leases) as pg_store:
                    postgres = ingest(pg_store, tiles, trips, turn, seed=turn)
            finally:
                leases.close()
            s_turn, p_turn = statistics.median(sqlite) * 1e3, statistics.median(postgres) * 1e3
            print(f"{turn:>10} | {s_turn / turn:>14.3f} {s_turn:>9.2f} | {p_turn / turn:>18.3f} "
                  f"{p_turn:>9.2f} | {p_turn / s_turn:.2f}x")


if __name__ == "__main__":
    main()
