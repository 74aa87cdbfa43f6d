"""Two routers chained on loopback: vehicle on router A, worker and planner on router B."""

from __future__ import annotations

import pytest

from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.services import RouterProcess
from egcvmap_stream.transport.session import SessionConfig, open_session
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import fast_updater_config, row_of_tiles, synthetic_trip, wait_for

pytestmark = pytest.mark.integration


def test_two_router_chain() -> None:
    tiles = row_of_tiles(1)
    # each router a process of its own, as deployed (services.RouterProcess says why)
    with RouterProcess() as a, RouterProcess(["--connect", a]) as b, \
            open_session(SessionConfig.client([b])) as worker_session, \
            open_session(SessionConfig.client([b])) as planner_session, \
            open_session(SessionConfig.client([a])) as vehicle_session, \
            TileWorker(worker_session, WorkerConfig("chain-b", metrics_interval_s=0.0),
                       fast_updater_config(), ClassicalFuser()) as worker, \
            TileSubscriber(planner_session, tiles=tiles) as planner, \
            VehiclePublisher(vehicle_session, match_timeout_s=20.0) as vehicle:
        sent = sum(len(vehicle.publish_trip(synthetic_trip(tiles, i, seed=5))) for i in range(3))
        assert vehicle.unmatched == 0
        assert planner.wait_until(
            lambda p: (r := p.replica(tiles[0])) is not None and len(r.trip_ids) == 3, 20.0)
        assert wait_for(lambda: worker.metrics.counter("accepted") == sent, 20.0), \
            (worker.metrics.counter("accepted"), sent)
