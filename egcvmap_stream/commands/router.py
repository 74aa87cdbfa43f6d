"""``egcvmap router``: a zenoh router (a session in router mode) for workers, vehicles, planners."""

from __future__ import annotations

import argparse

from egcvmap_stream.commands.session_flags import add_session_flags, open_flagged_session


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "router",
        help="run a zenoh router that workers, vehicles and planners connect to",
        description="Run a zenoh router. Routers on several machines are chained with --connect; "
        "multicast scouting stays off unless --multicast is given.",
    )
    add_session_flags(parser, connect_help="another router to connect to (repeatable)",
                      listen_help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447; "
                      "port 0 picks a free one, printed at start)",
                      config_aliases=("--config",))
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
    )

    config = SessionConfig.router(
        listen=args.listen or [DEFAULT_ROUTER_ENDPOINT],
        connect=args.connect,
        multicast_scouting=args.multicast,
        lease_ms=args.lease_ms,
    )
    stop = stop_event_on_signals()
    with open_flagged_session(args, lambda: config) as session:
        endpoints = listen_endpoints(session)
        print(f"egcvmap router {session.zid()} listening on {' '.join(endpoints)}", flush=True)
        while not stop.wait(1.0):
            pass
    return 0
