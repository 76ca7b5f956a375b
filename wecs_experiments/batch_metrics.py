"""The metrics of ``wecs_experiments.metrics``, accumulated online for N robots.

The definitions are those of :func:`wecs_experiments.metrics.compute_metrics` (errors from
the speed step on, settling of the 100 ms trailing mean of the walking speed in ±5 %,
stability over the whole run), evaluated sample by sample at the full control rate —
nothing is decimated, so the settling time is exact (same trailing window, same judged
samples, same "first judged sample after the last one outside"). Sums are accumulated in
time order where ``compute_metrics`` uses numpy's pairwise ``mean``, so the MAE/RMSE
values differ by rounding only (≲ 1e-12 relative; ``tests/test_batch.py`` checks it).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from wecs_experiments import metrics as mt
from wecs_experiments.kernel_cache import refresh

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The per-robot metric keys, in ``compute_metrics`` order.
METRIC_KEYS = (
    "settling_time_s",
    *(f"{kind}_{q}_{unit}" for q, unit in (("x", "mm"), ("y", "mm"), ("heading", "rad"),
                                            ("longitudinal", "mm"), ("lateral", "mm"))
      for kind in ("mae", "rmse", "max")),
    "rmse_speed_radps", "control_tv_per_s", "stable",
)
_ERRORS = (("x", 1e3), ("y", 1e3), ("heading", 1.0), ("longitudinal", 1e3), ("lateral", 1e3))


class StreamingMetrics:
    """Online ``compute_metrics`` for N robots sampled on the common time grid ``t``.

    Call :meth:`add` once per control period k with the robots' samples at t[k] and the
    reference at t[k]; :meth:`result` gives every metric as an array (N,).
    """

    def __init__(self, t: Array, step_time_s: float, n: int) -> None:
        self.t = t
        self.step_time = step_time_s
        self.n = n
        self.evaluated = t >= step_time_s
        if not self.evaluated.any():
            raise ValueError(f"no samples at or after step_time_s={step_time_s!r}")
        self.first_eval = int(np.argmax(self.evaluated))
        self.n_eval = int(self.evaluated.sum())
        # settling: the trailing window's first sample for every k (as metrics does)
        self.win_first = np.searchsorted(t, t - mt.SETTLING_WINDOW_S, side="right")
        span = int((np.arange(t.shape[0]) + 1 - self.win_first).max())
        self._ring = span + 2
        self.arrays = MetricsArrays(
            self.win_first.astype(np.int64), self.evaluated.copy(), self.first_eval,
            self._ring, np.zeros(n), np.zeros((self._ring, n)),
            np.full(n, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64),
            np.full(n, -1, dtype=np.int64), np.zeros((5, n)), np.zeros((5, n)),
            np.zeros((5, n)), np.zeros((4, n)), np.zeros(n), np.zeros(n), np.zeros((2, n)),
            np.zeros(n))

    def add(self, k: int, x: Array, y: Array, heading: Array, speed: Array, omega: Array,
            omega_ref: Array, u: Array, f_hat: Array, ref_x: float, ref_y: float,
            ref_heading: float, speed_ref: float) -> None:
        """Sample k: pose (m, m, rad), speed (m/s), ω and ω_ref (2, N) rad/s, u (2, N) V,
        f_hat (3, N), and the reference pose and speed at t[k] (the same for every
        column)."""
        add_kernel(self.arrays, k, RefSample(ref_x, ref_y, ref_heading, speed_ref,
                                             float(np.cos(ref_heading)),
                                             float(np.sin(ref_heading))),
                   np.zeros((4, 0)), x, y, heading, speed, omega, omega_ref, u, f_hat)

    def result(self) -> dict[str, Array]:
        """Every metric of ``compute_metrics`` per robot (``stable`` as 0/1 floats)."""
        out: dict[str, Array] = {}
        ma = self.arrays
        last_out, last_judged = ma.last_out, ma.last_judged
        never = (last_judged < 0) | (last_out == last_judged)
        settle = self.t[np.maximum(ma.settle, 0)] - self.step_time
        settle[never] = math.nan
        out["settling_time_s"] = settle
        m = self.n_eval
        for i, (name, scale) in enumerate(_ERRORS):
            unit = "rad" if name == "heading" else "mm"
            out[f"mae_{name}_{unit}"] = ma.e_sum[i] * scale / m
            out[f"rmse_{name}_{unit}"] = np.sqrt(ma.e_sq[i] * (scale * scale) / m)
            out[f"max_{name}_{unit}"] = ma.e_max[i] * scale
        out["rmse_speed_radps"] = np.sqrt(ma.speed_sq / (2 * m))
        span = float(self.t[self.evaluated][-1] - self.t[self.first_eval])
        out["control_tv_per_s"] = ma.tv / span / 2.0 if span > 0.0 else np.full(
            self.n, math.nan)
        am = ma.all_max
        stable = (np.isfinite(ma.nan) & (am[0] < mt.STABLE_MAX_LATERAL_M)
                  & (am[1] < mt.STABLE_MAX_HEADING_RAD) & (am[2] < mt.STABLE_MAX_OMEGA_RADPS)
                  & (am[3] < mt.STABLE_MAX_OMEGA_RADPS))
        out["stable"] = stable.astype(float)
        return {key: out[key] for key in METRIC_KEYS}


@njit(cache=True, inline="always")
def _nanmax(a: float, b: float) -> float:
    """``np.maximum(a, b)``: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


class MetricsArrays(NamedTuple):
    """The running sums of :class:`StreamingMetrics` and its per-sample schedule."""

    win_first: IntArray  #: first sample of the trailing window ending at k
    evaluated: NDArray[np.bool_]  #: k at or after the step
    first_eval: int
    ring: int  #: length of the ring of cumulative speed sums
    csum: Array
    csum_hist: Array
    last_out: IntArray  #: per column: the last judged sample outside the band (−1: none)
    settle: IntArray  #: the first judged sample after ``last_out`` (−1: none yet)
    last_judged: IntArray  #: the last judged sample (−1: none)
    e_sum: Array  #: Σ|error| of x, y, heading, longitudinal, lateral (5, N)
    e_sq: Array
    e_max: Array
    all_max: Array  #: |e_d|, |dφ|, |ω_L|, |ω_R| over every sample (4, N)
    speed_sq: Array
    tv: Array
    u_prev: Array
    nan: Array  #: 0, or NaN once any sample was


class RefSample(NamedTuple):
    """The reference at one sample: position (m), heading (rad, with its cos and sin),
    walking speed (m/s)."""

    x: float
    y: float
    heading: float
    speed: float
    cos: float
    sin: float


@njit(cache=True, nogil=True)
def add_kernel(ma: MetricsArrays, k: int, ref: RefSample, refs: Array, x: Array, y: Array,
               heading: Array, speed: Array, omega: Array, omega_ref: Array, u: Array,
               f_hat: Array) -> None:
    """:meth:`StreamingMetrics.add` for every column (same operations, column by column).

    ``refs`` (4, N): each column's own reference (x m, y m, heading rad, speed m/s — the
    path-following mode's), or zero columns: ``ref`` for every column."""
    ring, first = ma.ring, ma.win_first[k]
    own = refs.shape[1] > 0
    speed_ref, ref_x, ref_y, ref_heading, c, s = (ref.speed, ref.x, ref.y, ref.heading,
                                                   ref.cos, ref.sin)
    evaluated, after_first = ma.evaluated[k], k > ma.first_eval
    csum, csum_hist, last_out = ma.csum, ma.csum_hist, ma.last_out
    settle, last_judged = ma.settle, ma.last_judged
    e_sum, e_sq, e_max, all_max = ma.e_sum, ma.e_sq, ma.e_max, ma.all_max
    speed_sq, tv, u_prev, nan = ma.speed_sq, ma.tv, ma.u_prev, ma.nan
    for j in range(x.shape[0]):
        if own:
            ref_x, ref_y, ref_heading, speed_ref = refs[0, j], refs[1, j], refs[2, j], \
                refs[3, j]
            c, s = math.cos(ref_heading), math.sin(ref_heading)
        # trailing mean of the walking speed (cumulative sum, as metrics._trailing_mean)
        csum[j] += speed[j]
        csum_hist[(k + 1) % ring, j] = csum[j]
        mean = (csum[j] - csum_hist[first % ring, j]) / (k + 1 - first)
        if evaluated and speed_ref != 0.0:  # a judged sample (metrics.settling_time)
            last_judged[j] = k
            if not abs(mean - speed_ref) <= mt.SETTLING_BAND * abs(speed_ref):
                last_out[j] = k
                settle[j] = -1
            elif settle[j] < 0:
                settle[j] = k
        dx = x[j] - ref_x
        dy = y[j] - ref_y
        e_d = -s * dx + c * dy
        d_phi = heading[j] - ref_heading
        all_max[0, j] = _nanmax(all_max[0, j], abs(e_d))
        all_max[1, j] = _nanmax(all_max[1, j], abs(d_phi))
        all_max[2, j] = _nanmax(all_max[2, j], abs(omega[0, j]))
        all_max[3, j] = _nanmax(all_max[3, j], abs(omega[1, j]))
        nan[j] += 0.0 * (f_hat[0, j] + f_hat[1, j] + f_hat[2, j] + u[0, j] + u[1, j]
                         + omega_ref[0, j] + omega_ref[1, j] + speed[j])
        if not evaluated:
            continue
        e_s = c * dx + s * dy
        for i in range(5):
            err = dx if i == 0 else (dy if i == 1 else (d_phi if i == 2 else (
                e_s if i == 3 else e_d)))
            a = abs(err)
            e_sum[i, j] += a
            e_sq[i, j] += a * a
            e_max[i, j] = _nanmax(e_max[i, j], a)
        ew_l = omega[0, j] - omega_ref[0, j]
        ew_r = omega[1, j] - omega_ref[1, j]
        speed_sq[j] += ew_l * ew_l + ew_r * ew_r
        if after_first:
            tv[j] += abs(u[0, j] - u_prev[0, j]) + abs(u[1, j] - u_prev[1, j])
        u_prev[0, j] = u[0, j]
        u_prev[1, j] = u[1, j]


refresh(__name__)
