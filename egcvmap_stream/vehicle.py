"""The vehicle client: split a trip into per-tile batches and put each on its tile's key.

``VehiclePublisher(session).publish_trip(trip)`` splits the WGS84 trip into z19 tile
batches (each with the context margin around its tile, ``tiles.split_trip``), stamps
``sent_at_ns``, and puts each batch on ``egcvmap/v1/trips/<region>/<tile>`` with BLOCK
congestion control. The first put on a tile waits (bounded) until a worker subscribes,
so a batch is not lost to a subscription still being propagated; a batch for a tile
nobody serves is still put (and counted in ``unmatched``). Fire-and-forget: delivery
is zenoh's reliable channel, not an acknowledgement from the worker.

``publish_trip(trip, ack=True)`` instead sends each batch to its tile's acknowledged
ingest queryable and waits for the worker's answer, retrying on silence
(``transport.ingest``): at-least-once delivery, exactly-once effect, since the worker
answers a repeat with ``duplicate``. It returns one ``IngestAck`` per batch.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Literal, overload

import zenoh

from egcvmap_stream import codec
from egcvmap_stream.clock import Clock, SystemClock
from egcvmap_stream.domain import Trip, TripBatch
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.transport.ingest import IngestAck, ingest_batch
from egcvmap_stream.transport.publishers import KeyedPublisher

log = logging.getLogger(__name__)



class VehiclePublisher:
    """Publishes trips of one or more vehicles over ``session`` (the caller closes it).

    ``close`` (or leaving the ``with`` block) waits until ``linger_s`` has passed since the
    last put, so batches zenoh still holds queued are sent before the session closes.
    """

    def __init__(self, session: zenoh.Session, margin_m: float = 5.0, match_timeout_s: float = 1.0,
                 clock: Clock | None = None, max_publishers: int = 1024, linger_s: float = 1.0) -> None:
        self.margin_m = margin_m
        self._clock = clock or SystemClock()
        self._session = session
        self._publishers = KeyedPublisher(session, match_timeout_s=match_timeout_s,
                                          max_publishers=max_publishers, linger_s=linger_s)
        self.batches_sent = 0

    @property
    def unmatched(self) -> int:
        """Tiles whose first batch found no subscribed worker in time."""
        return self._publishers.unmatched

    @overload
    def publish_trip(self, trip: Trip, ack: Literal[False] = False, retries: int = 3,
                     timeout_s: float = 2.0) -> list[TripBatch]: ...

    @overload
    def publish_trip(self, trip: Trip, ack: Literal[True], retries: int = 3,
                     timeout_s: float = 2.0) -> list[IngestAck]: ...

    def publish_trip(self, trip: Trip, ack: bool = False, retries: int = 3,
                     timeout_s: float = 2.0) -> list[TripBatch] | list[IngestAck]:
        """Split ``trip`` per tile and send every batch.

        Without ``ack``: put each batch, return the batches as sent. With ``ack``: send each
        through the ingest queryable, ``timeout_s`` per attempt and up to ``retries``
        repeats, and return the worker's answers (``IngestAck.delivered`` when it holds it).
        """
        batches = split_trip(trip, self.margin_m)
        if ack:
            acks = [self.publish_batch_acked(batch, retries, timeout_s) for batch in batches]
            log.debug("trip %s/%s: %d tile batches, %d delivered", trip.vehicle_id, trip.trip_id,
                      len(acks), sum(a.delivered for a in acks))
            return acks
        sent = [self.publish_batch(batch) for batch in batches]
        log.debug("trip %s/%s: %d tile batches", trip.vehicle_id, trip.trip_id, len(sent))
        return sent

    def publish_batch_acked(self, batch: TripBatch, retries: int = 3, timeout_s: float = 2.0) -> IngestAck:
        """Send one batch through its tile's ingest queryable until a worker answers."""
        stamped = dataclasses.replace(batch, sent_at_ns=self._clock.now_ns())
        result = ingest_batch(self._session, stamped, codec.encode_trip_batch(stamped), retries, timeout_s)
        self.batches_sent += 1
        return result

    def publish_batch(self, batch: TripBatch) -> TripBatch:
        """Put one already-split batch (stamped with ``sent_at_ns``) on its tile's key."""
        stamped = dataclasses.replace(batch, sent_at_ns=self._clock.now_ns())
        self._publishers.put(trips_key(stamped.tile), codec.encode_trip_batch(stamped),
                             attachment=MessageKind.TRIP_BATCH.encode())
        self.batches_sent += 1
        return stamped

    def close(self) -> None:
        self._publishers.close()

    def __enter__(self) -> VehiclePublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
