"""What a worker has published, per tile, for the state queryable to answer from.

Holds the encoded latest ``tile_update`` and the last ``max_diffs`` encoded diffs of each
tile, no more bytes of a tile's diffs than its latest update has, and at most
``max_diff_bytes`` of diffs in all (the oldest held go first, whichever tile they belong
to): what a resync needs is bounded whatever senders make the tiles publish, and a
planner whose diffs are gone gets the full update. A chain of diffs longer than the
update would bring a planner to the same version in more bytes than the update does, so
it is not held. (The bound applies when each update is recorded: a worker restored from
its store, which bounds the stored diffs by the last update alone, may hold a few more
than the worker that wrote them, never fewer.) Written by the worker
loop after each publication, read by zenoh's queryable threads; a lock keeps each tile's
entry consistent (a reader never sees an update without the diffs leading to it).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field

from egcvmap_stream.protocol import MessageKind


@dataclass(slots=True)
class _TileHistory:
    version: int
    update_payload: bytes
    diffs: deque[tuple[int, int, bytes]] = field(default_factory=deque)  # (from, to, payload)
    diff_bytes: int = 0  # of ``diffs``


class PublishedHistory:
    """Latest state and a bounded chain of diffs per tile."""

    def __init__(self, max_diffs: int = 32, max_diff_bytes: int = 1 << 62) -> None:
        if max_diffs < 0 or max_diff_bytes < 0:
            raise ValueError("max_diffs and max_diff_bytes must be >= 0")
        self._max_diffs = max_diffs
        self._max_diff_bytes = max_diff_bytes
        self._tiles: dict[str, _TileHistory] = {}
        self._lock = threading.Lock()
        self.diff_bytes = 0
        self._diff_count = 0
        self._order: deque[tuple[str, int]] = deque()  # (tile, to_version) of diffs, oldest first

    def record(self, tile: str, version: int, update_payload: bytes,
               diff: tuple[int, int, bytes] | None) -> None:
        """Remember ``version`` of ``tile``; ``diff`` is ``(from_version, to_version, payload)``.

        An empty ``update_payload``: the update is recorded next (a restore records the stored
        diffs first), so the diffs are not yet bounded by its size."""
        with self._lock:
            entry = self._tiles.get(tile)
            if entry is None:
                entry = _TileHistory(version, update_payload)
                self._tiles[tile] = entry
            entry.version = version
            entry.update_payload = update_payload
            if diff is not None and self._max_diffs:
                if entry.diffs and entry.diffs[-1][1] != diff[0]:
                    self._drop_oldest(entry, len(entry.diffs))  # a broken chain is useless to a resync
                if len(entry.diffs) >= self._max_diffs:
                    self._drop_oldest(entry, 1)
                entry.diffs.append(diff)
                entry.diff_bytes += len(diff[2])
                self.diff_bytes += len(diff[2])
                self._diff_count += 1
                self._order.append((tile, diff[1]))
            while update_payload and entry.diff_bytes > len(update_payload):
                self._drop_oldest(entry, 1)
            self._keep_within_bytes()

    def _drop_oldest(self, entry: _TileHistory, n: int) -> None:
        for _ in range(n):
            size = len(entry.diffs.popleft()[2])
            entry.diff_bytes -= size
            self.diff_bytes -= size
            self._diff_count -= 1

    def _keep_within_bytes(self) -> None:
        while self.diff_bytes > self._max_diff_bytes and self._order:
            tile, to_version = self._order.popleft()
            entry = self._tiles[tile]
            if entry.diffs and entry.diffs[0][1] == to_version:  # else dropped already
                self._drop_oldest(entry, 1)
        if len(self._order) > 2 * self._diff_count + 64:  # forget what was dropped per tile
            self._order = deque((t, v) for t, v in self._order
                                if any(d[1] == v for d in self._tiles[t].diffs))

    def forget(self, tile: str) -> None:
        """Drop ``tile``'s state and diffs (it is about to be recorded anew)."""
        with self._lock:
            entry = self._tiles.pop(tile, None)
            if entry is not None:
                self._drop_oldest(entry, len(entry.diffs))
                self._order = deque((t, v) for t, v in self._order if t != tile)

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
                    return [(MessageKind.TILE_DIFF, payload) for _, _, payload in chain]
            return [(MessageKind.TILE_UPDATE, entry.update_payload)]

    def tiles(self) -> list[str]:
        with self._lock:
            return sorted(self._tiles)
