"""``RouterProcess``: a router of its own process routes between clients, ends cleanly, and
receives on the pool every ``egcvmap`` command sets."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from egcvmap_stream import cli
from egcvmap_stream.services import RouterProcess
from egcvmap_stream.transport.publishers import declare_reliable_publisher, wait_matching
from egcvmap_stream.transport.session import SessionConfig, open_session

from .conftest import wait_for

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


def _threads_named(pid: int, prefix: str) -> int:
    tasks = Path(f"/proc/{pid}/task")
    return sum(1 for t in tasks.iterdir() if (t / "comm").read_text().startswith(prefix))


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads thread names from /proc")
@pytest.mark.parametrize(("given", "expected"), [(None, 8), ("(rx: (worker_threads: 3))", 3)])
def test_an_egcvmap_process_receives_on_eight_threads_unless_zenoh_runtime_says_otherwise(
        given: str | None, expected: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """zenoh names its receive pool's threads ``rx-<n>`` and starts them with the first link."""
    assert f"worker_threads: {expected}" in (given or cli.ZENOH_RUNTIME)
    if given is None:
        monkeypatch.delenv("ZENOH_RUNTIME", raising=False)
    else:
        monkeypatch.setenv("ZENOH_RUNTIME", given)
    router = RouterProcess()
    with router as endpoint, open_session(SessionConfig.client([endpoint])):
        assert router.child is not None
        pid = router.child.proc.pid
        assert wait_for(lambda: _threads_named(pid, "rx-") == expected, 20.0), _threads_named(pid, "rx-")
