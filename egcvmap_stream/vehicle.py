"""The vehicle client: split a trip into per-tile batches and put each on its tile's key.

``VehiclePublisher(session).publish_trip(trip)`` splits the WGS84 trip into z19 tile
batches (each with the context margin around its tile, ``tiles.split_trip``), stamps
``sent_at_ns``, and puts each batch on ``egcvmap/v1/trips/<region>/<tile>`` with BLOCK
congestion control. The first put on a tile waits (bounded) until a worker subscribes,
so a batch is not lost to a subscription still being propagated; a batch for a tile
nobody serves is still put (and counted in ``unmatched``). Fire-and-forget: delivery
is zenoh's reliable channel, not an acknowledgement from the worker.
"""

from __future__ import annotations

import dataclasses
import logging

import zenoh

from egcvmap_stream import codec
from egcvmap_stream.clock import Clock, SystemClock
from egcvmap_stream.domain import Trip, TripBatch
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.transport.publishers import KeyedPublisher

log = logging.getLogger(__name__)

TRIP_KIND = b"trip_batch"


class VehiclePublisher:
    """Publishes trips of one or more vehicles over ``session`` (the caller closes it)."""

    def __init__(self, session: zenoh.Session, margin_m: float = 5.0, match_timeout_s: float = 1.0,
                 clock: Clock | None = None, max_publishers: int = 1024) -> None:
        self.margin_m = margin_m
        self._clock = clock or SystemClock()
        self._publishers = KeyedPublisher(session, match_timeout_s=match_timeout_s,
                                          max_publishers=max_publishers)
        self.batches_sent = 0

    @property
    def unmatched(self) -> int:
        """Tiles whose first batch found no subscribed worker in time."""
        return self._publishers.unmatched

    def publish_trip(self, trip: Trip) -> list[TripBatch]:
        """Split ``trip`` per tile and put every batch; returns the batches as sent."""
        sent = [self.publish_batch(batch) for batch in split_trip(trip, self.margin_m)]
        log.debug("trip %s/%s: %d tile batches", trip.vehicle_id, trip.trip_id, len(sent))
        return sent

    def publish_batch(self, batch: TripBatch) -> TripBatch:
        """Put one already-split batch (stamped with ``sent_at_ns``) on its tile's key."""
        stamped = dataclasses.replace(batch, sent_at_ns=self._clock.now_ns())
        self._publishers.put(trips_key(stamped.tile), codec.encode_trip_batch(stamped), attachment=TRIP_KIND)
        self.batches_sent += 1
        return stamped

    def close(self) -> None:
        self._publishers.close()

    def __enter__(self) -> VehiclePublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
