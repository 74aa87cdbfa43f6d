"""What the tile store gives back: stored trips, diffs and tiles, and their updater snapshot."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from egcvmap_stream.domain import TripKey
from egcvmap_stream.errors import InvalidMessage, StateError
from egcvmap_stream.updater.state import PublishedState, UpdaterCounters, UpdaterState
from egcvmap_stream.updater.triggers import Pending


@dataclass(frozen=True, slots=True)
class StoredTrip:
    key: TripKey
    payload: bytes
    captured_at_ns: int
    received_at_ns: int


class StoredDiff(NamedTuple):
    """A wire ``tile_diff`` payload from ``from_version`` to ``to_version`` (a plain 3-tuple too)."""

    from_version: int
    to_version: int
    payload: bytes


@dataclass(frozen=True, slots=True)
class StoredTile:
    """Everything stored about one tile. ``trips`` in window order, ``seen``/``diffs`` oldest first."""

    tile: str
    trips: tuple[StoredTrip, ...] = ()
    seen: tuple[TripKey, ...] = ()
    latest: PublishedState | None = None
    update_payload: bytes | None = None
    diffs: tuple[StoredDiff, ...] = ()
    pending: Pending = field(default_factory=Pending)
    next_request_id: int = 1
    counters: UpdaterCounters = field(default_factory=UpdaterCounters)
    updated_at_ns: int = 0

    @property
    def version(self) -> int:
        return 0 if self.latest is None else self.latest.version


def to_updater_state(stored: StoredTile) -> UpdaterState:
    """Decode the stored payloads (wire codec) into the snapshot a ``TileUpdater`` resumes from."""
    from egcvmap_stream import codec

    batches = []
    for trip in stored.trips:
        try:
            batch = codec.decode_trip_batch(trip.payload)
        except InvalidMessage as exc:
            raise StateError(f"tile {stored.tile}: stored trip {trip.key.vehicle_id}/{trip.key.trip_id} "
                             f"does not decode: {exc}") from exc
        if batch.key != trip.key:
            raise StateError(f"tile {stored.tile}: stored trip row {trip.key} holds the payload "
                             f"of {batch.key}")
        batches.append(batch)
    return UpdaterState(
        tile=stored.tile,
        window=tuple(batches),
        seen=stored.seen,
        latest=stored.latest,
        pending=stored.pending,
        next_request_id=stored.next_request_id,
        counters=stored.counters,
    )
