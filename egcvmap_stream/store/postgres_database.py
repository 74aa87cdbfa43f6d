"""Opening the PostgreSQL state database: connect, create the schema once, check what is there.

The tables are those of the SQLite state (``store.database``) with PostgreSQL's types,
plus ``leases`` (``store.lease``); text columns compare bytewise (``COLLATE "C"``),
as SQLite's do, so rows come back in the same order from either store. Every worker of
a deployment may share one database: rows are keyed by tile, and a worker reads only
the tiles of the shards it serves.

Creating is race-free: the first connection to find no ``meta`` table takes a
transaction-level advisory lock, creates every table and the ``meta`` rows in one
transaction; a concurrent opener waits on the lock and then finds them. An existing
database must name this product and ``SCHEMA_VERSION`` in ``meta`` and have a store id,
else opening raises ``StateError`` saying what is wrong (there is no ``--reset-state``
for a shared database: moving it aside is an operator's decision).

Durability is the server's: a commit returns once its WAL is flushed on the primary
(``synchronous_commit=on``, forced per connection), and with a synchronous standby also
on the replica; surviving the loss of the database's machine is PostgreSQL's replication.
"""

from __future__ import annotations

import logging
import re
import time
import uuid
from dataclasses import dataclass

import psycopg

from egcvmap_stream.errors import StateError
from egcvmap_stream.store.database import PRODUCT

log = logging.getLogger(__name__)

DSN_SCHEMES = ("postgresql://", "postgres://")
#: The layout of the PostgreSQL tables (versioned apart from the SQLite file's).
SCHEMA_VERSION = 1
#: Any constant: serialises schema creation between workers opening an empty database at once.
_CREATE_LOCK = 0x6567_6376_6D61_70

_SCHEMA = (
    'CREATE TABLE meta (key TEXT COLLATE "C" PRIMARY KEY, value TEXT NOT NULL)',
    """CREATE TABLE tiles (
        tile TEXT COLLATE "C" PRIMARY KEY,
        next_request_id BIGINT NOT NULL,
        pending BYTEA NOT NULL,
        counters BYTEA NOT NULL,
        updated_at_ns BIGINT NOT NULL,
        checksum BYTEA NOT NULL)""",
    """CREATE TABLE trips (
        tile TEXT COLLATE "C" NOT NULL,
        vehicle_id TEXT COLLATE "C" NOT NULL,
        trip_id TEXT COLLATE "C" NOT NULL,
        captured_at_ns BIGINT NOT NULL,
        received_at_ns BIGINT NOT NULL,
        payload BYTEA NOT NULL,
        checksum BYTEA NOT NULL,
        PRIMARY KEY (tile, vehicle_id, trip_id))""",
    """CREATE TABLE seen (
        tile TEXT COLLATE "C" NOT NULL,
        vehicle_id TEXT COLLATE "C" NOT NULL,
        trip_id TEXT COLLATE "C" NOT NULL,
        seq BIGINT NOT NULL,
        checksum BYTEA NOT NULL,
        PRIMARY KEY (tile, vehicle_id, trip_id))""",
    "CREATE INDEX seen_by_age ON seen (tile, seq)",
    """CREATE TABLE publications (
        tile TEXT COLLATE "C" PRIMARY KEY,
        version BIGINT NOT NULL,
        state BYTEA NOT NULL,
        update_payload BYTEA,
        checksum BYTEA NOT NULL)""",
    """CREATE TABLE diffs (
        tile TEXT COLLATE "C" NOT NULL,
        from_version BIGINT NOT NULL,
        to_version BIGINT NOT NULL,
        payload BYTEA NOT NULL,
        checksum BYTEA NOT NULL,
        PRIMARY KEY (tile, to_version))""",
    """CREATE TABLE leases (
        shard TEXT COLLATE "C" PRIMARY KEY,
        epoch BIGINT NOT NULL,
        holder TEXT COLLATE "C" NOT NULL,
        expires_at TIMESTAMPTZ NOT NULL)""",
)


@dataclass(frozen=True, slots=True)
class OpenedDatabase:
    connection: psycopg.Connection
    store_id: str
    created: bool


def is_dsn(value: str) -> bool:
    return value.startswith(DSN_SCHEMES)


def display_dsn(dsn: str) -> str:
    """``dsn`` without its password, for messages and logs."""
    return re.sub(r"(://[^:/@]+):[^@]*@", r"\1:***@", dsn)


def connect(dsn: str, what: str = "state store") -> psycopg.Connection:
    """An autocommit connection (transactions are explicit) with synchronous commits."""
    try:
        connection = psycopg.connect(dsn, autocommit=True, connect_timeout=10,
                                     application_name="egcvmap-worker")
        connection.execute("SET synchronous_commit = on")
    except psycopg.Error as exc:
        raise StateError(f"cannot connect to the {what} {display_dsn(dsn)}: "
                         f"{str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}"
                         ) from exc
    return connection


def open_database(dsn: str) -> OpenedDatabase:
    """Connect, create the schema if the database is empty, check ``meta``; see the module docstring."""
    connection = connect(dsn)
    try:
        created = _create_if_missing(connection)
        store_id = _check(connection, dsn)
    except psycopg.Error as exc:
        connection.close()
        raise StateError(f"state store {display_dsn(dsn)}: {exc}") from exc
    except BaseException:
        connection.close()
        raise
    return OpenedDatabase(connection, store_id, created)


def ensure_schema(dsn: str) -> None:
    """Create the schema of an empty database (for a lease holder that opens no store yet)."""
    opened = open_database(dsn)
    opened.connection.close()


def _has_meta(connection: psycopg.Connection) -> bool:
    row = connection.execute("SELECT to_regclass('meta') IS NOT NULL").fetchone()
    return bool(row and row[0])


def _create_if_missing(connection: psycopg.Connection) -> bool:
    if _has_meta(connection):
        return False
    with connection.transaction():
        connection.execute("SELECT pg_advisory_xact_lock(%s)", (_CREATE_LOCK,))
        if _has_meta(connection):
            return False
        for statement in _SCHEMA:
            connection.execute(statement)
        with connection.cursor() as cursor:
            cursor.executemany("INSERT INTO meta (key, value) VALUES (%s, %s)", [
                ("product", PRODUCT),
                ("schema_version", str(SCHEMA_VERSION)),
                ("store_id", uuid.uuid4().hex),
                ("created_at_ns", str(time.time_ns())),
            ])
    log.info("created the tile state schema")
    return True


def _check(connection: psycopg.Connection, dsn: str) -> str:
    where = f"state store {display_dsn(dsn)}"
    meta: dict[str, str] = dict(connection.execute("SELECT key, value FROM meta").fetchall())
    if meta.get("product") != PRODUCT:
        raise StateError(f"{where} is not a tile state database (product {meta.get('product')!r})")
    if meta.get("schema_version") != str(SCHEMA_VERSION):
        raise StateError(f"{where} has schema version {meta.get('schema_version')!r}; "
                         f"this build reads version {SCHEMA_VERSION}")
    if not meta.get("store_id"):
        raise StateError(f"{where} has no store id")
    return str(meta["store_id"])
