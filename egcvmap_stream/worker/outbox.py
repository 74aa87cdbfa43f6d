"""Where the worker loop's outputs go, and what every output must be before it goes.

The loop publishes through an ``Outbox`` (the service's reliable publishers, or a list in
core tests and benchmarks); ``check_own_tile`` keeps a version on its own tile's keys.
"""

from __future__ import annotations

from typing import Protocol

from egcvmap_stream import codec
from egcvmap_stream.errors import InvalidMessage, StateError
from egcvmap_stream.keyexpr import PREFIX, KeyKind, parse_tile_from_key
from egcvmap_stream.limits import printable
from egcvmap_stream.protocol import MessageKind


class Outbox(Protocol):
    """Where the loop's outputs go: ``kind`` is the message kind of ``payload``."""

    def publish(self, key: str, payload: bytes, kind: str) -> None: ...


def worker_errors_key(worker_id: str) -> str:
    """Error reports about payloads whose key names no valid tile (no tile errors key exists)."""
    return f"{PREFIX}/workers/{worker_id}/errors"


def check_own_tile(key: str, payload: bytes, kind: str) -> None:
    """Raise ``StateError`` unless an update or diff ``payload`` names the tile of ``key``: a
    worker never publishes a version on another tile's keys, whatever mixed them up."""
    if kind not in (MessageKind.TILE_UPDATE, MessageKind.TILE_DIFF):
        return
    try:
        tile = parse_tile_from_key(key, KeyKind.UPDATE if kind == MessageKind.TILE_UPDATE else KeyKind.DIFF)
    except InvalidMessage as exc:
        raise StateError(f"a {kind} refused on {printable(key)}: {exc}") from None
    named = codec.peek_tile(payload)
    if named != tile:
        raise StateError(f"a {kind} of tile {named} refused on the keys of tile {tile}")


def list_outbox() -> tuple[Outbox, list[tuple[str, bytes, str]]]:
    """An outbox that appends ``(key, payload, kind)`` to a list (core tests, benchmarks)."""
    sent: list[tuple[str, bytes, str]] = []

    class _ListOutbox:
        def publish(self, key: str, payload: bytes, kind: str) -> None:
            sent.append((key, payload, kind))

    return _ListOutbox(), sent

