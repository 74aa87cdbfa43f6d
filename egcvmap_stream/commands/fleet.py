"""``egcvmap fleet``: stream a simulated fleet's trips over a district to the tile workers.

Trips come from ``sim.simulate_district`` (time-ordered); each is split per tile and put
on the tiles' trip keys (``VehiclePublisher``) at ``--rate`` trips per second. Capture
times are moved to the present (the simulated timeline's spacing is not kept), so a live
worker's window age rules see fresh trips; ``--keep-times`` keeps the simulated times.
At the end it prints one ``fleet summary {json}`` line: trips, batches, batches per tile.
"""

from __future__ import annotations

import argparse
import sys

from egcvmap_stream.commands.options import non_negative_float, positive_int, tile_grid
from egcvmap_stream.commands.session_flags import add_session_flags, open_flagged_session


def _lonlat(text: str) -> tuple[float, float]:
    try:
        lon, lat = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LON,LAT, got {text!r}") from None
    return lon, lat


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fleet",
        help="stream a simulated fleet's trips over a district to the workers",
        description="Simulate a district (seeded) and publish its trips, split per z19 tile.",
    )
    add_session_flags(parser, connect_help="router endpoint (repeatable)", required=True)
    parser.add_argument("--seed", type=int, required=True, help="district seed")
    parser.add_argument("--rate", type=non_negative_float, default=10.0,
                        help="trips per second (0: as fast as possible)")
    parser.add_argument("--tiles", type=tile_grid, default=(3, 3), metavar="N|WxH",
                        help="district size in z19 tiles: N (N x N) or WxH, as egcvmap demo takes it")
    parser.add_argument("--trips", type=positive_int, default=150, help="number of trips")
    parser.add_argument("--vehicles", type=positive_int, default=40, help="fleet size")
    parser.add_argument("--centre", type=_lonlat, default=None, metavar="LON,LAT",
                        help="a point in the district's centre tile (default: the simulator's)")
    parser.add_argument("--no-change", action="store_true", help="no map change in the timeline")
    parser.add_argument("--keep-times", action="store_true", help="keep the simulated capture times")
    parser.add_argument("--ack", action="store_true",
                        help="send each batch through the acknowledged ingest queryable (retried until "
                        "a worker answers) instead of a fire-and-forget put")
    parser.add_argument("--match-timeout", type=float, default=2.0, metavar="S",
                        help="wait this long for a worker on each new tile before putting")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import json
    import time
    from collections import Counter

    from egcvmap_stream.sim import DistrictConfig, simulate_district
    from egcvmap_stream.transport.lifecycle import stop_event_on_signals
    from egcvmap_stream.transport.session import SessionConfig
    from egcvmap_stream.vehicle import VehiclePublisher

    tiles_x, tiles_y = args.tiles
    options: dict[str, object] = {"tiles_x": tiles_x, "tiles_y": tiles_y, "n_trips": args.trips,
                                  "n_vehicles": args.vehicles}
    if args.centre is not None:
        options["centre_lon"], options["centre_lat"] = args.centre
    if args.no_change:
        options["change_at_fraction"] = None
    try:
        district = simulate_district(args.seed, DistrictConfig(**options))  # type: ignore[arg-type]
    except ValueError as exc:
        print(f"egcvmap fleet: {exc}", file=sys.stderr)
        return 2
    print(f"egcvmap fleet: district seed {args.seed}, {len(district.tiles)} tiles, "
          f"{len(district.trips)} trips", flush=True)
    stop = stop_event_on_signals()
    per_tile: Counter[str] = Counter()
    acks: Counter[str] = Counter()
    sent_trips = 0
    started = time.monotonic()
    with open_flagged_session(args, lambda: SessionConfig.client(args.connect)) as session, \
            VehiclePublisher(session, match_timeout_s=args.match_timeout) as vehicle:
        for k, trip in enumerate(district.trips):
            if stop.is_set():
                break
            if args.rate > 0:
                delay = started + k / args.rate - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
            if not args.keep_times:
                trip = dataclasses.replace(trip, captured_at_ns=time.time_ns())
            if args.ack:
                for ack in vehicle.publish_trip(trip, ack=True):
                    per_tile[ack.batch.tile] += 1
                    acks[ack.status.value if ack.status is not None else ack.reason or "no_reply"] += 1
            else:
                for batch in vehicle.publish_trip(trip):
                    per_tile[batch.tile] += 1
            sent_trips += 1
        elapsed = time.monotonic() - started
        summary = {"trips": sent_trips, "batches": sum(per_tile.values()), "seconds": round(elapsed, 3),
                   "unmatched_tiles": vehicle.unmatched, "tiles": dict(sorted(per_tile.items()))}
        if args.ack:
            summary["acks"] = dict(sorted(acks.items()))
    print(f"fleet summary {json.dumps(summary)}", flush=True)
    return 0
