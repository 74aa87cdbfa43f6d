"""``egcvmap router`` and ``egcvmap worker`` as processes: start, serve, stop cleanly."""

from __future__ import annotations

import itertools

import pytest

from egcvmap_stream.keyexpr import WORKERS_ALL_KEY
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.transport.queries import alive_keys
from egcvmap_stream.transport.session import SessionConfig, open_session
from egcvmap_stream.vehicle import VehiclePublisher

from .conftest import row_of_tiles, synthetic_trip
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
            assert worker.stop() == 0, worker.lines[-40:]
        assert any("final" in line for line in worker.lines)
    finally:
        assert router.stop() == 0, router.lines[-40:]  # on a hang: the stacks it was killed in


def test_worker_refuses_options_it_cannot_honour() -> None:
    worker = Service(["worker", "--listen", "tcp/127.0.0.1:0", "--reset-state"])
    assert worker.proc.wait(timeout=30) == 2
    worker.stop()
    assert any("need --state-dir" in line for line in worker.lines)


def test_worker_without_connect_hosts_the_router() -> None:
    worker = Service(["worker", "--listen", "tcp/127.0.0.1:0", "--worker-id", "embedded-1",
                      "--debounce-ms", "50", "--metrics-interval", "0"])
    try:
        endpoint = endpoint_from(worker.wait_line(r"router listening on (tcp/\S+)", 30.0))
        worker.wait_line(r"embedded-1 .* serving every region", 30.0)
        tiles = row_of_tiles(1)
        with open_session(SessionConfig.client([endpoint])) as vehicle_session, \
                open_session(SessionConfig.client([endpoint])) as planner_session, \
                TileSubscriber(planner_session, tiles=tiles) as planner, \
                VehiclePublisher(vehicle_session, match_timeout_s=5.0) as vehicle:
            vehicle.publish_trip(synthetic_trip(tiles, 0, seed=9))
            assert vehicle.unmatched == 0
            assert planner.wait_version(tiles[0], 1, 20.0)
    finally:
        assert worker.stop() == 0


def test_a_service_that_hangs_at_shutdown_is_killed_with_its_stacks_printed() -> None:
    child = Service([], module="tests.integration.hang_child")
    child.wait_line("hanging", 30.0)
    assert child.stop(timeout_s=1.0) == -9 and child.killed
    assert any("most recent call first" in line for line in child.lines)
    assert any("_hang" in line for line in child.lines)


def test_an_idle_worker_prints_its_metrics_line_once() -> None:
    worker = Service(["worker", "--listen", "tcp/127.0.0.1:0", "--worker-id", "quiet-1",
                      "--debounce-ms", "50", "--metrics-interval", "0.05"])
    try:
        endpoint = endpoint_from(worker.wait_line(r"router listening on (tcp/\S+)", 30.0))
        worker.wait_line(r"quiet-1 .* serving every region", 30.0)
        worker.wait_line(r"metrics quiet-1: received=0 ", 30.0)  # idle first, before any trip
        tiles = row_of_tiles(1)
        with open_session(SessionConfig.client([endpoint])) as session, \
                VehiclePublisher(session, match_timeout_s=5.0) as vehicle:
            vehicle.publish_trip(synthetic_trip(tiles, 0, seed=3))
            worker.wait_line(r"metrics quiet-1: .*published=[1-9]", 30.0)
    finally:
        assert worker.stop() == 0
    lines = [line for line in worker.lines if line.startswith("metrics quiet-1: ")]
    assert lines[0].startswith("metrics quiet-1: received=0 ")  # idle at first: said once
    assert all(a != b for a, b in itertools.pairwise(lines)), lines
    assert any(line.startswith("metrics quiet-1 final: ") for line in worker.lines)
