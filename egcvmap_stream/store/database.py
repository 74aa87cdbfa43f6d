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
   unused ``n``), the move is logged, and a fresh database is created;
4. holds it against its high-water mark (``store.high_water``): a database behind the
   last commit the mark recorded (a damaged or deleted write-ahead log, an older copy of
   the file), of another store, or whose mark is missing, has lost acknowledged commits
   and is refused, unless ``reset`` (moved aside as above) or ``accept_rollback`` (the
   operator takes the older state: logged, and the mark follows the database).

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
from egcvmap_stream.store.high_water import (
    Mark,
    MarkWriter,
    StateRolledBack,
    check_against_mark,
    create_mark,
    mark_path,
    read_mark,
)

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
    mark: MarkWriter


def sidecars(path: Path) -> tuple[Path, Path]:
    return path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")


def open_database(path: Path, reset: bool = False, lock_timeout_s: float = 0.0,
                  full_check: bool = True, accept_rollback: bool = False) -> OpenedDatabase:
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
            error = _missing_database(path)
            if error is not None:
                if reset:
                    moved = move_aside(path, error)
                elif accept_rollback:
                    log.warning("state rollback accepted: %s; starting empty", error)
                else:
                    raise error
            _create(path)
            created = True
        try:
            connection, store_id, mark = _open_checked(path, check, accept_rollback)
        except StateError as error:
            if not reset:
                raise
            moved = move_aside(path, error)
            _create(path)
            created = True
            connection, store_id, mark = _open_checked(path, check, accept_rollback)
        return OpenedDatabase(connection, lock_fd, store_id, created, moved, mark)
    except OSError as exc:
        os.close(lock_fd)
        raise StateError(f"cannot use the state file {path}: {exc}") from exc
    except BaseException:
        os.close(lock_fd)
        raise


def _missing_database(path: Path) -> StateError | None:
    """Why starting empty in place of the missing ``path`` would lose something, if it would."""
    wal, _ = sidecars(path)
    if wal.exists() and wal.stat().st_size > 0:
        return StateError(f"state file {path} is missing but its write-ahead log {wal} exists")
    try:
        mark = read_mark(mark_path(path))
    except StateError as error:
        return error
    if mark is not None and mark.commit_seq > 0:
        return StateRolledBack(f"state file {path} is missing but its high-water mark {mark_path(path)} "
                               f"records {mark.commit_seq} commits of store {mark.store_id}")
    return None


def _open_checked(path: Path, check: str,
                  accept_rollback: bool) -> tuple[sqlite3.Connection, str, MarkWriter]:
    connection, store_id = _connect_checked(path, check)
    try:
        mark = _hold_to_mark(path, connection, store_id, accept_rollback)
    except BaseException:
        connection.close()
        raise
    return connection, store_id, mark


def _hold_to_mark(path: Path, connection: sqlite3.Connection, store_id: str,
                  accept_rollback: bool) -> MarkWriter:
    where = mark_path(path)
    row = connection.execute("SELECT value FROM meta WHERE key = 'commit_seq'").fetchone()
    if row is None:  # written before commits were counted: start counting, trusting the file
        connection.execute("INSERT INTO meta (key, value) VALUES ('commit_seq', '0')")
        commit_seq, mark = 0, None
        log.info("state file %s: counting commits from now on, in %s", path, where)
    else:
        commit_seq = int(row[0])
        try:
            mark = read_mark(where)
            reason = check_against_mark(path, store_id, commit_seq, mark)
        except StateError as error:
            mark, reason = None, str(error)
        if reason is not None:
            if not accept_rollback:
                raise StateRolledBack(reason)
            log.warning("state rollback accepted: %s; serving the older state, and the versions after "
                        "it may be published again with other content", reason)
            mark = None
    current = Mark(store_id, commit_seq)
    if mark is None or mark.store_id != store_id:
        create_mark(where, current)
    writer = MarkWriter(where, current)
    if mark is not None and mark.commit_seq != commit_seq:
        writer.record(commit_seq)  # in place: needs no free space (a restart on a full disk)
    return writer


def release(opened: OpenedDatabase) -> None:
    with contextlib.suppress(sqlite3.Error):
        opened.connection.close()
    opened.mark.close()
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
    store_id = uuid.uuid4().hex
    connection = _connect(tmp)
    try:
        connection.executescript("BEGIN;" + _SCHEMA + "COMMIT;")
        with connection:
            connection.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", [
                ("product", PRODUCT),
                ("schema_version", str(SCHEMA_VERSION)),
                ("store_id", store_id),
                ("created_at_ns", str(time.time_ns())),
                ("commit_seq", "0"),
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
    # The mark first: a database never exists without one (a crash in between leaves a mark
    # of zero commits, which lets the next start create the database again).
    create_mark(mark_path(path), Mark(store_id, 0))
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
    for side, suffix in zip((*sidecars(path), mark_path(path)), ("-wal", "-shm", ".hwm"), strict=True):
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
