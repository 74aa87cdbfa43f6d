"""Every access-control rule of ``docs/zenoh/acl-router.json5`` held against each role.

A real TLS router with the shipped ACL; one client per role (certificate common names
``egcvmap-worker``, ``egcvmap-vehicle``, ``egcvmap-planner``) tries every kind of access the
system has, against a reference worker session on the other side. ``ALLOWED`` is the
table of ``docs/SECURITY.md``; anything a role is not granted there must not get through.

Denials are checked without waiting out a timeout where the links allow: messages on one
zenoh link arrive in order, so once a query round trip over the actor's link (and then
over the reference's) has come back, anything the router let through has been delivered.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh

from .test_tls import client_config, make_pki, router_config, tls_endpoint

pytestmark = [pytest.mark.integration, pytest.mark.slow]

REGION, TILE, OTHER_TILE = "120203233230", "1202032332303131012", "1202032332303131013"
TRIPS = f"egcvmap/v1/trips/{REGION}/{TILE}"
INGEST = f"egcvmap/v1/ingest/{REGION}/{TILE}"
UPDATE = f"egcvmap/v1/tiles/{REGION}/{TILE}/update"
STATE = f"egcvmap/v1/tiles/{REGION}/{TILE}/state"
SERVED_STATE = f"egcvmap/v1/tiles/{REGION}/{OTHER_TILE}/state"
SERVED_INGEST = f"egcvmap/v1/ingest/{REGION}/{OTHER_TILE}"
WORKERS = "egcvmap/v1/workers/*"
REAL_WORKER = "egcvmap/v1/workers/real"
METRICS = "egcvmap/v1/workers/real/metrics"
QUERY_TIMEOUT_S = 2.0
WAIT_S = 10.0

ROLES = ("worker", "vehicle", "planner")
#: What each role may do (docs/SECURITY.md, "Access control"); everything else is denied.
ALLOWED: dict[str, set[str]] = {
    "put trips": {"worker", "vehicle"},
    "put a tile update": {"worker"},
    "receive trips": {"worker"},
    "receive tile updates": {"worker", "planner"},
    "query ingest": {"worker", "vehicle"},
    "query state": {"worker", "planner"},
    "serve state": {"worker"},
    "serve ingest": {"worker"},
    "query worker metrics": {"worker"},
    "declare a worker liveliness token": {"worker"},
    "watch worker liveliness": {"worker", "planner"},
    "query worker liveliness": {"worker", "planner"},
}
#: A query the role may make, answered over its own link: the round trip that orders it.
SYNC_KEY = {"worker": STATE, "vehicle": INGEST, "planner": STATE}


def _open(sessions: list[zenoh.Session], config: zenoh.Config) -> zenoh.Session:
    session = zenoh.open(config)
    sessions.append(session)
    return session


def _replies(session: zenoh.Session, key: str, timeout_s: float = QUERY_TIMEOUT_S) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in session.get(key, timeout=timeout_s) if r.ok is not None]


def _sync(session: zenoh.Session, role: str) -> None:
    assert _replies(session, SYNC_KEY[role], WAIT_S) == [b"echo"], f"{role}: no round trip"


class Inbox:
    def __init__(self) -> None:
        self.items: queue.Queue[tuple[str, bytes]] = queue.Queue()

    def __call__(self, sample: zenoh.Sample) -> None:
        self.items.put((str(sample.key_expr), sample.payload.to_bytes() if sample.payload else b""))

    def seen(self) -> list[tuple[str, bytes]]:
        return list(self.items.queue)

    def wait_for(self, item: tuple[str, bytes]) -> None:
        assert self.arrived(item, WAIT_S), f"{item} never arrived"

    def arrived(self, item: tuple[str, bytes], wait_s: float) -> bool:
        """Whether ``item`` is here, waiting up to ``wait_s`` for it."""
        deadline = time.monotonic() + wait_s
        while item not in self.seen():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True


def _observed(pki: Path, sessions: list[zenoh.Session], role: str) -> dict[str, bool]:
    """Which of ``ALLOWED``'s accesses got through for ``role``."""
    router = _open(sessions, router_config(pki, acl=True))
    endpoint = tls_endpoint(router)
    reference = _open(sessions, client_config(pki, endpoint, "egcvmap-worker"))
    remote = zenoh.Locality.REMOTE

    def echo(query: zenoh.Query) -> None:
        query.reply(str(query.key_expr), b"echo")

    for key in (STATE, INGEST, METRICS):
        reference.declare_queryable(key, echo, complete=True)
    ref_trips, ref_tiles, ref_tokens = Inbox(), Inbox(), Inbox()
    reference.declare_subscriber("egcvmap/v1/trips/**", ref_trips, allowed_origin=remote)
    reference.declare_subscriber("egcvmap/v1/tiles/**", ref_tiles, allowed_origin=remote)
    reference.liveliness().declare_subscriber(WORKERS, ref_tokens)
    _sync(reference, "worker")

    actor = _open(sessions, client_config(pki, endpoint, f"egcvmap-{role}"))
    act_trips, act_tiles, act_tokens = Inbox(), Inbox(), Inbox()
    actor.declare_subscriber("egcvmap/v1/trips/**", act_trips, allowed_origin=remote)
    actor.declare_subscriber("egcvmap/v1/tiles/**", act_tiles, allowed_origin=remote)
    actor.liveliness().declare_subscriber(WORKERS, act_tokens)
    actor.declare_queryable(SERVED_STATE, lambda q: q.reply(SERVED_STATE, role.encode()), complete=True)
    actor.declare_queryable(SERVED_INGEST, lambda q: q.reply(SERVED_INGEST, role.encode()), complete=True)
    forged_token = actor.liveliness().declare_token(f"egcvmap/v1/workers/fake-{role}")
    actor.put(TRIPS, f"trip from {role}".encode())
    actor.put(UPDATE, f"update from {role}".encode())
    _sync(actor, role)  # the router has handled all of the above
    real_token = reference.liveliness().declare_token(REAL_WORKER)
    reference.put(TRIPS, b"reference trip")
    reference.put(UPDATE, b"reference update")
    _sync(reference, "worker")  # ... and forwarded what it let through to the reference
    _sync(actor, role)  # ... and to the actor
    ref_tokens.wait_for((REAL_WORKER, b""))

    def delivered(access: str, inbox: Inbox, item: tuple[str, bytes]) -> bool:
        # A granted message may still be in flight behind the round trips (a link's priority
        # lanes do not order data against query replies), so it gets time to arrive; a denied
        # one has had the round trips to show up, and must not have.
        return inbox.arrived(item, WAIT_S if role in ALLOWED[access] else 0.0)

    def answered(access: str, ask: Callable[[], bool]) -> bool:
        # Likewise a granted query is asked again until the declarations it needs have
        # reached the router; a denied one is asked once (it waits out its timeout).
        deadline = time.monotonic() + (WAIT_S if role in ALLOWED[access] else 0.0)
        while not (got := ask()) and time.monotonic() < deadline:
            time.sleep(0.05)
        return got

    def liveliness_replies() -> bool:
        replies = actor.liveliness().get(WORKERS, timeout=QUERY_TIMEOUT_S)
        return REAL_WORKER in [str(r.ok.key_expr) for r in replies if r.ok is not None]

    observed = {
        "put trips": delivered("put trips", ref_trips, (TRIPS, f"trip from {role}".encode())),
        "put a tile update": delivered(
            "put a tile update", ref_tiles, (UPDATE, f"update from {role}".encode())
        ),
        "receive trips": delivered("receive trips", act_trips, (TRIPS, b"reference trip")),
        "receive tile updates": delivered("receive tile updates", act_tiles, (UPDATE, b"reference update")),
        "query ingest": answered("query ingest", lambda: _replies(actor, INGEST) == [b"echo"]),
        "query state": answered("query state", lambda: _replies(actor, STATE) == [b"echo"]),
        "serve state": answered("serve state", lambda: _replies(reference, SERVED_STATE) == [role.encode()]),
        "serve ingest": answered(
            "serve ingest", lambda: _replies(reference, SERVED_INGEST) == [role.encode()]
        ),
        "query worker metrics": answered(
            "query worker metrics", lambda: _replies(actor, METRICS) == [b"echo"]
        ),
        "declare a worker liveliness token": answered(
            "declare a worker liveliness token",
            lambda: any(k.endswith(f"fake-{role}") for k, _ in ref_tokens.seen()),
        ),
        "watch worker liveliness": delivered("watch worker liveliness", act_tokens, (REAL_WORKER, b"")),
        "query worker liveliness": answered("query worker liveliness", liveliness_replies),
    }
    forged_token.undeclare()
    real_token.undeclare()
    return observed


@pytest.fixture()
def sessions():
    opened: list[zenoh.Session] = []
    yield opened
    for session in reversed(opened):
        session.close()


@pytest.mark.parametrize("role", ROLES)
def test_each_role_gets_exactly_what_the_access_control_table_grants(
        tmp_path: Path, sessions: list[zenoh.Session], role: str) -> None:
    observed = _observed(make_pki(tmp_path / "pki"), sessions, role)
    expected = {access: role in roles for access, roles in ALLOWED.items()}
    wrong = {access: ("got through" if got else "was refused") for access, got in observed.items()
             if got != expected[access]}
    assert not wrong, f"{role}: {wrong}"

