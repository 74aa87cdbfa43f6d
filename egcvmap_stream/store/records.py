"""Byte forms of the updater values the tile store keeps besides wire payloads, and row checksums.

Trip batches are stored as the payloads received (decoded again with the wire codec);
what has no wire form is encoded here with msgpack: the latest published state in
tile-local metres (points as raw little-endian float64, so a restore is bit-exact and the
content hash still matches; with each element's existence test and the trips it took in,
absent from records written before them), the pending trigger state and the counters.

Every row carries ``row_checksum(...)``: SHA-256 over the msgpack array of the row's
other columns, so a flipped byte in a key column is caught as surely as one in a payload.
Decoding problems raise ``StateError`` naming what could not be read.
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import fields
from typing import Any

import msgpack
import numpy as np

from egcvmap_stream.domain import ElementClass, MapElement, TripKey
from egcvmap_stream.errors import StateError
from egcvmap_stream.updater.existence import Existence
from egcvmap_stream.updater.state import PublishedState, UpdaterCounters
from egcvmap_stream.updater.triggers import Pending

_PENDING_FIELDS = tuple(f.name for f in fields(Pending))
_COUNTER_NAMES = tuple(f.name for f in fields(UpdaterCounters))
_COUNTER_FIELDS = frozenset(_COUNTER_NAMES)


class _Packers(threading.local):
    """One msgpack packer per thread: ``packb`` would make (and allocate) one every call."""

    def __init__(self) -> None:
        self.packer = msgpack.Packer(use_bin_type=True)


_PACKERS = _Packers()


def row_checksum(*columns: object) -> bytes:
    """SHA-256 of the msgpack array of ``columns`` (ints, strings, bytes, None)."""
    return hashlib.sha256(_PACKERS.packer.pack(columns)).digest()


def _pack(value: object) -> bytes:
    return _PACKERS.packer.pack(value)


def _unpack(blob: bytes, what: str) -> Any:
    try:
        return msgpack.unpackb(blob, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on bad bytes
        raise StateError(f"{what}: unreadable record ({type(exc).__name__}: {exc})") from exc


_PUBLISHED_FIELDS = tuple(f.name for f in fields(PublishedState))
# Fields later versions added; a record written before them restores with their defaults.
_ADDED_FIELDS = ("existence", "tested_trips", "held_m", "held_existence")


def _plain(value: object) -> object:
    return [_plain(v) for v in value] if isinstance(value, tuple) else value


def _frozen(value: object) -> object:
    return tuple(_frozen(v) for v in value) if isinstance(value, list) else value


def encode_published(state: PublishedState) -> bytes:
    """Every field of ``PublishedState``; elements with their points as raw float64 bytes."""
    record: dict[str, object] = {}
    for name in _PUBLISHED_FIELDS:
        if name in ("elements_m", "held_m"):
            record[name] = [
                [e.cls.value, np.ascontiguousarray(e.points, dtype="<f8").tobytes(), e.score, e.element_id,
                 e.support]
                for e in getattr(state, name)
            ]
        elif name in ("existence", "held_existence"):
            record[name] = [[x.llr, x.passes, x.seen, x.decision] for x in getattr(state, name)]
        elif name == "tested_trips":
            record[name] = [[k.vehicle_id, k.trip_id, k.tile] for k in state.tested_trips]
        else:
            record[name] = _plain(getattr(state, name))
    return _pack(record)


def decode_published(blob: bytes, what: str) -> PublishedState:
    data = _unpack(blob, what)
    if not isinstance(data, dict):
        raise StateError(f"{what}: malformed published state")
    missing = [name for name in _PUBLISHED_FIELDS if name not in data and name not in _ADDED_FIELDS]
    if missing:
        raise StateError(f"{what}: published state lacks {', '.join(missing)}")
    try:
        kwargs = {name: _frozen(data[name]) for name in _PUBLISHED_FIELDS
                  if name not in ("elements_m", *_ADDED_FIELDS)}
        for name in ("existence", "held_existence"):
            kwargs[name] = tuple(Existence(float(llr), float(passes), float(seen), int(decision))
                                 for llr, passes, seen, decision in data.get(name, ()))
        kwargs["tested_trips"] = tuple(TripKey(str(v), str(t), str(q))
                                       for v, t, q in data.get("tested_trips", ()))
        for name in ("elements_m", "held_m"):
            kwargs[name] = tuple(
                MapElement(ElementClass(cls), np.frombuffer(points, dtype="<f8").reshape(-1, 2), score,
                           element_id, support)
                for cls, points, score, element_id, support in data.get(name, ())
            )
        return PublishedState(**kwargs)  # type: ignore[arg-type]
    except (KeyError, TypeError, ValueError) as exc:
        raise StateError(f"{what}: malformed published state ({type(exc).__name__}: {exc})") from exc


def encode_pending(pending: Pending) -> bytes:
    return _pack([getattr(pending, name) for name in _PENDING_FIELDS])


def decode_pending(blob: bytes, what: str) -> Pending:
    data = _unpack(blob, what)
    if not isinstance(data, list) or len(data) != len(_PENDING_FIELDS):
        raise StateError(f"{what}: malformed pending state")
    try:
        return Pending(**dict(zip(_PENDING_FIELDS, data, strict=True)))
    except TypeError as exc:
        raise StateError(f"{what}: malformed pending state ({exc})") from exc


def encode_counters(counters: UpdaterCounters) -> bytes:
    # the map ``dataclasses.asdict`` gives, in field order, without its deep copy of every value
    return _pack({name: getattr(counters, name) for name in _COUNTER_NAMES})


def decode_counters(blob: bytes, what: str) -> UpdaterCounters:
    data = _unpack(blob, what)
    if not isinstance(data, dict) or not set(data) <= _COUNTER_FIELDS:
        raise StateError(f"{what}: malformed counters")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in data.values()):
        raise StateError(f"{what}: counters must be integers")
    return UpdaterCounters(**data)
