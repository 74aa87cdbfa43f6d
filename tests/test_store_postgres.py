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
from updater_scenes import SECOND, tile_at

from egcvmap_stream.domain import TripKey
from egcvmap_stream.errors import StateError
from egcvmap_stream.store import TileStore
from egcvmap_stream.store.postgres import PostgresTileStore
from egcvmap_stream.store.postgres_database import display_dsn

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
