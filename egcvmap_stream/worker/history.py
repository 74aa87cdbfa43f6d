"""What a worker has published, per tile, for the state queryable to answer from.

Holds the encoded latest ``tile_update`` and the last ``max_diffs`` encoded diffs of each
tile. Written by the worker loop after each publication, read by zenoh's queryable
threads; a lock keeps each tile's entry consistent (a reader never sees an update
without the diffs leading to it).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

UPDATE_KIND = "tile_update"
DIFF_KIND = "tile_diff"


@dataclass(slots=True)
class _TileHistory:
    version: int
    update_payload: bytes
    diffs: deque[tuple[int, int, bytes]] = field(default_factory=deque)  # (from, to, payload)


class PublishedHistory:
    """Latest state and a bounded chain of diffs per tile."""

    def __init__(self, max_diffs: int = 32) -> None:
        if max_diffs < 0:
            raise ValueError("max_diffs must be >= 0")
        self._max_diffs = max_diffs
        self._tiles: dict[str, _TileHistory] = {}
        self._lock = threading.Lock()

    def record(self, tile: str, version: int, update_payload: bytes,
               diff: tuple[int, int, bytes] | None) -> None:
        """Remember ``version`` of ``tile``; ``diff`` is ``(from_version, to_version, payload)``."""
        with self._lock:
            entry = self._tiles.get(tile)
            if entry is None:
                entry = _TileHistory(version, update_payload, deque(maxlen=self._max_diffs))
                self._tiles[tile] = entry
            entry.version = version
            entry.update_payload = update_payload
            if diff is not None and self._max_diffs:
                if entry.diffs and entry.diffs[-1][1] != diff[0]:
                    entry.diffs.clear()  # a broken chain is useless to a resyncing planner
                entry.diffs.append(diff)

    def latest_version(self, tile: str) -> int | None:
        with self._lock:
            entry = self._tiles.get(tile)
            return entry.version if entry is not None else None

    def answer(self, tile: str, since: int | None) -> list[tuple[str, bytes]]:
        """``[(kind, payload)]`` bringing a replica at ``since`` to the latest version.

        The diffs ``since -> ... -> latest`` in order when all are still held, else the full
        latest update (also when ``since`` is missing, ahead, or already the latest).
        An empty list: the tile has no published state.
        """
        with self._lock:
            entry = self._tiles.get(tile)
            if entry is None:
                return []
            if since is not None and since < entry.version:
                chain = [d for d in entry.diffs if d[0] >= since]
                if chain and chain[0][0] == since and chain[-1][1] == entry.version:
                    return [(DIFF_KIND, payload) for _, _, payload in chain]
            return [(UPDATE_KIND, entry.update_payload)]

    def tiles(self) -> list[str]:
        with self._lock:
            return sorted(self._tiles)
