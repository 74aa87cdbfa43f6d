"""Overload with acknowledged ingestion: a durable worker process flooded at 10x its fusion rate.

A worker process (``egcvmap worker --state-dir``, classical fuser, fuse at once) behind an
in-process router. First its fusion capacity is measured (1000 / median ``fusion_ms``
fusions per second, one fusion thread). Then a flood of fire-and-forget trip batches
arrives over ``--tiles`` tiles at ``--factor`` times that capacity for ``--seconds``,
while another vehicle sends acknowledged batches (up to 3 retries) to its own tile,
one at a time, 100 ms apart. Prints:

* offered and accepted batches, fusions (how many trips each fusion coalesced);
* acknowledgement success and latency (p50/p99) during the flood;
* the worker's resident memory: before, peak (``VmHWM``), after;
* how long the backlog took to drain once the flood stopped.

Run: ``.venv/bin/python bench/bench_overload_ack.py [--seconds 5] [--factor 10] [--tiles 20]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import TripBatch
from egcvmap_stream.keyexpr import ingest_key, metrics_key, trips_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.tiles import quadkey_to_tile_xy, tile_xy_to_quadkey
from egcvmap_stream.transport.publishers import KeyedPublisher
from egcvmap_stream.transport.queries import get_replies, wait_queryable
from egcvmap_stream.transport.session import (
    ANY_LOOPBACK_PORT,
    SessionConfig,
    listen_port,
    loopback_endpoint,
    open_session,
)
from egcvmap_stream.vehicle import VehiclePublisher

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bench_flood import BASE
from bench_flood import batch as flood_batch
from integration.processes import Service

WORKER = "overload"


def batch(tile: str, vehicle: str, i: int, rng: np.random.Generator) -> TripBatch:
    return flood_batch(tile, vehicle, f"t{i:07d}", rng)


def metrics(session) -> dict:
    replies = get_replies(session, metrics_key(WORKER), timeout_s=10.0).replies
    return msgpack.unpackb(replies[0].payload) if replies else {}


def wait_metrics(session, timeout_s: float = 300.0) -> dict:
    """The worker's metrics; a worker busy with a backlog may let a query time out: ask again."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = metrics(session)
        if m:
            return m
    raise TimeoutError("the worker did not answer its metrics query")


def status_kb(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--factor", type=float, default=10.0)
    parser.add_argument("--tiles", type=int, default=20)
    add_smoke_flag(parser, seconds=1.0, tiles=2)
    args = parse_args(parser)
    x, y, _ = quadkey_to_tile_xy(BASE)
    tiles = [tile_xy_to_quadkey(x + i, y) for i in range(args.tiles)]
    ack_tile = tile_xy_to_quadkey(x, y + 1)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as state, \
            open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        endpoint = loopback_endpoint(listen_port(router))
        worker = Service(["worker", "--connect", endpoint, "--state-dir", state, "--worker-id", WORKER,
                          "--fuser", "classical", "--debounce-ms", "0", "--max-pending-trips", "1",
                          "--rate-limit", "0", "--metrics-interval", "0"])
        try:
            worker.wait_line(r"serving", 60.0)
            pid = worker.proc.pid
            with open_session(SessionConfig.client([endpoint])) as flood_session, \
                    open_session(SessionConfig.client([endpoint])) as ack_session, \
                    open_session(SessionConfig.client([endpoint])) as probe:
                assert wait_queryable(ack_session, ingest_key(ack_tile), 10.0)
                publisher = KeyedPublisher(flood_session, match_timeout_s=5.0)
                # Calibrate on full windows: 12 batches on each of 3 tiles, one at a time, each
                # fused on its own; the median over the last 10 fusions of every tile.
                n = 0
                for tile in tiles[:3]:
                    for _ in range(12):
                        b = batch(tile, "calib", n, rng)
                        n += 1
                        publisher.put(trips_key(b.tile), codec.encode_trip_batch(b),
                                      attachment=MessageKind.TRIP_BATCH.encode())
                        time.sleep(0.1)
                m = wait_metrics(probe)
                fusion_ms = m["histograms"]["fusion_ms"]["p50_ms"]
                capacity = 1000.0 / max(fusion_ms, 1e-3)
                rate = args.factor * capacity
                total = int(rate * args.seconds)
                print(f"fusion p50 {fusion_ms:.1f} ms -> capacity {capacity:.0f} fusions/s; flooding "
                      f"{total} batches at {rate:.0f}/s over {len(tiles)} tiles for {args.seconds:.0f} s")
                payloads = []
                for i in range(total):
                    b = batch(tiles[i % len(tiles)], f"flood{i % 50}", n + i, rng)
                    payloads.append((trips_key(b.tile), codec.encode_trip_batch(b)))
                before_kb = status_kb(pid, "VmRSS")
                base = wait_metrics(probe)["counters"]
                acks: list[tuple[float, bool, int, str | None]] = []
                stop = threading.Event()

                def acked() -> None:
                    with VehiclePublisher(ack_session) as vehicle:
                        k = 0
                        while not stop.is_set():
                            b = batch(ack_tile, "acker", k, rng)
                            k += 1
                            start = time.perf_counter()
                            ack = vehicle.publish_batch_acked(b, retries=3, timeout_s=10.0)
                            elapsed = time.perf_counter() - start
                            acks.append((elapsed, ack.delivered, ack.attempts, ack.reason))
                            stop.wait(0.1)

                acker = threading.Thread(target=acked)
                acker.start()
                started = time.perf_counter()
                for i, (key, payload) in enumerate(payloads):
                    delay = started + i / rate - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    publisher.put(key, payload, attachment=MessageKind.TRIP_BATCH.encode())
                flood_s = time.perf_counter() - started
                stop.set()
                acker.join()
                drain_start = time.perf_counter()
                while True:
                    g = wait_metrics(probe)["gauges"]
                    if not (g.get("queue_depth") or g.get("fusions_in_flight") or g.get("pending_tiles")):
                        break
                    time.sleep(0.1)
                drain_s = time.perf_counter() - drain_start
                end = wait_metrics(probe)["counters"]
                peak_kb = status_kb(pid, "VmHWM")
                after_kb = status_kb(pid, "VmRSS")
                publisher.close()
            accepted = end.get("accepted", 0) - base.get("accepted", 0)
            fused = end.get("fused", 0) - base.get("fused", 0)
            ok = [t for t, delivered, _, _ in acks if delivered]
            retried = sum(1 for _, _, attempts, _ in acks if attempts > 1)
            failed = sorted({str(reason) for _, delivered, _, reason in acks if not delivered})
            ms = sorted(t * 1e3 for t in ok) or [0.0]
            print(f"offered {total} in {flood_s:.1f} s ({total / flood_s:.0f}/s); accepted {accepted} "
                  f"(incl. acked); rejected {sum(v for k, v in end.items() if k.startswith('rejected.'))}; "
                  f"fusions {fused} ({accepted / max(fused, 1):.1f} trips per fusion)")
            print(f"acknowledged during the flood: {len(ok)}/{len(acks)} delivered ({retried} after a "
                  f"retry; failures: {', '.join(failed) or 'none'}), latency p50 "
                  f"{statistics.median(ms):.1f} ms, p99 {ms[int(0.99 * (len(ms) - 1))]:.1f} ms, "
                  f"max {ms[-1]:.1f} ms")
            print(f"worker RSS: before {before_kb / 1024:.0f} MiB, peak {peak_kb / 1024:.0f} MiB, "
                  f"after {after_kb / 1024:.0f} MiB; backlog drained {drain_s:.1f} s after the flood")
        finally:
            worker.stop()


if __name__ == "__main__":
    main()
