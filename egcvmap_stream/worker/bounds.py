"""What a worker holds on behalf of senders, bounded whatever they send.

* ``HeldTrips``: the trips in every tile's window, as bytes of their stored (canonical)
  encoding, and the number of tiles; a batch that would pass ``WorkerConfig.max_tiles``,
  ``max_stored_batch_bytes`` or ``max_held_bytes`` is refused before the updater sees it.
* ``Refusals``: payloads the inbox refused (``overloaded``) are counted here per key and
  sender (never the payload kept) until the loop reports them, one report per key and
  sender with its count; at most ``max_refusal_reports`` entries, beyond which one entry
  counts the rest.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterable
from dataclasses import dataclass

from egcvmap_stream import codec
from egcvmap_stream.domain import TripKey
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.keyexpr import PREFIX
from egcvmap_stream.protocol import Reason
from egcvmap_stream.worker.config import WorkerConfig

#: Bytes of a refused payload read for its vehicle and trip ids (they come first in a batch
#: the codec writes; a padded payload is not read further).
_IDENTITY_PREFIX_BYTES = 4096
#: The key of the report counting refusals beyond ``max_refusal_reports`` keys and senders.
OVERFLOW_KEY = f"{PREFIX}/trips/**"


class HeldTrips:
    """Stored bytes of every window trip, per tile; owned by the loop thread."""

    def __init__(self, config: WorkerConfig) -> None:
        self._config = config
        # Per tile: id of a window key -> (the key, its stored bytes). The updater hands the
        # same key objects every time, so a sync finds its held trips by identity instead of
        # hashing every key of the window (the key is kept, so its id is not reused).
        self._sizes: dict[str, dict[int, tuple[TripKey, int]]] = {}
        self._tile_bytes: dict[str, int] = {}
        self.total_bytes = 0

    def check(self, tile: str, tiles_held: int, is_new_tile: bool, stored_bytes: int) -> None:
        """Raise ``InvalidMessage`` if a batch of ``stored_bytes`` for ``tile`` would pass a bound."""
        cfg = self._config
        if stored_bytes > cfg.max_stored_batch_bytes:
            raise InvalidMessage("payload", f"the batch takes {stored_bytes} bytes stored, at most "
                                 f"{cfg.max_stored_batch_bytes}", reason=Reason.PAYLOAD_TOO_LARGE)
        if is_new_tile and tiles_held >= cfg.max_tiles:
            raise InvalidMessage("tile", f"the worker holds its maximum of {cfg.max_tiles} tiles; "
                                 f"{tile} is not taken", reason=Reason.OVERLOADED)
        if self.total_bytes + stored_bytes > cfg.max_held_bytes:
            raise InvalidMessage("trip", f"the worker holds its maximum of {cfg.max_held_bytes} bytes "
                                 "of trips; retry later", reason=Reason.OVERLOADED)

    def sync(self, tile: str, window: Iterable[TripKey], added: dict[TripKey, int] | None = None) -> None:
        """Make ``tile``'s entry the trips in ``window`` (``added``: sizes of trips new to it; a
        trip held already keeps its size)."""
        old = self._sizes.get(tile, {})
        by_value: dict[TripKey, int] | None = None  # made for a key held as another object
        kept: dict[int, tuple[TripKey, int]] = {}
        tile_bytes = 0
        for key in window:
            entry = old.get(id(key))
            if entry is None:
                size = added.get(key) if added else None
                if size is None:
                    if by_value is None:
                        by_value = dict(old.values())
                    size = by_value.get(key)
                    if size is None:
                        continue
                entry = (key, size)
            kept[id(key)] = entry
            tile_bytes += entry[1]
        self.total_bytes += tile_bytes - self._tile_bytes.get(tile, 0)
        self._sizes[tile] = kept
        self._tile_bytes[tile] = tile_bytes


@dataclass(slots=True)
class Refusal:
    """Payloads the inbox refused on one key from one sender since the last report: the first
    one's receive time and trip, and how many."""

    key: str
    vehicle_id: str | None
    received_at_ns: int
    trip_id: str | None
    count: int = 0


class Refusals:
    """Refused payloads waiting to be reported, one entry per key and sender; filled from
    zenoh's threads, drained by the loop (one report per entry and turn, with its count).

    Memory is bounded whatever the flood: at most ``capacity`` entries; refusals for further
    keys or senders are counted on one entry for every trip key (``OVERFLOW_KEY``), so each
    refused payload is still counted in some report.
    """

    def __init__(self, capacity: int) -> None:
        self._entries: dict[tuple[str, str | None], Refusal] = {}
        self._overflow: Refusal | None = None
        self._capacity = capacity
        self._lock = threading.Lock()

    def add(self, key: str, payload: bytes, received_at_ns: int) -> None:
        """Count one refusal (never raises, never waits beyond a lock)."""
        try:
            vehicle_id, trip_id = codec.peek_identity(payload[:_IDENTITY_PREFIX_BYTES])
        except Exception:  # identity is best effort on a payload not even decoded
            vehicle_id = trip_id = None
        with self._lock:
            entry = self._entries.get((key, vehicle_id))
            if entry is None:
                if len(self._entries) < self._capacity:
                    entry = Refusal(sys.intern(key), vehicle_id, received_at_ns, trip_id)
                    self._entries[(entry.key, vehicle_id)] = entry
                else:
                    if self._overflow is None:
                        self._overflow = Refusal(OVERFLOW_KEY, None, received_at_ns, None)
                    entry = self._overflow
            entry.count += 1

    def take(self) -> list[Refusal]:
        with self._lock:
            items = list(self._entries.values())
            if self._overflow is not None:
                items.append(self._overflow)
            self._entries = {}
            self._overflow = None
        return items
