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
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import time

import msgpack
import numpy as np

from egcvmap_stream import codec
from egcvmap_stream.domain import ElementClass, MapElement, TripBatch
from egcvmap_stream.fusion.single_trip import SingleTripFuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.testing import FakeClock
from egcvmap_stream.tiles import TileFrame, quadkey_to_tile_xy, tile_of, tile_xy_to_quadkey
from egcvmap_stream.transport.subscribers import Received
from egcvmap_stream.updater import TriggerConfig, UpdaterConfig
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.loop import WorkerLoop

BASE = tile_of(11.5755, 48.1372)
KINDS = ("garbage", "ext", "padded", "oversized", "new-tile", "long-line")


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise KeyError("VmRSS")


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
    args = parser.parse_args()
    logging.disable(logging.WARNING)  # one line per refusal otherwise
    rng = np.random.default_rng(0)
    now_ns = time.time_ns()
    clock = FakeClock(now_ns)
    outbox = CountingOutbox()
    config = WorkerConfig("hostile", metrics_interval_s=0.0, max_tiles=args.max_tiles)
    loop = WorkerLoop(config, UpdaterConfig(triggers=TriggerConfig(debounce_ns=0, max_pending_trips=50)),
                      SingleTripFuser(), outbox, clock=clock, inline_fusion=True)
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
    print(f"{2 * args.payloads} hostile payloads ({', '.join(KINDS)} in turn), max_tiles {args.max_tiles}")
    print(f"  RSS MiB: start {marks[0]:.0f}, after the first {args.payloads} {marks[1]:.0f}, after the "
          f"next {args.payloads} {marks[2]:.0f} (second half {marks[2] - marks[1]:+.0f} MiB)")
    print(f"  accepted {c.get('accepted', 0)}, rejected {rejected}; tiles {len(loop.tiles())}, "
          f"held trip bytes {g.get('held_trip_bytes', 0) / 2**20:.1f} MiB, outputs {outbox.sent}")


if __name__ == "__main__":
    main()
