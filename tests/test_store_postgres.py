"""The PostgreSQL store against the SQLite store as oracle: the same writes leave the same tiles.

The PostgreSQL store stages a transaction's writes and sends their net effect (the last
row per key, inserts that a later delete cancels dropped); random sequences of every
write, grouped into random transactions, some rolled back, must leave exactly what the
SQLite store (which writes each statement as it comes) holds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from updater_scenes import SECOND, TripMaker, ground_truth, tile_at

from egcvmap_stream.domain import TileExtent, TripKey
from egcvmap_stream.errors import StateError
from egcvmap_stream.store import TileStore
from egcvmap_stream.store.postgres import PostgresTileStore
from egcvmap_stream.store.postgres_database import display_dsn
from egcvmap_stream.updater import UpdaterConfig, WindowConfig

TILES = (tile_at(48.137), tile_at(48.138))
T0 = 1_767_225_600 * SECOND


class Aborted(Exception):
    pass


def _apply(store: TileStore, rng: np.random.Generator, steps: int) -> None:
    """``steps`` random writes in random transactions; the same ``rng`` seed gives the same writes."""
    step = 0
    while step < steps:
        size = int(rng.integers(1, 12))
        abort = rng.random() < 0.2
        try:
            with store.transaction():
                for _ in range(size):
                    tile = TILES[int(rng.integers(0, len(TILES)))]
                    key = TripKey(f"v{int(rng.integers(0, 3))}", f"t{int(rng.integers(0, 25))}", tile)
                    if rng.random() < 0.7:
                        store.put_trip(tile, key, bytes(rng.integers(0, 256, 8, dtype=np.uint8)), T0 + step,
                                       T0 + step)
                    else:
                        store.evict_trips(tile, [key])
                    step += 1
                if abort:
                    raise Aborted
        except Aborted:
            pass


@pytest.mark.parametrize("seed", range(4))
def test_random_writes_leave_the_same_tiles_as_in_sqlite(postgres_dsn: str, tmp_path: Path,
                                                         seed: int) -> None:
    with TileStore.in_dir(tmp_path, seen_capacity=9) as oracle, \
            PostgresTileStore(postgres_dsn, seen_capacity=9) as store:
        _apply(oracle, np.random.default_rng(seed), 160)
        _apply(store, np.random.default_rng(seed), 160)
        assert store.tiles() == oracle.tiles() == sorted(TILES)
        expected = {tile: oracle.load_tile(tile) for tile in TILES}
        for tile in TILES:
            assert store.load_tile(tile) == expected[tile], tile
    with PostgresTileStore(postgres_dsn, seen_capacity=9) as reopened:  # committed, not only cached
        for tile in TILES:
            assert reopened.load_tile(tile) == expected[tile], tile


def test_a_damaged_row_or_a_foreign_database_is_refused(postgres_dsn: str) -> None:
    import psycopg

    with PostgresTileStore(postgres_dsn) as store:
        store.put_trip(TILES[0], TripKey("v", "t", TILES[0]), b"payload", T0, T0)
    with psycopg.connect(postgres_dsn, autocommit=True) as connection:
        connection.execute("UPDATE trips SET payload = 'payloaD'::bytea")
    with pytest.raises(StateError, match=r"checksum mismatch in trip v/t of tile"):
        PostgresTileStore(postgres_dsn)
    with psycopg.connect(postgres_dsn, autocommit=True) as connection:
        connection.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    with pytest.raises(StateError, match="has schema version '99'; this build reads version 1"):
        PostgresTileStore(postgres_dsn)


def test_the_password_never_appears_in_messages() -> None:
    assert display_dsn("postgresql://worker:s3cret@db.example:5432/tiles") == \
        "postgresql://worker:***@db.example:5432/tiles"
    with pytest.raises(StateError) as refused:
        PostgresTileStore("postgresql://worker:s3cret@127.0.0.1:1/tiles")
    assert "s3cret" not in str(refused.value) and "cannot connect" in str(refused.value)


def _restored(store: PostgresTileStore) -> dict[str, object]:
    """Everything a worker restores from ``store``, per tile (handing the states over)."""
    return {tile: (store.load(tile), store.published(tile), store.trip_sizes(tile)) for tile in store.tiles()}


@pytest.mark.parametrize("seed", range(2))
def test_a_warm_standby_reads_again_exactly_the_tiles_written_and_ends_as_a_fresh_open(
        postgres_dsn: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    config = UpdaterConfig(window=WindowConfig(max_trips=3, seen_capacity=5))
    tiles = (*TILES, tile_at(48.139))
    makers = {tile: TripMaker(tile, rng) for tile in tiles}
    truths = {tile: ground_truth(TileExtent(), rng) for tile in tiles}
    updaters = {tile: config.build(tile) for tile in tiles}
    with PostgresTileStore(postgres_dsn, seen_capacity=5) as holder, \
            PostgresTileStore(postgres_dsn, seen_capacity=5, restorable=True) as standby:
        assert standby.refresh() == []
        for step in range(12):
            written = sorted({tiles[int(i)] for i in rng.integers(0, len(tiles), int(rng.integers(0, 3)))})
            with holder.transaction():
                now = T0 + step * SECOND
                for tile in written:
                    updaters[tile].on_batch(makers[tile].batch(truths[tile], now), now)
                    holder.save(tile, updaters[tile].snapshot(), now)
            assert standby.refresh() == written, step  # no more, no less: windows evict, keys expire
            assert standby.refresh() == []
        with PostgresTileStore(postgres_dsn, seen_capacity=5, restorable=True) as fresh:
            expected = _restored(fresh)
        assert _restored(standby) == expected
        assert {tile: state for tile, (state, _, _) in expected.items()} == \
            {tile: updater.snapshot() for tile, updater in updaters.items() if tile in expected}


def test_a_warm_standby_follows_a_rolled_back_transaction_by_reading_nothing(postgres_dsn: str) -> None:
    with PostgresTileStore(postgres_dsn) as holder, \
            PostgresTileStore(postgres_dsn, restorable=True) as standby:
        with pytest.raises(Aborted), holder.transaction():
            holder.put_trip(TILES[0], TripKey("v", "t", TILES[0]), b"x", T0, T0)
            raise Aborted
        assert standby.refresh() == [] and standby.tiles() == []
