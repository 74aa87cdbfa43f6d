"""The high-water mark beside a state database: the store id and number of its last commit.

SQLite cannot tell a write-ahead log that was cut, overwritten or deleted (or a database
file replaced by an older copy) from one that simply holds fewer commits: it starts on
the older state. So every commit also counts itself in the database (``meta.commit_seq``)
and, once the commit is durable and before the caller acknowledges anything, the count
is written to ``state.sqlite3.hwm`` and flushed with ``fdatasync``. At open a database
whose count is behind the mark (or whose store id differs from the mark's, or whose mark
is missing) has lost acknowledged commits, and is refused.

The file is two fixed 512-byte slots, written alternately in place (no rename, no
directory fsync, no change of size, so ``fdatasync`` flushes one data block): a torn write
damages at most the slot being written, and the other still holds the previous commit.
Each slot: magic, store id (32 hex digits), commit number, SHA-256 of those (16 bytes).
"""

from __future__ import annotations

import hashlib
import os
import struct
from dataclasses import dataclass
from pathlib import Path

from egcvmap_stream.errors import StateError

MARK_SUFFIX = ".hwm"
_MAGIC = b"EGCVHWM1"
_SLOT = 512
_BODY = struct.Struct(">8s32sQ")


class StateRolledBack(StateError):
    """The database is behind (or not the store of) its high-water mark: commits were lost."""


@dataclass(frozen=True, slots=True)
class Mark:
    store_id: str
    commit_seq: int


def mark_path(database_path: Path) -> Path:
    return database_path.with_name(database_path.name + MARK_SUFFIX)


def _encode(mark: Mark) -> bytes:
    body = _BODY.pack(_MAGIC, mark.store_id.encode("ascii"), mark.commit_seq)
    return (body + hashlib.sha256(body).digest()[:16]).ljust(_SLOT, b"\0")


def _decode(slot: bytes) -> Mark | None:
    size = _BODY.size
    if len(slot) < size + 16:
        return None
    body, digest = slot[:size], slot[size:size + 16]
    if hashlib.sha256(body).digest()[:16] != digest:
        return None
    magic, store_id, seq = _BODY.unpack(body)
    if magic != _MAGIC:
        return None
    return Mark(store_id.decode("ascii"), seq)


def read_mark(path: Path) -> Mark | None:
    """The newest valid slot of the mark at ``path``; None if there is no file.

    A file with no valid slot is a ``StateError``: the mark itself was damaged.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise StateError(f"cannot read the high-water mark {path}: {exc}") from exc
    marks = [m for m in (_decode(data[i:i + _SLOT]) for i in (0, _SLOT)) if m is not None]
    if not marks:
        raise StateRolledBack(f"high-water mark {path} is damaged (no valid record)")
    return max(marks, key=lambda m: m.commit_seq)


def create_mark(path: Path, mark: Mark) -> None:
    """Write a fresh mark atomically (temporary file, fsync, rename, directory fsync)."""
    tmp = path.with_name(f"{path.name}.init-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, _encode(mark) * 2)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class MarkWriter:
    """Keeps the mark file open and records each commit in it, flushed before returning."""

    def __init__(self, path: Path, mark: Mark) -> None:
        self.path = path
        self.store_id = mark.store_id
        self.commit_seq = mark.commit_seq
        self._fd = os.open(path, os.O_RDWR)

    def record(self, commit_seq: int) -> None:
        # Counted first: should the write fail, the next commit still takes a new number.
        self.commit_seq = commit_seq
        os.pwrite(self._fd, _encode(Mark(self.store_id, commit_seq)), (commit_seq % 2) * _SLOT)
        os.fdatasync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def check_against_mark(database: Path, store_id: str, commit_seq: int, mark: Mark | None) -> str | None:
    """Why the database at ``database`` has lost acknowledged commits, or None if it has not."""
    where = mark_path(database)
    if mark is None:
        return (f"state file {database} is at commit {commit_seq} but its high-water mark {where} "
                "is missing (cannot tell whether acknowledged commits were lost)")
    if mark.store_id != store_id:
        return (f"state file {database} is store {store_id} but its high-water mark {where} names "
                f"store {mark.store_id} (the file was replaced by another database)")
    if commit_seq < mark.commit_seq:
        return (f"state file {database} is at commit {commit_seq}, behind its high-water mark at commit "
                f"{mark.commit_seq}: {mark.commit_seq - commit_seq} acknowledged commits are missing "
                "(a damaged or deleted write-ahead log, or an older copy of the file)")
    return None
