"""A state that lost acknowledged commits is refused at open: the high-water mark.

A writer process is killed with SIGKILL in the middle of a stream of durable trips, so its
write-ahead log holds the latest commits. Then the log is cut, overwritten or deleted, or
the database replaced by an older copy or another store's: SQLite alone would open the
older state without a word. Each case must be a ``StateError`` with its reason; only
``accept_rollback`` (the operator's word) or ``reset`` opens it.
"""

from __future__ import annotations

import logging
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from store_writes import TileWindow

from egcvmap_stream.domain import TripKey
from egcvmap_stream.errors import StateError
from egcvmap_stream.store import STATE_FILE, TileStore
from egcvmap_stream.store.high_water import mark_path, read_mark

pytestmark = pytest.mark.integration

TILE = "1202032332303131012"
#: (a state killed after 40 acknowledged trips, a copy taken after the first 10, the trips acknowledged)
Crashed = tuple[Path, Path, list[int]]

_WRITER = """
import sys
from egcvmap_stream.domain import TripKey
from egcvmap_stream.store import TileStore
sys.path.insert(0, sys.argv[4])
from store_writes import TileWindow
store = TileStore.open(sys.argv[1])
window = TileWindow.loaded(store, sys.argv[3])
i = int(sys.argv[2])
while True:
    window.add(store, TripKey("veh", f"t{i}", sys.argv[3]), bytes([i % 251]) * 3000, i, i)
    print(i, flush=True)
    i += 1
"""


def killed_writer(state_dir: Path, start: int, acknowledged: int) -> list[int]:
    """Run a writer until ``acknowledged`` trips are committed, SIGKILL it; the trips' numbers."""
    child = subprocess.Popen([sys.executable, "-c", _WRITER, str(state_dir / STATE_FILE), str(start), TILE,
                              str(Path(__file__).parent)], stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None
    got: list[int] = []
    while len(got) < acknowledged:
        line = child.stdout.readline()
        assert line, "the writer died on its own"
        got.append(int(line))
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    return got


def stored_trips(state_dir: Path, **kwargs: object) -> set[int]:
    with TileStore.in_dir(state_dir, **kwargs) as store:  # type: ignore[arg-type]
        stored = store.load_tile(TILE)
        return set() if stored is None else {int(t.key.trip_id[1:]) for t in stored.trips}


@pytest.fixture(scope="module")
def crashed(tmp_path_factory: pytest.TempPathFactory) -> Crashed:
    """(a state killed after 40 acknowledged trips, a copy of it taken after the first 10, the trips)."""
    root = tmp_path_factory.mktemp("crashed")
    state = root / "state"
    first = killed_writer(state, 0, 10)
    shutil.copytree(state, root / "older")
    rest = killed_writer(state, 10, 30)
    wal = state / (STATE_FILE + "-wal")
    assert wal.stat().st_size > 0, "the killed writer left its commits in the write-ahead log"
    return state, root / "older", first + rest


def damaged_copy(crashed: Crashed, tmp_path: Path, damage: Callable[[Path, Path], None]) -> Path:
    state, older, _ = crashed
    target = tmp_path / "state"
    shutil.copytree(state, target)
    damage(target, older)
    return target


def _cut_wal(state: Path, older: Path) -> None:
    wal = state / (STATE_FILE + "-wal")
    os.truncate(wal, wal.stat().st_size // 2)


def _random_bytes_in_wal(state: Path, older: Path) -> None:
    wal = state / (STATE_FILE + "-wal")
    with wal.open("r+b") as f:
        f.seek(wal.stat().st_size // 2)
        f.write(random.Random(7).randbytes(256))


def _wal_and_shm_deleted(state: Path, older: Path) -> None:
    for suffix in ("-wal", "-shm"):
        (state / (STATE_FILE + suffix)).unlink(missing_ok=True)


def _older_copy(state: Path, older: Path) -> None:
    for suffix in ("", "-wal", "-shm"):
        (state / (STATE_FILE + suffix)).unlink(missing_ok=True)
        if (older / (STATE_FILE + suffix)).exists():
            shutil.copy(older / (STATE_FILE + suffix), state / (STATE_FILE + suffix))


def _older_copy_of_the_file_alone(state: Path, older: Path) -> None:
    """A backup that copies only ``state.sqlite3`` (not its write-ahead log), put back."""
    for suffix in ("-wal", "-shm"):
        (state / (STATE_FILE + suffix)).unlink(missing_ok=True)
    shutil.copy(older / STATE_FILE, state / STATE_FILE)


def _database_deleted(state: Path, older: Path) -> None:
    for suffix in ("", "-wal", "-shm"):
        (state / (STATE_FILE + suffix)).unlink(missing_ok=True)


def _another_store(state: Path, older: Path) -> None:
    _database_deleted(state, older)
    other = state.parent / "other"
    with TileStore.in_dir(other) as store:
        TileWindow(TILE).add(store, TripKey("veh", "x", TILE), b"x", 0, 0)
    shutil.copy(other / STATE_FILE, state / STATE_FILE)


def _mark_deleted(state: Path, older: Path) -> None:
    mark_path(state / STATE_FILE).unlink()


def _mark_damaged(state: Path, older: Path) -> None:
    mark_path(state / STATE_FILE).write_bytes(bytes(1024))


CASES = {
    "cut write-ahead log": (_cut_wal, "behind its high-water mark"),
    "random bytes in the write-ahead log": (_random_bytes_in_wal, "behind its high-water mark"),
    "write-ahead log and shared memory deleted": (_wal_and_shm_deleted, "behind its high-water mark"),
    "older copy of the state": (_older_copy, "behind its high-water mark"),
    "older copy of the database file alone": (_older_copy_of_the_file_alone, "behind its high-water mark"),
    "database deleted": (_database_deleted, "is missing but its high-water mark .* records"),
    "another store's database": (_another_store, "names store"),
    "mark deleted": (_mark_deleted, "high-water mark .* is missing"),
    "mark damaged": (_mark_damaged, "high-water mark .* is damaged"),
}


def test_the_killed_writer_lost_nothing(crashed: Crashed, tmp_path: Path) -> None:
    # The undamaged state opens (no false alarm after SIGKILL) with every acknowledged trip.
    state = damaged_copy(crashed, tmp_path, lambda s, o: None)
    assert set(crashed[2]) <= stored_trips(state)
    assert set(crashed[2]) <= stored_trips(state)  # and again, once the mark followed the open


@pytest.mark.parametrize("case", list(CASES))
def test_each_rollback_is_refused_with_its_reason(crashed: Crashed, tmp_path: Path,
                                                  case: str) -> None:
    damage, reason = CASES[case]
    state = damaged_copy(crashed, tmp_path, damage)
    with pytest.raises(StateError, match=reason):
        TileStore.in_dir(state)
    with pytest.raises(StateError, match=reason):  # refusing changed nothing
        TileStore.in_dir(state)


@pytest.mark.parametrize("case", ["cut write-ahead log", "write-ahead log and shared memory deleted",
                                  "database deleted"])
def test_accepting_the_rollback_opens_the_older_state_and_says_so(
        crashed: Crashed, tmp_path: Path, case: str, caplog: pytest.LogCaptureFixture) -> None:
    damage, _ = CASES[case]
    state = damaged_copy(crashed, tmp_path, damage)
    with caplog.at_level(logging.WARNING):
        kept = stored_trips(state, accept_rollback=True)
    assert "state rollback accepted" in caplog.text
    assert not set(crashed[2]) <= kept  # the older state: some acknowledged trips are gone
    assert stored_trips(state) == kept  # the mark followed: the next plain start is not refused


def test_reset_moves_the_mark_aside_with_the_state(crashed: Crashed, tmp_path: Path) -> None:
    state = damaged_copy(crashed, tmp_path, _cut_wal)
    with TileStore.in_dir(state, reset=True) as store:
        assert store.created and store.tiles() == []
        assert store.moved_aside == state / f"{STATE_FILE}.corrupt-1"
    assert (state / f"{STATE_FILE}.corrupt-1.hwm").exists()
    mark = read_mark(mark_path(state / STATE_FILE))
    assert mark is not None and mark.commit_seq == 0


def test_every_commit_is_counted_in_the_mark(tmp_path: Path) -> None:
    window = TileWindow(TILE)
    with TileStore.in_dir(tmp_path) as store:
        for i in range(5):
            window.add(store, TripKey("veh", f"t{i}", TILE), b"p", i, i)
        with store.transaction():  # a group commit is one commit
            for i in range(5, 9):
                window.add(store, TripKey("veh", f"t{i}", TILE), b"p", i, i)
        mark = read_mark(mark_path(tmp_path / STATE_FILE))
        assert mark is not None and mark.commit_seq == 6 and mark.store_id == store.store_id


def test_a_state_written_before_commits_were_counted_opens_and_starts_counting(tmp_path: Path) -> None:
    with TileStore.in_dir(tmp_path) as store:
        TileWindow(TILE).add(store, TripKey("veh", "t0", TILE), b"p", 0, 0)
    with sqlite3.connect(tmp_path / STATE_FILE) as db:
        db.execute("DELETE FROM meta WHERE key = 'commit_seq'")
    mark_path(tmp_path / STATE_FILE).unlink()
    assert stored_trips(tmp_path) == {0}
    mark = read_mark(mark_path(tmp_path / STATE_FILE))
    assert mark is not None and mark.commit_seq == 0
