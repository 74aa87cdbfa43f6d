"""``RouterProcess``: a router of its own process routes between clients and ends cleanly."""

from __future__ import annotations

import threading

import pytest

from egcvmap_stream.services import RouterProcess
from egcvmap_stream.transport.publishers import declare_reliable_publisher, wait_matching
from egcvmap_stream.transport.session import SessionConfig, open_session

pytestmark = pytest.mark.integration


def test_a_router_process_routes_between_clients_and_exits_cleanly_when_left() -> None:
    router = RouterProcess()
    with router as endpoint:
        assert endpoint.startswith("tcp/127.0.0.1:") and not endpoint.endswith(":0")
        got: list[bytes] = []
        arrived = threading.Event()

        def on_sample(sample) -> None:  # type: ignore[no-untyped-def]
            got.append(sample.payload.to_bytes())
            arrived.set()

        with open_session(SessionConfig.client([endpoint])) as receiver, \
                open_session(SessionConfig.client([endpoint])) as sender:
            sub = receiver.declare_subscriber("egcvmap/v1/probe", on_sample)
            publisher = declare_reliable_publisher(sender, "egcvmap/v1/probe")
            assert wait_matching(publisher, 5.0)
            publisher.put(b"through the router")
            assert arrived.wait(5.0)
            publisher.undeclare()
            sub.undeclare()
    assert got == [b"through the router"]
    assert router.child is not None and router.child.proc.returncode == 0 and not router.child.killed
