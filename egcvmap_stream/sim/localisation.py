"""Localisation and calibration errors: what displaces everything a vehicle reports.

A vehicle's :class:`Calibration` (camera-to-vehicle offset and yaw, sensor quality) is the
same on all its trips, so it does not average out over one vehicle's trips. A trip's
:class:`PoseError` (GNSS bias drifting slowly along the route, heading error, rarely a
gross wrong fix) is drawn per trip; a location's own GNSS bias (urban canyon) is shared
by every trip there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from egcvmap_stream.domain import FloatArray
from egcvmap_stream.sim.config import ErrorConfig


@dataclass(frozen=True, slots=True)
class Calibration:
    """A vehicle's systematic errors: perception offset in its own frame (x ahead, y left),
    and its sensor quality ``noise_scale`` (multiplies its noise, false-positive rate and
    miss rate; 1 is a typical vehicle)."""

    lateral_m: float
    longitudinal_m: float
    yaw_rad: float
    noise_scale: float = 1.0


def draw_calibration(rng: np.random.Generator, errors: ErrorConfig) -> Calibration:
    scale = errors.calib_outlier_scale if rng.random() < errors.calib_outlier_prob else 1.0
    quality = float(np.clip(np.exp(rng.normal(0.0, errors.vehicle_quality_sigma)), 0.5, 2.5))
    return Calibration(
        float(rng.normal(0.0, errors.calib_lateral_sigma_m * scale)),
        float(rng.normal(0.0, errors.calib_longitudinal_sigma_m * scale)),
        math.radians(float(rng.normal(0.0, errors.calib_yaw_sigma_deg * scale))),
        quality,
    )


@dataclass(frozen=True, slots=True)
class PoseError:
    """One trip's localisation error: GNSS bias drifting slowly along the route, heading, and
    the scale of its perceived distances."""

    bias_m: tuple[float, float]
    heading_rad: float
    drift_m: tuple[float, float]
    wavelength_m: tuple[float, float]
    phase: tuple[float, float]
    range_scale: float = 1.0  # multiplies every perceived distance from the vehicle

    def offset_at(self, s_m: FloatArray) -> FloatArray:
        """``(N, 2)`` translation error at route arc lengths ``s_m``."""
        s = np.asarray(s_m, dtype=np.float64)[:, None]
        wave = np.sin(2 * math.pi * s / np.asarray(self.wavelength_m) + np.asarray(self.phase))
        return np.asarray(self.bias_m) + np.asarray(self.drift_m) * wave


def draw_pose_error(
    rng: np.random.Generator, errors: ErrorConfig, site_bias_m: tuple[float, float] = (0.0, 0.0)
) -> PoseError:
    """A trip's pose error; ``site_bias_m`` is the location's GNSS bias every trip there shares."""
    sx, sy = site_bias_m
    if rng.random() < errors.gross_pose_error_prob:  # a wrong GNSS fix, e.g. one lane over
        ang, size = float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(*errors.gross_pose_error_m))
        sx, sy = sx + size * math.cos(ang), sy + size * math.sin(ang)
    error = PoseError(
        (sx + float(rng.normal(0.0, errors.gnss_sigma_m)), sy + float(rng.normal(0.0, errors.gnss_sigma_m))),
        math.radians(float(rng.normal(0.0, errors.heading_sigma_deg))),
        (float(rng.normal(0.0, errors.gnss_drift_m)), float(rng.normal(0.0, errors.gnss_drift_m))),
        (
            float(rng.uniform(*errors.gnss_drift_wavelength_m)),
            float(rng.uniform(*errors.gnss_drift_wavelength_m)),
        ),
        (float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(0, 2 * math.pi))),
    )
    if errors.range_scale_sigma > 0.0:  # drawn last, so models without it keep their draws
        error = replace(error, range_scale=1.0 + float(rng.normal(0.0, errors.range_scale_sigma)))
    return error
