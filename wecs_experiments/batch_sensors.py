"""The sensors of ``vehicle_sim.sensors`` / ``vehicle.py``, vectorised over N robots.

- :class:`GaussStreams`: each robot's ``random.Random(seed)`` ``gauss`` sequence, drawn in
  blocks. The Mersenne Twister state is copied from ``random.Random(seed)`` and advanced
  by a compiled copy of CPython's generator; ``random()`` and the Box–Muller pair of
  ``random.gauss`` use the same libm ``log``/``sqrt``/``cos``/``sin``, so the values are
  the scalar code's.
- :func:`draw_schedule`: where each draw of a block of ticks goes, in the order the
  scalar :class:`vehicle_sim.vehicle.Vehicle` makes them (speeds every tick, attitude
  every 5th — heading, yaw rate, pitch, roll —, pressures every 10th).
- :class:`BatchEncoder`: the M/T method of :class:`vehicle_sim.sensors.EncoderMT` on M
  channels (compiled, channel by channel), exactly (same edge interpolation, 1 µs
  rounding, window and timeout rules). The edge list is a ring buffer per channel that
  grows when a channel's window would not fit (never at walking speeds: 64 edges hold
  2 ms at ~50 rad/s).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from vehicle_sim.sensors import (
    ENCODER_COUNTS,
    MT_MIN_WINDOW_S,
    MT_TIMEOUT_S,
    TIMER_RESOLUTION_S,
)
from wecs_experiments.kernel_cache import refresh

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


@njit(cache=True, inline="always")
def _twist(mt: IntArray) -> None:
    """The Mersenne Twister's state update (MT19937, as CPython's ``_randommodule.c``:
    the three index ranges written out, no modulo)."""
    for kk in range(624):
        nxt = kk + 1 if kk < 623 else 0
        far = kk + 397 if kk < 227 else kk - 227
        y = (mt[kk] & 0x80000000) | (mt[nxt] & 0x7FFFFFFF)
        v = mt[far] ^ (y >> 1)
        if y & 1:
            v ^= 0x9908B0DF
        mt[kk] = v


@njit(cache=True, inline="always")
def _genrand(mt: IntArray, pos: IntArray, j: int) -> int:
    """Next 32-bit word of stream j (``genrand_uint32``); state words held in int64."""
    p = pos[j]
    if p >= 624:
        _twist(mt[j])
        p = 0
    y = mt[j, p]
    pos[j] = p + 1
    y ^= y >> 11
    y ^= (y << 7) & 0x9D2C5680
    y ^= (y << 15) & 0xEFC60000
    y ^= y >> 18
    return y


@njit(cache=True, inline="always")
def _random(mt: IntArray, pos: IntArray, j: int) -> float:
    """``random.random()``: 53 bits from two words, (a·2²⁶ + b)/2⁵³."""
    a = _genrand(mt, pos, j) >> 5
    b = _genrand(mt, pos, j) >> 6
    return (a * 67108864.0 + b) * (1.0 / 9007199254740992.0)


@njit(cache=True, nogil=True)
def _gauss_kernel(mt: IntArray, pos: IntArray, has_next: NDArray[np.bool_], nxt: Array,
                  out: Array) -> None:
    """``random.gauss(0, 1)`` (Box–Muller pairs, the second one kept) ``out.shape[1]``
    times for every stream."""
    for j in range(out.shape[0]):
        for i in range(out.shape[1]):
            if has_next[j]:
                has_next[j] = False
                out[j, i] = nxt[j]
                continue
            x2pi = _random(mt, pos, j) * _TWOPI
            g2rad = math.sqrt(-2.0 * math.log(1.0 - _random(mt, pos, j)))
            out[j, i] = math.cos(x2pi) * g2rad
            nxt[j] = math.sin(x2pi) * g2rad
            has_next[j] = True


class GaussStreams:
    """Standard normal draws z of ``random.Random(seed).gauss`` for many seeds.

    ``gauss(mu, sigma)`` returns ``mu + z*sigma``; :meth:`draw` returns the z, (R, count).
    Each stream's Mersenne Twister state is copied from ``random.Random(seed)`` and run
    by a compiled copy of CPython's generator, ``random()`` and ``gauss`` (same libm
    ``log``/``sqrt``/``cos``/``sin``), so the values are those of the scalar code.
    """

    def __init__(self, seeds: list[int]) -> None:
        self._mt = np.empty((len(seeds), 624), dtype=np.int64)
        self._pos = np.empty(len(seeds), dtype=np.int64)
        for j, seed in enumerate(seeds):
            _, internal, gauss_next = random.Random(seed).getstate()
            self._mt[j] = internal[:624]
            self._pos[j] = internal[624]
        self._has_next = np.zeros(len(seeds), dtype=np.bool_)
        self._next = np.zeros(len(seeds))

    def draw(self, count: int) -> Array:
        """The next ``count`` draws of every stream, (R, count)."""
        out = np.empty((self._mt.shape[0], count))
        _gauss_kernel(self._mt, self._pos, self._has_next, self._next, out)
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


class EncoderArrays(NamedTuple):
    """The edge rings and counters of :class:`BatchEncoder` (M channels)."""

    ring_t: Array  #: edge times, s (M, cap)
    ring_c: IntArray  #: edge counts (M, cap)
    n_edges: IntArray  #: edges so far (absolute numbers)
    first: IntArray  #: the oldest edge of the window
    last_count: IntArray  #: the last count read
    speed: Array  #: the last speed, rad/s
    dead: NDArray[np.bool_]  #: channels that read NaN for good
    started: IntArray  #: (1,): 0 before the first sample


@njit(cache=True, nogil=True)
def encoder_need(e: EncoderArrays, theta: Array) -> int:
    """Ring slots the next :func:`encoder_kernel` call needs at most (live + new edges)."""
    most = 0
    if e.started[0] == 0:
        return 1
    for j in range(theta.shape[0]):
        raw = math.floor(theta[j] / _COUNT)
        m = abs(raw - e.last_count[j])
        if m <= MAX_COUNTS_PER_PERIOD:
            most = max(most, e.n_edges[j] - e.first[j] + int(m))
    return most


@njit(cache=True, nogil=True)
def encoder_kernel(e: EncoderArrays, t_prev: float, theta_prev: Array, t: float,
                   theta: Array) -> None:
    """``EncoderMT.sample`` on every channel (the edge list ``ring[first:n_edges]``) at
    the true angles theta (M,), rad, at t; the speeds into ``e.speed``."""
    ring_t, ring_c, n_edges, first = e.ring_t, e.ring_c, e.n_edges, e.first
    count = e.last_count
    speed, dead = e.speed, e.dead
    started = e.started[0] != 0
    e.started[0] = 1
    cap = ring_t.shape[1]
    mask = cap - 1  # cap is a power of two
    for j in range(theta.shape[0]):
        raw = math.floor(theta[j] / _COUNT)
        if not started:
            if not math.isfinite(raw):
                dead[j] = True
        elif not abs(raw - count[j]) <= MAX_COUNTS_PER_PERIOD:
            dead[j] = True
        if dead[j]:
            raw = float(count[j]) if started else 0.0
        cnt = int(raw)
        if not started:
            count[j] = cnt
            ring_t[j, 0] = t
            ring_c[j, 0] = cnt
            n_edges[j] = 1
            first[j] = 0
            speed[j] = math.nan if dead[j] else 0.0
            continue
        ne = n_edges[j]
        if cnt != count[j]:
            step = 1 if cnt > count[j] else -1
            offset = 0 if step > 0 else 1  # a downward edge at c is the top of count c
            dtheta = theta[j] - theta_prev[j]
            span = t - t_prev
            for c in range(count[j] + step, cnt + step, step):
                frac = ((c + offset) * _COUNT - theta_prev[j]) / dtheta if dtheta != 0.0 \
                    else 1.0
                frac = 0.0 if frac < 0.0 else (1.0 if frac > 1.0 else frac)
                te = t_prev + frac * span
                te = np.rint(te / TIMER_RESOLUTION_S) * TIMER_RESOLUTION_S
                ring_t[j, ne & mask] = te
                ring_c[j, ne & mask] = c
                ne += 1
            n_edges[j] = ne
            count[j] = cnt
        last_t = ring_t[j, (ne - 1) & mask]
        last_c = ring_c[j, (ne - 1) & mask]
        if t - last_t > MT_TIMEOUT_S:
            first[j] = ne - 1
            speed[j] = math.nan if dead[j] else 0.0
            continue
        # the oldest edge that still leaves a window of at least MT_MIN_WINDOW_S
        f = first[j]
        while ne - f > 2 and last_t - ring_t[j, (f + 1) & mask] >= MT_MIN_WINDOW_S:
            f += 1
        first[j] = f
        first_t = ring_t[j, f & mask]
        first_c = ring_c[j, f & mask]
        if last_t > first_t and last_c != first_c:
            speed[j] = (last_c - first_c) * _COUNT / (last_t - first_t)
        if dead[j]:
            speed[j] = math.nan


class BatchEncoder:
    """M/T speed measurement on M channels (rad/s), as ``EncoderMT`` on each (compiled).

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
        self.started = np.zeros(1, dtype=np.int64)

    @property
    def arrays(self) -> EncoderArrays:
        """The arrays the kernels work on (new ones after a :meth:`grow`)."""
        return EncoderArrays(self.ring_t, self.ring_c, self.n_edges, self.first, self.count,
                             self.speed, self.dead, self.started)

    def grow(self, need: int) -> None:
        """Re-lay every channel's live edges into a ring of at least ``need`` slots."""
        cap = self.cap
        while cap < need:
            cap *= 2
        rt = np.zeros((self.m, cap))
        rc = np.zeros((self.m, cap), dtype=np.int64)
        for j in range(self.m):
            e = np.arange(self.first[j], self.n_edges[j])
            rt[j, e % cap] = self.ring_t[j, e % self.cap]
            rc[j, e % cap] = self.ring_c[j, e % self.cap]
        self.ring_t, self.ring_c, self.cap = rt, rc, cap

    def sample(self, t_prev: float, theta_prev: Array, t: float, theta: Array) -> Array:
        """Feed the true angles (M,) at the end of a period; return the speeds (M,)."""
        theta = np.ascontiguousarray(theta, dtype=float)
        need = encoder_need(self.arrays, theta)
        if need > self.cap:
            self.grow(need)
        encoder_kernel(self.arrays, t_prev, np.ascontiguousarray(theta_prev, dtype=float), t,
                       theta)
        return self.speed.copy()


refresh(__name__)
