"""``egcvmap router``: a zenoh router (a session in router mode) for workers, vehicles, planners."""

from __future__ import annotations

import argparse

from egcvmap_stream.commands.options import endpoint


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "router",
        help="run a zenoh router that workers, vehicles and planners connect to",
        description="Run a zenoh router. Routers on several machines are chained with --connect; "
        "multicast scouting stays off unless --multicast is given.",
    )
    parser.add_argument("--listen", action="append", type=endpoint, metavar="EP",
                        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447; "
                        "port 0 picks a free one, printed at start)")
    parser.add_argument("--connect", action="append", type=endpoint, default=[], metavar="EP",
                        help="another router to connect to (repeatable)")
    parser.add_argument("--config", default=None, metavar="FILE.json5",
                        help="a zenoh configuration file (docs/zenoh/); the other options are then ignored")
    parser.add_argument("--multicast", action="store_true", help="enable multicast scouting")
    parser.add_argument("--lease-ms", type=int, default=None,
                        help="link lease; a silent peer is declared gone after it")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from egcvmap_stream.transport.lifecycle import stop_event_on_signals
    from egcvmap_stream.transport.session import (
        DEFAULT_ROUTER_ENDPOINT,
        SessionConfig,
        listen_endpoints,
        open_session,
        open_session_from_file,
    )

    config = SessionConfig.router(
        listen=args.listen or [DEFAULT_ROUTER_ENDPOINT],
        connect=args.connect,
        multicast_scouting=args.multicast,
        lease_ms=args.lease_ms,
    )
    stop = stop_event_on_signals()
    with (open_session_from_file(args.config) if args.config else open_session(config)) as session:
        endpoints = listen_endpoints(session)
        print(f"egcvmap router {session.zid()} listening on {' '.join(endpoints)}", flush=True)
        while not stop.wait(1.0):
            pass
    return 0
