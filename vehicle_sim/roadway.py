"""Roadway and load disturbances (pure, seeded, deterministic).

The coal roadway is uneven: each track runs over its own band-limited random height
profile h_i(s) (s = distance the track has walked, m). The slope dh/ds under a track
adds a grade force (W/2)·dh/ds against it, which reaches the motor through the reducer
as a load torque — so the disturbance scales with weight and depends on where the
machine is, not on the clock, as a real floor does. The same profiles give the chassis
pitch and roll seen by the attitude sensor.

On top of the floor: a step load torque at the motor shaft on one or both sides, and a
change of the track slip at a given time (``DisturbanceSpec``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vehicle_sim.plant_kernel import PROFILE_STEP_M, profile_lookup
from wecs_service.scenario import DisturbanceSpec

__all__ = ["PROFILE_STEP_M", "PROFILE_LENGTH_M", "Roadway", "band_limited_profiles",
           "profiles", "slip_factor", "step_load_torque"]

#: Length of the stored profiles, m (beyond it they repeat).
PROFILE_LENGTH_M = 400.0
#: Samples of a profile.
PROFILE_SAMPLES = int(PROFILE_LENGTH_M / PROFILE_STEP_M)
#: Band of the unevenness: wavelengths from 0.3 m to 4 m (track-pitch to bump scale).
WAVELENGTH_MIN_M = 0.3
WAVELENGTH_MAX_M = 4.0
#: RMS slope of the built-in rough roadway (roughness = 1), rad.
SLOPE_RMS = 0.02


def profiles(roughness: float, seeds: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Height (m) and slope profiles of the left and right track lanes of each seed,
    float64 (len(seeds), 2, PROFILE_SAMPLES) each: each seed's generator draws the left
    then the right lane's white noise; the band shaping runs on all rows at once (row by
    row the same arithmetic, so a roadway is the same alone or in a batch)."""
    n = PROFILE_SAMPLES
    white = np.empty((2 * len(seeds), n))
    for j, seed in enumerate(seeds):
        rng = np.random.default_rng(seed)
        rng.standard_normal(out=white[2 * j])
        rng.standard_normal(out=white[2 * j + 1])
    height = SLOPE_RMS * roughness * band_limited_profiles(white, PROFILE_STEP_M)
    slope = np.gradient(height, PROFILE_STEP_M, axis=-1)
    return height.reshape(len(seeds), 2, n), slope.reshape(len(seeds), 2, n)


def band_limited_profiles(white: np.ndarray, step: float) -> np.ndarray:
    """Height profiles (zero mean, unit-RMS slope in the roadway band) from white noise.

    ``white`` (..., n): one profile per row of standard normal draws; the transform runs
    along the last axis, row by row the same arithmetic as for a single profile (so a
    batch of rows gives each row's profile exactly).
    """
    n = white.shape[-1]
    spectrum = np.fft.rfft(white, axis=-1)
    k, lo, hi = _band(n, step)
    spectrum[..., :lo] = 0.0
    spectrum[..., hi:] = 0.0
    # shape the spectrum so that slopes (not heights) are flat in the band
    spectrum[..., lo:hi] /= 2.0 * math.pi * k[lo:hi]
    height = np.fft.irfft(spectrum, n, axis=-1)
    slope = np.gradient(height, step, axis=-1)
    rms = np.sqrt(np.mean(slope**2, axis=-1, keepdims=True))
    return np.asarray(height / rms, dtype=float)


def _band(n: int, step: float) -> tuple[np.ndarray, int, int]:
    """Spatial frequencies of an n-sample rfft (cycles/m) and the roadway band as the
    index range [lo, hi) (the frequencies increase, so the band is one run)."""
    k = np.fft.rfftfreq(n, d=step)  # cycles per metre
    inside = np.flatnonzero((k >= 1.0 / WAVELENGTH_MAX_M) & (k <= 1.0 / WAVELENGTH_MIN_M))
    return k, int(inside[0]), int(inside[-1]) + 1


@dataclass
class Roadway:
    """Seeded roadway: height profiles of the left and right track lanes.

    ``height(side, s)`` in m and ``slope(side, s)`` (dimensionless) at track distance s;
    ``heights``, ``slopes``: the profiles (2, PROFILE_SAMPLES), one numpy buffer each
    (it goes back to the system with the vehicle), for the plant kernel's lookups
    (:func:`vehicle_sim.plant_kernel.profile_value`, the one lookup of the single plant
    and the batch).
    """

    roughness: float
    seed: int
    heights: np.ndarray = field(init=False, repr=False)
    slopes: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        height, slope = profiles(self.roughness, [self.seed])
        self.heights, self.slopes = height[0], slope[0]

    def height(self, side: int, s: float) -> float:
        """Floor height under track ``side`` (0 left, 1 right) at distance s, m."""
        out: float = profile_lookup(self.heights, side, s)
        return out

    def slope(self, side: int, s: float) -> float:
        """Floor slope dh/ds under track ``side`` at distance s (rise per run)."""
        out: float = profile_lookup(self.slopes, side, s)
        return out


def step_load_torque(spec: DisturbanceSpec, t: float) -> tuple[float, float]:
    """Extra load torque at the left and right motor shafts at time t, N·m."""
    if spec.load_torque_Nm == 0.0 or t < spec.load_time_s:
        return 0.0, 0.0
    left = spec.load_torque_Nm if spec.load_side in ("left", "both") else 0.0
    right = spec.load_torque_Nm if spec.load_side in ("right", "both") else 0.0
    return left, right


def slip_factor(spec: DisturbanceSpec, t: float) -> float:
    """Factor on the track slip parameters at time t (1 before the slip change)."""
    if spec.slip_change_time_s is None or t < spec.slip_change_time_s:
        return 1.0
    return spec.slip_change_scale
