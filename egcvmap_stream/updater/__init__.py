"""The tile updater core: sliding windows, re-fusion triggers, versions, stable ids, diffs.

Pure and clock-injected: every method takes ``now_ns``; nothing here fuses, publishes or
reads a clock. ``UpdaterConfig(...).build(tile)`` makes one tile's ``TileUpdater``.
"""

from egcvmap_stream.updater.config import DiffConfig, TriggerConfig, WindowConfig
from egcvmap_stream.updater.diff import DiffMismatch, apply_diff, diff_updates, empty_update
from egcvmap_stream.updater.hashing import content_hash_local, content_hash_of_update
from egcvmap_stream.updater.state import PublishedState, UpdaterCounters, UpdaterState
from egcvmap_stream.updater.tile_updater import (
    BatchOutcome,
    FusionRequest,
    Publication,
    TileUpdater,
    UpdaterConfig,
)
from egcvmap_stream.updater.triggers import Pending

__all__ = [
    "BatchOutcome",
    "DiffConfig",
    "DiffMismatch",
    "FusionRequest",
    "Pending",
    "Publication",
    "PublishedState",
    "TileUpdater",
    "TriggerConfig",
    "UpdaterConfig",
    "UpdaterCounters",
    "UpdaterState",
    "WindowConfig",
    "apply_diff",
    "content_hash_local",
    "content_hash_of_update",
    "diff_updates",
    "empty_update",
]
