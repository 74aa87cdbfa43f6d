"""Perception-noise models: named sets of error, field-of-view and fleet settings.

A fleet's perception differs from one supplier to the next, so no fuser should be built
for one noise model. Each model here overrides some of :class:`ErrorConfig`,
:class:`FovConfig` and the fleet size on top of a scene configuration; ``standard`` is
the simulator's own model and overrides nothing. ``mixture`` draws one of the
training models per scene (docs/SIMULATOR.md describes each one).

``few-vehicles`` is held out: it never enters the mixture, and no parameter of any fuser
is chosen on it, so its figures show how a method does on noise it never met.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from egcvmap_stream.sim.config import SimConfig

STANDARD = "standard"
MIXTURE = "mixture"
HELD_OUT_NOISE = "few-vehicles"


@dataclass(frozen=True, slots=True)
class NoiseModel:
    """Overrides of ``ErrorConfig`` and ``FovConfig`` fields, and the fleet's vehicle count
    (``None``: every crowdsourced trip another vehicle)."""

    summary: str
    errors: tuple[tuple[str, object], ...] = ()
    fov: tuple[tuple[str, object], ...] = ()
    n_vehicles: int | None = None


NOISE_MODELS: dict[str, NoiseModel] = {
    STANDARD: NoiseModel("the simulator's own model: fragmented lines, GNSS bias, calibration, clutter"),
    "whole-line": NoiseModel(
        "whole lines with irregular vertices, constant pose offsets with rare bad fixes, drift, "
        "mirrored calibration, range-scale error, false parallel lines 3-4 m off, fading ends",
        errors=(
            ("fragments_per_100m", 0.2),
            ("vertex_spacing_m", (1.0, 3.0)),
            ("vertex_spacing_jitter", 0.6),
            ("gnss_sigma_m", 0.3),
            ("gross_pose_error_prob", 0.04),
            ("gross_pose_error_m", (0.8, 1.3)),
            ("gnss_drift_m", 0.25),
            ("gnss_drift_wavelength_m", (30.0, 100.0)),
            ("calib_lateral_sigma_m", 0.35),
            ("calib_longitudinal_sigma_m", 0.35),
            ("calib_yaw_sigma_deg", 0.3),
            ("calib_outlier_prob", 0.0),
            ("range_scale_sigma", 0.015),
            ("fp_parallel_per_trip", 1.0),
            ("fp_parallel_offset_m", (3.0, 4.0)),
            ("truncation_min_m", 0.5),
            ("truncation_max_m", 3.0),
        ),
        fov=(("ahead_m", 30.0), ("behind_m", 30.0)),
    ),
    "fragmented": NoiseModel(
        "short range (12 m ahead, 6 behind, 8 aside), lines cut every few metres, "
        "jittery vertices, more phantom paint",
        errors=(
            ("fragments_per_100m", 6.0),
            ("fragment_gap_m", (0.5, 3.0)),
            ("min_piece_m", 1.0),
            ("truncation_max_m", 1.5),
            ("noise_white_sigma_m", 0.06),
            ("fp_dividers_per_trip", 1.5),
        ),
        fov=(("ahead_m", 12.0), ("behind_m", 6.0), ("side_m", 8.0)),
    ),
    HELD_OUT_NOISE: NoiseModel(
        "three vehicles share the trips, each with a strong calibration error "
        "(0.5 m lateral, 0.8 m longitudinal, 0.8 deg yaw) that repeats on all its trips",
        errors=(
            ("calib_lateral_sigma_m", 0.5),
            ("calib_longitudinal_sigma_m", 0.8),
            ("calib_yaw_sigma_deg", 0.8),
            ("calib_outlier_prob", 0.0),
            ("vehicle_quality_sigma", 0.5),
        ),
        n_vehicles=3,
    ),
}

#: The models the mixture draws from (every model but the held-out one).
TRAINING_NOISE: tuple[str, ...] = tuple(n for n in NOISE_MODELS if n != HELD_OUT_NOISE)
#: What ``--noise`` accepts.
NOISE_CHOICES: tuple[str, ...] = (*NOISE_MODELS, MIXTURE)


def with_noise(config: SimConfig, name: str) -> SimConfig:
    """``config`` with noise model ``name``'s overrides applied (``mixture``: drawn per scene)."""
    if name == MIXTURE:
        return replace(config, noise=MIXTURE)
    if name not in NOISE_MODELS:
        raise ValueError(f"unknown noise model {name!r}; choose one of {', '.join(NOISE_CHOICES)}")
    model = NOISE_MODELS[name]
    return replace(
        config,
        noise=name,
        errors=replace(config.errors, **dict(model.errors)),  # type: ignore[arg-type]
        fov=replace(config.fov, **dict(model.fov)),  # type: ignore[arg-type]
        n_vehicles=model.n_vehicles if model.n_vehicles is not None else config.n_vehicles,
    )


def resolve_mixture(config: SimConfig, rng: np.random.Generator) -> SimConfig:
    """A mixture configuration turned into one drawn training model (others unchanged)."""
    if config.noise != MIXTURE:
        return config
    return with_noise(config, TRAINING_NOISE[int(rng.integers(len(TRAINING_NOISE)))])
