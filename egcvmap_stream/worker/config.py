"""Configuration of a tile worker service (apart from the updater's own configuration)."""

from __future__ import annotations

import json
from dataclasses import dataclass

from egcvmap_stream.admission.step import in_regions, served_regions
from egcvmap_stream.keyexpr import validate_worker_id


@dataclass(frozen=True, slots=True)
class WorkerConfig:
    """How one worker serves its tiles.

    ``regions``: the shards served: z12 regions, or finer quadkey prefixes of up to 19
    digits (``tiles``: a shard), so one busy region can be split among workers (empty:
    every region); they must be disjoint (none inside another). ``queue_capacity`` and
    ``queue_max_bytes``: trip payloads (and their bytes) waiting for the loop; beyond either,
    or beyond its tile's fair share of them, a payload is refused at once with reason
    ``overloaded`` (counted and error-reported, one report per key and sender and loop turn
    with a count, for up to ``max_refusal_reports`` keys and senders at once, the rest on one
    report): zenoh's receiving thread never waits, since a blocked callback makes zenoh close
    the senders' transports. ``ingest_queue_capacity`` and ``ingest_queue_max_bytes``: the
    same for acknowledged batches, in a lane of their own that the loop takes first, so a
    flood of unacknowledged puts does not shut acknowledged vehicles out.
    ``max_tiles``: tiles held at most (a batch for another tile is ``overloaded``);
    ``max_stored_batch_bytes``: the stored (canonical) encoding of one admitted batch, its
    unknown fields left out (``payload_too_large`` beyond); ``max_held_bytes``: stored bytes
    of every window's trips together (``overloaded`` beyond). The defaults keep one worker
    under 1 GiB resident whatever senders send (docs/SECURITY.md).
    ``fusion_threads``: fusions run on this many executor threads, never on zenoh's.
    ``history_diffs``: diffs held per tile for ``state?since=`` resyncs, no more bytes of
    them than the tile's latest update, and ``max_history_bytes`` of diffs in all tiles
    (the oldest go first; a resync beyond them gets the full update).
    ``metrics_interval_s``: how often the metrics line is logged (0: never).
    """

    worker_id: str
    regions: tuple[str, ...] = ()
    queue_capacity: int = 10_000
    queue_max_bytes: int = 64 << 20
    ingest_queue_capacity: int = 1_000
    ingest_queue_max_bytes: int = 16 << 20
    max_refusal_reports: int = 100_000
    max_tiles: int = 10_000
    max_stored_batch_bytes: int = 256 << 10
    max_held_bytes: int = 128 << 20
    fusion_threads: int = 1
    history_diffs: int = 32
    max_history_bytes: int = 64 << 20
    metrics_interval_s: float = 10.0

    def __post_init__(self) -> None:
        validate_worker_id(self.worker_id)
        served_regions(self.regions)
        if self.queue_capacity < 1:
            raise ValueError("queue_capacity must be >= 1")
        for name in ("queue_max_bytes", "ingest_queue_capacity", "ingest_queue_max_bytes",
                     "max_refusal_reports", "max_tiles", "max_stored_batch_bytes", "max_held_bytes",
                     "max_history_bytes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.fusion_threads < 1:
            raise ValueError("fusion_threads must be >= 1")
        if self.history_diffs < 0:
            raise ValueError("history_diffs must be >= 0")

    def to_metadata(self) -> dict[str, str]:
        """What a recording of this worker says of it (``replay.recorder.run_metadata``): replay
        reads the regions served; the rest describes the run."""
        return {"worker_id": self.worker_id, "regions": json.dumps(list(self.regions)),
                "queue_capacity": str(self.queue_capacity), "fusion_threads": str(self.fusion_threads),
                "history_diffs": str(self.history_diffs)}

    def serves(self, tile: str) -> bool:
        return in_regions(tile, self.regions)
