"""Sensor models: motor encoders, attitude sensor, pressure transducers (pure, seeded).

- Motor speed: a motor-side incremental encoder with ``ENCODER_COUNTS`` counts/rev,
  read by the M/T method (count the edges in the window and divide the angle they span
  by the time between the first and the last edge, timed with a 1 µs clock), so the
  resolution is fine at walking speed where a plain count per 1 ms (0.77 rad/s per count)
  would be useless. Plus optional white noise. The method is one compiled kernel over
  channels (:mod:`vehicle_sim.encoder_kernel`); :class:`EncoderMT` is its one-channel
  wrapper and the batch runs it on every robot's two channels.
- Attitude: heading, yaw rate, pitch, roll sampled at 200 Hz with white noise (the
  heading wrapped to (−π, π] as a real sensor reports it); the yaw rate (gyro) carries a
  constant bias if the scenario sets one (``[sensors] yaw_rate_bias_radps``).
- Load pressures: sampled at 100 Hz, 0.01 MPa resolution, small white noise.

Noise (docs/model.md, Sensors): every robot draws from its own ``numpy.random.Generator``
per sensor group — motor speeds, attitude, pressures —, the three spawned from
``numpy.random.SeedSequence(seed)`` (:func:`noise_generators`), each sample taking a fixed
number of standard normals (:data:`GROUP_DRAWS`) in a fixed order. The draws are taken in
blocks (:class:`NoiseStreams`); a Generator's ``standard_normal`` gives the same sequence
however it is split into blocks, so one robot (:class:`SensorSuite`) and a column of the
batch (``wecs_experiments.batch``) read the same numbers whatever their block sizes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from vehicle_sim import encoder_kernel as ek
from vehicle_sim.encoder_kernel import (
    ENCODER_COUNTS,
    MT_MIN_WINDOW_S,
    MT_TIMEOUT_S,
    TIMER_RESOLUTION_S,
    EncoderArrays,
)
from wecs_service.angles import wrap_angle

__all__ = ["ENCODER_COUNTS", "MT_MIN_WINDOW_S", "MT_TIMEOUT_S", "TIMER_RESOLUTION_S"]

Array = NDArray[np.float64]

#: Yaw-rate noise (gyro), rad/s.
YAW_RATE_NOISE = 1e-3
#: Pitch/roll noise, rad.
TILT_NOISE = 5e-4
#: Pressure noise, Pa.
PRESSURE_NOISE = 0.02e6

#: The sensor groups, each with its own noise Generator (index into ``SeedSequence.spawn``).
SPEED, ATTITUDE, PRESSURE = range(3)
#: Standard normals per sample of each group, in this order: motor speeds (left, right),
#: attitude (heading, yaw rate, pitch, roll), pressures (left, right). A sample takes its
#: draws whether or not its noise is on (heading noise 0: the heading draw is unused),
#: except the motor speeds, which draw nothing when their noise is off.
GROUP_DRAWS = (2, 4, 2)
#: Samples per block a single robot draws at once (any size gives the same numbers).
SUITE_BLOCK = 256


def noise_generators(seed: int) -> tuple[np.random.Generator, ...]:
    """The noise Generators of one robot's sensor groups (``SPEED``, ``ATTITUDE``,
    ``PRESSURE``), spawned from ``SeedSequence(seed)`` (seed ≥ 0)."""
    return tuple(np.random.Generator(np.random.PCG64(s))
                 for s in np.random.SeedSequence(seed).spawn(len(GROUP_DRAWS)))


class NoiseStreams:
    """The sensor-noise standard normals of R robots, one Generator per robot and group."""

    def __init__(self, seeds: Sequence[int]) -> None:
        self._gens = [noise_generators(s) for s in seeds]

    def draw(self, group: int, samples: int) -> Array:
        """The next ``samples`` samples of ``group`` of every robot: standard normals
        (R, samples, ``GROUP_DRAWS[group]``)."""
        out = np.empty((len(self._gens), samples, GROUP_DRAWS[group]))
        for j, gens in enumerate(self._gens):
            gens[group].standard_normal(out=out[j])
        return out


def _compiled(kernel: Any, *args: Any) -> Callable[..., Any]:
    """The machine code of numba ``kernel`` for the types of ``args``, called directly
    (no typing and overload selection per call; as ``wecs_service.control.observer``)."""
    kernel(*args)  # compiled, or loaded from numba's cache, for these types
    return kernel.overloads[tuple(numba.typeof(a) for a in args)].entry_point


class EncoderBank:
    """M/T speed measurement on M channels (rad/s): :func:`~vehicle_sim.encoder_kernel.
    encoder_kernel` on arrays it owns, the edge rings grown when a sample needs it."""

    def __init__(self, channels: int, capacity: int = ek.EDGE_CAPACITY) -> None:
        self.arrays: EncoderArrays = ek.encoder_arrays(channels, capacity)
        probe = ek.encoder_arrays(channels, capacity)
        self._kernel = _compiled(ek.encoder_kernel, probe, 0.0, probe.speed, 0.0,
                                 probe.speed)

    @property
    def cap(self) -> int:
        """Ring slots per channel now."""
        return int(self.arrays.ring_t.shape[1])

    @property
    def speed(self) -> Array:
        """The last speeds (M,), rad/s (the kernel's array: read, don't keep)."""
        return self.arrays.speed

    def grow(self, need: int) -> None:
        """Rings of at least ``need`` slots (the live edges kept)."""
        self.arrays = ek.grow(self.arrays, need)

    def sample(self, t_prev: float, theta_prev: Array, t: float, theta: Array) -> Array:
        """Feed the true angles (M,) at t_prev and t (rad, s); the speeds (M,), rad/s
        (:attr:`speed`)."""
        need = self._kernel(self.arrays, t_prev, theta_prev, t, theta)
        if need:
            self.grow(need)
            self._kernel(self.arrays, t_prev, theta_prev, t, theta)
        return self.arrays.speed


class EncoderMT:
    """Speed from one incremental encoder by the M/T method (rad/s): the one-channel
    :class:`EncoderBank`."""

    def __init__(self) -> None:
        self._bank = EncoderBank(1)
        self._prev = np.zeros(1)
        self._now = np.zeros(1)

    @property
    def speed(self) -> float:
        """The last measured speed, rad/s."""
        return float(self._bank.speed[0])

    def sample(self, t_prev: float, theta_prev: float, t: float, theta: float) -> float:
        """Feed the true angle (rad) at the start and the end of a sample period (s);
        return the measured speed."""
        self._prev[0] = theta_prev
        self._now[0] = theta
        return float(self._bank.sample(t_prev, self._prev, t, self._now)[0])


class AttitudeReading(NamedTuple):
    """One attitude sample (a NamedTuple: built 200 times per simulated second)."""

    heading: float  #: rad, wrapped to (−π, π]
    yaw_rate: float  #: rad/s
    pitch: float  #: rad
    roll: float  #: rad


class SensorSuite:
    """All sensors of one vehicle, with their own seeded noise (:class:`NoiseStreams`)."""

    def __init__(self, seed: int, speed_noise: float = 0.0, heading_noise: float = 0.0,
                 yaw_rate_bias: float = 0.0) -> None:
        """Noise standard deviations in rad/s (speeds) and rad (heading); ``yaw_rate_bias``:
        the gyro's constant bias, rad/s, added to every yaw-rate sample."""
        self._noise = NoiseStreams([seed])
        self._blocks: list[list[list[float]]] = [[] for _ in GROUP_DRAWS]
        self._next = [0] * len(GROUP_DRAWS)
        self.speed_noise = speed_noise
        self.heading_noise = heading_noise
        self.yaw_rate_bias = yaw_rate_bias
        self.encoders = EncoderBank(2)
        self._prev = np.zeros(2)
        self._now = np.zeros(2)

    def _draws(self, group: int) -> list[float]:
        """The standard normals of the next sample of ``group``."""
        i = self._next[group]
        block = self._blocks[group]
        if i == len(block):
            block = self._blocks[group] = self._noise.draw(group, SUITE_BLOCK)[0].tolist()
            i = 0
        self._next[group] = i + 1
        return block[i]

    def motor_speeds(
        self, t_prev: float, theta_prev: tuple[float, float], t: float,
        theta: tuple[float, float],
    ) -> tuple[float, float]:
        """Measured (left, right) motor speed, rad/s, from the true angles (rad) at the
        start and the end of the sample period (s)."""
        prev, now = self._prev, self._now
        prev[0], prev[1] = theta_prev
        now[0], now[1] = theta
        speed = self.encoders.sample(t_prev, prev, t, now)
        w_l, w_r = float(speed[0]), float(speed[1])
        if self.speed_noise > 0.0:
            z = self._draws(SPEED)
            w_l += z[0] * self.speed_noise
            w_r += z[1] * self.speed_noise
        return w_l, w_r

    def attitude(self, heading: float, yaw_rate: float, pitch: float,
                 roll: float) -> AttitudeReading:
        """Measured attitude from the true one (rad, rad/s)."""
        z = self._draws(ATTITUDE)
        h = heading + z[0] * self.heading_noise if self.heading_noise > 0.0 else heading
        return AttitudeReading(
            heading=wrap_angle(h),
            yaw_rate=yaw_rate + z[1] * YAW_RATE_NOISE + self.yaw_rate_bias,
            pitch=pitch + z[2] * TILT_NOISE,
            roll=roll + z[3] * TILT_NOISE,
        )

    def pressures(self, p_left: float, p_right: float) -> tuple[float, float]:
        """Measured load pressures, MPa (0.01 MPa resolution), from the true ones, Pa."""
        z = self._draws(PRESSURE)
        return (
            round((p_left + z[0] * PRESSURE_NOISE) / 1e4) / 100.0,
            round((p_right + z[1] * PRESSURE_NOISE) / 1e4) / 100.0,
        )
