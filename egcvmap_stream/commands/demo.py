"""``egcvmap demo``: a live city block end to end on this machine, with pictures and a summary.

Starts a zenoh router on loopback, tile workers as separate processes serving different
z12 regions, streams a simulated fleet over a district (mixed conditions, a real map change
half way) and replicates every tile in a planner; records everything to MCAP. Writes
``demo.mcap``, ``summary.json``, ``map.png``, per-tile PNGs under ``tiles/`` and
``map.geojson`` to ``--out``, and prints the headline figures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from egcvmap_stream.commands.options import positive_float, positive_int, tile_grid


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo", help="run a live city block end to end (router, workers, fleet, planner, recording)",
        description="A live city block end to end on this machine: a zenoh router, tile worker processes, "
        "a simulated fleet with a real map change, a planner replicating every tile, all recorded; then "
        "pictures and a summary in --out.")
    parser.add_argument("--out", type=Path, default=Path("demo-out"), help="output directory")
    parser.add_argument("--tiles", type=tile_grid, default=(3, 3), metavar="N|WxH",
                        help="district size in z19 tiles: N (N x N) or WxH, as egcvmap fleet takes it")
    parser.add_argument("--trips", type=positive_int, default=150, help="trips the fleet drives")
    parser.add_argument("--vehicles", type=positive_int, default=40, help="fleet size")
    parser.add_argument("--workers", type=positive_int, default=2,
                        help="tile worker processes, each serving its own z12 regions (at most one per "
                        "region the district touches)")
    parser.add_argument("--fuser", choices=("learned", "classical", "single-trip"), default="learned",
                        help="the workers' fuser (egcvmap worker defaults to classical; the demo shows "
                        "the shipped learned one)")
    parser.add_argument("--checkpoint", default=None, metavar="FILE.pt",
                        help="weights for --fuser learned, as egcvmap worker takes them (default: the "
                        "default shipped ones)")
    parser.add_argument("--rate", type=positive_float, default=2.5, metavar="TRIPS/S", help="fleet rate")
    parser.add_argument("--seed", type=int, default=7, help="district seed")
    parser.add_argument("--view", action="store_true",
                        help="serve the live web map of the demo (egcvmap view) while it runs, and "
                        "after it until Ctrl-C")
    parser.add_argument("--view-port", type=int, default=8765, metavar="PORT",
                        help="port of --view (0 picks a free one)")
    parser.add_argument("--view-host", default="127.0.0.1", metavar="HOST", help="address of --view")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from egcvmap_stream.demo.run import DemoConfig, print_headline, run_demo

    if args.checkpoint is not None and args.fuser != "learned":
        print("egcvmap demo: --checkpoint is for --fuser learned", file=sys.stderr)
        return 2
    config = DemoConfig(out_dir=args.out, tiles=args.tiles, trips=args.trips, vehicles=args.vehicles,
                        workers=args.workers, fuser=args.fuser, checkpoint=args.checkpoint,
                        rate_trips_per_s=args.rate, seed=args.seed)
    if not args.view:
        summary = run_demo(config)
        print_headline(summary, args.out)
        return 0
    from egcvmap_stream.transport.lifecycle import stop_event_on_signals
    from egcvmap_stream.viewer.model import ViewModel
    from egcvmap_stream.viewer.server import ViewServer

    model = ViewModel()
    try:
        server = ViewServer(model, host=args.view_host, port=args.view_port)
    except OSError as exc:
        print(f"egcvmap demo: --view cannot serve on {args.view_host}:{args.view_port}: {exc}",
              file=sys.stderr)
        return 2
    with server:
        print(f"demo: live map at {server.url}", file=sys.stderr, flush=True)
        summary = run_demo(config, view=model)
        print_headline(summary, args.out)
        stop = stop_event_on_signals()
        print(f"demo: the live map stays at {server.url} until Ctrl-C", file=sys.stderr, flush=True)
        while not stop.wait(1.0):
            pass
    return 0
