"""Run metrics, defined once: this docstring is their definition (docs/results.md).

They are computed once, too: one streaming accumulator (:func:`add_kernel`, compiled, over
N columns, one sample at a time) serves ``compute_metrics`` (a trace, N = 1), the batch
(``wecs_experiments.batch_loop``: every period of N robots) and the dashboard's running
metrics (``dashboard.model.RunningMetrics``: samples as they arrive). Sums are taken in
time order (MAE, RMSE: Σ|e|/M, √(Σe²/M)); the trailing mean of the settling test is a
difference of cumulative sums, as below.

All error statistics are taken over the samples with ``t >= step_time_s`` (the speed step)
to the end of the run. With ``dx = x − x_ref``, ``dy = y − y_ref`` (inertial frame) and
``dφ = heading − heading_ref``:

* ``mae_x_mm``, ``rmse_x_mm``, ``max_x_mm`` (and the same for y): mean absolute, root mean
  square and maximum absolute of dx (dy), mm — the paper's X/Y errors.
* ``mae_heading_rad``, ``rmse_heading_rad``, ``max_heading_rad``: the same for dφ, rad.
* along-track ``e_s = cos φ_ref·dx + sin φ_ref·dy`` ("longitudinal") and cross-track
  ``e_d = −sin φ_ref·dx + cos φ_ref·dy`` ("lateral", + = left of the reference), mm:
  ``mae_/rmse_/max_longitudinal_mm`` and ``mae_/rmse_/max_lateral_mm``.
* ``rmse_speed_radps``: RMS over both motors (all samples of both pooled) of
  ``omega − omega_ref``, rad/s.
* ``control_tv_per_s``: chattering, the total variation of the valve commands
  ``Σ|Δu|`` summed over both valves, divided by the time span of the evaluated samples and
  by 2 (so it is per valve), V/s.
* ``settling_time_s``: see :func:`settling_time`.
* ``stable``: see :func:`is_stable`.

With the path (:func:`compute_metrics`'s ``path``), the path metrics (docs/guidance.md):

* ``mae_path_distance_mm``, ``max_path_distance_mm``: mean and largest |d| of the signed
  distance d from the true position to the closest point of the path (+ left), mm —
  the deviation from the path, free of any lag along it;
* ``path_completed``: a path with an end (waypoints) was reached: the closest point came
  within :data:`ARRIVAL_TOLERANCE_M` of the end; an endless path was followed to the
  run's end (|d| stayed below :data:`STABLE_MAX_LATERAL_M`);
* ``completion_lag_s``: arrival time minus the time the reference's schedule reaches
  the end (``nan`` if not reached); for an endless path, the distance the machine is
  behind the schedule at the run's end divided by the scheduled speed;
* ``speed_limited_share``: share of the evaluated samples in which the supervisor held
  the walking speed down (speed scale below ``LIMITED_BELOW``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from wecs_experiments.kernel_cache import refresh
from wecs_experiments.trace import Trace
from wecs_service.control.guidance import LIMITED_BELOW, path_distances, path_table
from wecs_service.reference import Reference

SETTLING_BAND = 0.05
"""Half-width of the settling band, as a fraction of the speed reference (±5 %)."""

SETTLING_WINDOW_S = 0.1
"""Length of the trailing moving-average window applied to the walking speed before the
settling test, s (100 ms, so that roadway noise does not decide the settling time)."""

STABLE_MAX_LATERAL_M = 0.5
"""A run is unstable if the cross-track error ever reaches this, m."""

STABLE_MAX_HEADING_RAD = 0.3
"""A run is unstable if the heading error ever reaches this, rad."""

STABLE_MAX_OMEGA_RADPS = 20.0
"""A run is unstable if a motor speed ever reaches this magnitude, rad/s (the no-load
maximum walking speed 0.35 m/s is ≈ 6.3 rad/s at the motor)."""

ARRIVAL_TOLERANCE_M = 0.05
"""The end of a path counts as reached when the closest point is this near it, m."""

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: The per-run metric keys without a path, in ``compute_metrics`` order.
METRIC_KEYS = (
    "settling_time_s",
    *(f"{kind}_{q}_{unit}" for q, unit in (("x", "mm"), ("y", "mm"), ("heading", "rad"),
                                            ("longitudinal", "mm"), ("lateral", "mm"))
      for kind in ("mae", "rmse", "max")),
    "rmse_speed_radps", "control_tv_per_s", "stable",
)
#: The error statistics the accumulator keeps (row i of ``e_sum``/``e_sq``/``e_max``) and
#: the factor from SI to the reported unit.
_ERRORS = (("x", 1e3), ("y", 1e3), ("heading", 1.0), ("longitudinal", 1e3), ("lateral", 1e3))


class Clock(NamedTuple):
    """The samples an accumulator call walks through (common to every column): their
    time (s), the first sample of the trailing window ending at each (absolute sample
    numbers), whether each is evaluated (at or after the step), and the absolute number
    of the first one."""

    t: FloatArray
    win_first: IntArray
    evaluated: NDArray[np.bool_]
    offset: int


class MetricsArrays(NamedTuple):
    """The running sums of N columns (the accumulator's state) and the current clock."""

    clock: Clock
    band: float  #: the settling band (``SETTLING_BAND``)
    ring: int  #: length of the ring of cumulative speed sums (> samples per window + 1)
    csum: FloatArray  #: Σ speed so far (N,)
    csum_hist: FloatArray  #: (ring, N): csum after sample k at row (k + 1) % ring
    settle_t: FloatArray  #: the first judged sample after the last one outside, s (NaN)
    n_eval: IntArray  #: evaluated samples so far (N,)
    e_sum: FloatArray  #: Σ|error| of x, y, heading, longitudinal, lateral (5, N), SI
    e_sq: FloatArray  #: Σ error² (5, N)
    e_max: FloatArray  #: max |error| (5, N)
    all_max: FloatArray  #: |e_d|, |dφ|, |ω_L|, |ω_R| over every sample (4, N)
    speed_sq: FloatArray  #: Σ (ω − ω_ref)² of both motors (N,)
    tv: FloatArray  #: Σ|Δu| of both valves (N,)
    u_prev: FloatArray  #: (2, N)
    t_first: FloatArray  #: time of the first evaluated sample, s (N,)
    t_last: FloatArray  #: time of the last evaluated sample, s (N,)
    nan: FloatArray  #: 0, or NaN once any input of a column was


class RefSample(NamedTuple):
    """The reference at one sample: position (m), heading (rad, with its cos and sin),
    walking speed (m/s)."""

    x: float
    y: float
    heading: float
    speed: float
    cos: float
    sin: float


def clock(t: FloatArray, evaluated: NDArray[np.bool_], offset: int = 0,
          window_s: float = SETTLING_WINDOW_S) -> Clock:
    """The :class:`Clock` of samples at times t (non-decreasing, s) with their
    evaluated flags: the trailing window of sample k holds the samples with time in
    (t_k − window_s, t_k]."""
    t = np.ascontiguousarray(t, dtype=float)
    first = np.searchsorted(t, t - window_s, side="right").astype(np.int64) + offset
    return Clock(t, first, np.ascontiguousarray(evaluated, dtype=np.bool_), offset)


def ring_length(c: Clock) -> int:
    """Ring rows an accumulator needs for the windows of clock c (≥ 2)."""
    if c.t.shape[0] == 0:
        return 2
    return int((np.arange(c.t.shape[0]) + c.offset + 1 - c.win_first).max()) + 2


def metric_arrays(c: Clock, n: int, ring: int | None = None,
                  band: float = SETTLING_BAND) -> MetricsArrays:
    """A fresh accumulator of n columns at clock c (ring: see :func:`ring_length`)."""
    ring = ring_length(c) if ring is None else ring
    return MetricsArrays(c, band, ring, np.zeros(n), np.zeros((ring, n)), np.full(n, np.nan),
                         np.zeros(n, dtype=np.int64), np.zeros((5, n)), np.zeros((5, n)),
                         np.zeros((5, n)), np.zeros((4, n)), np.zeros(n), np.zeros(n),
                         np.zeros((2, n)), np.full(n, np.nan), np.full(n, np.nan),
                         np.zeros(n))


@njit(cache=True, inline="always")
def _nanmax(a: float, b: float) -> float:
    """``np.maximum(a, b)``: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@njit(cache=True, nogil=True)
def add_kernel(ma: MetricsArrays, i: int, ref: RefSample, refs: FloatArray, x: FloatArray,
               y: FloatArray, heading: FloatArray, speed: FloatArray, omega: FloatArray,
               omega_ref: FloatArray, u: FloatArray, f_hat: FloatArray,
               neurons: FloatArray, scale: FloatArray) -> None:
    """Sample i of ``ma.clock`` for every column: pose x, y (m), heading (rad), walking
    speed (m/s), ω and ω_ref (2, N) rad/s, u (2, N) V, f_hat (3, N), neurons (3, N),
    the supervisor's speed scale (N,). ``refs`` (4, N): each column's own reference
    (x m, y m, heading rad, speed m/s), or zero columns: ``ref`` for every column.
    The definitions are the module docstring's."""
    ck = ma.clock
    k = ck.offset + i  # the absolute sample number
    t_k, evaluated = ck.t[i], ck.evaluated[i]
    ring, first = ma.ring, ck.win_first[i]
    own = refs.shape[1] > 0
    speed_ref, ref_x, ref_y, ref_heading, c, s = (ref.speed, ref.x, ref.y, ref.heading,
                                                   ref.cos, ref.sin)
    csum, csum_hist, settle_t = ma.csum, ma.csum_hist, ma.settle_t
    e_sum, e_sq, e_max, all_max = ma.e_sum, ma.e_sq, ma.e_max, ma.all_max
    speed_sq, tv, u_prev, nan = ma.speed_sq, ma.tv, ma.u_prev, ma.nan
    n_eval = ma.n_eval
    for j in range(x.shape[0]):
        if own:
            ref_x, ref_y, ref_heading, speed_ref = refs[0, j], refs[1, j], refs[2, j], \
                refs[3, j]
            c, s = math.cos(ref_heading), math.sin(ref_heading)
        # trailing mean of the walking speed: a difference of cumulative sums
        csum[j] += speed[j]
        csum_hist[(k + 1) % ring, j] = csum[j]
        mean = (csum[j] - csum_hist[first % ring, j]) / (k + 1 - first)
        if evaluated and speed_ref != 0.0:  # a judged sample (settling_time)
            if not abs(mean - speed_ref) <= ma.band * abs(speed_ref):  # NaN: outside
                settle_t[j] = math.nan
            elif settle_t[j] != settle_t[j]:
                settle_t[j] = t_k
        dx = x[j] - ref_x
        dy = y[j] - ref_y
        e_d = -s * dx + c * dy
        d_phi = heading[j] - ref_heading
        all_max[0, j] = _nanmax(all_max[0, j], abs(e_d))
        all_max[1, j] = _nanmax(all_max[1, j], abs(d_phi))
        all_max[2, j] = _nanmax(all_max[2, j], abs(omega[0, j]))
        all_max[3, j] = _nanmax(all_max[3, j], abs(omega[1, j]))
        nan[j] += 0.0 * (f_hat[0, j] + f_hat[1, j] + f_hat[2, j] + u[0, j] + u[1, j]
                         + omega_ref[0, j] + omega_ref[1, j] + speed[j] + speed_ref
                         + neurons[0, j] + neurons[1, j] + neurons[2, j] + scale[j])
        if not evaluated:
            continue
        e_s = c * dx + s * dy
        for q in range(5):
            err = dx if q == 0 else (dy if q == 1 else (d_phi if q == 2 else (
                e_s if q == 3 else e_d)))
            a = abs(err)
            e_sum[q, j] += a
            e_sq[q, j] += a * a
            e_max[q, j] = _nanmax(e_max[q, j], a)
        ew_l = omega[0, j] - omega_ref[0, j]
        ew_r = omega[1, j] - omega_ref[1, j]
        speed_sq[j] += ew_l * ew_l + ew_r * ew_r
        if n_eval[j] > 0:
            tv[j] += abs(u[0, j] - u_prev[0, j]) + abs(u[1, j] - u_prev[1, j])
        else:
            ma.t_first[j] = t_k
        ma.t_last[j] = t_k
        n_eval[j] += 1
        u_prev[0, j] = u[0, j]
        u_prev[1, j] = u[1, j]


@njit(cache=True, nogil=True)
def add_samples(ma: MetricsArrays, refs: FloatArray, x: FloatArray, y: FloatArray,
                heading: FloatArray, speed: FloatArray, omega: FloatArray,
                omega_ref: FloatArray, u: FloatArray, f_hat: FloatArray,
                neurons: FloatArray, scale: FloatArray) -> None:
    """Every sample of ``ma.clock`` for one column (:func:`add_kernel` in time order):
    the arguments of :func:`add_kernel` with the column axis replaced by the samples
    (refs (4, T), x (T,), …, omega (2, T), f_hat (3, T))."""
    none = RefSample(0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    for i in range(x.shape[0]):
        add_kernel(ma, i, none, refs[:, i:i + 1], x[i:i + 1], y[i:i + 1],
                   heading[i:i + 1], speed[i:i + 1], omega[:, i:i + 1],
                   omega_ref[:, i:i + 1], u[:, i:i + 1], f_hat[:, i:i + 1],
                   neurons[:, i:i + 1], scale[i:i + 1])


_loaded = False


def load() -> None:
    """Compile (or load from numba's cache) the accumulator for the argument types
    ``compute_metrics`` and the dashboard pass, so that the first metrics of a process
    (the dashboard's first truth samples) do not wait for it. Calls after the first
    return at once."""
    global _loaded
    if _loaded:
        return
    z1, z2, z3, z4 = np.zeros(1), np.zeros((2, 1)), np.zeros((3, 1)), np.zeros((4, 1))
    ma = metric_arrays(clock(z1, np.ones(1, dtype=np.bool_)), 1)
    add_samples(ma, z4, z1, z1, z1, z1, z2, z2, z2, z3, z3, np.ones(1))
    _loaded = True


def _sane(ma: MetricsArrays) -> NDArray[np.bool_]:
    """Per column: every input finite and both motor speeds below the limit."""
    am = ma.all_max
    return (np.isfinite(ma.nan) & np.isfinite(am[0]) & np.isfinite(am[1])
            & (am[2] < STABLE_MAX_OMEGA_RADPS) & (am[3] < STABLE_MAX_OMEGA_RADPS))


def result(ma: MetricsArrays, step_time_s: float) -> dict[str, FloatArray]:
    """Every metric of :data:`METRIC_KEYS` per column from the accumulated sums
    (``stable`` as 0/1 floats; the step at ``step_time_s``, s)."""
    out: dict[str, FloatArray] = {"settling_time_s": ma.settle_t - step_time_s}
    m = ma.n_eval.astype(float)
    with np.errstate(all="ignore"):
        for i, (name, factor) in enumerate(_ERRORS):
            unit = "rad" if name == "heading" else "mm"
            out[f"mae_{name}_{unit}"] = ma.e_sum[i] * factor / m
            out[f"rmse_{name}_{unit}"] = np.sqrt(ma.e_sq[i] * (factor * factor) / m)
            out[f"max_{name}_{unit}"] = ma.e_max[i] * factor
        out["rmse_speed_radps"] = np.sqrt(ma.speed_sq / (2 * m))
        span = ma.t_last - ma.t_first
        out["control_tv_per_s"] = np.where(span > 0.0, ma.tv / span / 2.0, math.nan)
    am = ma.all_max
    stable = _sane(ma) & (am[0] < STABLE_MAX_LATERAL_M) & (am[1] < STABLE_MAX_HEADING_RAD)
    out["stable"] = stable.astype(float)
    return {key: out[key] for key in METRIC_KEYS}


class StreamingMetrics:
    """The accumulator of N columns sampled on the common time grid ``t`` (s), with the
    step at ``step_time_s``: :attr:`arrays` goes to :func:`add_kernel` once per sample
    k of the grid (the batch loop), :meth:`result` gives every metric as an array (N,)."""

    def __init__(self, t: FloatArray, step_time_s: float, n: int) -> None:
        evaluated = np.asarray(t) >= step_time_s
        if not evaluated.any():
            raise ValueError(f"no samples at or after step_time_s={step_time_s!r}")
        self.step_time = step_time_s
        self.arrays = metric_arrays(clock(t, evaluated), n)

    def result(self) -> dict[str, FloatArray]:
        """Every metric of ``compute_metrics`` per column (``stable`` as 0/1 floats)."""
        return result(self.arrays, self.step_time)


def _accumulate(trace: Trace, step_time_s: float, band: float = SETTLING_BAND,
                window_s: float = SETTLING_WINDOW_S) -> MetricsArrays:
    """The accumulator over every sample of ``trace`` (one column)."""
    ma = metric_arrays(clock(trace.t, trace.t >= step_time_s, window_s=window_s), 1,
                       band=band)

    def rows(*names: str) -> FloatArray:
        return np.ascontiguousarray(np.vstack([getattr(trace, n) for n in names]),
                                    dtype=float)

    def col(name: str) -> FloatArray:
        return np.ascontiguousarray(getattr(trace, name), dtype=float)

    add_samples(ma, rows("x_ref", "y_ref", "heading_ref", "speed_ref"), col("x"), col("y"),
                col("heading"), col("speed"), rows("omega_left", "omega_right"),
                rows("omega_ref_left", "omega_ref_right"), rows("u_left", "u_right"),
                rows("f_hat_left", "f_hat_right", "f_hat_heading"),
                rows("neurons_left", "neurons_right", "neurons_heading"), col("speed_scale"))
    return ma


def settling_time(trace: Trace, step_time_s: float,
                  band: float = SETTLING_BAND, window_s: float = SETTLING_WINDOW_S) -> float:
    """Settling time of the walking speed after the step, s.

    The walking speed ``trace.speed`` is averaged over a trailing window of ``window_s``
    (the window at the step still contains samples from before it). Only samples with
    ``t >= step_time_s`` and a non-zero ``speed_ref`` are judged; a sample is inside when
    ``|mean_speed − speed_ref| <= band·|speed_ref|`` (the band follows the current
    reference sample). The settling instant is the first judged sample after the last one
    outside the band (the first judged sample if none is outside), and the result is that
    instant minus ``step_time_s``. Returns ``nan`` if the last judged sample is outside
    the band (never settles) or no sample is judged.
    """
    return float(_accumulate(trace, step_time_s, band, window_s).settle_t[0] - step_time_s)


def is_stable(trace: Trace, path_error: tuple[FloatArray, FloatArray] | None = None) -> bool:
    """Whether the run stayed sane over the whole run: every trace array finite, the
    cross-track error below :data:`STABLE_MAX_LATERAL_M`, the heading error below
    :data:`STABLE_MAX_HEADING_RAD` and both motor speeds below
    :data:`STABLE_MAX_OMEGA_RADPS` in magnitude. ``path_error``: the distance to the path
    (m) and the path's heading at the closest point (rad) of every sample, which then
    replace the errors against the time-based reference."""
    return _stable(_accumulate(trace, float(trace.t[0]) if len(trace.t) else 0.0), trace,
                   path_error)


def _stable(ma: MetricsArrays, trace: Trace,
            path_error: tuple[FloatArray, FloatArray] | None) -> bool:
    if not np.isfinite(trace.t).all():
        return False
    if path_error is None:
        return bool(result(ma, 0.0)["stable"][0])
    e_d, heading_ref = path_error
    return bool(
        _sane(ma)[0]
        and np.max(np.abs(e_d), initial=0.0) < STABLE_MAX_LATERAL_M
        and np.max(np.abs(trace.heading - heading_ref), initial=0.0) < STABLE_MAX_HEADING_RAD)


def track_errors(dx: FloatArray, dy: FloatArray,
                  heading_ref: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Along-track e_s and cross-track e_d errors (same unit as dx, dy) of a position
    error (dx, dy) = actual − reference, in the frame of the reference heading (rad):
    e_s = cos φ_ref·dx + sin φ_ref·dy (+ ahead), e_d = −sin φ_ref·dx + cos φ_ref·dy
    (+ left). Used by the metrics and by the dashboard."""
    c, s = np.cos(heading_ref), np.sin(heading_ref)
    return c * dx + s * dy, -s * dx + c * dy


def path_metrics(trace: Trace, path: Reference, step_time_s: float
                 ) -> tuple[dict[str, float | bool], tuple[FloatArray, FloatArray]]:
    """The path metrics of the module docstring (samples from ``step_time_s``, s), and of
    every sample the signed distance to the path (m) and the path's heading at the
    closest point (rad)."""
    d, s, h = path_distances(path_table(path.segments), np.ascontiguousarray(trace.x),
                             np.ascontiguousarray(trace.y))
    m = trace.t >= step_time_s
    a = np.abs(d[m])
    out: dict[str, float | bool] = {
        "mae_path_distance_mm": float(np.mean(a)) * 1e3,
        "max_path_distance_mm": float(np.max(a)) * 1e3,
    }
    length = path.path_length_m
    if math.isfinite(length):
        arrived = np.flatnonzero(s >= length - ARRIVAL_TOLERANCE_M)
        out["path_completed"] = bool(arrived.size)
        out["completion_lag_s"] = (float(trace.t[arrived[0]]) - path.end_time_s
                                   if arrived.size else math.nan)
    else:
        out["path_completed"] = bool(np.max(np.abs(d)) < STABLE_MAX_LATERAL_M)
        t_end = float(trace.t[-1])
        behind = path.speed_mps * max(0.0, t_end - path.start_time_s) - float(s[-1])
        out["completion_lag_s"] = behind / path.speed_mps
    out["speed_limited_share"] = float(np.mean(trace.speed_scale[m] < LIMITED_BELOW))
    return out, (d, h)


def compute_metrics(trace: Trace, step_time_s: float,
                    path: Reference | None = None) -> dict[str, float | bool]:
    """All metrics of one run (see the module docstring), evaluated from ``step_time_s``
    (s) to the end; with ``path`` (the scenario's reference as written) the path
    metrics too, and ``stable`` judged on the distance to the path. Raises
    ``ValueError`` if no sample has ``t >= step_time_s``."""
    if not np.any(trace.t >= step_time_s):
        raise ValueError(f"no samples at or after step_time_s={step_time_s!r}")
    ma = _accumulate(trace, step_time_s)
    out: dict[str, float | bool] = {k: float(v[0]) for k, v in
                                    result(ma, step_time_s).items() if k != "stable"}
    if path is None:
        out["stable"] = _stable(ma, trace, None)
        return out
    extra, path_error = path_metrics(trace, path, step_time_s)
    out |= extra
    out["stable"] = _stable(ma, trace, path_error)
    return out


refresh(__name__)
