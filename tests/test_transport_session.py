"""Session config, port discovery, reliable pub/sub, queries and liveliness on real loopback zenoh."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest

from egcvmap_stream.protocol import MessageKind
from egcvmap_stream.transport.publishers import KeyedPublisher, declare_reliable_publisher, wait_matching
from egcvmap_stream.transport.queries import (
    alive_keys,
    declare_liveliness,
    declare_queryable,
    get_replies,
    reply,
    wait_queryable,
)
from egcvmap_stream.transport.session import (
    ANY_LOOPBACK_PORT,
    SessionConfig,
    TransportError,
    listen_endpoints,
    listen_port,
    loopback_endpoint,
    open_session,
)
from egcvmap_stream.transport.subscribers import BoundedInbox, Received, subscribe


def test_config_is_explicit_and_validated() -> None:
    cfg = SessionConfig.router(listen=[ANY_LOOPBACK_PORT])
    zcfg = json.loads(cfg.to_zenoh_config().get_json("listen/endpoints"))
    assert zcfg == [ANY_LOOPBACK_PORT]
    assert cfg.to_zenoh_config().get_json("scouting/multicast/enabled") == "false"
    with pytest.raises(ValueError, match="connect endpoint"):
        SessionConfig(mode="client")
    with pytest.raises(ValueError, match="does not listen"):
        SessionConfig(mode="client", connect=("tcp/127.0.0.1:1",), listen=(ANY_LOOPBACK_PORT,))
    with pytest.raises(ValueError, match="endpoint"):
        SessionConfig.router(listen=["127.0.0.1:7447"])


def test_port_in_use_fails_at_once() -> None:
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        taken = listen_endpoints(router)[0]
        with pytest.raises(TransportError, match="router session"):
            open_session(SessionConfig.router(listen=[taken]))


@pytest.fixture()
def router_endpoint():
    with open_session(SessionConfig.router(listen=[ANY_LOOPBACK_PORT])) as router:
        yield loopback_endpoint(listen_port(router))


def test_clients_meet_through_router(router_endpoint: str) -> None:
    got: list[Received] = []
    done = threading.Event()
    n = 500

    def on_received(r: Received) -> None:
        got.append(r)
        if len(got) == n:
            done.set()

    with open_session(SessionConfig.client([router_endpoint])) as a, \
            open_session(SessionConfig.client([router_endpoint])) as b:
        sub = subscribe(b, "test/**", on_received, now_ns=lambda: 7)
        pub = declare_reliable_publisher(a, "test/x")
        assert wait_matching(pub, 5.0)
        for i in range(n):
            pub.put(i.to_bytes(4, "big"), attachment=b"k")
        assert done.wait(10.0)
        sub.undeclare()
    assert [int.from_bytes(r.payload, "big") for r in got] == list(range(n))
    assert got[0].key == "test/x" and got[0].attachment == b"k" and got[0].received_at_ns == 7


def test_keyed_publisher_waits_for_subscribers_and_evicts(router_endpoint: str) -> None:
    got: list[str] = []
    done = threading.Event()
    with open_session(SessionConfig.client([router_endpoint])) as a, \
            open_session(SessionConfig.client([router_endpoint])) as b:
        def on_sample(sample) -> None:
            got.append(str(sample.key_expr))
            if len(got) == 3:
                done.set()

        sub = b.declare_subscriber("k/*", on_sample)
        keyed = KeyedPublisher(a, match_timeout_s=5.0, max_publishers=2)
        for key in ("k/1", "k/2", "k/3"):
            keyed.put(key, b"x")
        assert done.wait(5.0)
        assert keyed.unmatched == 0
        keyed.close()
        sub.undeclare()
    assert sorted(got) == ["k/1", "k/2", "k/3"]


def test_keyed_publisher_lingers_after_its_last_put_so_a_burst_closed_at_once_arrives(
        router_endpoint: str) -> None:
    n = 3000
    got: list[int] = []
    with open_session(SessionConfig.client([router_endpoint])) as b:
        sub = b.declare_subscriber("burst/*", lambda sample: got.append(1))
        with open_session(SessionConfig.client([router_endpoint])) as a:
            idle = KeyedPublisher(a, linger_s=5.0)
            started = time.monotonic()
            idle.close()  # nothing put: nothing to wait for
            assert time.monotonic() - started < 1.0
            keyed = KeyedPublisher(a, match_timeout_s=5.0, linger_s=0.5)
            for i in range(n):
                keyed.put(f"burst/{i % 7}", bytes(2000))
            last_put = time.monotonic()
            keyed.close()
            assert time.monotonic() - last_put >= 0.45  # lingered (a lower bound, not a speed)
        deadline = time.monotonic() + 10.0
        while len(got) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        sub.undeclare()
    assert len(got) == n
    with pytest.raises(ValueError, match="linger_s"):
        KeyedPublisher(None, linger_s=-1.0)  # type: ignore[arg-type]


def test_queries_return_all_replies_with_kinds_and_liveliness(router_endpoint: str) -> None:
    with open_session(SessionConfig.client([router_endpoint])) as server, \
            open_session(SessionConfig.client([router_endpoint])) as client:

        def on_query(query) -> None:
            since = query.parameters.get("since")
            for i in range(3):
                reply(query, "q/tile/state", f"{since}:{i}".encode(), kind=MessageKind.TILE_DIFF)

        queryable = declare_queryable(server, "q/*/state", on_query)
        token = declare_liveliness(server, "live/w1")
        assert wait_queryable(client, "q/tile/state", 5.0)
        assert not wait_queryable(client, "q/other/nothing", 0.05)
        result = get_replies(client, "q/tile/state?since=4", timeout_s=5.0)
        assert [r.payload for r in result.replies] == [b"4:0", b"4:1", b"4:2"]
        assert {r.kind for r in result.replies} == {MessageKind.TILE_DIFF}
        assert alive_keys(client, "live/*") == ["live/w1"]
        token.undeclare()
        queryable.undeclare()


def test_bounded_inbox_refuses_when_full_and_never_refuses_control() -> None:
    inbox: BoundedInbox[int, int] = BoundedInbox(capacity=2)
    assert inbox.offer(1) and inbox.offer(2)
    assert not inbox.offer(3, wait_s=0.01)
    inbox.put_control(99)
    control, items = inbox.drain(0.0)
    assert control == [99] and items == [1, 2]
    assert inbox.high_water == 2
    # A waiting producer gets in as soon as the loop drains.
    assert inbox.offer(4) and inbox.offer(5)
    t = threading.Thread(target=lambda: inbox.drain(1.0))
    t.start()
    assert inbox.offer(6, wait_s=2.0)
    t.join()
    inbox.close()
    assert not inbox.offer(7, wait_s=1.0)


def test_bounded_inbox_refuses_at_once_beyond_its_bytes() -> None:
    inbox: BoundedInbox[str, int] = BoundedInbox(capacity=100, max_bytes=1000)
    assert inbox.offer("a", 600) and inbox.offer("b", 400)
    assert inbox.queued_bytes == 1000
    assert not inbox.offer("c", 1)  # no wait: refused at once
    assert inbox.offer("empty", 0)
    assert inbox.drain(0.0, max_items=1)[1] == ["a"]
    assert inbox.queued_bytes == 400
    assert inbox.offer("c", 600) and not inbox.offer("d", 1)
    assert inbox.drain(0.0)[1] == ["b", "empty", "c"] and inbox.queued_bytes == 0


def test_a_key_holds_at_most_its_fair_share_and_a_new_key_always_finds_room() -> None:
    inbox: BoundedInbox[str, int] = BoundedInbox(capacity=12, max_bytes=1 << 20)
    flooded = [inbox.offer(f"f{i}", 1, key="flood") for i in range(12)]
    assert flooded == [True] * 6 + [False] * 6  # one key alone: 12 // (1 + 1)
    assert inbox.offer("h0", 1, key="honest")  # nothing queued for it: taken
    assert not inbox.offer("f12", 1, key="flood")  # two keys now: 12 // 3 = 4, it holds 6
    assert [inbox.offer(f"h{i}", 1, key="honest") for i in range(1, 5)] == [True, True, True, False]
    assert inbox.drain(0.0)[1] == [f"f{i}" for i in range(6)] + [f"h{i}" for i in range(4)]
    # Bytes too: one key holds at most max_bytes // (keys + 1).
    by_bytes: BoundedInbox[str, int] = BoundedInbox(capacity=100, max_bytes=900)
    assert [by_bytes.offer(f"b{i}", 200, key="big") for i in range(3)] == [True, True, False]
    assert by_bytes.offer("s", 300, key="small") and not by_bytes.offer("b3", 1, key="big")
    assert by_bytes.offer("unkeyed", 200)  # no key: only the bounds apply (900 bytes now)
    assert not by_bytes.offer("unkeyed2", 1)


def test_the_priority_lane_has_its_own_room_and_is_drained_first() -> None:
    inbox: BoundedInbox[str, int] = BoundedInbox(capacity=2, max_bytes=100, priority_capacity=2,
                                                 priority_max_bytes=100)
    assert inbox.offer("a", 10) and inbox.offer("b", 10) and not inbox.offer("c", 10)
    assert inbox.offer("p1", 60, priority=True) and not inbox.offer("p2", 60, priority=True)
    assert inbox.offer("p2", 40, priority=True) and not inbox.offer("p3", 0, priority=True)
    assert inbox.depth() == 4 and inbox.queued_bytes == 120
    assert inbox.drain(0.0, max_items=3)[1] == ["p1", "p2", "a"]
    assert inbox.drain(0.0)[1] == ["b"] and inbox.queued_bytes == 0
    assert inbox.offer("c", 10) and inbox.offer("p3", 10, priority=True)
    assert inbox.take_priority() == ["p3"] and inbox.take_priority() == [] and inbox.depth() == 1
    plain: BoundedInbox[str, int] = BoundedInbox(capacity=1)  # no priority lane: one queue
    assert plain.offer("x", priority=True) and not plain.offer("y") and plain.take_priority() == []


def test_documented_router_chain_configs_parse() -> None:
    import zenoh

    docs = Path(__file__).resolve().parents[1] / "docs" / "zenoh"
    files = sorted(docs.glob("*.json5"))
    assert {f.name for f in files} >= {"router-a.json5", "router-b.json5", "client.json5"}
    for path in files:
        config = zenoh.Config.from_file(str(path))
        assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    chain = zenoh.Config.from_file(str(docs / "router-b.json5"))
    assert json.loads(chain.get_json("connect/endpoints")) == json.loads(
        zenoh.Config.from_file(str(docs / "router-a.json5")).get_json("listen/endpoints"))
