"""A bounded flood on loopback: is every batch sent either accepted or reported?

A worker process (``egcvmap worker``, classical fuser, no rate limit) behind a router process
(``services.RouterProcess``); ``--publishers`` processes each put distinct trip batches with BLOCK congestion
control, as fast as they can, on ``--tiles`` tiles for ``--seconds``; meanwhile a vehicle
in this process sends acknowledged batches to its own tile, one after another. An observer
here counts the error reports on every error key by reason, with the trips they name.
Once the worker has drained, prints:

* sent (all publishers), received and accepted (worker metrics), reported (payloads counted
  by error reports, by reason: an ``overloaded`` report counts the refusals of one sender on
  one key in one worker turn), and ``sent - accepted - reported`` (0: nothing lost);
* acknowledged batches: delivered / tried, and the reasons of the others;
* whether a metrics query was answered during the flood, and the worker's peak RSS.

    .venv/bin/python bench/bench_flood.py [--seconds 20] [--publishers 3] [--tiles 20] [--drain-s 600]
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import msgpack
import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement, TripBatch
from egcvmap_stream.keyexpr import PREFIX, ingest_key, metrics_key, trips_key
from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.services import RouterProcess
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_of, tile_xy_to_quadkey
from egcvmap_stream.transport.publishers import declare_reliable_publisher, wait_matching
from egcvmap_stream.transport.queries import URGENT, get_replies, wait_queryable
from egcvmap_stream.transport.session import SessionConfig, open_session
from egcvmap_stream.vehicle import VehiclePublisher

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from integration.processes import Service

BASE = tile_of(11.5755, 48.1372)
WORKER = "flood"


def batch(tile: str, vehicle: str, trip: str, rng: np.random.Generator) -> TripBatch:
    frame = TileFrame(tile)
    elements = []
    for y in (-7.0, -3.5, 0.0, 3.5, 7.0):
        pts = np.column_stack([np.linspace(-28, 28, 20), np.full(20, y)]) + rng.normal(0, 0.05, (20, 2))
        elements.append(MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(pts), 0.9))
    return TripBatch(vehicle, trip, tile, time.time_ns() - 3_600_000_000_000, tuple(elements))


def publish(endpoint: str, index: int, tiles: list[str], seconds: float, start_at: float,
            out: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    """One publisher process: distinct batches round-robin over ``tiles`` until time is up."""
    rng = np.random.default_rng(index)
    templates = [codec.encode_trip_batch(batch(t, f"pub{index}", "t0000000", rng)) for t in tiles]
    with open_session(SessionConfig.client([endpoint])) as session:
        pubs = [declare_reliable_publisher(session, trips_key(t)) for t in tiles]
        for p in pubs:
            wait_matching(p, 10.0)
        time.sleep(max(0.0, start_at - time.time()))
        sent = 0
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            k = sent % len(tiles)
            # the trip id is a fixed-width field of the template: replace it in the bytes
            payload = templates[k].replace(b"t0000000", f"t{sent:07d}".encode(), 1)
            pubs[k].put(payload, attachment=MessageKind.TRIP_BATCH.encode())
            sent += 1
        time.sleep(3.0)  # let zenoh flush what is queued before the session closes
        for p in pubs:
            p.undeclare()
    out.put(sent)


def metrics(session, timeout_s: float = 5.0) -> dict | None:  # type: ignore[no-untyped-def,type-arg]
    replies = get_replies(session, metrics_key(WORKER), timeout_s=timeout_s, priority=URGENT).replies
    return msgpack.unpackb(replies[0].payload) if replies else None


def status_kb(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--publishers", type=int, default=3)
    parser.add_argument("--tiles", type=int, default=20)
    parser.add_argument("--drain-s", type=float, default=600.0, help="longest wait for the worker to drain")
    add_smoke_flag(parser, seconds=0.3, publishers=1, tiles=2, drain_s=400.0)
    args = parse_args(parser)
    x, y, _ = quadkey_to_tile_xy(BASE)
    tiles = [tile_xy_to_quadkey(x + i, y) for i in range(args.tiles)]
    ack_tile = tile_xy_to_quadkey(x, y + 1)
    by_reason: dict[str, Counter[bool]] = {}  # reason -> payloads counted, flood's (True) or not
    lock = threading.Lock()
    reports_seen = [0]

    def on_report(sample) -> None:  # type: ignore[no-untyped-def]
        r = codec.decode_error_report(sample.payload.to_bytes())
        with lock:
            reports_seen[0] += 1
            by_reason.setdefault(r.reason, Counter())[(r.vehicle_id or "").startswith("pub")] += r.count

    ctx = multiprocessing.get_context("spawn")
    router = RouterProcess()
    with router as endpoint:
        worker = Service(["worker", "--connect", endpoint, "--worker-id", WORKER, "--fuser", "classical",
                          "--rate-limit", "0", "--metrics-interval", "0"])
        try:
            worker.wait_line(r"serving", 60.0)
            with open_session(SessionConfig.client([endpoint])) as observer, \
                    open_session(SessionConfig.client([endpoint])) as ack_session:
                sub = observer.declare_subscriber(f"{PREFIX}/errors/**", on_report)
                assert wait_queryable(ack_session, ingest_key(ack_tile), 10.0)
                out: multiprocessing.Queue = ctx.Queue()  # type: ignore[type-arg]
                start_at = time.time() + 8.0  # every publisher declared and matched by then
                procs = [ctx.Process(target=publish, args=(endpoint, i, tiles, args.seconds, start_at, out))
                         for i in range(args.publishers)]
                for p in procs:
                    p.start()
                acks: list[tuple[bool, str | None]] = []
                stop = threading.Event()

                def acked() -> None:
                    rng = np.random.default_rng(99)
                    with VehiclePublisher(ack_session) as vehicle:
                        k = 0
                        while not stop.is_set():
                            b = batch(ack_tile, "acker", f"a{k:06d}", rng)
                            k += 1
                            ack = vehicle.publish_batch_acked(b, retries=5, timeout_s=5.0)
                            acks.append((ack.delivered, ack.reason))

                time.sleep(max(0.0, start_at - time.time()))
                acker = threading.Thread(target=acked)
                acker.start()
                time.sleep(args.seconds / 2)
                started = time.perf_counter()
                mid = metrics(observer, timeout_s=5.0)
                mid_s = time.perf_counter() - started
                sent = sum(out.get() for _ in procs)
                for p in procs:
                    p.join()
                stop.set()
                acker.join()
                print(f"flood over: {sent} sent; waiting for the worker to drain", flush=True)
                final: dict = {}  # type: ignore[type-arg]
                give_up = time.monotonic() + args.drain_s
                while time.monotonic() < give_up:  # drained: nothing queued, every refusal reported
                    m = metrics(observer, timeout_s=10.0) or {}
                    c, g = m.get("counters", {}), m.get("gauges", {})
                    with lock:
                        reported = sum(sum(v.values()) for v in by_reason.values())
                        print(f"  received {c.get('received')}, accepted {c.get('accepted')}, "
                          f"reported {reported}, queued {g.get('queue_depth')}", flush=True)
                    if m:
                        final = m
                    done = c.get("accepted", 0) + reported >= c.get("received", 0)
                    if m and not g.get("queue_depth") and done:
                        break
                    time.sleep(2.0)
                time.sleep(1.0)
                final = metrics(observer, timeout_s=10.0) or final
                sub.undeclare()
            c = final["counters"]
            acked_ok = sum(1 for ok, _ in acks if ok)
            acked_tries = len(acks)
            ack_accepted = c.get("ingest_accepted", 0)
            with lock:  # the flood's trips only (the acknowledged vehicle's are answered, too)
                reasons = Counter({k: v[True] for k, v in by_reason.items()})
            flood_reported = sum(reasons.values())
            flood_accepted = c.get("accepted", 0) - ack_accepted
            print(f"{args.publishers} publishers x {args.seconds:.0f} s on {args.tiles} tiles (BLOCK puts)")
            print(f"  sent {sent}, worker received {c.get('received', 0) - acked_tries}, "
                  f"accepted {flood_accepted}, reported {flood_reported} ({dict(reasons)})")
            print(f"  sent - accepted - reported = {sent - flood_accepted - flood_reported}; "
                  f"error reports received {reports_seen[0]}")
            failed = Counter(str(reason) for ok, reason in acks if not ok)
            print(f"  acknowledged: {acked_ok}/{acked_tries} delivered; "
                  f"not delivered: {dict(failed) or 'none'}")
            print(f"  metrics query mid-flood: {'answered' if mid else 'no answer'} in {mid_s:.2f} s; "
                  f"worker peak RSS {status_kb(worker.proc.pid, 'VmHWM') / 1024:.0f} MiB")
        finally:
            worker.stop()
        # zenoh prints its errors there (the CLI turns its log on): a transport it closed is one
        for name, lines in (("worker", worker.lines), ("router", router.child.lines if router.child else [])):
            closing = [line for line in lines if "Closing transport" in line or "Unable to push" in line]
            print(f"  {name} log lines about closed transports: {len(closing)}")


if __name__ == "__main__":
    main()
