"""The opt-in arterial layout family."""

from __future__ import annotations

import numpy as np

from egcvmap_stream.domain import ElementClass
from egcvmap_stream.sim import ALL_FAMILIES, LAYOUT_FAMILIES, SimConfig, simulate_scene


def test_arterial_is_opt_in_so_existing_scenes_keep_their_family() -> None:
    assert "arterial" in ALL_FAMILIES and "arterial" not in LAYOUT_FAMILIES
    assert SimConfig().families == LAYOUT_FAMILIES


def test_arterials_have_many_dividers_and_two_to_three_lanes_each_way() -> None:
    for seed in range(900_000, 900_008):
        scene = simulate_scene(seed, SimConfig(n_trips=1, families=("arterial",)))
        main = scene.params["roads"][0]
        assert 2 <= max(main["lanes_fwd"], main["lanes_bwd"]) <= 3
        assert 3.0 <= main["lane_width_m"] <= 3.6
        dividers = [e for e in scene.ground_truth if e.cls is ElementClass.LANE_DIVIDER]
        assert len(dividers) >= 4
        for e in scene.ground_truth:
            assert (np.abs(e.points) <= 30.0 + 1e-9).all()
