"""The zenoh session flags shared by every command that opens a session of its own.

``--connect EP`` (repeatable) and ``--zenoh-config FILE.json5`` (TLS, access control: see
``docs/zenoh/``) exclude each other; commands that can host a router also take ``--listen
EP``, which a configuration file replaces as well.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import TYPE_CHECKING

from egcvmap_stream.commands.options import endpoint

if TYPE_CHECKING:
    import zenoh

    from egcvmap_stream.transport.session import SessionConfig


def add_session_flags(
    parser: argparse.ArgumentParser,
    *,
    connect_help: str,
    listen_help: str | None = None,
    required: bool = False,
    config_aliases: tuple[str, ...] = (),
) -> None:
    """Add ``--connect`` and ``--zenoh-config`` (one of them when ``required``), and
    ``--listen`` when ``listen_help`` is given; ``config_aliases``: older names of
    ``--zenoh-config`` that keep working."""
    if listen_help is not None:
        parser.add_argument("--listen", action="append", type=endpoint, metavar="EP", help=listen_help)
    where = parser.add_mutually_exclusive_group(required=required)
    where.add_argument("--connect", action="append", type=endpoint, default=[], metavar="EP",
                       help=connect_help)
    replaced = "--connect and --listen" if listen_help is not None else "--connect"
    where.add_argument("--zenoh-config", *config_aliases, dest="zenoh_config", default=None,
                       metavar="FILE.json5",
                       help=f"open the zenoh session from this configuration file instead of {replaced} "
                       "(TLS, access control: docs/zenoh/)")


def open_flagged_session(args: argparse.Namespace, config: Callable[[], SessionConfig]) -> zenoh.Session:
    """The session ``--zenoh-config`` describes, or else the one ``config()`` builds from the
    other flags; the caller closes it."""
    from egcvmap_stream.transport.session import open_session, open_session_from_file

    if args.zenoh_config is not None:
        return open_session_from_file(args.zenoh_config)
    return open_session(config())
