"""A map change travels the live path: vehicle -> worker -> planner over zenoh."""

from __future__ import annotations

import time

import pytest
from road_trips import AFTER, BEFORE, SECOND_NS, TILE, reflects, road_batch

from egcvmap_stream.fusion.classical import ClassicalFuser
from egcvmap_stream.planner import TileSubscriber
from egcvmap_stream.tiles import TileFrame
from egcvmap_stream.vehicle import VehiclePublisher
from egcvmap_stream.worker.config import WorkerConfig
from egcvmap_stream.worker.service import TileWorker

from .conftest import fast_updater_config, wait_for

pytestmark = pytest.mark.integration

WINDOW = 10


def test_planner_sees_the_changed_map(client_session) -> None:
    epoch_ns = time.time_ns() - 3600 * SECOND_NS
    frame = TileFrame(TILE)
    with TileWorker(client_session(), WorkerConfig("change-1", metrics_interval_s=0.0),
                    fast_updater_config(), ClassicalFuser()) as worker, \
            TileSubscriber(client_session(), tiles=[TILE]) as planner, \
            VehiclePublisher(client_session()) as vehicle:

        def local() -> list:
            replica = planner.replica(TILE)
            elements = () if replica is None else replica.elements
            return [e.with_points(frame.to_local(e.points)) for e in elements]

        for index in range(WINDOW + 2 * WINDOW):
            truth = BEFORE if index < WINDOW else AFTER
            published = worker.metrics.counter("published")
            vehicle.publish_batch(road_batch(TILE, truth, index, seed=21, epoch_ns=epoch_ns))
            assert wait_for(lambda p=published: worker.metrics.counter("published") > p, 10.0)
            if index == WINDOW - 1:
                assert planner.wait_until(lambda _: all(reflects(local(), BEFORE, AFTER).values()), 10.0)
        assert planner.wait_until(lambda _: all(reflects(local(), AFTER, BEFORE).values()), 10.0)
        assert planner.hash_mismatches == 0
