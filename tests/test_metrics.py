"""Run metrics on closed-form traces (wecs_experiments.metrics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wecs_experiments.metrics import (
    METRIC_KEYS,
    SETTLING_BAND,
    SETTLING_WINDOW_S,
    RefSample,
    StreamingMetrics,
    add_kernel,
    compute_metrics,
    settling_time,
)
from wecs_experiments.trace import Trace

DT = 1e-3
T0 = 0.5


def make_trace(duration_s: float = 10.0, **columns: float | np.ndarray) -> Trace:
    """A trace on a 1 kHz grid; unspecified columns are zero."""
    t = np.arange(int(round(duration_s / DT)) + 1) * DT
    data = {name: np.zeros_like(t) for name in Trace.field_names()}
    data["t"] = t
    for name, value in columns.items():
        data[name] = np.broadcast_to(np.asarray(value, dtype=float), t.shape).copy()
    return Trace(**data)


def _t(duration_s: float = 10.0) -> np.ndarray:
    return np.arange(int(round(duration_s / DT)) + 1) * DT


def test_expected_keys() -> None:
    m = compute_metrics(make_trace(speed_ref=0.2, speed=0.2), T0)
    for key in ("settling_time_s", "mae_x_mm", "mae_y_mm", "mae_heading_rad",
                "mae_longitudinal_mm", "mae_lateral_mm", "max_lateral_mm", "rmse_speed_radps",
                "control_tv_per_s", "stable", "rmse_x_mm", "rmse_y_mm", "max_x_mm", "max_y_mm",
                "max_heading_rad", "rmse_lateral_mm"):
        assert key in m
    assert m["stable"] is True
    assert all(isinstance(v, float) for k, v in m.items() if k != "stable")


def test_constant_offsets() -> None:
    """x off by +3 mm, y by −4 mm, heading by 0.02 rad, reference heading π/2."""
    m = compute_metrics(make_trace(x=0.003, y=-0.004, heading=math.pi / 2 + 0.02,
                                   heading_ref=math.pi / 2), T0)
    assert m["mae_x_mm"] == pytest.approx(3.0) and m["rmse_x_mm"] == pytest.approx(3.0)
    assert m["max_x_mm"] == pytest.approx(3.0)
    assert m["mae_y_mm"] == pytest.approx(4.0) and m["rmse_y_mm"] == pytest.approx(4.0)
    assert m["max_y_mm"] == pytest.approx(4.0)
    assert m["mae_heading_rad"] == pytest.approx(0.02)
    assert m["max_heading_rad"] == pytest.approx(0.02)
    # heading_ref = π/2: along-track = dy = −4 mm, cross-track = −dx = −3 mm
    assert m["mae_longitudinal_mm"] == pytest.approx(4.0)
    assert m["mae_lateral_mm"] == pytest.approx(3.0)
    assert m["max_lateral_mm"] == pytest.approx(3.0) and m["rmse_lateral_mm"] == pytest.approx(3.0)


def test_errors_only_after_step() -> None:
    """A large error before the step does not count; a ramp after it has known MAE/RMSE."""
    t = _t()
    after = t >= T0
    dy = np.where(after, 0.01 * (t - T0), 1.0)  # ramp 0 → 95 mm after the step
    m = compute_metrics(make_trace(y=dy), T0)
    ramp = 10.0 * (t[after] - T0)  # mm
    assert m["mae_y_mm"] == pytest.approx(np.mean(ramp))
    assert m["mae_y_mm"] == pytest.approx(95.0 / 2, rel=1e-3)
    assert m["rmse_y_mm"] == pytest.approx(95.0 / math.sqrt(3), rel=1e-3)
    assert m["max_y_mm"] == pytest.approx(95.0)


def test_rmse_speed_pools_both_motors() -> None:
    m = compute_metrics(make_trace(omega_left=3.0 + 0.3, omega_ref_left=3.0,
                                   omega_right=3.0 - 0.4, omega_ref_right=3.0), T0)
    assert m["rmse_speed_radps"] == pytest.approx(math.sqrt((0.3**2 + 0.4**2) / 2))


def test_control_tv_square_wave() -> None:
    """±a square wave at f Hz: 2f transitions of 2a per second -> 4·a·f V/s per valve."""
    t = _t()
    a, f = 1.5, 5.0
    u = a * np.sign(np.sin(2 * math.pi * f * (t + 0.25 / f)))  # +a at t = 0, no zeros on grid
    m = compute_metrics(make_trace(u_left=u, u_right=u), T0)
    # transitions after T0 within the run: exactly the count, divided by the span
    span = t[-1] - T0
    n_transitions = np.count_nonzero(np.diff(u[t >= T0]))
    assert m["control_tv_per_s"] == pytest.approx(n_transitions * 2 * a / span)
    assert m["control_tv_per_s"] == pytest.approx(4 * a * f, rel=0.02)
    # one valve quiet: the per-valve mean halves
    m1 = compute_metrics(make_trace(u_left=u, u_right=2.0), T0)
    assert m1["control_tv_per_s"] == pytest.approx(m["control_tv_per_s"] / 2)


@pytest.mark.parametrize("tau", [0.1, 0.3, 1.0])
def test_settling_first_order(tau: float) -> None:
    """v = v_ref(1 − exp(−(t − t0)/τ)). Without the window it enters ±5 % at τ·ln 20; the
    trailing 100 ms mean lags: it reaches 0.95 v_ref at u with
    1 − e^(−u/τ)·τ(e^(W/τ) − 1)/W = 0.95, i.e. u = τ ln 20 + τ ln(τ(e^(W/τ) − 1)/W)
    (≈ τ ln 20 + W/2 for τ ≫ W). Tolerance: 2 samples for the discrete window."""
    t = _t(8.0)
    v_ref = 0.2
    speed = np.where(t >= T0, v_ref * (1 - np.exp(-(t - T0) / tau)), 0.0)
    speed_ref = np.where(t >= T0, v_ref, 0.0)
    tr = make_trace(8.0, speed=speed, speed_ref=speed_ref)
    w = SETTLING_WINDOW_S
    expected = tau * math.log(1 / SETTLING_BAND) + tau * math.log(tau * (math.exp(w / tau) - 1) / w)
    assert settling_time(tr, T0) == pytest.approx(expected, abs=2 * DT)
    assert compute_metrics(tr, T0)["settling_time_s"] == pytest.approx(expected, abs=2 * DT)
    if tau >= 0.3:
        assert settling_time(tr, T0) == pytest.approx(tau * math.log(20) + w / 2, abs=0.01)


def test_settling_uses_last_exit_and_nan_if_never() -> None:
    t = _t()
    speed_ref = np.where(t >= T0, 0.2, 0.0)
    speed = speed_ref.copy()
    speed[(t > 4.0) & (t < 4.3)] = 0.1  # a dip well outside the band
    tr = make_trace(speed=speed, speed_ref=speed_ref)
    # the window mean is back inside ±5 % (deficit 0.1·n/100 <= 0.01 m/s) once the
    # 100-sample window holds at most n = 10 dip samples: at t = 4.3 + 0.1 − 0.01 s
    st = settling_time(tr, T0)
    assert st == pytest.approx(4.3 + SETTLING_WINDOW_S * (1 - 0.1) - T0, abs=2 * DT)
    # still outside at the end: never settles
    speed[t > 9.0] = 0.0
    assert math.isnan(settling_time(make_trace(speed=speed, speed_ref=speed_ref), T0))
    # reference ending (speed_ref 0, e.g. end of a path) is not judged
    ended = np.where(t > 9.0, 0.0, speed_ref)
    speed2 = speed_ref.copy()
    speed2[t > 9.0] = 0.0
    st2 = settling_time(make_trace(speed=speed2, speed_ref=ended), T0)
    # an ideal step: the window still holds pre-step zeros until 95 % of it is after the step
    assert st2 == pytest.approx(SETTLING_WINDOW_S * (1 - SETTLING_BAND), abs=2 * DT)


def test_stable_flags() -> None:
    assert compute_metrics(make_trace(y=0.49), T0)["stable"] is True
    assert compute_metrics(make_trace(y=0.51), T0)["stable"] is False
    # lateral error before the step counts too (stability is judged over the whole run)
    y = np.zeros_like(_t())
    y[10] = 0.6
    assert compute_metrics(make_trace(y=y), T0)["stable"] is False
    assert compute_metrics(make_trace(heading=0.31), T0)["stable"] is False
    assert compute_metrics(make_trace(omega_right=-20.5), T0)["stable"] is False
    nan_u = np.zeros_like(_t())
    nan_u[-3] = np.nan
    m = compute_metrics(make_trace(u_left=nan_u), T0)
    assert m["stable"] is False and math.isnan(m["control_tv_per_s"])


def test_no_samples_after_step() -> None:
    with pytest.raises(ValueError, match="no samples"):
        compute_metrics(make_trace(1.0), 2.0)


def _random_traces(n: int, seed: int = 11) -> list[Trace]:
    """n traces on a 1 kHz grid (4 s, step at T0): random walks of the pose around a
    turning reference, speeds that settle (some never do), chattering commands, one NaN."""
    rng = np.random.default_rng(seed)
    t = _t(4.0)
    out = []
    for j in range(n):
        cols = {name: rng.normal(0.0, 1.0, t.shape) for name in Trace.field_names()}
        cols["t"] = t
        cols["speed_ref"] = np.where(t >= T0, rng.uniform(0.05, 0.3), 0.0)
        tau = rng.uniform(0.05, 2.0)
        cols["speed"] = cols["speed_ref"] * (1 - np.exp(-np.maximum(t - T0, 0) / tau)) \
            + rng.normal(0.0, 0.004, t.shape)
        cols["heading_ref"] = np.cumsum(rng.normal(0.0, 0.01, t.shape))
        cols["x_ref"] = np.cumsum(np.cos(cols["heading_ref"])) * 2e-4
        cols["y_ref"] = np.cumsum(np.sin(cols["heading_ref"])) * 2e-4
        for q, ref in (("x", "x_ref"), ("y", "y_ref"), ("heading", "heading_ref")):
            cols[q] = cols[ref] + np.cumsum(rng.normal(0.0, 1e-4, t.shape))
        cols["omega_left"] = rng.normal(0.0, 5.0 if j % 9 else 30.0, t.shape)
        if j == 5:
            cols["f_hat_left"][2000] = math.nan
        out.append(Trace(**cols))
    return out


def test_one_column_equals_a_column_of_64() -> None:
    """N = 1 equals one column of N = 64: the accumulator run on 64 columns at once, one
    sample at a time (as the batch loop), gives each column exactly what compute_metrics
    gives its trace alone (the accumulator on N = 1)."""
    traces = _random_traces(64)
    t = traces[0].t
    sm = StreamingMetrics(t, T0, 64)

    def stack(name: str) -> np.ndarray:
        return np.ascontiguousarray(np.stack([getattr(tr, name) for tr in traces]))

    cols = {name: stack(name) for name in Trace.field_names()}
    none = RefSample(0.0, 0.0, 0.0, 0.0, 1.0, 0.0)

    def at(k: int, *names: str) -> np.ndarray:
        return np.ascontiguousarray(np.stack([cols[nm][:, k] for nm in names]))

    for k in range(t.shape[0]):
        add_kernel(sm.arrays, k, none, at(k, "x_ref", "y_ref", "heading_ref", "speed_ref"),
                   at(k, "x")[0], at(k, "y")[0], at(k, "heading")[0], at(k, "speed")[0],
                   at(k, "omega_left", "omega_right"), at(k, "omega_ref_left", "omega_ref_right"),
                   at(k, "u_left", "u_right"), at(k, "f_hat_left", "f_hat_right", "f_hat_heading"),
                   at(k, "neurons_left", "neurons_right", "neurons_heading"),
                   at(k, "speed_scale")[0])
    batch = sm.result()
    assert list(batch) == list(METRIC_KEYS)
    stable = []
    for j, tr in enumerate(traces):
        one = compute_metrics(tr, T0)
        for key in METRIC_KEYS:
            want = float(one[key])
            np.testing.assert_array_equal(batch[key][j], want, err_msg=f"{key} column {j}")
        stable.append(one["stable"])
    assert 0 < sum(stable) < 64  # both kinds of run are in the test
    # and the sums are the definitions' (numpy over the evaluated samples; rounding only)
    m = t >= T0
    for j in (0, 1, 2):
        tr = traces[j]
        dx = (tr.x - tr.x_ref)[m]
        assert batch["mae_x_mm"][j] == pytest.approx(np.mean(np.abs(dx)) * 1e3, rel=1e-12)
        assert batch["rmse_x_mm"][j] == pytest.approx(np.sqrt(np.mean(dx**2)) * 1e3,
                                                      rel=1e-12)
        assert batch["max_x_mm"][j] == np.max(np.abs(dx)) * 1e3
        tv = np.sum(np.abs(np.diff(tr.u_left[m]))) + np.sum(np.abs(np.diff(tr.u_right[m])))
        assert batch["control_tv_per_s"][j] == pytest.approx(tv / (t[m][-1] - T0) / 2,
                                                             rel=1e-12)
    assert np.isnan(batch["settling_time_s"]).any() and not np.isnan(batch["settling_time_s"]).all()
