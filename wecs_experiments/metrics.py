"""Run metrics, defined once (DESIGN.md §6).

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

import numpy as np
from numpy.typing import NDArray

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


def _trailing_mean(t: FloatArray, v: FloatArray, window_s: float) -> FloatArray:
    """Mean of ``v`` over the samples with time in ``(t_k − window_s, t_k]`` for every k
    (shorter at the start of the run). ``t`` must be non-decreasing."""
    csum = np.concatenate(([0.0], np.cumsum(v)))
    first = np.searchsorted(t, t - window_s, side="right")
    last = np.arange(1, t.shape[0] + 1)
    return (csum[last] - csum[first]) / (last - first)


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
    t, speed_ref = trace.t, trace.speed_ref
    mean_speed = _trailing_mean(t, trace.speed, window_s)
    judged = np.flatnonzero((t >= step_time_s) & (speed_ref != 0.0))
    if judged.size == 0:
        return math.nan
    err = np.abs(mean_speed[judged] - speed_ref[judged])
    inside = err <= band * np.abs(speed_ref[judged])  # False for NaN
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        k = 0
    elif outside[-1] == judged.size - 1:
        return math.nan
    else:
        k = int(outside[-1]) + 1
    return float(t[judged[k]] - step_time_s)


def is_stable(trace: Trace, path_error: tuple[FloatArray, FloatArray] | None = None) -> bool:
    """Whether the run stayed sane over the whole run: every trace array finite, the
    cross-track error below :data:`STABLE_MAX_LATERAL_M`, the heading error below
    :data:`STABLE_MAX_HEADING_RAD` and both motor speeds below
    :data:`STABLE_MAX_OMEGA_RADPS` in magnitude. ``path_error``: the distance to the path
    (m) and the path's heading at the closest point (rad) of every sample, which then
    replace the errors against the time-based reference."""
    if not all(np.all(np.isfinite(getattr(trace, name))) for name in Trace.field_names()):
        return False
    if path_error is not None:
        e_d, heading_ref = path_error
    else:
        _, e_d = track_errors(trace.x - trace.x_ref, trace.y - trace.y_ref, trace.heading_ref)
        heading_ref = trace.heading_ref
    return bool(
        np.max(np.abs(e_d), initial=0.0) < STABLE_MAX_LATERAL_M
        and np.max(np.abs(trace.heading - heading_ref), initial=0.0)
        < STABLE_MAX_HEADING_RAD
        and np.max(np.abs(trace.omega_left), initial=0.0) < STABLE_MAX_OMEGA_RADPS
        and np.max(np.abs(trace.omega_right), initial=0.0) < STABLE_MAX_OMEGA_RADPS
    )


def track_errors(dx: FloatArray, dy: FloatArray,
                  heading_ref: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Along-track e_s and cross-track e_d errors (same unit as dx, dy) of a position
    error (dx, dy) = actual − reference, in the frame of the reference heading (rad):
    e_s = cos φ_ref·dx + sin φ_ref·dy (+ ahead), e_d = −sin φ_ref·dx + cos φ_ref·dy
    (+ left). Used by the metrics and by the dashboard."""
    c, s = np.cos(heading_ref), np.sin(heading_ref)
    return c * dx + s * dy, -s * dx + c * dy


def _stats(prefix: str, err: FloatArray, unit: str, scale: float = 1.0) -> dict[str, float]:
    """MAE, RMSE and max |err| of ``err · scale``, keyed ``mae_PREFIX_UNIT`` etc."""
    a = np.abs(err) * scale
    return {
        f"mae_{prefix}_{unit}": float(np.mean(a)),
        f"rmse_{prefix}_{unit}": float(np.sqrt(np.mean(a * a))),
        f"max_{prefix}_{unit}": float(np.max(a)),
    }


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
    m = trace.t >= step_time_s
    if not np.any(m):
        raise ValueError(f"no samples at or after step_time_s={step_time_s!r}")
    dx = trace.x[m] - trace.x_ref[m]
    dy = trace.y[m] - trace.y_ref[m]
    e_s, e_d = track_errors(dx, dy, trace.heading_ref[m])
    out: dict[str, float | bool] = {"settling_time_s": settling_time(trace, step_time_s)}
    out |= _stats("x", dx, "mm", 1e3)
    out |= _stats("y", dy, "mm", 1e3)
    out |= _stats("heading", trace.heading[m] - trace.heading_ref[m], "rad")
    out |= _stats("longitudinal", e_s, "mm", 1e3)
    out |= _stats("lateral", e_d, "mm", 1e3)
    e_omega = np.concatenate((trace.omega_left[m] - trace.omega_ref_left[m],
                              trace.omega_right[m] - trace.omega_ref_right[m]))
    out["rmse_speed_radps"] = float(np.sqrt(np.mean(e_omega * e_omega)))
    t = trace.t[m]
    span = float(t[-1] - t[0])
    tv = float(np.sum(np.abs(np.diff(trace.u_left[m]))) + np.sum(np.abs(np.diff(trace.u_right[m]))))
    out["control_tv_per_s"] = tv / span / 2.0 if span > 0.0 else math.nan
    if path is None:
        out["stable"] = is_stable(trace)
        return out
    extra, path_error = path_metrics(trace, path, step_time_s)
    out |= extra
    out["stable"] = is_stable(trace, path_error)
    return out
