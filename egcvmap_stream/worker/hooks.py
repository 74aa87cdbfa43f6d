"""Ports the worker loop offers to recording and persistence.

The loop calls them on its own thread, in order, synchronously; an implementation that
is slow slows the worker (it may buffer). ``NullRecorder`` records nothing; no store means no persistence.
"""

from __future__ import annotations

from collections.abc import Mapping
from contextlib import AbstractContextManager
from typing import Protocol

from egcvmap_stream.domain import TripKey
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
    """Durable per-tile updater state: what a restarted worker resumes from (``store.TileStore``)."""

    def load(self, tile: str) -> UpdaterState | None:
        """The last saved snapshot of ``tile``'s updater, or ``None`` for a fresh tile."""
        ...

    def save(self, tile: str, snapshot: UpdaterState, now_ns: int,
             payloads: Mapping[TripKey, tuple[bytes, int]] | None = None,
             update_payload: bytes | None = None, diff: tuple[int, int, bytes] | None = None) -> None:
        """Persist ``snapshot`` (from ``TileUpdater.snapshot()``) before the loop goes on.

        ``payloads``: new window trips as received, ``(payload, received_at_ns)``;
        ``update_payload``/``diff``: the wire form of a new latest version, saved before it
        is published.
        """
        ...

    def tiles(self) -> list[str]:
        """Every tile with saved state."""
        ...

    def published(self, tile: str) -> tuple[bytes | None, list[tuple[int, int, bytes]]]:
        """The saved wire update of the latest version, and the diffs leading to it, oldest first."""
        ...

    def trip_sizes(self, tile: str) -> dict[TripKey, int]:
        """The saved payload size of each trip in the window (what the worker holds of it)."""
        ...

    def transaction(self) -> AbstractContextManager[None]:
        """Group saves into one durable commit."""
        ...

    def close(self) -> None: ...


class NullRecorder:
    def record(self, key: str, kind: str, payload: bytes, log_time_ns: int,
               publish_time_ns: int | None) -> None:
        return None

    def close(self) -> None:
        return None
