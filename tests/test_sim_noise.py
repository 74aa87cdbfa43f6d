"""Perception-noise models: each changes what it says, the standard one nothing."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

from egcvmap_stream.commands.train_data import training_noise
from egcvmap_stream.domain import ElementClass
from egcvmap_stream.sim import ErrorConfig, SimConfig, simulate_scene
from egcvmap_stream.sim.noise import (
    HELD_OUT_NOISE,
    MIXTURE,
    NOISE_CHOICES,
    NOISE_MODELS,
    STANDARD,
    TRAINING_NOISE,
    with_noise,
)
from tests.test_sim import EXACT, _same_scene

LANE = ElementClass.LANE_DIVIDER


def test_standard_overrides_nothing() -> None:
    base = SimConfig(n_trips=3)
    assert with_noise(base, STANDARD) == base
    assert _same_scene(simulate_scene(11, with_noise(base, STANDARD)), simulate_scene(11, base))


@pytest.mark.parametrize("name", [n for n in NOISE_MODELS if n != STANDARD])
def test_every_model_changes_the_trips_but_not_the_ground_truth(name: str) -> None:
    base = SimConfig(n_trips=3)
    noisy = simulate_scene(11, with_noise(base, name))
    plain = simulate_scene(11, base)
    assert not _same_scene(noisy, plain)
    assert all(a.same_as(b) for a, b in zip(noisy.ground_truth, plain.ground_truth, strict=True))
    assert noisy.params["noise"] == name


def test_unknown_model_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match="unknown noise model 'loud'"):
        with_noise(SimConfig(), "loud")


def test_few_vehicles_share_their_calibration_across_trips() -> None:
    scene = simulate_scene(5, with_noise(SimConfig(n_trips=10), HELD_OUT_NOISE))
    by_vehicle: dict[str, set[str]] = {}
    for trip, cal in zip(scene.trips, scene.params["trip_calibrations"], strict=True):
        by_vehicle.setdefault(trip.vehicle_id, set()).add(json.dumps(cal))
    assert 1 < len(by_vehicle) <= 3
    assert all(len(cals) == 1 for cals in by_vehicle.values())


def test_mixture_draws_training_models_per_scene_never_the_held_out_one() -> None:
    config = with_noise(SimConfig(n_trips=1), MIXTURE)
    drawn = {simulate_scene(seed, config).params["noise"] for seed in range(24)}
    assert drawn == set(TRAINING_NOISE)
    assert HELD_OUT_NOISE not in TRAINING_NOISE


def test_irregular_vertex_spacing() -> None:
    def step_spread(jitter: float) -> float:
        errors = dataclasses.replace(EXACT, vertex_spacing_jitter=jitter, vertex_spacing_m=(2.0, 2.0))
        scene = simulate_scene(3, SimConfig(n_trips=3, errors=errors, families=("straight",)))
        spreads = []
        for trip in scene.trips:
            for e in trip.elements:
                steps = np.linalg.norm(np.diff(e.points, axis=0), axis=1)[:-1]  # the last step is a remainder
                if e.cls is LANE and len(steps) >= 5:
                    spreads.append(steps.std() / steps.mean())
        assert spreads
        return float(np.mean(spreads))

    assert step_spread(0.0) < 0.02
    assert step_spread(0.6) > 0.15


def _largest_offset(errors: ErrorConfig) -> float:
    """How far any perceived divider point inside the tile lies from the true dividers."""
    scene = simulate_scene(3, SimConfig(n_trips=4, errors=errors, families=("straight",)))
    truth = shapely.union_all([LineString(e.points) for e in scene.ground_truth if e.cls is LANE])
    return max(
        truth.distance(shapely.Point(p))
        for t in scene.trips
        for e in t.elements
        if e.cls is LANE
        for p in e.points
        if (np.abs(p) < 28).all()
    )


def test_range_scale_error_moves_dividers_off_the_route() -> None:
    # Exact perception puts every point on the truth; a 5 % scale error on distances from
    # the vehicle moves a divider a few metres aside by a tenth of a metre or more.
    assert _largest_offset(EXACT) < 0.05
    assert _largest_offset(dataclasses.replace(EXACT, range_scale_sigma=0.05)) > 0.1


def test_false_parallel_lines_lie_three_to_four_metres_from_a_divider() -> None:
    errors = dataclasses.replace(EXACT, fp_parallel_per_trip=4.0)
    scene = simulate_scene(3, SimConfig(n_trips=4, errors=errors, families=("straight",)))
    truth = shapely.union_all([LineString(e.points) for e in scene.ground_truth if e.cls is LANE])
    distances = [
        np.mean([truth.distance(shapely.Point(p)) for p in e.points])
        for t in scene.trips
        for e in t.elements
        if e.cls is LANE
    ]
    ghosts = [d for d in distances if d > 0.05]
    assert ghosts
    # a copy 3-4 m aside of a divider lies at most 4 m from the dividers (nearer where
    # it falls between two of them)
    assert max(ghosts) <= 4.0 + 1e-6


def test_the_commands_offer_every_model_and_training_refuses_the_held_out_one() -> None:
    from egcvmap_stream.cli import build_parser

    parser = build_parser()
    for name in NOISE_CHOICES:
        assert parser.parse_args(["simulate", "--out", "x", "--noise", name]).noise == name
    for name in (*TRAINING_NOISE, MIXTURE):
        assert parser.parse_args(["train", "--out", "x", "--noise", name]).noise == name
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--out", "x", "--noise", HELD_OUT_NOISE])
    with pytest.raises(ValueError, match="held out"):
        training_noise(HELD_OUT_NOISE)
