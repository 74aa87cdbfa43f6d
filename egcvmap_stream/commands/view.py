"""``egcvmap view``: a live web map of the subscribed tiles, served on a local port.

Replicates tiles with ``TileSubscriber`` (late join, gap resync, content-hash checks) and
serves one self-contained page (no internet needed): the fused map in one metric frame,
tile outlines with version and age, diffs flashing as they arrive (Server-Sent Events),
pan and zoom, element details on hover, each tile's version history on click, and an
optional ground-truth overlay. ``--rerun FILE.rrd`` also logs every change to a Rerun
recording. ``--min-score S`` shows only the elements scored at least ``S``, the cut a
planner makes with ``TileSubscriber(min_score=...)``; the worker publishes every element
its existence test accepts.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from egcvmap_stream.commands.options import unit_interval
from egcvmap_stream.commands.session_flags import add_session_flags, open_flagged_session

if TYPE_CHECKING:
    from egcvmap_stream.planner import TileChange
    from egcvmap_stream.viewer.rerun_log import RerunMapLogger


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "view", help="serve a live web map of the tiles (browser view)",
        description="A live web map of the subscribed tiles, served on a local port: versions, diffs as "
        "they arrive, each tile's history, element details and an optional ground-truth overlay.")
    add_session_flags(parser, connect_help="router endpoint (repeatable; default tcp/127.0.0.1:7447)")
    parser.add_argument("--region", action="append", default=[], metavar="QK12",
                        help="replicate every tile of this z12 region, or of a finer shard of one: a "
                             "quadkey prefix of 13-19 digits (repeatable)")
    parser.add_argument("--tile", action="append", default=[], metavar="QK19",
                        help="replicate this z19 tile (repeatable); with neither --region nor --tile, "
                        "every region that publishes is discovered")
    parser.add_argument("--host", default="127.0.0.1", help="address to serve on")
    parser.add_argument("--port", type=int, default=8765, help="port to serve on (0 picks a free one)")
    parser.add_argument("--truth", type=Path, default=None, metavar="DIR",
                        help="ground truth to overlay: a data directory (label/<scene>.txt) or GeoJSON")
    parser.add_argument("--rerun", type=Path, default=None, metavar="FILE.rrd",
                        help="also log every tile change to this Rerun recording")
    parser.add_argument("--history", type=int, default=64, metavar="N", help="versions kept per tile")
    parser.add_argument("--min-score", type=unit_interval, default=0.0, metavar="S",
                        help="show only elements scored at least S, 0-1 (a planner's cut; 0: everything "
                        "published)")
    parser.set_defaults(func=run)


def rerun_callback(logger: RerunMapLogger, min_score: float = 0.0) -> Callable[[TileChange], None]:
    """An ``on_change`` that logs each change: a whole state after a resync, else the diff
    (the subscriber's, through its ``min_score``; a whole state is cut the same way here).

    Subscribers of several regions call it from their own threads, so calls are serialised.
    """
    import threading
    import time

    from egcvmap_stream.domain import TileDiff
    from egcvmap_stream.planner import scored_at_least

    lock = threading.Lock()

    def record(change: TileChange) -> None:
        now = time.time_ns()
        with lock:
            if change.resynced or change.previous_version == 0:
                logger.log_update(scored_at_least(change.update, min_score), now)
            else:
                logger.log_diff(TileDiff(change.tile, change.previous_version, change.version,
                                         change.update.created_at_ns, change.added, change.removed,
                                         change.modified, change.update.content_hash,
                                         change.update.trip_ids), now)

    return record


def run(args: argparse.Namespace) -> int:
    from egcvmap_stream.errors import DatasetError, EgcvmapError
    from egcvmap_stream.tiles import validate_shard, validate_tile
    from egcvmap_stream.transport.lifecycle import stop_event_on_signals
    from egcvmap_stream.transport.session import DEFAULT_ROUTER_ENDPOINT, SessionConfig
    from egcvmap_stream.viewer.live import LiveSource
    from egcvmap_stream.viewer.model import ViewModel
    from egcvmap_stream.viewer.server import ViewServer
    from egcvmap_stream.viewer.truth import load_truth

    try:
        for tile in args.tile:
            validate_tile(tile, "--tile")
        for region in args.region:
            validate_shard(region, "--region")
    except EgcvmapError as exc:
        print(f"egcvmap view: {exc}", file=sys.stderr)
        return 2
    model = ViewModel(history=max(1, args.history), min_score=args.min_score)
    if args.truth is not None:
        try:
            model.set_truth(load_truth(args.truth, args.tile))
        except DatasetError as exc:
            print(f"egcvmap view: --truth: {exc}", file=sys.stderr)
            return 2
    stop = stop_event_on_signals()
    try:
        server = ViewServer(model, host=args.host, port=args.port)
    except OSError as exc:
        print(f"egcvmap view: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
        return 2
    recorder = None
    if args.rerun is not None:
        # Imported only when asked for: the Rerun SDK is heavy and optional.
        try:
            from egcvmap_stream.viewer.rerun_log import RerunMapLogger
        except ImportError as exc:
            server.close()
            if exc.name is None or exc.name.split(".")[0] not in ("rerun", "pyarrow"):
                raise
            print("egcvmap view: --rerun needs rerun-sdk: pip install 'egcvmap-stream[rerun]'",
                  file=sys.stderr)
            return 2
        recorder = RerunMapLogger(args.rerun, frame="region")
    record = rerun_callback(recorder, args.min_score) if recorder is not None else None
    try:
        with open_flagged_session(
                args, lambda: SessionConfig.client(args.connect or [DEFAULT_ROUTER_ENDPOINT])) as session, \
                LiveSource(session, model, tiles=args.tile, regions=args.region, on_change=record,
                           min_score=args.min_score) as source:
            server.start()
            what = ("discovering regions" if source.discovering else
                    f"{len(args.region)} region(s), {len(args.tile)} tile(s)")
            print(f"egcvmap view: serving {server.url} ({what})", flush=True)
            while not stop.wait(1.0):
                pass
    except EgcvmapError as exc:
        print(f"egcvmap view: {exc}", file=sys.stderr)
        return 2
    finally:
        server.close()
        if recorder is not None:
            recorder.close()
    return 0
