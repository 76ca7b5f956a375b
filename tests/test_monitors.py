"""The fault detectors of the service core on their own (:mod:`wecs_service.daemon.monitors`,
docs/faults.md), with reference values: the E2E window, the limits, dead reckoning of the
tracking monitor, the orifice law of the plausibility monitor, streaks and back-off. Their
use inside :class:`ServiceCore`, cycle by cycle, is ``tests/test_faults.py``.
"""

from __future__ import annotations

import math

import pytest

from vehicle_sim.params import PlantParams
from wecs_service.daemon.monitors import (
    Backoff,
    E2EMonitor,
    PlausibilityMonitor,
    StreakCounter,
    TrackingMonitor,
    expected_speed,
    limit_faults,
)
from wecs_service.protocol import Fault


def test_e2e_monitor_sliding_window() -> None:
    m = E2EMonitor(max_errors=5, window_s=0.1)
    assert not any(m.reject("A", 0.02 * k) for k in range(50))  # 5 per 100 ms
    m = E2EMonitor(max_errors=5, window_s=0.1)
    assert [m.reject("A", 0.019 * k) for k in range(7)] == [False] * 5 + [True] * 2
    assert m.recent("A", 0.114) == 6 and m.recent("A", 0.2) == 1
    assert not m.quiet(0.114) and m.quiet(0.2)
    assert not m.reject("B", 0.114)  # per message


def test_limit_faults_reference_values() -> None:
    kw = {"speed_limit_radps": 10.0, "pressure_limit_mpa": 30.0, "tilt_limit_rad": 0.35}
    assert limit_faults("MotorSpeeds", {"LeftSpeed": -10.0, "RightSpeed": 0}, **kw) == Fault.NONE
    assert limit_faults("MotorSpeeds", {"LeftSpeed": -10.001, "RightSpeed": 0},
                        **kw) == Fault.SPEED_LIMIT
    assert limit_faults("LoadPressures", {"LeftPressure": 0, "RightPressure": -30.01},
                        **kw) == Fault.PRESSURE_LIMIT
    assert limit_faults("Attitude", {"Pitch": 0.0, "Roll": 0.351, "Heading": 3.0,
                                     "YawRate": 0.0}, **kw) == Fault.TILT_LIMIT
    assert limit_faults("EStop", {"Active": 1}, **kw) == Fault.NONE


def test_tracking_monitor_dead_reckoning() -> None:
    m = TrackingMonitor(0.056, cross_track_limit_m=1.0, heading_limit_rad=0.5)
    m.start(0.0, 0.0)
    for k in range(1000):  # 1 s at ω = 5 rad/s (0.28 m/s) along heading 0.2 rad
        m.update(5.0, 5.0, 0.2, 1e-3, 0.28 * (k + 1) * 1e-3, 0.0, 0.0)
    assert m.x_m == pytest.approx(0.28 * math.cos(0.2), rel=1e-9)
    assert m.last.cross_track_m == pytest.approx(0.28 * math.sin(0.2), rel=1e-9)
    assert m.last.heading_rad == pytest.approx(0.2)
    # the reference heading is unwrapped, the sensor's wrapped: 2π apart is no error
    assert m.update(0.0, 0.0, 0.1, 1e-3, m.x_m, m.y_m, 0.1 + 2 * math.pi) == Fault.NONE
    assert m.update(0.0, 0.0, 0.0, 1e-3, m.x_m, m.y_m - 1.01, 0.0) == Fault.TRACKING_LIMIT


def test_expected_speed_orifice_law_less_leakage() -> None:
    """ω = (Q_rated·x·sqrt((P_s − sgn(x)·p)/P_s) − C_m·p)/D_m with 60 L/min rated, 20 MPa
    supply, 1.6e-4 m³/rad and C_m = 1e-11 m³/(s·Pa) (C_m·p/D_m = 0.0625 rad/s per MPa)."""
    p = PlantParams()
    assert expected_speed(p, 1.0, 0.0) == pytest.approx(6.25)
    assert expected_speed(p, -0.5, 5.0) == pytest.approx(
        -0.5 * 6.25 * math.sqrt(25 / 20) - 5 * 0.0625)
    # no flow at the supply pressure: the load drives the motor back through the leakage
    assert expected_speed(p, 0.8, 20.0) == pytest.approx(-20 * 0.0625)
    # the soak's false alarm: spool −0.11 against −8.81 MPa delivers what leaks (≈ 0)
    assert expected_speed(p, -0.11, -8.81) == pytest.approx(
        -0.11 * 6.25 * math.sqrt(11.19 / 20) + 8.81 * 0.0625)
    assert abs(expected_speed(p, -0.11, -8.81)) < 0.05


def test_a_machine_holding_its_load_at_a_small_spool_is_plausible() -> None:
    """The event of a 600 s soak (2026-12-21): left speed −0.030 rad/s, spool −0.11, load
    pressure −8.81 MPa for 0.3 s. The leakage takes the spool's flow: nothing trips, however
    long; the same reading at spool −0.5 (2.0 rad/s implied) trips after 0.3 s."""
    m = PlausibilityMonitor(PlantParams(), spool_min=0.1, speed_ratio=0.25, time_s=0.3,
                            frozen_time_s=10.0)
    noise = (-0.030, -0.027)
    for k in range(2000):
        assert not m.update(k * 1e-3, (-0.11, 0.0), (noise[k % 2], 0.0), (-8.81, 0.0))
    tripped = next(k for k in range(2000, 3000)
                   if m.update(k * 1e-3, (-0.5, 0.0), (noise[k % 2], 0.0), (-8.81, 0.0)))
    assert (tripped - 2000) * 1e-3 == pytest.approx(0.301, abs=1.5e-3)


def test_plausibility_monitor_ignores_small_commands_and_resets() -> None:
    m = PlausibilityMonitor(PlantParams(), spool_min=0.1, speed_ratio=0.25, time_s=0.3,
                            frozen_time_s=0.25)
    for k in range(1000):  # spool below the threshold: a frozen 0 is fine
        assert not m.update(k * 1e-3, (0.09, -0.09), (0.0, 0.0), (0.0, 0.0))
    for k in range(300):  # wrong sign: speed −1 rad/s under spool +0.5 (noisy reading)
        assert not m.update(1.0 + k * 1e-3, (0.5, 0.0), (-1.0 + 1e-3 * (k % 2), 0.0),
                            (1.0, 0.0))
    assert m.update(1.301, (0.5, 0.0), (-1.0, 0.0), (1.0, 0.0))
    assert m.reason.startswith("left speed -1.000")
    m.reset()
    assert not m.update(1.302, (0.5, 0.0), (-1.0, 0.0), (1.0, 0.0))


def test_stalled_motor_building_pressure_is_plausible() -> None:
    """Spool +0.3, speed ≈ 0: while the load pressure in the spool's direction keeps
    rising (oil compressed against a stalled motor, 2 MPa per 0.1 s) nothing trips, however
    long; once the pressure stops rising (at 10 MPa, where the spool still implies
    0.70 rad/s after the leakage), the no-response window runs out after 0.3 s. A pressure
    rising the other way (reversed valve) never restarts the window."""
    m = PlausibilityMonitor(PlantParams(), spool_min=0.1, speed_ratio=0.25, time_s=0.3,
                            frozen_time_s=10.0)
    noise = (0.0, 0.003)
    for k in range(500):  # 0 → 10 MPa in 0.5 s
        assert not m.update(k * 1e-3, (0.3, 0.0), (noise[k % 2], 0.0), (0.02 * k, 0.0))
    tripped = next(k for k in range(500, 2000)
                   if m.update(k * 1e-3, (0.3, 0.0), (noise[k % 2], 0.0), (10.0, 0.0)))
    assert 0.75 < tripped * 1e-3 <= 0.801  # the last restart was at 9 MPa or above (≥ 0.45 s)
    m.reset()
    tripped = next(k for k in range(2000)
                   if m.update(k * 1e-3, (0.3, 0.0), (noise[k % 2], 0.0), (-0.02 * k, 0.0)))
    assert 0.3 < tripped * 1e-3 <= 0.302


def test_streak_counter_and_backoff() -> None:
    c = StreakCounter(3)
    assert [c.update(e) for e in (True, True, False, True, True, True, True)] == \
        [False, False, False, False, False, True, True]
    assert c.longest == 4
    b = Backoff(0.1, 5.0)
    assert not b.due(10.0) and b.due(10.1)
    times = []
    t = 10.1
    for _ in range(8):
        b.attempted(t)
        assert b.next_t is not None
        times.append(round(b.next_t - t, 6))
        t = b.next_t
    assert times == [0.2, 0.4, 0.8, 1.6, 3.2, 5.0, 5.0, 5.0]
    b.reset()
    assert b.delay_s == 0.1 and b.next_t is None
