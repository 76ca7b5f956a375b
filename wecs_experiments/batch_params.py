"""Per-robot inputs of the batch plant: true parameters and roadway slopes (numpy).

:class:`RobotParams` holds, per robot, the constants :class:`vehicle_sim.plant.Plant`
derives from its ``PlantParams`` (:func:`plant_constants`: the scalar ``scaled`` and the
scalar ``_precompute`` arithmetic, so they are bit-identical). :class:`BatchRoadway` holds each
robot's roadway slope, made exactly as ``vehicle_sim.roadway.Roadway`` makes it, but only
over the distance a run can cover: N = 1000 robots × 2 tracks × the full 40,000-sample
profile would be 640 MB in float64; a 25 s run needs ≈ 16 m forward + 1 m back, 1,700
samples, ≈ 27 MB for 1000 robots. A lookup outside the window falls back to the full
profile (regenerated and cached for that robot), so results stay exact.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from vehicle_sim import roadway as rw
from vehicle_sim.params import PlantParams
from vehicle_sim.plant import ORIFICE_LINEAR_DP
from wecs_experiments.kernel_cache import refresh
from wecs_service.machine import track_normal_loads, track_rolling_resistances
from wecs_service.scenario import DisturbanceSpec, PlantScales, SensorSpec

Array = NDArray[np.float64]

#: Bound on a track's speed used to size the stored roadway window, m/s. The valves pass
#: at most 1.5 × the rated flow (supply + relief pressure across the land), ≈ 0.53 m/s.
TRACK_SPEED_BOUND_MPS = 0.6
#: Extra distance stored beyond that bound, forward and backward, m.
WINDOW_MARGIN_M = 1.0
#: Robots whose roadway profiles are shaped in one batch of FFTs (2 rows each; 32 robots
#: ≈ 20 MB of temporaries).
PROFILE_CHUNK = 32
_PROFILE_STEP_M = rw.PROFILE_STEP_M


#: Columns of the per-robot constant table (:func:`plant_constants`), each the named
#: attribute ``vehicle_sim.plant.Plant._precompute`` derives from the robot's parameters.
(K_WV2, K_VALVE_DAMP, K_SUPPLY, K_RATED_FLOW, K_LINEAR_ROOT, K_HG, K_DM, K_LEAK, K_BM,
 K_MINV_A, K_MINV_B, K_K, K_LOAD_PER_FORCE, K_WEIGHT, K_HALF_W, K_ROLL_L, K_EPS, K_TWO_EPS,
 K_ICR_SPACING, K_GAUGE, K_MU_MAX, K_MASS, K_LENGTH, K_HALF_L, K_SLIP_PER_TRACTION,
 K_ICR_EXPANSION, K_FULL_SCALE, K_INV_EPS, K_INV_ICR_SPACING, K_INV_GAUGE, K_INV_HALF_L,
 K_STEER_ARG, K_STEER_MOMENT, K_ROLL_R, K_LOAD_L, K_LOAD_R, K_TAN_CROSS,
 K_YAW_RATE_BIAS) = range(38)
N_CONSTANTS = 38


def plant_constants(p: PlantParams, world: DisturbanceSpec | None = None,
                    sensors: SensorSpec | None = None) -> Array:
    """The constants of ``Plant._precompute`` for the parameters p, as one float64 vector
    (columns ``K_*``), with the scalar code's own arithmetic (bit-identical).

    ``world``: the scenario's floor (cross slope and resistance asymmetry, docs/model.md
    "Cross slope"; the normal loads and rolling resistances come from the same
    ``wecs_service.machine`` functions as the single plant's); ``sensors``: the gyro bias
    (``K_YAW_RATE_BIAS``, rad/s). None: a level, even floor and no bias.

    This vector is all a compiled per-robot right-hand side needs
    (:func:`wecs_experiments.batch_plant.rhs`); ``vehicle_sim.plant.Plant`` could hand the
    same vector to the same kernel.
    """
    k = p.track_per_motor
    eta = p.reducer_efficiency
    spacing = p.icr_spacing
    a_d = p.mass / 4.0 + p.yaw_inertia / (spacing * p.track_gauge)
    a_o = p.mass / 4.0 - p.yaw_inertia / (spacing * p.track_gauge)
    m11 = p.motor_inertia + k * k / eta * a_d
    m12 = k * k / eta * a_o
    det = m11 * m11 - m12 * m12
    w = p.weight
    theta = world.cross_slope_rad if world is not None else 0.0
    asym = world.resistance_asymmetry if world is not None else 0.0
    n_l, n_r = track_normal_loads(p, theta)
    roll_l, roll_r = track_rolling_resistances(p, theta, asym)
    w_n = n_l + n_r  # W cos θ (= W on a level floor)
    out = np.empty(N_CONSTANTS)
    out[K_WV2] = p.valve_natural_freq * p.valve_natural_freq
    out[K_VALVE_DAMP] = 2.0 * p.valve_damping * p.valve_natural_freq
    out[K_SUPPLY] = p.supply_pressure
    out[K_RATED_FLOW] = p.rated_flow
    out[K_LINEAR_ROOT] = math.sqrt(ORIFICE_LINEAR_DP * p.supply_pressure)
    out[K_HG] = p.hydraulic_gain
    out[K_DM] = p.motor_displacement
    out[K_LEAK] = p.leakage
    out[K_BM] = p.viscous_damping
    out[K_MINV_A] = m11 / det
    out[K_MINV_B] = -m12 / det
    out[K_K] = k
    out[K_LOAD_PER_FORCE] = k / eta
    out[K_WEIGHT] = w_n
    out[K_HALF_W] = 0.5 * w
    out[K_ROLL_L] = roll_l
    out[K_ROLL_R] = roll_r
    out[K_LOAD_L] = n_l
    out[K_LOAD_R] = n_r
    out[K_TAN_CROSS] = math.tan(theta)
    out[K_YAW_RATE_BIAS] = sensors.yaw_rate_bias_radps if sensors is not None else 0.0
    out[K_EPS] = p.smoothing_speed
    out[K_TWO_EPS] = 2.0 * p.smoothing_speed
    out[K_ICR_SPACING] = spacing
    out[K_GAUGE] = p.track_gauge
    out[K_MU_MAX] = p.lateral_coeff_max
    out[K_MASS] = p.mass
    out[K_LENGTH] = p.contact_length
    out[K_HALF_L] = 0.5 * p.contact_length
    out[K_SLIP_PER_TRACTION] = p.slip_per_traction
    out[K_ICR_EXPANSION] = p.icr_expansion
    out[K_FULL_SCALE] = p.command_full_scale_v
    # the divisions by constants of _track_motion, as multiplications by the inverse
    out[K_INV_EPS] = 1.0 / p.smoothing_speed
    out[K_INV_ICR_SPACING] = 1.0 / spacing
    out[K_INV_GAUGE] = 1.0 / p.track_gauge
    out[K_INV_HALF_L] = 1.0 / (0.5 * p.contact_length)
    out[K_STEER_ARG] = p.track_gauge / (2.0 * p.smoothing_speed)
    out[K_STEER_MOMENT] = w_n * p.contact_length / 4.0
    return out


@dataclass(frozen=True)
class RobotParams:
    """Per-robot constants of the true plant: row i is :func:`plant_constants` of robot
    i's ``nominal.scaled(scales[i])``, shape (N, N_CONSTANTS) (SI units)."""

    table: Array

    @classmethod
    def from_scales(cls, nominal: PlantParams, scales: Sequence[PlantScales],
                    world: DisturbanceSpec | None = None,
                    sensors: SensorSpec | None = None) -> RobotParams:
        """Constants of every robot, computed with the scalar code's own ``scaled``, on
        the scenario's floor ``world`` and with its gyro bias (:func:`plant_constants`)."""
        table = np.empty((len(scales), N_CONSTANTS))
        for i, sc in enumerate(scales):
            table[i] = plant_constants(nominal.scaled(sc), world, sensors)
        return cls(table)


class BatchRoadway:
    """The roadway slope under each robot's tracks, from each robot's seed.

    Profiles are made exactly as ``vehicle_sim.roadway.Roadway`` makes them (same numpy
    generator, same draws), but only the slope over ``[-back_m, forward_m]`` of track
    distance is kept, float64, shape (N, 2, W). A lookup outside it falls back to the
    full profile (regenerated and cached for that robot).
    """

    def __init__(self, roughness: float, seeds: Sequence[int], forward_m: float,
                 back_m: float = WINDOW_MARGIN_M) -> None:
        self.roughness = roughness
        self.seeds = list(seeds)
        self.n = int(rw.PROFILE_LENGTH_M / rw.PROFILE_STEP_M)
        self.n_fwd = min(self.n - 2, math.ceil(forward_m / rw.PROFILE_STEP_M) + 2)
        self.n_back = min(self.n - self.n_fwd - 1, math.ceil(back_m / rw.PROFILE_STEP_M) + 1)
        width = self.n_fwd + 1 + self.n_back
        self.table = np.zeros((len(self.seeds), 2, width))
        self._full: dict[int, Array] = {}
        if roughness != 0.0:
            for r in range(0, len(self.seeds), PROFILE_CHUNK):
                full = self._slopes(self.seeds[r:r + PROFILE_CHUNK])
                rows = slice(r, r + full.shape[0])
                self.table[rows, :, : self.n_fwd + 1] = full[:, :, : self.n_fwd + 1]
                self.table[rows, :, self.n_fwd + 1:] = full[:, :, self.n - self.n_back:]

    def full_slopes(self, seed: int) -> Array:
        """Both slope profiles of one seed, (2, n), as ``Roadway`` computes them."""
        return self._slopes([seed])[0]

    def _slopes(self, seeds: Sequence[int]) -> Array:
        """Both slope profiles of each seed, (len(seeds), 2, n), as ``Roadway`` computes
        them: each seed's generator draws the left then the right lane's white noise, and
        the band shaping runs on all rows at once (row by row the same arithmetic)."""
        white = np.empty((2 * len(seeds), self.n))
        for j, seed in enumerate(seeds):
            rng = np.random.default_rng(seed)
            rng.standard_normal(out=white[2 * j])
            rng.standard_normal(out=white[2 * j + 1])
        scale = rw.SLOPE_RMS * self.roughness
        height = scale * rw.band_limited_profiles(white, rw.PROFILE_STEP_M)
        slopes: Array = np.gradient(height, rw.PROFILE_STEP_M, axis=-1)
        return slopes.reshape(len(seeds), 2, self.n)

    def slope(self, s: Array, robots: NDArray[np.int64] | None = None) -> Array:
        """Slope under the left (row 0) and right (row 1) track at distances s (2, N), m
        (:func:`window_slopes`, and the full profile where a track is outside the
        window)."""
        rows = np.arange(s.shape[1]) if robots is None else robots
        out = np.empty(s.shape)
        outside = np.empty(s.shape, dtype=np.bool_)
        window_slopes(self.table, rows, np.ascontiguousarray(s, dtype=float), self.n,
                      self.n_fwd, self.n_back, out, outside)
        for side, col in zip(*np.nonzero(outside), strict=True):
            out[side, col] = self._slow_slope(int(rows[col]), side, float(s[side, col]))
        return out

    def _slow_slope(self, r: int, side: int, s: float) -> float:
        """The scalar lookup on the full profile (outside the stored window)."""
        if self.roughness == 0.0:
            return 0.0
        full = self._full.get(r)
        if full is None:
            full = self._full[r] = self.full_slopes(self.seeds[r])
        n = self.n
        pos = (s / rw.PROFILE_STEP_M) % n
        i = int(pos)
        if i >= n:  # a hair below 0: the modulo rounds up to exactly n
            i, pos = 0, 0.0
        frac = pos - i
        j = i + 1 if i + 1 < n else 0
        return float(full[side, i] + frac * (full[side, j] - full[side, i]))


@njit(cache=True, nogil=True)
def window_slopes(road: Array, robot: NDArray[np.int64], dist: Array, n: int, n_fwd: int,
                  n_back: int, out: Array, outside: NDArray[np.bool_]) -> bool:
    """Slope under each track of every column (``vehicle_sim.roadway.Roadway.slope``)
    from the stored windows ``road`` (R, 2, W) of :class:`BatchRoadway`: ``out[side, j]``
    at track distance ``dist[side, j]`` (m) on robot ``robot[j]``'s profile of ``n``
    samples (periodic), 0.0 for a non-finite distance (a diverged robot has no roadway).
    ``outside[side, j]`` tells where the lookup needs a sample outside the window; there
    ``out`` is left to the caller (the full profile). Returns whether every lookup was in
    the window."""
    shift = n - n_fwd - 1 - n_back  # window slot = profile index − shift behind the start
    ok = True
    for j in range(dist.shape[1]):
        r = robot[j]
        for side in range(2):
            d = dist[side, j]
            outside[side, j] = False
            if not math.isfinite(d):
                out[side, j] = 0.0
                continue
            # Python's float modulo (fmod, then towards the divisor's sign), as Roadway
            pos = np.fmod(d / _PROFILE_STEP_M, float(n))
            if pos < 0.0:
                pos += n
            i = int(pos)
            if i >= n:  # a hair below 0: the modulo rounds up to exactly n
                i, pos = 0, 0.0
            frac = pos - i
            k = i + 1 if i + 1 < n else 0
            if not ((i <= n_fwd or i >= n - n_back) and (k <= n_fwd or k >= n - n_back)):
                outside[side, j] = True
                ok = False
                continue
            wi = i if i <= n_fwd else i - shift
            wk = k if k <= n_fwd else k - shift
            ti = road[r, side, wi]
            out[side, j] = ti + frac * (road[r, side, wk] - ti)
    return ok


def roadway_forward_m(duration_s: float) -> float:
    """Track distance a run of ``duration_s`` can cover (sizes the roadway window), m."""
    return TRACK_SPEED_BOUND_MPS * duration_s + WINDOW_MARGIN_M


def robot_params(scales: Sequence[PlantScales], nominal: PlantParams | None = None,
                 world: DisturbanceSpec | None = None,
                 sensors: SensorSpec | None = None) -> RobotParams:
    """Per-robot constants for ``scales`` (nominal: ``PlantParams()``) on the floor
    ``world`` with the gyro bias of ``sensors`` (None: level, even, no bias)."""
    return RobotParams.from_scales(nominal if nominal is not None else PlantParams(), scales,
                                   world, sensors)


refresh(__name__)
