"""Seeded, deterministic simulation of road scenes, crowdsourced trips and map changes.

Pure: no I/O, no global random state; every draw comes from ``numpy`` generators seeded
from the arguments. Single-tile scenes (``simulate_scene``) are in tile-local metres;
districts (``simulate_district``) are geo-referenced multi-tile areas with a timeline.
"""

from egcvmap_stream.sim.changes import MapChange
from egcvmap_stream.sim.config import (
    ALL_FAMILIES,
    CHANGE_KINDS,
    LAYOUT_FAMILIES,
    ChangeConfig,
    ConditionEffect,
    ConditionEffects,
    DistrictConfig,
    ErrorConfig,
    Fleet,
    FovConfig,
    LayoutConfig,
    SimConfig,
)
from egcvmap_stream.sim.district import District, simulate_district
from egcvmap_stream.sim.scene import SimScene, scene_name, simulate_scene, simulate_scenes

__all__ = [
    "ALL_FAMILIES",
    "CHANGE_KINDS",
    "LAYOUT_FAMILIES",
    "ChangeConfig",
    "ConditionEffect",
    "ConditionEffects",
    "District",
    "DistrictConfig",
    "ErrorConfig",
    "Fleet",
    "FovConfig",
    "LayoutConfig",
    "MapChange",
    "SimConfig",
    "SimScene",
    "scene_name",
    "simulate_district",
    "simulate_scene",
    "simulate_scenes",
]
