"""Damaged state is caught at open with a clear StateError; reset moves it aside; SIGKILL loses nothing."""

from __future__ import annotations

import logging
import os
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest
from store_writes import TileWindow

from egcvmap_stream.domain import TripKey
from egcvmap_stream.errors import StateError
from egcvmap_stream.store import STATE_FILE, TileStore

TILE = "1202032332303131012"
MARKER = b"PAYLOAD-MARKER-"


def payload(i: int) -> bytes:
    return MARKER + f"{i:06d}".encode() + bytes(range(256)) * 8


def filled_state(state_dir: Path, n: int = 40) -> Path:
    window = TileWindow(TILE)
    with TileStore.in_dir(state_dir) as store, store.transaction():
        for i in range(n):
            window.add(store, TripKey("veh", f"t{i}", TILE), payload(i), i, i)
    path = state_dir / STATE_FILE
    assert not path.with_name(STATE_FILE + "-wal").exists() or \
        path.with_name(STATE_FILE + "-wal").stat().st_size == 0
    return path


def flip(path: Path, offset: int) -> None:
    with path.open("r+b") as f:
        f.seek(offset)
        byte = f.read(1)
        f.seek(offset)
        f.write(bytes([byte[0] ^ 0xFF]))


def test_a_flipped_byte_in_a_payload_is_caught_by_the_row_checksum(tmp_path: Path) -> None:
    path = filled_state(tmp_path)
    offset = path.read_bytes().index(MARKER + b"000007") + 40
    flip(path, offset)
    with pytest.raises(StateError, match=r"checksum mismatch in trip veh/t7 of tile"):
        TileStore.in_dir(tmp_path)


def test_a_flipped_byte_in_any_copy_of_a_key_is_caught(tmp_path: Path) -> None:
    pristine = filled_state(tmp_path, n=3).read_bytes()
    path = tmp_path / STATE_FILE
    # Each trip id is stored in its row, in the primary-key index and in the seen table.
    offsets = [i for i in range(len(pristine)) if pristine.startswith(b"veht1", i)]
    assert len(offsets) >= 3
    for offset in offsets:
        path.write_bytes(pristine)
        flip(path, offset + 4)
        with pytest.raises(StateError, match=r"checksum mismatch|damaged"):
            TileStore.in_dir(tmp_path)


def test_a_damaged_header_is_not_a_database(tmp_path: Path) -> None:
    path = filled_state(tmp_path)
    for offset in range(16):
        flip(path, offset)
    with pytest.raises(StateError, match="not a readable SQLite database"):
        TileStore.in_dir(tmp_path)


def test_a_damaged_page_fails_the_page_check(tmp_path: Path) -> None:
    path = filled_state(tmp_path)
    page_size = 4096
    with path.open("r+b") as f:  # the b-tree header of the third page
        f.seek(2 * page_size)
        f.write(b"\x55" * 12)
    with pytest.raises(StateError, match=str(path)):
        TileStore.in_dir(tmp_path)


@pytest.mark.parametrize("fraction", [0.3, 0.6, 0.9])
def test_a_truncated_file_is_detected(tmp_path: Path, fraction: float) -> None:
    path = filled_state(tmp_path)
    size = path.stat().st_size
    os.truncate(path, int(size * fraction))
    with pytest.raises(StateError, match=str(path)):
        TileStore.in_dir(tmp_path)


def test_an_empty_or_garbage_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / STATE_FILE
    path.write_bytes(b"")
    with pytest.raises(StateError, match="is empty"):
        TileStore.in_dir(tmp_path)
    path.write_bytes(os.urandom(10_000))
    with pytest.raises(StateError, match="not a readable SQLite database"):
        TileStore.in_dir(tmp_path)


def test_another_sqlite_database_or_schema_version_is_refused(tmp_path: Path) -> None:
    other = tmp_path / "other"
    other.mkdir()
    sqlite3.connect(other / STATE_FILE).executescript("CREATE TABLE x (y); INSERT INTO x VALUES (1);")
    with pytest.raises(StateError, match="not a tile state database"):
        TileStore.in_dir(other)
    path = filled_state(tmp_path, n=1)
    with sqlite3.connect(path) as db:
        db.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    with pytest.raises(StateError, match="schema version '99'; this build reads version 1"):
        TileStore.in_dir(tmp_path)


def test_a_write_ahead_log_without_its_database_is_refused(tmp_path: Path) -> None:
    (tmp_path / (STATE_FILE + "-wal")).write_bytes(b"\x37\x7f\x06\x82" + bytes(60))
    with pytest.raises(StateError, match="missing but its write-ahead log"):
        TileStore.in_dir(tmp_path)


def test_reset_moves_bad_state_aside_and_starts_empty(tmp_path: Path, caplog) -> None:
    path = filled_state(tmp_path)
    flip(path, path.read_bytes().index(MARKER + b"000003") + 30)
    with caplog.at_level(logging.WARNING), TileStore.in_dir(tmp_path, reset=True) as store:
        assert store.created and store.tiles() == []
        assert store.moved_aside == tmp_path / f"{STATE_FILE}.corrupt-1"
    assert "moved it aside" in caplog.text and "checksum mismatch" in caplog.text
    assert (tmp_path / f"{STATE_FILE}.corrupt-1").exists()
    (tmp_path / STATE_FILE).write_bytes(b"garbage" * 100)
    with TileStore.in_dir(tmp_path, reset=True) as store:
        assert store.moved_aside == tmp_path / f"{STATE_FILE}.corrupt-2"
    with TileStore.in_dir(tmp_path, reset=True) as store:  # good state is kept
        assert store.moved_aside is None and not store.created


_WRITER = """
import sys
from egcvmap_stream.domain import TripKey
from egcvmap_stream.store import TileStore
sys.path.insert(0, sys.argv[3])
from store_writes import TileWindow
from test_store_integrity import TILE, payload
store = TileStore.open(sys.argv[1])
window = TileWindow.loaded(store, TILE)
i = int(sys.argv[2])
while True:
    window.add(store, TripKey("veh", f"t{i}", TILE), payload(i), i, i)
    print(i, flush=True)
    i += 1
"""


@pytest.mark.integration
def test_every_acknowledged_trip_survives_sigkill(tmp_path: Path) -> None:
    path = tmp_path / STATE_FILE
    acknowledged: list[int] = []
    start = 0
    for kill_after in (1, 7, 25):
        child = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), str(start),
                                  str(Path(__file__).parent)], stdout=subprocess.PIPE, text=True)
        assert child.stdout is not None
        got = []
        while len(got) < kill_after:
            line = child.stdout.readline()
            assert line, "the writer died on its own"
            got.append(int(line))
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
        acknowledged += got
        with TileStore.open(path) as store:  # the checks at open pass on the killed writer's state
            stored = store.load_tile(TILE)
            assert stored is not None
            present = {int(t.key.trip_id[1:]) for t in stored.trips}
            assert set(acknowledged) <= present
            assert all(t.payload == payload(int(t.key.trip_id[1:])) for t in stored.trips)
            start = max(present) + 1


def test_a_worker_state_whose_trips_do_not_decode_is_refused(tmp_path: Path) -> None:
    filled_state(tmp_path, n=2)  # checksums fine, payloads are not trip batches
    with TileStore.in_dir(tmp_path) as store:
        assert store.tiles() == [TILE]
    with pytest.raises(StateError, match=r"stored trip veh/t0 does not decode"):
        TileStore.in_dir(tmp_path, restorable=True)
    with TileStore.in_dir(tmp_path, restorable=True, reset=True) as store:
        assert store.tiles() == [] and store.moved_aside is not None


def test_an_unusable_state_directory_is_a_state_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_bytes(b"")
    with pytest.raises(StateError, match="cannot use the state directory"):
        TileStore.in_dir(blocker / "state")
