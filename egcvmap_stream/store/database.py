"""Opening the worker's state database: lock, create, check, refuse or move aside.

One SQLite file per worker state directory, ``<state-dir>/state.sqlite3``, in WAL mode
with ``synchronous=FULL``: a commit returns only after its WAL frames are fsynced, so
what a commit covered survives a process kill and a power cut alike (``NORMAL`` would
only survive a process kill). The price is one fsync per commit (about 3 ms on the
development machines' ext4 disk), which ``TileStore.transaction`` amortises by letting
a caller group many writes into one commit.

Opening (``open_database``):

1. takes an exclusive ``flock`` on ``state.sqlite3.lock``: a second worker on the same
   state (a standby on a shared volume) waits up to ``lock_timeout_s`` and then gets
   ``StateLocked``; the kernel drops the lock the moment the holder dies;
2. creates a missing file atomically (built under a temporary name, fsynced, renamed),
   so an existing ``state.sqlite3`` was always complete at birth;
3. checks it: it opens as SQLite, ``PRAGMA integrity_check`` is ``ok`` (every page, and
   every index agrees with its table; ``full_check=False`` runs the faster
   ``quick_check``, which skips the index comparison), the ``meta`` table
   names this product and ``SCHEMA_VERSION``. Any failure is a ``StateError`` saying
   which file and what is wrong, unless ``reset`` is given: then the file (and its
   ``-wal``/``-shm``) are moved aside to ``state.sqlite3.corrupt-<n>`` (the smallest
   unused ``n``), the move is logged, and a fresh database is created.

The caller (``TileStore``) then verifies every row's checksum, which catches damage
inside records that SQLite's page-level check cannot see.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import sqlite3
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from egcvmap_stream.errors import StateError

log = logging.getLogger(__name__)

STATE_FILE = "state.sqlite3"
SCHEMA_VERSION = 1
PRODUCT = "egcvmap-stream tile state"

_SCHEMA = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL) STRICT;
CREATE TABLE tiles (
    tile TEXT PRIMARY KEY,
    next_request_id INTEGER NOT NULL,
    pending BLOB NOT NULL,
    counters BLOB NOT NULL,
    updated_at_ns INTEGER NOT NULL,
    checksum BLOB NOT NULL
) STRICT;
CREATE TABLE trips (
    tile TEXT NOT NULL,
    vehicle_id TEXT NOT NULL,
    trip_id TEXT NOT NULL,
    captured_at_ns INTEGER NOT NULL,
    received_at_ns INTEGER NOT NULL,
    payload BLOB NOT NULL,
    checksum BLOB NOT NULL,
    PRIMARY KEY (tile, vehicle_id, trip_id)
) STRICT;
CREATE TABLE seen (
    tile TEXT NOT NULL,
    vehicle_id TEXT NOT NULL,
    trip_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    checksum BLOB NOT NULL,
    PRIMARY KEY (tile, vehicle_id, trip_id)
) STRICT;
CREATE INDEX seen_by_age ON seen (tile, seq);
CREATE TABLE publications (
    tile TEXT PRIMARY KEY,
    version INTEGER NOT NULL,
    state BLOB NOT NULL,
    update_payload BLOB,
    checksum BLOB NOT NULL
) STRICT;
CREATE TABLE diffs (
    tile TEXT NOT NULL,
    from_version INTEGER NOT NULL,
    to_version INTEGER NOT NULL,
    payload BLOB NOT NULL,
    checksum BLOB NOT NULL,
    PRIMARY KEY (tile, to_version)
) STRICT;
"""


class StateLocked(StateError):
    """Another live process holds the state directory."""


@dataclass(frozen=True, slots=True)
class OpenedDatabase:
    connection: sqlite3.Connection
    lock_fd: int
    store_id: str
    created: bool
    moved_aside: Path | None


def sidecars(path: Path) -> tuple[Path, Path]:
    return path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")


def open_database(path: Path, reset: bool = False, lock_timeout_s: float = 0.0,
                  full_check: bool = True) -> OpenedDatabase:
    """Lock, create or check ``path``; see the module docstring."""
    check = "integrity_check" if full_check else "quick_check"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock_fd = _lock(path.with_name(path.name + ".lock"), lock_timeout_s)
    except OSError as exc:
        raise StateError(f"cannot use the state directory {path.parent}: {exc}") from exc
    try:
        moved: Path | None = None
        created = False
        if not path.exists():
            wal, _ = sidecars(path)
            if wal.exists() and wal.stat().st_size > 0:
                error = StateError(f"state file {path} is missing but its write-ahead log {wal} exists")
                if not reset:
                    raise error
                moved = move_aside(path, error)
            _create(path)
            created = True
        try:
            connection, store_id = _connect_checked(path, check)
        except StateError as error:
            if not reset:
                raise
            moved = move_aside(path, error)
            _create(path)
            created = True
            connection, store_id = _connect_checked(path, check)
        return OpenedDatabase(connection, lock_fd, store_id, created, moved)
    except OSError as exc:
        os.close(lock_fd)
        raise StateError(f"cannot use the state file {path}: {exc}") from exc
    except BaseException:
        os.close(lock_fd)
        raise


def release(opened: OpenedDatabase) -> None:
    with contextlib.suppress(sqlite3.Error):
        opened.connection.close()
    os.close(opened.lock_fd)


def _lock(lock_path: Path, timeout_s: float) -> int:
    fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            if time.monotonic() >= deadline:
                holder = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
                os.close(fd)
                raise StateLocked(f"state {lock_path.with_suffix('')} is held by another process "
                                  f"(pid {holder}); one worker per state directory") from None
            time.sleep(0.05)
    os.ftruncate(fd, 0)
    os.pwrite(fd, str(os.getpid()).encode("ascii"), 0)
    return fd


def _connect(path: Path) -> sqlite3.Connection:
    connection = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    try:
        mode = connection.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise StateError(f"state file {path}: cannot use write-ahead logging (journal mode {mode})")
        connection.execute("PRAGMA synchronous=FULL")
    except BaseException:
        connection.close()
        raise
    return connection


def _connect_checked(path: Path, check: str) -> tuple[sqlite3.Connection, str]:
    if path.stat().st_size == 0:
        raise StateError(f"state file {path} is empty (partially written?)")
    try:
        connection = _connect(path)
    except sqlite3.DatabaseError as exc:
        raise StateError(f"state file {path} is not a readable SQLite database: {exc}") from exc
    try:
        problems = [row[0] for row in connection.execute(f"PRAGMA {check}")]
        if problems != ["ok"]:
            raise StateError(f"state file {path} is damaged: {'; '.join(map(str, problems[:5]))}")
        tables = {row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "meta" not in tables:
            raise StateError(f"state file {path} is not a tile state database (no meta table)")
        meta = dict(connection.execute("SELECT key, value FROM meta").fetchall())
        if meta.get("product") != PRODUCT:
            raise StateError(f"state file {path} is not a tile state database "
                             f"(product {meta.get('product')!r})")
        if meta.get("schema_version") != str(SCHEMA_VERSION):
            raise StateError(f"state file {path} has schema version {meta.get('schema_version')!r}; "
                             f"this build reads version {SCHEMA_VERSION}")
        if not meta.get("store_id"):
            raise StateError(f"state file {path} has no store id")
    except sqlite3.DatabaseError as exc:
        connection.close()
        raise StateError(f"state file {path} is damaged: {exc}") from exc
    except BaseException:
        connection.close()
        raise
    return connection, meta["store_id"]


def _create(path: Path) -> None:
    """Build a fresh database under a temporary name, then rename it into place."""
    tmp = path.with_name(f"{path.name}.init-{os.getpid()}")
    for leftover in (tmp, *sidecars(tmp)):
        leftover.unlink(missing_ok=True)
    connection = _connect(tmp)
    try:
        connection.executescript("BEGIN;" + _SCHEMA + "COMMIT;")
        with connection:
            connection.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", [
                ("product", PRODUCT),
                ("schema_version", str(SCHEMA_VERSION)),
                ("store_id", uuid.uuid4().hex),
                ("created_at_ns", str(time.time_ns())),
            ])
        connection.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    finally:
        connection.close()
    for leftover in sidecars(tmp):
        leftover.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    log.info("created tile state %s", path)


def move_aside(path: Path, error: StateError) -> Path:
    n = 1
    while path.with_name(f"{path.name}.corrupt-{n}").exists():
        n += 1
    target = path.with_name(f"{path.name}.corrupt-{n}")
    if path.exists():
        os.replace(path, target)
    else:
        target.touch()
    for side, suffix in zip(sidecars(path), ("-wal", "-shm"), strict=True):
        if side.exists():
            os.replace(side, target.with_name(target.name + suffix))
    _fsync_dir(path.parent)
    log.warning("state reset: %s; moved it aside to %s and starting empty", error, target)
    return target


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
