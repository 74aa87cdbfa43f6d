"""Durable worker state: one SQLite database per state directory (edge).

``TileStore.in_dir(state_dir, reset=False)`` opens ``<state_dir>/state.sqlite3``;
``store.save(tile, snapshot, now_ns)`` persists what a worker acknowledges, ``store.load(tile)``
gives the ``UpdaterState`` a restarted ``TileUpdater`` resumes from.
"""

from egcvmap_stream.store.database import SCHEMA_VERSION, STATE_FILE, StateLocked
from egcvmap_stream.store.high_water import StateRolledBack
from egcvmap_stream.store.tile_store import TileStore
from egcvmap_stream.store.values import StoredDiff, StoredTile, StoredTrip, to_updater_state

__all__ = [
    "SCHEMA_VERSION",
    "STATE_FILE",
    "StateLocked",
    "StateRolledBack",
    "StoredDiff",
    "StoredTile",
    "StoredTrip",
    "TileStore",
    "to_updater_state",
]
