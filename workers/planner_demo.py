"""A planner replicating tiles: ``python -m workers.planner_demo --connect EP --region QK12 ...``.

Prints one line per change (tile, version, added/removed/modified counts). On SIGINT or
SIGTERM it writes ``--out`` (JSON: per tile the version, content hash, element count and
trip ids of its replica, plus resync counters) and exits.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from contextlib import ExitStack

from egcvmap_stream.planner import TileChange, TileSubscriber
from egcvmap_stream.transport.lifecycle import stop_event_on_signals
from egcvmap_stream.transport.session import SessionConfig, open_session

#: Each region's subscriber calls back on a thread of its own, and ``print`` writes the text
#: and the newline separately: unguarded, two changes can land on one line.
_print_lock = threading.Lock()


def _print_change(change: TileChange) -> None:
    how = " (resync)" if change.resynced else ""
    line = (f"tile {change.tile} v{change.previous_version}->v{change.version} +{len(change.added)} "
            f"-{len(change.removed)} ~{len(change.modified)}{how}")
    with _print_lock:
        print(line, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="planner_demo", description=__doc__.splitlines()[0])
    parser.add_argument("--connect", action="append", required=True, metavar="EP")
    parser.add_argument("--region", action="append", default=[], metavar="QK12")
    parser.add_argument("--tile", action="append", default=[], metavar="QK19")
    parser.add_argument("--out", default=None, help="write the replica summary here at exit")
    parser.add_argument("--quiet", action="store_true", help="do not print each change")
    args = parser.parse_args(argv)
    if not args.region and not args.tile:
        parser.error("give --region or --tile")
    stop = stop_event_on_signals()
    on_change = None if args.quiet else _print_change
    with open_session(SessionConfig.client(args.connect)) as session, ExitStack() as stack:
        planners = [stack.enter_context(TileSubscriber(session, region=r, on_change=on_change))
                    for r in args.region]
        if args.tile:
            by_tile = TileSubscriber(session, tiles=args.tile, on_change=on_change)
            planners.append(stack.enter_context(by_tile))
        print("planner ready", flush=True)
        stop.wait()
        summary: dict[str, object] = {"tiles": {}, "resyncs": sum(p.resyncs for p in planners),
                                      "hash_mismatches": sum(p.hash_mismatches for p in planners)}
        tiles: dict[str, object] = {}
        for planner in planners:
            for tile in planner.versions():
                replica = planner.replica(tile)
                if replica is not None:
                    tiles[tile] = {"version": replica.version, "content_hash": replica.content_hash,
                                   "elements": len(replica.elements), "trip_ids": list(replica.trip_ids)}
        summary["tiles"] = tiles
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            json.dump(summary, f, indent=1, sort_keys=True)
    print(f"planner done: {len(tiles)} tiles", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
