"""Codec throughput on trip batches: a realistic one (30 elements x 20 points, with coverage)
and the simulator's, each as the codec writes it and as other conforming encoders may.

Prints messages/s, best of several interleaved repeats, for:

* msgpack's bare ``unpackb`` of the same bytes (the floor), with default options and with
  the codec's options (arrays as tuples, size limits);
* ``decode_trip_batch`` (decode + full validation into domain values), and its general
  path alone (what payloads the compiled fast path steps aside for cost);
* ``encode_trip_batch`` (validation + packing);

and the ratio of decode time to the floor's. Then, for each layout of each batch (the
codec's; keys in reverse order; float32 coordinates; integer scores), ``decode_trip_batch``
over ``unpackb`` of the same bytes, summed over the simulator's batches.
Run: ``.venv/bin/python bench/bench_codec.py``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import msgpack
import numpy as np
from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.domain import Condition, ElementClass, MapElement, TripBatch
from egcvmap_stream.errors import InvalidMessage
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.tiles import TileFrame, split_trip, tile_of

#: A z19 tile in central Munich.
TILE = tile_of(11.5755, 48.1372)


def realistic_batch(seed: int = 0, n_elements: int = 30, n_points: int = 20) -> TripBatch:
    """Dividers, stop lines and crosswalks inside one tile, built in local metres, WGS84 out."""
    rng = np.random.default_rng(seed)
    frame = TileFrame(TILE)
    classes = (ElementClass.LANE_DIVIDER, ElementClass.STOP_LINE, ElementClass.CROSSWALK)
    elements = []
    for i in range(n_elements):
        cls = classes[i % 3]
        t = np.linspace(0.0, 1.0, n_points)
        if cls is ElementClass.CROSSWALK:
            centre = rng.uniform(-20.0, 20.0, 2)
            angle = np.linspace(0.0, 2 * np.pi, n_points, endpoint=False)
            pts_m = centre + np.column_stack([4.0 * np.cos(angle), 1.5 * np.sin(angle)])
        else:
            start = rng.uniform(-32.0, 32.0, 2)
            heading = rng.uniform(0, 2 * np.pi)
            length = 60.0 if cls is ElementClass.LANE_DIVIDER else 6.0
            direction = np.array([np.cos(heading), np.sin(heading)])
            pts_m = start + np.outer(t * length, direction) + rng.normal(0.0, 0.05, (n_points, 2))
        elements.append(MapElement(cls, frame.to_lonlat(pts_m), float(rng.uniform(0.3, 1.0))))
    angle = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
    coverage_m = np.column_stack([30.0 * np.cos(angle), 30.0 * np.sin(angle)])
    return TripBatch(
        vehicle_id="veh-00042",
        trip_id="trip-2026-12-12-0007",
        tile=TILE,
        captured_at_ns=1_765_522_800_000_000_000,
        elements=tuple(elements),
        condition=Condition.NORMAL,
        coverage=frame.to_lonlat(coverage_m),
        sent_at_ns=1_765_522_801_000_000_000,
    )


def simulated_batches(seed: int = 100, n_trips: int = 10) -> list[TripBatch]:
    """The batches of one simulated 3x3-tile district: what a worker typically receives."""
    district = simulate_district(seed, DistrictConfig(n_trips=n_trips, change_at_fraction=None))
    return [b for trip in district.trips for b in split_trip(trip)]


def _reversed_keys(value: object) -> object:
    if isinstance(value, dict):
        return {k: _reversed_keys(value[k]) for k in reversed(list(value))}
    if isinstance(value, list):
        return [_reversed_keys(v) for v in value]
    return value


def _integer_scores(doc: dict) -> dict:
    """Scores of 1 and 0 as integers (allowed where a number is), others kept."""
    elements = [{**e, "score": round(e["score"])} if "score" in e else e for e in doc["elements"]]
    return {**doc, "elements": elements}


#: Other encoders' layouts of the same batch: name -> (codec payload -> payload).
OTHER_ENCODERS: dict[str, Callable[[bytes], bytes]] = {
    "keys in reverse order": lambda p: msgpack.packb(_reversed_keys(msgpack.unpackb(p))),
    "float32 coordinates": lambda p: msgpack.packb(msgpack.unpackb(p), use_single_float=True),
    "integer scores, reverse keys":
        lambda p: msgpack.packb(_reversed_keys(_integer_scores(msgpack.unpackb(p)))),
}


def _valid(payload: bytes) -> bool:
    try:
        codec.decode_trip_batch(payload)
    except InvalidMessage:
        return False
    return True


def best_rates(cases: dict[str, Callable[[], object]], number: int, repeats: int) -> dict[str, float]:
    """Best seconds per call of each case; repeats interleave the cases so load hits all alike."""
    best = {name: float("inf") for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            start = time.perf_counter()
            for _ in range(number):
                fn()
            best[name] = min(best[name], (time.perf_counter() - start) / number)
    return best


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--number", type=int, default=50, help="calls per timing")
    parser.add_argument("--repeats", type=int, default=200, help="timings per case; the best is kept")
    add_smoke_flag(parser, number=2, repeats=2)
    args = parse_args(parser)

    batch = realistic_batch()
    payload = codec.encode_trip_batch(batch)
    options = codec._UNPACK_OPTIONS
    cases: dict[str, Callable[[], object]] = {
        "msgpack.unpackb (floor)": lambda: msgpack.unpackb(payload),
        "msgpack.unpackb, codec options": lambda: msgpack.unpackb(payload, **options),
        "decode_trip_batch": lambda: codec.decode_trip_batch(payload),
        "decode, general path only": lambda: codec._decode_trip_batch(payload),
        "encode_trip_batch": lambda: codec.encode_trip_batch(batch),
    }
    seconds = best_rates(cases, args.number, args.repeats)
    n_points = sum(len(e.points) for e in batch.elements)
    print(f"trip batch: {len(batch.elements)} elements, {n_points} points, "
          f"{len(batch.coverage) if batch.coverage is not None else 0} coverage points, {len(payload)} bytes")
    print(f"best of {args.repeats} x {args.number} calls")
    for name, s in seconds.items():
        print(f"  {name:32s} {1.0 / s:10,.0f} msg/s  {s * 1e6:8.1f} us")
    floor = seconds["msgpack.unpackb (floor)"]
    floor_options = seconds["msgpack.unpackb, codec options"]
    decode = seconds["decode_trip_batch"]
    general = seconds["decode, general path only"]
    print(f"decode / floor: {decode / floor:.2f}x  (vs unpackb with the codec's options: "
          f"{decode / floor_options:.2f}x); general path / floor: {general / floor:.2f}x")
    layouts(batch, args.number, max(2, args.repeats // 4))
    return 0


def layouts(realistic: TripBatch, number: int, repeats: int) -> None:
    """``decode_trip_batch`` over the floor for every layout, realistic and simulated batches."""
    simulated = simulated_batches()
    groups = {"realistic": [codec.encode_trip_batch(realistic)],
              "simulated": [codec.encode_trip_batch(b) for b in simulated]}
    sizes = [len(p) for p in groups["simulated"]]
    print(f"simulated district: {len(simulated)} batches, {sum(sizes) / len(sizes):,.0f} bytes mean, "
          f"{sum(len(b.elements) for b in simulated) / len(simulated):.1f} elements mean")
    cases: dict[str, Callable[[], object]] = {}
    variants_of: dict[str, dict[str, list[bytes]]] = {}
    for group, payloads in groups.items():
        variants = variants_of[group] = {"codec": payloads, **{name: [encode(p) for p in payloads]
                                          for name, encode in OTHER_ENCODERS.items()}}
        for name, wire in variants.items():
            valid = [p for p in wire if _valid(p)]
            if len(valid) < len(wire):  # float32 merges some small rings' points: invalid then
                print(f"  {group} {name}: {len(wire) - len(valid)} of {len(wire)} batches invalid, left out")
            wire = variants[name] = valid
            cases[f"{group}|{name}|floor"] = lambda wire=wire: [msgpack.unpackb(p) for p in wire]
            cases[f"{group}|{name}|decode"] = lambda wire=wire: [codec.decode_trip_batch(p) for p in wire]
    scale = {"realistic": number, "simulated": max(1, number // 10)}
    best = {name: float("inf") for name in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            n = scale[name.split("|")[0]]
            start = time.perf_counter()
            for _ in range(n):
                fn()
            best[name] = min(best[name], (time.perf_counter() - start) / n)
    print(f"decode_trip_batch / unpackb by layout (best of {repeats}):")
    for group, payloads in groups.items():
        for name in ["codec", *OTHER_ENCODERS]:
            payloads = variants_of[group][name]
            floor, decode = best[f"{group}|{name}|floor"], best[f"{group}|{name}|decode"]
            print(f"  {group:9s} {name:30s} {decode / len(payloads) * 1e6:8.1f} us/batch  "
                  f"{decode / floor:5.2f}x")


if __name__ == "__main__":
    raise SystemExit(main())
