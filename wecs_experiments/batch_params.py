"""Per-robot inputs of the batch plant: true parameters, roadway slopes and heights (numpy).

:class:`RobotParams` holds, per robot, the constants of the one plant kernel
(:func:`vehicle_sim.plant_kernel.constants` of the robot's scaled parameters, as
:class:`vehicle_sim.plant.Plant` builds its own). :class:`BatchRoadway` holds each
robot's roadway slope (the grade load) and height (the roll the attitude sensor reads),
made by ``vehicle_sim.roadway.profiles`` as ``Roadway`` makes them, but only over the
distance a run can cover: N = 1000 robots × 2 tracks × the full 40,000-sample profile
would be 640 MB in float64 for each; a 25 s run needs ≈ 16 m forward + 1 m back, 1,700
samples, ≈ 27 MB each for 1000 robots. A lookup outside the window falls back to the full
profile (regenerated and cached for that robot), so results stay exact.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vehicle_sim import plant_kernel as pk
from vehicle_sim import roadway as rw
from vehicle_sim.params import PlantParams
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


@dataclass(frozen=True)
class RobotParams:
    """Per-robot constants of the true plant: row i is
    :func:`vehicle_sim.plant_kernel.constants` of robot i's ``nominal.scaled(scales[i])``,
    shape (N, N_CONSTANTS) (SI units)."""

    table: Array

    @classmethod
    def from_scales(cls, nominal: PlantParams, scales: Sequence[PlantScales],
                    world: DisturbanceSpec | None = None,
                    sensors: SensorSpec | None = None) -> RobotParams:
        """Constants of every robot, computed with the scalar code's own ``scaled``, on
        the scenario's floor ``world`` and with its gyro bias (``sensors``, None: none)."""
        bias = sensors.yaw_rate_bias_radps if sensors is not None else 0.0
        table = np.empty((len(scales), pk.N_CONSTANTS))
        for i, sc in enumerate(scales):
            table[i] = pk.constants(nominal.scaled(sc), world, bias)
        return cls(table)


class BatchRoadway:
    """The roadway slope and height under each robot's tracks, from each robot's seed.

    Profiles are made by ``vehicle_sim.roadway.profiles``, as ``Roadway`` makes them, but
    only the slope (``table``) and the height (``heights``) over ``[-back_m, forward_m]``
    of track distance are kept, float64, shape (N, 2, W) each. A lookup outside it falls
    back to the full profile (regenerated and cached for that robot).
    """

    def __init__(self, roughness: float, seeds: Sequence[int], forward_m: float,
                 back_m: float = WINDOW_MARGIN_M) -> None:
        self.roughness = roughness
        self.seeds = list(seeds)
        self.n = rw.PROFILE_SAMPLES
        self.n_fwd = min(self.n - 2, math.ceil(forward_m / rw.PROFILE_STEP_M) + 2)
        self.n_back = min(self.n - self.n_fwd - 1, math.ceil(back_m / rw.PROFILE_STEP_M) + 1)
        width = self.n_fwd + 1 + self.n_back
        self.table = np.zeros((len(self.seeds), 2, width))
        self.heights = np.zeros((len(self.seeds), 2, width))
        self._full: dict[int, tuple[Array, Array]] = {}
        if roughness != 0.0:
            for r in range(0, len(self.seeds), PROFILE_CHUNK):
                both = rw.profiles(roughness, self.seeds[r:r + PROFILE_CHUNK])
                for window, full in ((self.heights, both[0]), (self.table, both[1])):
                    rows = slice(r, r + full.shape[0])
                    window[rows, :, : self.n_fwd + 1] = full[:, :, : self.n_fwd + 1]
                    window[rows, :, self.n_fwd + 1:] = full[:, :, self.n - self.n_back:]

    def full_slopes(self, seed: int) -> Array:
        """Both slope profiles of one seed, (2, n), as ``Roadway`` computes them."""
        out: Array = rw.profiles(self.roughness, [seed])[1][0]
        return out

    def full_heights(self, seed: int) -> Array:
        """Both height profiles of one seed, (2, n), m, as ``Roadway`` computes them."""
        out: Array = rw.profiles(self.roughness, [seed])[0][0]
        return out

    def slope(self, s: Array, robots: NDArray[np.int64] | None = None) -> Array:
        """Slope under the left (row 0) and right (row 1) track at distances s (2, N), m
        (:func:`vehicle_sim.plant_kernel.window_slopes`, and the full profile where a
        track is outside the window)."""
        return self._lookup(1, s, robots)

    def height(self, s: Array, robots: NDArray[np.int64] | None = None) -> Array:
        """Floor height under the left (row 0) and right (row 1) track at distances s
        (2, N), m, as :meth:`slope` looks up the slope."""
        return self._lookup(0, s, robots)

    def _lookup(self, which: int, s: Array, robots: NDArray[np.int64] | None) -> Array:
        """Heights (which = 0) or slopes (1) at distances s (2, N) on robots' profiles."""
        rows = np.arange(s.shape[1]) if robots is None else robots
        out = np.empty(s.shape)
        outside = np.empty(s.shape, dtype=np.bool_)
        pk.window_slopes(self.table if which else self.heights, rows,
                         np.ascontiguousarray(s, dtype=float), self.n, self.n_fwd,
                         self.n_back, out, outside)
        for side, col in zip(*np.nonzero(outside), strict=True):
            out[side, col] = self._slow(which, int(rows[col]), side, float(s[side, col]))
        return out

    def _slow(self, which: int, r: int, side: int, s: float) -> float:
        """The scalar lookup on the full profile (outside the stored window)."""
        if self.roughness == 0.0:
            return 0.0
        full = self._full.get(r)
        if full is None:
            full = self._full[r] = rw.profiles(self.roughness, [self.seeds[r]])
        out: float = pk.profile_lookup(full[which][0], side, s)
        return out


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

