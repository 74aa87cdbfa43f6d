"""Configuration of a tile worker service (apart from the updater's own configuration)."""

from __future__ import annotations

from dataclasses import dataclass

from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.keyexpr import validate_worker_id
from egcvmap_stream.tiles import in_shard, validate_shard


@dataclass(frozen=True, slots=True)
class WorkerConfig:
    """How one worker serves its tiles.

    ``regions``: the shards served: z12 regions, or finer quadkey prefixes of up to 19
    digits (``tiles``: a shard), so one busy region can be split among workers (empty:
    every region); they must be disjoint (none inside another). ``queue_capacity``: trip
    payloads waiting for the loop; when full, zenoh's receiving thread waits up to
    ``block_timeout_s`` (back-pressure to the senders through BLOCK congestion control),
    then the payload is rejected with reason ``overloaded`` (counted, error-reported).
    ``fusion_threads``: fusions run on this many executor threads, never on zenoh's.
    ``history_diffs``: diffs held per tile for ``state?since=`` resyncs.
    ``metrics_interval_s``: how often the metrics line is logged (0: never).
    """

    worker_id: str
    regions: tuple[str, ...] = ()
    queue_capacity: int = 10_000
    block_timeout_s: float = 1.0
    fusion_threads: int = 1
    history_diffs: int = 32
    metrics_interval_s: float = 10.0

    def __post_init__(self) -> None:
        validate_worker_id(self.worker_id)
        for region in self.regions:
            validate_shard(region, "regions[]")
        for k, region in enumerate(self.regions):
            # nested or repeated shards would subscribe twice: every batch would arrive twice
            inner = [other for j, other in enumerate(self.regions) if j != k and in_shard(other, region)]
            if inner:
                raise InvalidMessage("regions[]", f"{inner[0]} lies inside {region}: give disjoint shards",
                                     reason="invalid_config")
        if self.queue_capacity < 1:
            raise ValueError("queue_capacity must be >= 1")
        if self.block_timeout_s < 0:
            raise ValueError("block_timeout_s must be >= 0")
        if self.fusion_threads < 1:
            raise ValueError("fusion_threads must be >= 1")
        if self.history_diffs < 0:
            raise ValueError("history_diffs must be >= 0")

    def serves(self, tile: str) -> bool:
        return not self.regions or any(in_shard(tile, shard) for shard in self.regions)
