"""Offline replay speed: recorded seconds per wall second of ``egcvmap replay --check``.

A district's trips (``sim.simulate_district``) are split per tile and fed at a fleet's rate
(``--batches-per-s``; 100 vehicles over 100 tiles, 4 trips per vehicle and hour, each
crossing 10 tiles, make 4,000 batches per hour, 1.1 per second) into a real worker loop on a
virtual clock, which records like a live worker (``worker.virtual``). Printed: the size of
that recording (inputs, decisions, outputs) per batch and per fleet hour, and the timed
check of it (wall time, recorded span, fusions per second). Then the golden recordings
are checked as they are (bursty: much denser than a fleet).

    .venv/bin/python bench/bench_replay.py [--trips N] [--batches-per-s R] [--fusers classical ...]
                                           [--checkpoint PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from collections import Counter
from pathlib import Path

from smoke import add_smoke_flag, parse_args

from egcvmap_stream import codec
from egcvmap_stream.errors import ModelError
from egcvmap_stream.fusers import make_fuser
from egcvmap_stream.keyexpr import trips_key
from egcvmap_stream.recording import read_messages
from egcvmap_stream.replay.runner import check_recording
from egcvmap_stream.sim import DistrictConfig, simulate_district
from egcvmap_stream.tiles import split_trip
from egcvmap_stream.updater import WindowConfig
from egcvmap_stream.updater.tile_updater import UpdaterConfig
from egcvmap_stream.worker.virtual import record_virtual_run

ROOT = Path(__file__).resolve().parent.parent
#: 100 vehicles x 4 trips per hour x 10 tiles per trip (docs/RECORDING.md, fleet figure).
FLEET_BATCHES_PER_HOUR = 4_000


def fleet_inputs(trips: int, batches_per_s: float, seed: int) -> list[tuple[int, str, bytes]]:
    district = simulate_district(seed, DistrictConfig(tiles_x=3, tiles_y=3, n_trips=trips, n_vehicles=40))
    out: list[tuple[int, str, bytes]] = []
    t = district.trips[0].captured_at_ns
    gap_ns = int(1e9 / batches_per_s)
    for trip in district.trips:
        trip = dataclasses.replace(trip, captured_at_ns=t)
        for batch in split_trip(trip, 5.0):
            out.append((t, trips_key(batch.tile), codec.encode_trip_batch(batch)))
            t += gap_ns
    return out


def _print_size(name: str, path: Path, batches: int) -> None:
    """On-disk size of the worker's own recording, split by kind, and per fleet hour."""
    raw: Counter[str] = Counter()
    count: Counter[str] = Counter()
    for message in read_messages([path]):
        raw[message.kind] += len(message.payload)
        count[message.kind] += 1
    size = path.stat().st_size
    parts = ", ".join(f"{kind} {count[kind]} x {raw[kind] / count[kind]:,.0f} B" for kind in sorted(raw))
    print(f"{name}: recording {size / 1e6:.2f} MB on disk for {batches} batches = "
          f"{size / batches:,.0f} B per batch (zstd; payloads before compression: {parts}); "
          f"at {FLEET_BATCHES_PER_HOUR} batches per hour: "
          f"{size / batches * FLEET_BATCHES_PER_HOUR / 1e6:.1f} MB per hour")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trips", type=int, default=120)
    parser.add_argument("--batches-per-s", type=float, default=1.1)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--fusers", nargs="+", default=["single-trip", "classical", "learned"])
    parser.add_argument("--checkpoint", default=None, metavar="PATH",
                        help="learned fuser checkpoint (default: the shipped one)")
    add_smoke_flag(parser, trips=3, fusers=["single-trip", "classical"])
    args = parse_args(parser)
    inputs = fleet_inputs(args.trips, args.batches_per_s, args.seed)
    span_s = (inputs[-1][0] - inputs[0][0]) / 1e9
    print(f"fleet-rate input: {len(inputs)} trip batches over {span_s:.0f} s of virtual time "
          f"({args.batches_per_s} batches/s)")
    config = UpdaterConfig(window=WindowConfig(max_trips=10, max_future_skew_ns=10**18))
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.fusers:
            options = {"checkpoint_path": args.checkpoint} if name == "learned" and args.checkpoint else {}
            try:
                fuser = make_fuser(name, **options)
            except ModelError as exc:
                print(f"{name}: skipped ({exc})")
                continue
            path = Path(tmp) / f"{name}.mcap"
            started = time.perf_counter()
            versions = record_virtual_run(path, inputs, updater_config=config, fuser=fuser, fuser_name=name,
                                          fuser_options=options)
            record_s = time.perf_counter() - started
            _print_size(name, path, len(inputs))
            checked = check_recording([path])
            result = checked.result
            assert result.identical, result.divergence
            print(f"{name}: {versions} versions from {result.fusions} fusions; recording {record_s:.1f} s; "
                  f"replay --check {checked.wall_s:.2f} s wall for {result.span_s:.0f} s recorded = "
                  f"{result.span_s / checked.wall_s:,.0f} recorded s per wall s "
                  f"({result.fusions / checked.wall_s:.1f} fusions/s, "
                  f"{result.messages / checked.wall_s:,.0f} messages/s)")
    for path in sorted((ROOT / "replay" / "golden").glob("*.mcap")):
        checked = check_recording([path])
        result = checked.result
        print(f"golden {path.name}: {result.messages} messages, {result.fusions} fusions, "
              f"{result.span_s:.1f} s recorded, {checked.wall_s:.2f} s wall = "
              f"{result.span_s / checked.wall_s:.1f} recorded s per wall s "
              f"({result.fusions / checked.wall_s:.1f} fusions/s); identical: {result.identical}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
