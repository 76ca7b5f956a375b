"""Closed loop through CAN (virtual bus, simulated time) against the direct lockstep run."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from wecs_experiments.can_runner import run_via_can
from wecs_experiments.metrics import compute_metrics, is_stable
from wecs_experiments.runner import run_direct
from wecs_experiments.trace import Trace
from wecs_service.daemon.config import ServiceConfig
from wecs_service.scenario import FaultSpec, load_scenario

DURATION_S = 3.0
MAE_REL, MAE_MM, MAE_RAD = 0.03, 0.1, 2e-5
"""The tolerance stated in ``wecs_experiments.can_runner``: 3 % or 0.1 mm / 2e-5 rad."""
PID_HEADING_RAD = 1e-4
"""The paper's PID bangs its valves between the stops at ≈ 11 Hz; its heading error is
that limit cycle's, and the protocol's quantisation shifts the cycle's phase. Over seeds
1–8 of 3 s ``step`` its heading MAE is 7.6e-5 … 3.6e-4 rad, and direct and CAN runs
differ by 6.6e-7 … 9.4e-5 rad (by up to 8.6e-5 before the M/T encoder stopped taking its
first sample for an edge): the bound is that difference, rounded up. The 2e-5 rad that
holds for SMC-SO failed for this PID on seeds 4 and 8 before that change too."""


@cache
def runs(scenario: str, controller: str) -> tuple[Trace, Trace]:
    s = load_scenario(scenario)
    return (run_direct(s, controller, duration_s=DURATION_S),
            run_via_can(s, controller, duration_s=DURATION_S))


def max_position_deviation_mm(a: Trace, b: Trace) -> float:
    return float(np.max(np.hypot(a.x - b.x, a.y - b.y))) * 1e3


@pytest.mark.parametrize(("scenario", "controller", "max_dev_mm", "heading_rad"), [
    ("step", "smc-so", 0.3, MAE_RAD), ("curve", "smc-so", 0.3, MAE_RAD),
    ("step", "pid", 3.0, PID_HEADING_RAD),
])
def test_via_can_equals_direct_within_quantisation(scenario: str, controller: str,
                                                   max_dev_mm: float,
                                                   heading_rad: float) -> None:
    direct, via = runs(scenario, controller)
    assert len(via) == len(direct) == round(DURATION_S / 1e-3)
    np.testing.assert_array_equal(via.t, direct.t)
    np.testing.assert_allclose(via.x_ref, direct.x_ref)  # same reference timing
    assert is_stable(via)
    step = load_scenario(scenario).reference.start_time_s
    md, mv = compute_metrics(direct, step), compute_metrics(via, step)
    for key, value in md.items():
        if key.startswith("mae_") and key.endswith("_mm"):
            assert mv[key] == pytest.approx(value, rel=MAE_REL, abs=MAE_MM), key
    assert mv["mae_heading_rad"] == pytest.approx(md["mae_heading_rad"], rel=MAE_REL,
                                                  abs=heading_rad)
    if not math.isnan(md["settling_time_s"]):
        assert abs(mv["settling_time_s"] - md["settling_time_s"]) <= 0.010 + 1e-9
    assert max_position_deviation_mm(direct, via) <= max_dev_mm


def test_running_from_t0_with_the_same_commands() -> None:
    """Autostart at t = 0: the first command is the direct run's exactly (same state, a
    zero speed that the frame carries exactly); the next nine differ only by the speed
    frames' rounding fed back — half a count (0.5 mrad/s) through the SMC law's
    proportional gain (k₁ + k₂ + k₃ + ε/Φ)/g = 26.6/10.42 = 2.55 V per rad/s is 1.3 mV,
    twice that for what earlier roundings left in ∫e and the observer (later they drift
    apart by a few mV)."""
    from wecs_service.control.nominal import NominalModel
    from wecs_service.control.walking import PAPER_SMC_SPEED as G
    from wecs_service.machine import MachineParams

    direct, via = runs("step", "smc-so")
    g = NominalModel.from_params(MachineParams()).g
    bound = 2.0 * 0.5e-3 * (G.k1 + G.k2 + G.k3 + G.eps / G.boundary) / g
    assert bound == pytest.approx(2.55e-3, rel=0.01)
    n = 10
    assert (via.u_left[0], via.u_right[0]) == (direct.u_left[0], direct.u_right[0])
    np.testing.assert_allclose(via.u_left[:n], direct.u_left[:n], atol=bound)
    np.testing.assert_allclose(via.u_right[:n], direct.u_right[:n], atol=bound)
    assert np.any(np.abs(via.u_left[:n]) > 0.01)  # the controller acted from the first cycles
    window = (via.t > 0.45) & (via.t < 0.6)  # the speed step: same instant in both runs
    assert np.corrcoef(via.u_left[window], direct.u_left[window])[0, 1] > 0.99


def test_real_daemon_rate_limit_stays_close_for_smc_so() -> None:
    """With the service's default spool rate limit the SMC-SO run changes by ~1 mm only."""
    s = load_scenario("step")
    direct, _ = runs("step", "smc-so")
    limited = run_via_can(s, "smc-so", duration_s=DURATION_S, config=ServiceConfig())
    assert is_stable(limited)
    assert max_position_deviation_mm(direct, limited) < 3.0
    step_u = np.abs(np.diff(limited.u_left))
    assert step_u.max() <= ServiceConfig().spool_rate_per_s * 1e-3 * 10.0 + 2e-3  # V/cycle


def test_sensor_stop_fault_through_can_makes_the_service_go_neutral() -> None:
    """MotorSpeeds stop at 1.0 s: the service's 20 ms watchdog drives the valves to 0."""
    s = replace(load_scenario("step"), faults=FaultSpec(stop_message="MotorSpeeds",
                                                        stop_time_s=1.0))
    trace = run_via_can(s, "smc-so", duration_s=2.0)
    t = trace.t
    assert np.all(np.abs(trace.u_left[(t > 0.6) & (t < 1.0)]) > 0.05)
    after = t >= 1.0 + ServiceConfig().speed_timeout_s + 2e-3
    assert np.all(trace.u_left[after] == 0.0) and np.all(trace.u_right[after] == 0.0)
    assert abs(trace.omega_left[-1]) < 0.2  # the motors stopped


def test_progress_reported() -> None:
    done: list[int] = []
    run_via_can(load_scenario("curve"), "smc", duration_s=0.25, progress=done.append,
                progress_every=100)
    assert done == [100, 100, 50]
