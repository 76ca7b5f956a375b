"""The M/T speed measurement of the motor encoders, compiled (numba), over M channels.

One kernel, :func:`encoder_kernel`, serves one robot (:class:`vehicle_sim.sensors.
EncoderMT`, one channel, and :class:`vehicle_sim.sensors.SensorSuite`, the two motors)
and the batch (``wecs_experiments.batch_loop``, 2·N channels), so both measure with the
same arithmetic.

The M/T method (docs/model.md, Sensors): count the encoder edges in a window and divide
the angle they span, (c_last − c_first)·2π/``ENCODER_COUNTS``, by the time between the
first and the last edge, timed with a ``TIMER_RESOLUTION_S`` clock. Edge times inside a
sample period are interpolated linearly in the true angle and rounded to the timer
(half to even, as Python's ``round``); the window is the shortest run of edges that
still spans ``MT_MIN_WINDOW_S``; with no edge for ``MT_TIMEOUT_S`` the speed reads 0.

Channel j's edge list is ``ring_t/ring_c[j, (first .. n_edges − 1) % cap]`` (absolute
edge numbers ``first`` ≤ e < ``n_edges``, ``cap`` a power of two). A channel that crosses
more than :data:`MAX_COUNTS_PER_PERIOD` counts in one period, or sees a non-finite angle,
is dead: it reads NaN from then on (a diverged run).

These functions read nothing from other files, so numba's on-disk cache (``cache=True``,
keyed on the file that holds a function) stays valid; the batch kernels that call them
are dropped from the cache when this file changes (``wecs_experiments.kernel_cache``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Encoder counts per motor revolution (docs/model.md, Parameters).
ENCODER_COUNTS = 4096
#: Edge-timer resolution of the M/T method, s.
TIMER_RESOLUTION_S = 1e-6
#: Shortest M/T window, s; the window stretches to include at least one edge.
MT_MIN_WINDOW_S = 2e-3
#: With no edge for this long the speed reads 0, s.
MT_TIMEOUT_S = 0.05
#: Initial ring capacity of the edge list (edges per channel; 64 edges hold 2 ms at
#: ~50 rad/s, so the ring never grows at walking speeds).
EDGE_CAPACITY = 64
#: Most counts a channel may cross in one period (≈ 390 rad/s at 1 ms, 20× the speed the
#: metrics call unstable); a channel beyond it, or with a non-finite angle, is dead.
MAX_COUNTS_PER_PERIOD = 256

#: One encoder count, rad.
COUNT_RAD = 2.0 * math.pi / ENCODER_COUNTS


class EncoderArrays(NamedTuple):
    """The edge rings and counters of M channels (see the module docstring)."""

    ring_t: Array  #: edge times, s (M, cap)
    ring_c: IntArray  #: edge counts (M, cap)
    n_edges: IntArray  #: edges so far (absolute numbers) (M,)
    first: IntArray  #: the oldest edge of the window (M,)
    last_count: IntArray  #: the last count read (M,)
    speed: Array  #: the last speed, rad/s (M,)
    dead: NDArray[np.bool_]  #: channels that read NaN for good (M,)
    started: IntArray  #: (1,): 0 before the first sample


def encoder_arrays(channels: int, capacity: int = EDGE_CAPACITY) -> EncoderArrays:
    """Fresh arrays of ``channels`` channels with rings of ``capacity`` (a power of two)."""
    if capacity <= 0 or capacity & (capacity - 1):
        raise ValueError(f"capacity must be a power of two, got {capacity}")
    return EncoderArrays(np.zeros((channels, capacity)),
                         np.zeros((channels, capacity), dtype=np.int64),
                         np.zeros(channels, dtype=np.int64), np.zeros(channels, dtype=np.int64),
                         np.zeros(channels, dtype=np.int64), np.zeros(channels),
                         np.zeros(channels, dtype=np.bool_), np.zeros(1, dtype=np.int64))


def grow(e: EncoderArrays, need: int) -> EncoderArrays:
    """The same channels with every live edge re-laid into rings of at least ``need``
    slots (the capacity doubled until it fits)."""
    old = e.ring_t.shape[1]
    cap = old
    while cap < need:
        cap *= 2
    m = e.ring_t.shape[0]
    rt = np.zeros((m, cap))
    rc = np.zeros((m, cap), dtype=np.int64)
    for j in range(m):
        idx = np.arange(e.first[j], e.n_edges[j])
        rt[j, idx % cap] = e.ring_t[j, idx % old]
        rc[j, idx % cap] = e.ring_c[j, idx % old]
    return e._replace(ring_t=rt, ring_c=rc)


@njit(cache=True, nogil=True)
def encoder_need(e: EncoderArrays, theta: Array) -> int:
    """Ring slots the next :func:`encoder_kernel` call at the angles theta (M,) needs at
    most (live + new edges of the fullest channel)."""
    if e.started[0] == 0:
        return 1
    most = 0
    for j in range(theta.shape[0]):
        m = abs(np.floor(theta[j] / COUNT_RAD) - e.last_count[j])  # NaN: not ≤
        if m <= MAX_COUNTS_PER_PERIOD:
            most = max(most, e.n_edges[j] - e.first[j] + int(m))
    return most


@njit(cache=True, nogil=True)
def encoder_kernel(e: EncoderArrays, t_prev: float, theta_prev: Array, t: float,
                   theta: Array) -> int:
    """One sample of every channel: the true angles theta_prev at t_prev and theta (M,)
    at t (rad, s); the speeds (rad/s) into ``e.speed``. Returns 0, or, when a ring is
    too small for the new edges, the slots needed (:func:`grow`, then call again;
    nothing changed)."""
    need = encoder_need(e, theta)
    if need > e.ring_t.shape[1]:
        return need
    ring_t, ring_c, n_edges, first = e.ring_t, e.ring_c, e.n_edges, e.first
    count = e.last_count
    speed, dead = e.speed, e.dead
    started = e.started[0] != 0
    e.started[0] = 1
    mask = ring_t.shape[1] - 1  # the capacity is a power of two
    for j in range(theta.shape[0]):
        raw = np.floor(theta[j] / COUNT_RAD)  # a float: NaN and ±inf stay what they are
        if not started:
            if not math.isfinite(raw):
                dead[j] = True
        elif not abs(raw - count[j]) <= MAX_COUNTS_PER_PERIOD:  # NaN: not ≤
            dead[j] = True
        if dead[j]:
            raw = float(count[j]) if started else 0.0
        cnt = int(raw)
        if not started:  # the first sample: its count, no edge yet, speed 0
            # (the count is where the angle is, not an edge: timing the first real edge
            # from this sample read one count over a fraction of a period, e.g. −6.8 rad/s
            # for a motor settling back across the boundary it starts on)
            count[j] = cnt
            n_edges[j] = 0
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
                frac = ((c + offset) * COUNT_RAD - theta_prev[j]) / dtheta \
                    if dtheta != 0.0 else 1.0
                frac = 0.0 if frac < 0.0 else (1.0 if frac > 1.0 else frac)
                te = t_prev + frac * span
                te = np.rint(te / TIMER_RESOLUTION_S) * TIMER_RESOLUTION_S
                ring_t[j, ne & mask] = te
                ring_c[j, ne & mask] = c
                ne += 1
            n_edges[j] = ne
            count[j] = cnt
        if ne == 0:  # no edge since the first sample: standstill
            speed[j] = math.nan if dead[j] else 0.0
            continue
        last_t = ring_t[j, (ne - 1) & mask]
        last_c = ring_c[j, (ne - 1) & mask]
        if t - last_t > MT_TIMEOUT_S:  # no edge for too long: standstill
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
            speed[j] = (last_c - first_c) * COUNT_RAD / (last_t - first_t)
        if dead[j]:
            speed[j] = math.nan
    return 0


def load() -> None:
    """Compile (or load from numba's cache) the kernel for the types every caller passes,
    so the first sample of a run does not pay for it."""
    e = encoder_arrays(1)
    encoder_kernel(e, 0.0, np.zeros(1), 0.0, np.zeros(1))
