"""Sensor models: motor encoders, attitude sensor, pressure transducers (pure, seeded).

- Motor speed: a motor-side incremental encoder with ``ENCODER_COUNTS`` counts/rev,
  read by the M/T method (count the edges in the window and divide the angle they span
  by the time between the first and the last edge, timed with a 1 µs clock), so the
  resolution is fine at walking speed where a plain count per 1 ms (0.77 rad/s per count)
  would be useless. Plus optional white noise.
- Attitude: heading, yaw rate, pitch, roll sampled at 200 Hz with white noise (the
  heading wrapped to (−π, π] as a real sensor reports it); the yaw rate (gyro) carries a
  constant bias if the scenario sets one (``[sensors] yaw_rate_bias_radps``).
- Load pressures: sampled at 100 Hz, 0.01 MPa resolution, small white noise.
"""

from __future__ import annotations

import math
import random
from typing import NamedTuple

from wecs_service.angles import wrap_angle

#: Encoder counts per motor revolution (DESIGN §4).
ENCODER_COUNTS = 4096
#: Edge-timer resolution of the M/T method, s.
TIMER_RESOLUTION_S = 1e-6
#: Shortest M/T window, s; the window stretches to include at least one edge.
MT_MIN_WINDOW_S = 2e-3
#: With no edge for this long the speed reads 0, s.
MT_TIMEOUT_S = 0.05
#: Yaw-rate noise (gyro), rad/s.
YAW_RATE_NOISE = 1e-3
#: Pitch/roll noise, rad.
TILT_NOISE = 5e-4
#: Pressure noise, Pa.
PRESSURE_NOISE = 0.02e6

_COUNT = 2.0 * math.pi / ENCODER_COUNTS


class EncoderMT:
    """Speed from one incremental encoder by the M/T method (rad/s)."""

    def __init__(self) -> None:
        self._count: int | None = None
        self._edges: list[tuple[float, int]] = []  # (edge time, count after it)
        self.speed = 0.0

    def sample(self, t_prev: float, theta_prev: float, t: float, theta: float) -> float:
        """Feed the true angle at the end of a sample period; return the measured speed.

        Edge times inside the period are interpolated linearly in the true angle and
        rounded to the timer resolution.
        """
        count = math.floor(theta / _COUNT)
        if self._count is None:
            self._count = count
            self._edges = [(t, count)]
            return 0.0
        edges = self._edges
        if count != self._count:
            step = 1 if count > self._count else -1
            offset = 0 if step > 0 else 1  # a downward edge at c is the top of count c
            dtheta = theta - theta_prev
            span = t - t_prev
            for c in range(self._count + step, count + step, step):
                frac = ((c + offset) * _COUNT - theta_prev) / dtheta if dtheta != 0.0 else 1.0
                frac = 0.0 if frac < 0.0 else (1.0 if frac > 1.0 else frac)
                te = t_prev + frac * span
                te = round(te / TIMER_RESOLUTION_S) * TIMER_RESOLUTION_S
                edges.append((te, c))
            self._count = count
        last_t, last_c = edges[-1]
        if t - last_t > MT_TIMEOUT_S:
            self._edges = [edges[-1]]
            self.speed = 0.0
            return 0.0
        # oldest edge that still leaves a window of at least MT_MIN_WINDOW_S
        while len(edges) > 2 and last_t - edges[1][0] >= MT_MIN_WINDOW_S:
            del edges[0]
        first_t, first_c = edges[0]
        if last_t > first_t and last_c != first_c:
            self.speed = (last_c - first_c) * _COUNT / (last_t - first_t)
        return self.speed


class AttitudeReading(NamedTuple):
    """One attitude sample (a NamedTuple: built 200 times per simulated second)."""

    heading: float  #: rad, wrapped to (−π, π]
    yaw_rate: float  #: rad/s
    pitch: float  #: rad
    roll: float  #: rad


class SensorSuite:
    """All sensors of one vehicle, with their own seeded noise."""

    def __init__(self, seed: int, speed_noise: float = 0.0, heading_noise: float = 0.0,
                 yaw_rate_bias: float = 0.0) -> None:
        """Noise standard deviations in rad/s (speeds) and rad (heading); ``yaw_rate_bias``:
        the gyro's constant bias, rad/s, added to every yaw-rate sample."""
        self._rng = random.Random(seed)
        self.speed_noise = speed_noise
        self.heading_noise = heading_noise
        self.yaw_rate_bias = yaw_rate_bias
        self.encoders = (EncoderMT(), EncoderMT())

    def motor_speeds(
        self, t_prev: float, theta_prev: tuple[float, float], t: float,
        theta: tuple[float, float],
    ) -> tuple[float, float]:
        """Measured (left, right) motor speed, rad/s."""
        left, right = self.encoders
        w_l = left.sample(t_prev, theta_prev[0], t, theta[0])
        w_r = right.sample(t_prev, theta_prev[1], t, theta[1])
        if self.speed_noise > 0.0:  # drawn left first, then right
            w_l += self._rng.gauss(0.0, self.speed_noise)
            w_r += self._rng.gauss(0.0, self.speed_noise)
        return w_l, w_r

    def attitude(self, heading: float, yaw_rate: float, pitch: float,
                 roll: float) -> AttitudeReading:
        g = self._rng.gauss
        h = heading + (g(0.0, self.heading_noise) if self.heading_noise > 0.0 else 0.0)
        h = wrap_angle(h)
        return AttitudeReading(
            heading=h,
            yaw_rate=yaw_rate + g(0.0, YAW_RATE_NOISE) + self.yaw_rate_bias,
            pitch=pitch + g(0.0, TILT_NOISE),
            roll=roll + g(0.0, TILT_NOISE),
        )

    def pressures(self, p_left: float, p_right: float) -> tuple[float, float]:
        """Measured load pressures, MPa (0.01 MPa resolution)."""
        g = self._rng.gauss
        return (
            round((p_left + g(0.0, PRESSURE_NOISE)) / 1e4) / 100.0,
            round((p_right + g(0.0, PRESSURE_NOISE)) / 1e4) / 100.0,
        )
