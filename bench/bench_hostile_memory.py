"""Resident memory of a worker loop fed hostile payloads: does the second half grow it?

The real ``WorkerLoop`` (the single-trip fuser, cheap to run, inline; worker defaults but
``--max-tiles``) is fed ``2 x --payloads`` hostile payloads in a fixed cycle of kinds, and its process's
resident memory (``VmRSS``) is read before, after the first half and after the second. The
outbox only counts what it is given. Kinds:

* ``garbage``: 2,000 random bytes; ``ext``: a valid batch with a zero-length extension type
  in an unknown field; ``padded``: a valid batch padded to about 900 KB with an unknown
  field (accepted; stored without the padding); ``oversized``: over 1 MiB;
* ``new-tile``: a valid batch for a tile never seen before, from an invented vehicle id;
* ``long-line``: a valid batch plus a lane divider from lon -179.9 to 179.9.

    .venv/bin/python bench/bench_hostile_memory.py [--payloads 10000] [--max-tiles 1000]

``--worst``: first the worst a sender can make the worker hold under the default bounds:
one small valid batch on each of ``max_tiles`` tiles, then valid batches of about
``max_stored_batch_bytes`` stored (500 elements) on those tiles until ``max_held_bytes`` refuses,
then the inbox filled (unacknowledged lane and acknowledged lane, payloads just under
1 MiB) and ``max_refusal_reports`` distinct senders refused at once; then the hostile cycle.
Prints the process's peak resident memory (``VmHWM``) after each phase.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time

import msgpack
import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement, TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.fusion.single_trip import SingleTripFuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_of, tile_xy_to_quadkey
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.ingest import IngestRequest
from egcvmap_stream.worker.loop import WorkerLoop

BASE = tile_of(11.5755, 48.1372)
KINDS = ("garbage", "ext", "padded", "oversized", "new-tile", "long-line")


def rss_mib(field: str = "VmRSS") -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    raise KeyError(field)


def largest_batch(tile: str, vehicle: str, trip: str, captured_ns: int, stored_max: int) -> TripBatch:
    """A valid batch of 500 lane dividers inside ``tile`` whose encoding is at most
    ``stored_max`` bytes, with as many points per element as fit."""
    frame = TileFrame(tile)
    rng = np.random.default_rng(len(trip))

    def make(points: int) -> TripBatch:
        xs = np.linspace(-20.0, 20.0, points)
        elements = tuple(MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(
            np.column_stack([xs, np.full(points, -20.0 + 40.0 * k / 500)])
            + rng.normal(0, 0.01, (points, 2))))
            for k in range(500))
        return TripBatch(vehicle, trip, tile, captured_ns, elements)

    low, high = 2, 1000
    while low < high:  # the most points per element whose batch still fits
        mid = (low + high + 1) // 2
        if fits(make(mid), stored_max):
            low = mid
        else:
            high = mid - 1
    return make(low)


def fits(b: TripBatch, stored_max: int) -> bool:
    try:
        return len(codec.encode_trip_batch(b)) <= stored_max
    except InvalidMessage:  # over the payload limit
        return False


def worst_sender(loop: WorkerLoop, clock: FakeClock, now_ns: int, rng: np.random.Generator) -> list[str]:
    """Fill every bound of ``loop``'s configuration as a sender can; returns a line per phase."""
    config = loop.config
    x, y, _ = quadkey_to_tile_xy(BASE)
    tiles = [tile_xy_to_quadkey(x + i % 100, y + 10 + i // 100) for i in range(config.max_tiles)]
    lines = []
    started = time.perf_counter()

    def drain() -> None:
        while not loop.idle():
            clock.advance(1_000_000_000)
            loop.step()

    def phase(name: str) -> None:
        c = loop.metrics.snapshot()["counters"]
        g = loop.metrics.snapshot()["gauges"]
        lines.append(line := f"  {name}: RSS {rss_mib():.0f} MiB, peak {rss_mib('VmHWM'):.0f} MiB; tiles "
                     f"{len(loop.tiles())}, held trip bytes {g.get('held_trip_bytes', 0) / 2**20:.1f} MiB, "
                     f"accepted {c.get('accepted', 0)}, overloaded {c.get('rejected.overloaded', 0)} "
                     f"({time.perf_counter() - started:.0f} s)")
        print(line, flush=True)

    for i, tile in enumerate(tiles):  # the smallest valid batch: one line of two points
        points = TileFrame(tile).to_lonlat(np.array([[-5.0, 0.0], [5.0, 0.0]]))
        smallest = TripBatch(f"w{i}", "s0", tile, now_ns, (MapElement(ElementClass.LANE_DIVIDER, points),))
        clock.advance(1_000_000)
        loop.offer(Received(trips_key(tile), codec.encode_trip_batch(smallest), None, clock.now_ns()))
        if i % 64 == 63:
            loop.step()
    drain()
    phase(f"one small batch on each of {len(tiles)} tiles")
    template = largest_batch(tiles[0], "big", "b0", now_ns, config.max_stored_batch_bytes)
    big = len(codec.encode_trip_batch(template))
    refused_before = loop.metrics.counter("rejected.overloaded")
    k = 0
    while loop.metrics.counter("rejected.overloaded") - refused_before < 20:
        tile = tiles[k % len(tiles)]
        b = dataclasses.replace(template, tile=tile, trip_id=f"b{k}", elements=tuple(
            e.with_points(TileFrame(tile).to_lonlat(TileFrame(tiles[0]).to_local(e.points)))
            for e in template.elements))
        clock.advance(1_000_000)
        loop.offer(Received(trips_key(tile), codec.encode_trip_batch(b), None, clock.now_ns()))
        k += 1
        if k % 8 == 0:
            drain()
    drain()
    phase(f"{k} batches of {big / 1024:.0f} KiB stored until max_held_bytes refused")
    message = msgpack.unpackb(codec.encode_trip_batch(template))
    message["padding"] = "p" * 60_000
    padded = msgpack.packb(message)
    filler = padded + b"\0" * (codec.MAX_PAYLOAD_BYTES - 1 - len(padded))  # refused when read: it waits
    queued = acked = 0
    for i, tile in enumerate(tiles):  # each payload its own bytes, as received
        if loop.offer(Received(trips_key(tile), filler[:-4] + i.to_bytes(4), None, clock.now_ns())):
            queued += 1
        elif loop.inbox.queued_bytes + len(filler) > config.queue_max_bytes:
            break
    for i, tile in enumerate(tiles):
        if loop.offer(IngestRequest(trips_key(tile), filler[:-4] + i.to_bytes(4), None, clock.now_ns())):
            acked += 1
        else:
            break
    small = batch(tiles[0], "x", "r0", now_ns, rng)
    for i in range(config.max_refusal_reports + 1000):  # each sender one refusal entry, the rest pooled
        payload = codec.encode_trip_batch(dataclasses.replace(small, vehicle_id=f"r{i}"))
        loop.offer(Received(trips_key(tiles[0]), payload, None, clock.now_ns()))
    phase(f"inbox full ({queued} + {acked} acknowledged payloads of 1 MiB, "
          f"{loop.inbox.queued_bytes / 2**20:.0f} MiB) and {config.max_refusal_reports + 1000} "
          "senders refused")
    loop.step()
    drain()
    phase("after the loop took them")
    return lines


class CountingOutbox:
    def __init__(self) -> None:
        self.sent = 0

    def publish(self, key: str, payload: bytes, kind: str) -> None:
        self.sent += 1


def batch(tile: str, vehicle: str, trip: str, captured_ns: int, rng: np.random.Generator) -> TripBatch:
    frame = TileFrame(tile)
    elements = []
    for y in (-7.0, -3.5, 0.0, 3.5, 7.0):
        pts = np.column_stack([np.linspace(-20, 20, 20), np.full(20, y)]) + rng.normal(0, 0.05, (20, 2))
        elements.append(MapElement(ElementClass.LANE_DIVIDER, frame.to_lonlat(pts), 0.9))
    return TripBatch(vehicle, trip, tile, captured_ns, tuple(elements))


def hostile(kind: str, i: int, now_ns: int, rng: np.random.Generator) -> tuple[str, bytes]:
    x, y, _ = quadkey_to_tile_xy(BASE)
    if kind == "new-tile":
        tile = tile_xy_to_quadkey(x + i % 4000, y + i // 4000 + 1)
        b = batch(tile, f"invented{i}", f"t{i}", now_ns, rng)
        return trips_key(tile), codec.encode_trip_batch(b)
    tile = tile_xy_to_quadkey(x + i % 20, y)
    b = batch(tile, f"v{i % 50}", f"t{i}", now_ns - i, rng)
    if kind == "garbage":
        return trips_key(tile), rng.integers(0, 256, 2000, dtype=np.uint8).tobytes()
    message = msgpack.unpackb(codec.encode_trip_batch(b))
    if kind == "ext":
        message["x"] = msgpack.ExtType(1, b"")
    elif kind == "padded":  # 15 unknown fields of 60 KB (a string may hold 64 KiB)
        message.update({f"padding{k}": "p" * 60_000 for k in range(15)})
    elif kind == "oversized":
        message["padding"] = "p" * 60_000
        return trips_key(tile), msgpack.packb(message) * 18
    elif kind == "long-line":
        lat = float(b.elements[0].points[0, 1])
        line = MapElement(ElementClass.LANE_DIVIDER, np.array([[-179.9, lat], [179.9, lat]]))
        return trips_key(tile), codec.encode_trip_batch(dataclasses.replace(b, elements=(*b.elements, line)))
    return trips_key(tile), msgpack.packb(message)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--payloads", type=int, default=10_000, help="payloads per half")
    parser.add_argument("--max-tiles", type=int, default=1000)
    parser.add_argument("--worst", action="store_true", help="fill every default bound first (see above)")
    add_smoke_flag(parser, payloads=50, max_tiles=20)
    args = parse_args(parser)
    logging.disable(logging.WARNING)  # one line per refusal otherwise
    rng = np.random.default_rng(0)
    now_ns = time.time_ns()
    clock = FakeClock(now_ns)
    outbox = CountingOutbox()
    config = WorkerConfig("hostile", metrics_interval_s=0.0,
                          **({} if args.worst else {"max_tiles": args.max_tiles}))  # type: ignore[arg-type]
    loop = WorkerLoop(config, UpdaterConfig(triggers=TriggerConfig(debounce_ns=0, max_pending_trips=50)),
                      SingleTripFuser(), outbox, clock=clock, inline_fusion=True)
    start = rss_mib()
    filled = worst_sender(loop, clock, now_ns, rng) if args.worst else []
    marks = [rss_mib()]
    for half in range(2):
        for j in range(args.payloads):
            i = half * args.payloads + j
            key, payload = hostile(KINDS[i % len(KINDS)], i, now_ns, rng)
            clock.advance(1_000_000)
            loop.offer(Received(key, payload, None, clock.now_ns()))
            if j % 64 == 63:
                loop.step()
        while not loop.idle():
            clock.advance(1_000_000_000)
            loop.step()
        marks.append(rss_mib())
    c = loop.metrics.snapshot()["counters"]
    g = loop.metrics.snapshot()["gauges"]
    rejected = {k.removeprefix("rejected."): v for k, v in c.items() if k.startswith("rejected.")}
    if args.worst:
        print(f"worst sender under the default bounds (start: RSS {start:.0f} MiB)", *filled, sep="\n")
    print(f"{2 * args.payloads} hostile payloads ({', '.join(KINDS)} in turn), max_tiles {config.max_tiles}")
    print(f"  RSS MiB: start {marks[0]:.0f}, after the first {args.payloads} {marks[1]:.0f}, after the "
          f"next {args.payloads} {marks[2]:.0f} (second half {marks[2] - marks[1]:+.0f} MiB)")
    print(f"  accepted {c.get('accepted', 0)}, rejected {rejected}; tiles {len(loop.tiles())}, "
          f"held trip bytes {g.get('held_trip_bytes', 0) / 2**20:.1f} MiB, outputs {outbox.sent}")
    print(f"  peak RSS (VmHWM) {rss_mib('VmHWM'):.0f} MiB")


if __name__ == "__main__":
    main()
