"""Ports the worker loop offers to recording and persistence.

The loop calls them on its own thread, in order, synchronously; an implementation that
is slow slows the worker (it may buffer). ``NullRecorder`` records nothing; no store means no persistence.
"""

from __future__ import annotations

from typing import Protocol

from egcvmap_stream.updater.state import UpdaterState


class WireRecorder(Protocol):
    """Receives every payload the worker took in and sent out, exactly as on the wire."""

    def record(self, key: str, kind: str, payload: bytes, log_time_ns: int,
               publish_time_ns: int | None) -> None:
        """``kind`` is the message kind (``trip_batch``, ``tile_update``, ``tile_diff``,
        ``error_report``); ``log_time_ns`` the receive (inputs) or send (outputs) time."""
        ...

    def close(self) -> None: ...


class TileStateStore(Protocol):
    """Durable per-tile updater state: what a restarted worker resumes from."""

    def load(self, tile: str) -> UpdaterState | None:
        """The last saved snapshot of ``tile``'s updater, or ``None`` for a fresh tile."""
        ...

    def save(self, tile: str, snapshot: UpdaterState, now_ns: int) -> None:
        """Persist ``snapshot`` (from ``TileUpdater.snapshot()``) before the loop goes on."""
        ...

    def close(self) -> None: ...


class NullRecorder:
    def record(self, key: str, kind: str, payload: bytes, log_time_ns: int,
               publish_time_ns: int | None) -> None:
        return None

    def close(self) -> None:
        return None
