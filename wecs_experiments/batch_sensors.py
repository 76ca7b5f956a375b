"""The sensors of ``vehicle_sim.sensors`` / ``vehicle.py``, vectorised over N robots.

- :class:`GaussStreams`: each robot's ``random.Random(seed)`` ``gauss`` sequence, drawn in
  blocks. The Mersenne Twister state is copied from ``random.Random(seed)`` into numpy's
  ``MT19937``, so the same 32-bit words come out; ``random()`` and the Box–Muller pair of
  ``random.gauss`` are then evaluated on arrays. Departure: ``np.log``/``np.sqrt``/
  ``np.cos``/``np.sin`` may differ from libm in the last bit, so a value may differ from
  ``gauss`` by ~1e-16 relative (never in the sequence or the pairing).
- :func:`draw_schedule`: where each draw of a block of ticks goes, in the order the
  scalar :class:`vehicle_sim.vehicle.Vehicle` makes them (speeds every tick, attitude
  every 5th — heading, yaw rate, pitch, roll —, pressures every 10th).
- :class:`BatchEncoder`: the M/T method of :class:`vehicle_sim.sensors.EncoderMT` on M
  channels, exactly (same edge interpolation, 1 µs rounding, window and timeout rules).
  The edge list is a ring buffer per channel that grows when a channel's window would
  not fit (never at walking speeds: 64 edges hold 2 ms at ~50 rad/s).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vehicle_sim.sensors import (
    ENCODER_COUNTS,
    MT_MIN_WINDOW_S,
    MT_TIMEOUT_S,
    TIMER_RESOLUTION_S,
)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

_COUNT = 2.0 * math.pi / ENCODER_COUNTS
_TWOPI = 2.0 * math.pi
#: Initial ring capacity of the encoder's edge list (edges per channel).
EDGE_CAPACITY = 64
#: Most counts a channel may cross in one period (≈ 390 rad/s at 1 ms, 20× the speed the
#: metrics call unstable); a channel beyond it, or with a non-finite angle, is dead: it
#: reads NaN from then on (where the scalar code would raise or stall on a diverged run).
MAX_COUNTS_PER_PERIOD = 256


class GaussStreams:
    """Standard normal draws z of ``random.Random(seed).gauss`` for many seeds.

    ``gauss(mu, sigma)`` returns ``mu + z*sigma``; :meth:`draw` returns the z, (R, count).
    """

    def __init__(self, seeds: list[int]) -> None:
        self._gens = []
        for seed in seeds:
            _, internal, _ = random.Random(seed).getstate()
            gen = np.random.MT19937()
            gen.state = {"bit_generator": "MT19937",
                         "state": {"key": np.asarray(internal[:624], dtype=np.uint32),
                                   "pos": int(internal[624])}}
            self._gens.append(gen)
        self._left = np.zeros((len(seeds), 0))

    def draw(self, count: int) -> Array:
        """The next ``count`` draws of every stream, (R, count)."""
        need = count - self._left.shape[1]
        if need > 0:
            pairs = (need + 1) // 2
            raw = np.stack([g.random_raw(4 * pairs) for g in self._gens]).reshape(-1, pairs, 4)
            raw = raw.astype(np.float64)
            a = np.floor(raw / 32.0)  # >> 5
            b = np.floor(raw / 64.0)  # >> 6
            r1 = (a[..., 0] * 67108864.0 + b[..., 1]) * (1.0 / 9007199254740992.0)
            r2 = (a[..., 2] * 67108864.0 + b[..., 3]) * (1.0 / 9007199254740992.0)
            x2pi = r1 * _TWOPI
            g2rad = np.sqrt(-2.0 * np.log(1.0 - r2))
            z = np.empty((len(self._gens), pairs, 2))
            z[..., 0] = np.cos(x2pi) * g2rad
            z[..., 1] = np.sin(x2pi) * g2rad
            self._left = np.concatenate((self._left, z.reshape(len(self._gens), -1)), axis=1)
        out, self._left = self._left[:, :count], self._left[:, count:]
        return out


@dataclass(frozen=True)
class DrawSchedule:
    """Column of every draw in a block of ticks (−1: no draw because the noise is 0)."""

    count: int  #: draws per block
    speed: IntArray  #: (B, 2) left/right motor-speed noise per tick
    attitude_ticks: IntArray  #: block-relative ticks (0-based) with an attitude sample
    attitude: IntArray  #: (B/5, 2) heading and yaw-rate noise
    pressure_ticks: IntArray  #: block-relative ticks with a pressure sample
    pressure: IntArray  #: (B/10, 2) left/right pressure noise


def draw_schedule(first_tick: int, n_ticks: int, speed_noise: bool, heading_noise: bool,
                  attitude_every: int = 5, pressure_every: int = 10) -> DrawSchedule:
    """The draws of ticks ``first_tick .. first_tick + n_ticks − 1`` (ticks count from 1,
    one per control period, as ``Vehicle._tick``), in ``Vehicle.step`` order."""
    col = 0
    speed = np.full((n_ticks, 2), -1, dtype=np.int64)
    att_ticks, att, pres_ticks, pres = [], [], [], []
    for i in range(n_ticks):
        tick = first_tick + i
        if speed_noise:
            speed[i] = (col, col + 1)
            col += 2
        if tick % attitude_every == 0:
            heading = -1
            if heading_noise:
                heading = col
                col += 1
            att_ticks.append(i)
            att.append((heading, col))  # yaw rate; pitch and roll follow, unused
            col += 3
        if tick % pressure_every == 0:
            pres_ticks.append(i)
            pres.append((col, col + 1))
            col += 2
    return DrawSchedule(col, speed, np.asarray(att_ticks, dtype=np.int64),
                        np.asarray(att, dtype=np.int64).reshape(-1, 2),
                        np.asarray(pres_ticks, dtype=np.int64),
                        np.asarray(pres, dtype=np.int64).reshape(-1, 2))


class BatchEncoder:
    """M/T speed measurement on M channels (rad/s), as ``EncoderMT`` on each.

    Channel j's edge list is ``ring_t/ring_c[j, (first .. n_edges − 1) % cap]`` (absolute
    edge numbers ``first`` ≤ e < ``n_edges``): the scalar list is ``edges[first:]``.
    """

    def __init__(self, channels: int, capacity: int = EDGE_CAPACITY) -> None:
        if capacity <= 0 or capacity & (capacity - 1):
            raise ValueError(f"capacity must be a power of two, got {capacity}")
        self.m = channels
        self.cap = capacity
        self.ring_t = np.zeros((channels, capacity))
        self.ring_c = np.zeros((channels, capacity), dtype=np.int64)
        self.n_edges = np.zeros(channels, dtype=np.int64)
        self.first = np.zeros(channels, dtype=np.int64)
        self.count = np.zeros(channels, dtype=np.int64)
        self.speed = np.zeros(channels)
        self.dead = np.zeros(channels, dtype=bool)
        self._base = np.arange(channels, dtype=np.int64) * capacity
        self._started = False

    def _grow(self, need: int) -> None:
        """Re-lay every channel's live edges into a ring of at least ``need`` slots."""
        cap = self.cap
        while cap < need:
            cap *= 2
        rt = np.zeros((self.m, cap))
        rc = np.zeros((self.m, cap), dtype=np.int64)
        rows = np.arange(self.m)
        for off in range(int((self.n_edges - self.first).max())):
            e = self.first + off
            ok = e < self.n_edges
            dst, src = (e % cap)[ok], (e % self.cap)[ok]
            rt[rows[ok], dst] = self.ring_t[rows[ok], src]
            rc[rows[ok], dst] = self.ring_c[rows[ok], src]
        self.ring_t, self.ring_c, self.cap = rt, rc, cap
        self._base = np.arange(self.m, dtype=np.int64) * cap

    def _flat(self, e: IntArray) -> IntArray:
        """Flat ring index of absolute edge numbers e (…, M)."""
        out: IntArray = self._base + (e & (self.cap - 1))  # cap is a power of two
        return out

    def sample(self, t_prev: float, theta_prev: Array, t: float, theta: Array) -> Array:
        """Feed the true angles (M,) at the end of a period; return the speeds (M,)."""
        with np.errstate(divide="ignore", invalid="ignore"):
            return self._sample(t_prev, theta_prev, t, theta)

    def _sample(self, t_prev: float, theta_prev: Array, t: float, theta: Array) -> Array:
        raw = np.floor(theta / _COUNT)
        if not self._started:
            self.dead |= ~np.isfinite(raw)
            raw[self.dead] = 0.0
        else:
            self.dead |= ~(np.abs(raw - self.count) <= MAX_COUNTS_PER_PERIOD)
        if self.dead.any():
            raw = np.where(self.dead, self.count, raw)
        count = raw.astype(np.int64)
        if not self._started:
            self._started = True
            self.count = count
            self.ring_t[:, 0] = t
            self.ring_c[:, 0] = count
            self.n_edges[:] = 1
            return np.where(self.dead, np.nan, 0.0)
        rt = self.ring_t.reshape(-1)
        rc = self.ring_c.reshape(-1)
        m = count - self.count
        n_step = np.abs(m)
        most = int(n_step.max())
        if most > 0:
            live = int((self.n_edges - self.first).max())
            if live + most > self.cap:
                self._grow(live + most)
                rt, rc = self.ring_t.reshape(-1), self.ring_c.reshape(-1)
            # the edges crossed in this period, all at once: (most, M); the entries of a
            # channel past its own crossings land behind its list (never read)
            j = np.arange(1, most + 1, dtype=np.int64)[:, None]
            step = np.sign(m)
            c = self.count + step * j
            edge_angle = (c + (step < 0)) * _COUNT
            frac = (edge_angle - theta_prev) / (theta - theta_prev)
            te = t_prev + np.clip(frac, 0.0, 1.0) * (t - t_prev)
            te = np.rint(te / TIMER_RESOLUTION_S) * TIMER_RESOLUTION_S
            idx = self._flat(self.n_edges + (j - 1))
            rt[idx] = te
            rc[idx] = c
            self.n_edges += n_step
            self.count = count
        last = self._flat(self.n_edges - 1)
        last_t = rt[last]
        last_c = rc[last]
        timeout = t - last_t > MT_TIMEOUT_S
        if timeout.any():
            self.first = np.where(timeout, self.n_edges - 1, self.first)
        # drop the oldest edge while the next one still leaves a window >= MT_MIN_WINDOW_S
        # (both conditions only become false further on, so the pops are a prefix)
        tries = max(most, 1) + 2
        while True:
            jj = np.arange(1, tries + 1, dtype=np.int64)[:, None]
            cand = self.first + jj
            ok = (self.n_edges - cand + 1 > 2) & (last_t - rt[self._flat(cand)] >= MT_MIN_WINDOW_S)
            pops = ok.sum(axis=0)
            self.first += pops
            if int(pops.max()) < tries:
                break
        f = self._flat(self.first)
        first_t = rt[f]
        first_c = rc[f]
        upd = (last_t > first_t) & (last_c != first_c)
        speed = np.where(upd, (last_c - first_c) * _COUNT / (last_t - first_t), self.speed)
        speed[timeout] = 0.0
        speed[self.dead] = np.nan
        self.speed = speed
        return speed
