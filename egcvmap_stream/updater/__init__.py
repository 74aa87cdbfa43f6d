"""The tile updater core: sliding windows, re-fusion triggers, versions, stable ids, diffs.

Pure and clock-injected: every method takes ``now_ns``; nothing here fuses, publishes or
reads a clock. ``UpdaterConfig(...).build(tile)`` makes one tile's ``TileUpdater``.
"""

from egcvmap_stream.updater.diff import DiffMismatch, apply_diff, diff_updates, empty_update
from egcvmap_stream.updater.evidence import EvidenceConfig
from egcvmap_stream.updater.existence import ExistenceConfig
from egcvmap_stream.updater.hashing import content_hash_local, content_hash_of_update
from egcvmap_stream.updater.identity import IdentityConfig
from egcvmap_stream.updater.publication import PublicationConfig
from egcvmap_stream.updater.state import PublishedState, UpdaterCounters, UpdaterState
from egcvmap_stream.updater.tile_updater import (
    BatchOutcome,
    FusionRequest,
    Publication,
    TileUpdater,
    UpdaterConfig,
)
from egcvmap_stream.updater.tolerance import ToleranceConfig
from egcvmap_stream.updater.triggers import Pending, TriggerConfig
from egcvmap_stream.updater.window import WindowConfig

__all__ = [
    "BatchOutcome",
    "DiffMismatch",
    "EvidenceConfig",
    "ExistenceConfig",
    "FusionRequest",
    "IdentityConfig",
    "Pending",
    "Publication",
    "PublicationConfig",
    "PublishedState",
    "TileUpdater",
    "ToleranceConfig",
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
