"""Trips written through the stores' one write path, ``save(tile, snapshot, now_ns)``, without an
updater: a test names a tile's window and remembered keys, and the store must hold exactly them."""

from __future__ import annotations

from dataclasses import dataclass, field

from egcvmap_stream.domain import TripBatch, TripKey
from egcvmap_stream.store import TileStore
from egcvmap_stream.updater.state import UpdaterState


@dataclass
class TileWindow:
    """One tile's window (trips without elements) and remembered keys, oldest first."""

    tile: str
    window: list[TripBatch] = field(default_factory=list)
    seen: list[TripKey] = field(default_factory=list)

    @classmethod
    def loaded(cls, store: TileStore, tile: str) -> TileWindow:
        """The window and remembered keys ``store`` holds for ``tile`` (empty when none)."""
        stored = store.load_tile(tile)
        if stored is None:
            return cls(tile)
        window = [TripBatch(t.key.vehicle_id, t.key.trip_id, tile, t.captured_at_ns, ())
                  for t in stored.trips]
        return cls(tile, window, list(stored.seen))

    def snapshot(self) -> UpdaterState:
        return UpdaterState(self.tile, tuple(self.window), tuple(self.seen))

    def add(self, store: TileStore, key: TripKey, payload: bytes, captured_at_ns: int,
            received_at_ns: int) -> None:
        """Admit ``key`` (window and remembered keys) and save, ``payload`` as received."""
        self.window.append(TripBatch(key.vehicle_id, key.trip_id, self.tile, captured_at_ns, ()))
        self.seen.append(key)
        store.save(self.tile, self.snapshot(), received_at_ns, payloads={key: (payload, received_at_ns)})

    def evict(self, store: TileStore, key: TripKey, now_ns: int) -> None:
        """Drop ``key`` from the window (it stays remembered) and save."""
        self.window = [b for b in self.window if b.key != key]
        store.save(self.tile, self.snapshot(), now_ns)
