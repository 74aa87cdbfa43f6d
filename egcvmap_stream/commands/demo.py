"""``egcvmap demo``: a live city block end to end on this machine, with pictures and a summary.

Starts a zenoh router on loopback, tile workers as separate processes serving different
z12 regions, streams a simulated fleet over a district (mixed conditions, a real map change
half way) and replicates every tile in a planner; records everything to MCAP. Writes
``demo.mcap``, ``summary.json``, ``map.png``, per-tile PNGs under ``tiles/`` and
``map.geojson`` to ``--out``, and prints the headline figures.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("demo", help="run a live city block end to end (router, workers, "
                                   "fleet, planner, recording)", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo-out"), help="output directory")
    parser.add_argument("--tiles", type=int, default=3, help="the district is N x N z19 tiles")
    parser.add_argument("--trips", type=int, default=150, help="trips the fleet drives")
    parser.add_argument("--vehicles", type=int, default=40, help="fleet size")
    parser.add_argument("--workers", type=int, default=2, help="tile worker processes (disjoint regions)")
    parser.add_argument("--fuser", choices=("learned", "classical", "single-trip"), default="classical")
    parser.add_argument("--rate", type=float, default=2.5, metavar="TRIPS/S", help="fleet rate")
    parser.add_argument("--seed", type=int, default=7, help="district seed")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from egcvmap_stream.demo.run import DemoConfig, print_headline, run_demo

    config = DemoConfig(out_dir=args.out, tiles=args.tiles, trips=args.trips, vehicles=args.vehicles,
                        workers=args.workers, fuser=args.fuser, rate_trips_per_s=args.rate, seed=args.seed)
    summary = run_demo(config)
    print_headline(summary, args.out)
    return 0
