"""Zenoh session configuration and opening.

Every listen endpoint is explicit and multicast scouting is off unless asked for: a
session never listens on all interfaces by accident, and tests never find strangers.
Topology (see ``docs/zenoh/``): one session in ``router`` mode per machine (``egcvmap
router``, or embedded in ``egcvmap worker``); workers, vehicles and planners connect to
it as ``client`` sessions; routers on several machines connect to each other.

Sessions must be closed (an unclosed session with a callback hangs the interpreter at
exit): use ``with open_session(cfg) as session: ...``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import zenoh

from egcvmap_stream.errors import EgcvmapError

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]

#: Where ``egcvmap router`` listens unless told otherwise.
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
#: Ask the operating system for a free port; read it back with ``listen_port``.
ANY_LOOPBACK_PORT = "tcp/127.0.0.1:0"


class TransportError(EgcvmapError):
    """A zenoh session that cannot be opened or does not answer as expected."""


@dataclass(frozen=True, slots=True)
class SessionConfig:
    """How one zenoh session is opened.

    ``listen``/``connect``: zenoh endpoints (``tcp/127.0.0.1:7447``). ``multicast_scouting``
    off by default; ``gossip`` lets peers that also listen find each other through the
    ones they connected to. ``timestamping`` stamps every sample with the sender's HLC
    time (needed for ``sample.timestamp``). ``lease_ms`` sets how soon a silent peer is
    declared gone (liveliness tokens vanish after about 0.75 of it); ``None`` keeps
    zenoh's default (10 s). ``admin_space`` exposes ``@/<zid>/**`` (port discovery).
    ``connect_timeout_ms`` bounds how long a client waits for its router at open.
    """

    mode: Mode = "client"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False
    timestamping: bool = False
    lease_ms: int | None = None
    admin_space: bool = True
    connect_timeout_ms: int | None = 5000

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode must be peer, client or router, got {self.mode!r}")
        if self.mode == "client" and not self.connect:
            raise ValueError("a client session needs at least one connect endpoint")
        if self.mode == "client" and self.listen:
            raise ValueError("a client session does not listen")
        for endpoint in (*self.listen, *self.connect):
            if "/" not in endpoint:
                raise ValueError(f"not a zenoh endpoint (proto/address): {endpoint!r}")

    @classmethod
    def router(cls, listen: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,), connect: Sequence[str] = (),
               **kwargs: object) -> SessionConfig:
        return cls(mode="router", listen=tuple(listen), connect=tuple(connect), **kwargs)  # type: ignore[arg-type]

    @classmethod
    def client(cls, connect: Sequence[str], **kwargs: object) -> SessionConfig:
        return cls(mode="client", connect=tuple(connect), **kwargs)  # type: ignore[arg-type]

    def to_zenoh_config(self) -> zenoh.Config:
        config = zenoh.Config()
        config.insert_json5("mode", json.dumps(self.mode))
        # Always explicit: an empty list means "listen nowhere", not zenoh's all-interfaces default.
        config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        config.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
        config.insert_json5("timestamping/enabled", json.dumps(self.timestamping))
        config.insert_json5("adminspace/enabled", json.dumps(self.admin_space))
        if self.lease_ms is not None:
            config.insert_json5("transport/link/tx/lease", json.dumps(self.lease_ms))
        if self.connect_timeout_ms is not None and self.connect:
            config.insert_json5("connect/timeout_ms", json.dumps(self.connect_timeout_ms))
        return config


def open_session(config: SessionConfig) -> zenoh.Session:
    """Open a session; the caller closes it (``with open_session(cfg) as s:``)."""
    try:
        session = zenoh.open(config.to_zenoh_config())
    except zenoh.ZError as exc:
        where = f"listen {list(config.listen)}, connect {list(config.connect)}"
        raise TransportError(f"cannot open a zenoh {config.mode} session ({where}): {exc}") from exc
    log.debug("opened zenoh %s session %s listen=%s connect=%s", config.mode, session.zid(),
              list(config.listen), list(config.connect))
    return session


def open_session_from_file(path: str) -> zenoh.Session:
    """Open a session from a zenoh JSON5 configuration file (see ``docs/zenoh/``)."""
    try:
        config = zenoh.Config.from_file(path)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot read zenoh configuration {path}: {exc}") from exc
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot open a zenoh session from {path}: {exc}") from exc


def listen_endpoints(session: zenoh.Session, timeout_s: float = 5.0) -> list[str]:
    """The endpoints ``session`` really listens on (ports resolved), from its admin space."""
    zid = session.zid()
    for kind in ("router", "peer"):
        for reply in session.get(f"@/{zid}/{kind}", timeout=timeout_s):
            if reply.ok is None:
                continue
            info = json.loads(reply.ok.payload.to_string())
            locators = info.get("locators")
            if isinstance(locators, list):
                return [str(loc) for loc in locators]
    raise TransportError(f"session {zid} reports no listen endpoints (admin space disabled, or a client?)")


def listen_port(session: zenoh.Session, timeout_s: float = 5.0) -> int:
    """The TCP port of the first endpoint ``session`` listens on."""
    for endpoint in listen_endpoints(session, timeout_s):
        address = endpoint.split("/", 1)[1].split("#", 1)[0]
        port = address.rsplit(":", 1)[-1]
        if port.isdigit():
            return int(port)
    raise TransportError(f"session {session.zid()} listens on no TCP port")


def loopback_endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"
