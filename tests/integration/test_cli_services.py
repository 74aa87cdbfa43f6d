"""``egcvmap router`` and ``egcvmap worker`` as processes: start, serve, stop cleanly."""

from __future__ import annotations

import pytest

from egcvmap_stream.keyexpr import WORKERS_ALL_KEY
from egcvmap_stream.transport.queries import alive_keys
from egcvmap_stream.transport.session import SessionConfig, open_session

from .processes import Service, endpoint_from

pytestmark = pytest.mark.integration


def test_router_and_worker_processes() -> None:
    router = Service(["router", "--listen", "tcp/127.0.0.1:0"])
    try:
        endpoint = endpoint_from(router.wait_line(r"listening on (tcp/\S+)", 20.0))
        worker = Service(["worker", "--connect", endpoint, "--worker-id", "cli-w1",
                          "--metrics-interval", "0"])
        try:
            worker.wait_line(r"cli-w1 .* serving every region", 30.0)
            with open_session(SessionConfig.client([endpoint])) as session:
                assert alive_keys(session, WORKERS_ALL_KEY) == ["egcvmap/v1/workers/cli-w1"]
        finally:
            assert worker.stop() == 0
        assert any("final" in line for line in worker.lines)
    finally:
        assert router.stop() == 0


def test_worker_refuses_options_it_cannot_honour() -> None:
    worker = Service(["worker", "--listen", "tcp/127.0.0.1:0", "--reset-state"])
    assert worker.proc.wait(timeout=30) == 2
    worker.stop()
    assert any("need --state-dir" in line for line in worker.lines)
