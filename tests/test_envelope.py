"""The speed–curvature envelope (wecs_service.control.envelope, docs/model.md
"Speed–curvature envelope"): hand-computed values at two radii, the shared orifice law,
the same Wong relation as the plant, and the simulated machine at the envelope's speed."""

from __future__ import annotations

import logging
import math
import pathlib
import uuid

import numpy as np
import pytest

from vehicle_sim import plant_kernel
from vehicle_sim.params import PlantParams
from vehicle_sim.plant import PL, PR, XL, XR, Plant
from wecs_service.control import envelope
from wecs_service.control.envelope import (
    max_speed,
    min_radius,
    segment_limits,
    segment_warnings,
    steady_turn,
)
from wecs_service.control.valve import orifice_flow, valve_speed_capacity
from wecs_service.daemon.monitors import expected_speed
from wecs_service.machine import MachineParams
from wecs_service.reference import Reference
from wecs_service.scenario import DisturbanceSpec, ReferenceSpec

M = MachineParams()
DT = 1e-3


def _hand_vmax(radius: float) -> tuple[float, float]:
    """v_max (m/s) and the outer load pressure (Pa) of a steady turn of ``radius`` (m),
    computed step by step with the default machine's numbers (the comments give them for
    R = 8 m | R = 3 m, started from v = 0.2127 | 0.1518 m/s: v_max hardly moves the
    loads, so one evaluation of the loads at a speed near v_max is enough).

    W = 15 000·9.81 = 147 150 N, χB = 1.92 m, L = 2.4 m, B = 1.6 m, f = 0.06, μ_max = 0.5,
    k_s = 0.02, r/n_m = 0.056 m/rad, η = 0.9, D_m = 1.6e-4 m³/rad, B_m = 0.353,
    C_m = 1e-11 m³/(s·Pa), Q_rated = 1e-3 m³/s, P_s = 20 MPa.
    """
    v = {8.0: 0.2127, 3.0: 0.1518}[radius]
    kappa = 1.0 / radius
    w, chib, length, gauge = 147_150.0, 1.92, 2.4, 1.6
    # ground track speeds, ICR: v(1 ± κχB/2) = 0.238224/0.187176 | 0.200376/0.103224 m/s
    vg_out, vg_in = v * (1 + kappa * chib / 2), v * (1 - kappa * chib / 2)
    v_out, v_in = vg_out, vg_in
    for _ in range(3):  # the slip makes the motors run faster than the ground: iterate
        vx, wz = (v_out + v_in) / 2, (v_out - v_in) / chib
        # 1st pass R = 8 | 3 m, μ_t = 0.5/(0.925 + 0.15 R/B) = 0.29851 | 0.41451;
        # converged (track-speed radius 7.712 | 2.948 m) 0.30340 | 0.41618
        mu_t = 0.5 / (0.925 + 0.15 * (vx / wz) / gauge)
        x0 = 15_000.0 * vx * wz * length / (2 * mu_t * w)  # 2.37 | 2.31 mm: negligible
        m_r = mu_t * w * length / 4 * (1 - (2 * x0 / length) ** 2)  # 26 788 | 36 744 N·m
        f_out = 0.06 * w / 2 + m_r / gauge  # 4 414.5 + M_r/B = 21 157 | 27 380 N
        f_in = 0.06 * w / 2 - m_r / gauge  # −12 328 | −18 551 N (the inner track brakes)
        s_out, s_in = 0.02 * f_out / (w / 2), 0.02 * f_in / (w / 2)  # 0.575 | 0.744 %
        v_out, v_in = vg_out / (1 - s_out), vg_in / (1 - s_in)  # 0.23960 | 0.20188 m/s
    omega = v_out / 0.056  # 4.2786 | 3.6050 rad/s
    p_out = (0.353 * omega + f_out * 0.056 / 0.9) / 1.6e-4  # 8.2370 | 10.6556 MPa
    # full stroke: Q√(1 − p/P_s) = D_m ω + C_m p → ω_max = 4.2784 | 3.6061 rad/s
    omega_max = (1e-3 * math.sqrt(1 - p_out / 20e6) - 1e-11 * p_out) / 1.6e-4
    # back to the ground: v = ω_max r/n_m (1 − slip)/(1 + κχB/2) = 0.21269 | 0.15185 m/s
    return omega_max * 0.056 * (1 - s_out) / (1 + kappa * chib / 2), p_out


@pytest.mark.parametrize(("radius", "left", "v_hand", "p_hand"),
                         [(8.0, True, 0.21269, 8.2370e6), (3.0, False, 0.15185, 10.6556e6)])
def test_envelope_against_the_hand_computation(radius: float, left: bool, v_hand: float,
                                               p_hand: float) -> None:
    v, p = _hand_vmax(radius)
    assert v == pytest.approx(v_hand, abs=1e-5)
    assert p == pytest.approx(p_hand, rel=1e-5)
    kappa = (1.0 if left else -1.0) / radius
    got = max_speed(M, kappa)
    assert got == pytest.approx(v, rel=2e-4)
    turn = steady_turn(M, got, kappa)
    outer, inner = (turn.right, turn.left) if left else (turn.left, turn.right)
    assert outer.pressure_pa == pytest.approx(p, rel=2e-4)
    assert outer.spool == pytest.approx(1.0, abs=1e-9)
    assert 0.0 < inner.spool < 0.5
    assert outer.capacity_radps == pytest.approx(outer.motor_speed_radps, rel=1e-9)
    # the tightest radius at that speed is that radius
    assert min_radius(M, got, left=left) == pytest.approx(radius, rel=1e-6)


def test_straight_line_top_speed_is_the_rolling_load_at_full_stroke() -> None:
    """κ = 0: p = (B_m ω + f(W/2)·r/(n η))/D_m ≈ 1.73 MPa, ω = (Q√(1 − p/P_s) − C_m p)/D_m."""
    v = max_speed(M, 0.0)
    turn = steady_turn(M, v, 0.0)
    p = turn.left.pressure_pa
    assert p == pytest.approx((0.353 * turn.left.motor_speed_radps
                               + 0.06 * 147_150.0 / 2 * 0.056 / 0.9) / 1.6e-4, rel=1e-6)
    omega = (1e-3 * math.sqrt(1 - p / 20e6) - 1e-11 * p) / 1.6e-4  # 5.87 rad/s
    slip = 0.02 * 0.06  # k_s·F/(W/2) with F = f·W/2
    assert v == pytest.approx(omega * 0.056 * (1 - slip), rel=1e-6)
    assert v == pytest.approx(0.3281, abs=1e-4)
    assert turn.left == turn.right


def test_vmax_falls_with_curvature_and_is_symmetric() -> None:
    radii = [math.inf, 50.0, 20.0, 10.0, 5.0, 2.0, 1.0]
    speeds = [max_speed(M, 0.0 if math.isinf(r) else 1.0 / r) for r in radii]
    assert all(a > b for a, b in zip(speeds, speeds[1:], strict=False))
    for r in radii[1:]:
        assert max_speed(M, -1.0 / r) == pytest.approx(max_speed(M, 1.0 / r), rel=1e-9)
    assert min_radius(M, 0.34) == math.inf  # beyond even the straight line
    assert min_radius(M, 0.01) == pytest.approx(M.icr_spacing / 2)  # the pivot limit


def test_the_envelope_uses_the_plants_wong_relation() -> None:
    """The envelope's track forces are plant_kernel.track_motion's at the same speeds."""
    p = PlantParams()
    plant = Plant(p, DisturbanceSpec(0.0, cross_slope_rad=0.1, resistance_asymmetry=0.2))
    roll = (plant._c[0, plant_kernel.ROLL_L], plant._c[0, plant_kernel.ROLL_R])
    loads = (plant._c[0, plant_kernel.LOAD_L], plant._c[0, plant_kernel.LOAD_R])
    for vl, vr in [(0.2, 0.2), (0.18, 0.24), (0.25, 0.1), (0.003, 0.1), (-0.05, 0.1)]:
        want = plant._track_motion(vl, vr)[:2]
        got = envelope._track_forces(p, vl, vr, roll, loads)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-9)


def test_one_orifice_law_for_the_monitor_the_envelope_and_the_plant() -> None:
    c_lin = math.sqrt(plant_kernel.ORIFICE_LINEAR_DP * M.supply_pressure)
    for x in (1.0, 0.5, -0.7):
        for p in (0.0, 3e6, -8e6, 15e6):
            want = plant_kernel.orifice_flow(x, p, M.supply_pressure, M.rated_flow, c_lin)
            assert orifice_flow(M, x, p) == pytest.approx(want, rel=1e-12)
            assert expected_speed(M, x, p / 1e6) == pytest.approx(
                (want - M.leakage * p) / M.motor_displacement, rel=1e-12)
    assert orifice_flow(M, 1.0, 25e6) == 0.0
    # 100 % capacity at the rolling load: (1e-3·√(1 − 0.08625) − 1e-11·1.725e6)/1.6e-4
    assert valve_speed_capacity(M, 1.725e6) == pytest.approx(5.8666, abs=1e-4)
    assert valve_speed_capacity(M, 1.725e6, -1.0) == pytest.approx(
        (-1e-3 * math.sqrt(1 + 1.725e6 / 20e6) - 1e-11 * 1.725e6) / 1.6e-4, rel=1e-12)


def _settle_on_arc(kappa: float, *, full_outer: bool, targets: tuple[float, float],
                   feed: tuple[float, float] = (0.0, 0.0), seconds: float = 8.0) -> Plant:
    """Walk the flat floor on curvature ``kappa``: either the outer valve at full stroke
    and a PI loop on the inner valve holding ω_z = κ v_x, or a PI loop per motor holding
    the motor speeds ``targets`` (rad/s) around the valve commands ``feed`` (V)."""
    plant = Plant(PlantParams(), DisturbanceSpec(0.0))
    left_outer = kappa < 0.0
    integ = [0.0, 0.0]
    for _ in range(round(seconds / DT)):
        s = plant.state
        if full_outer:
            vx, wz = plant.body_velocity()
            e = (kappa * vx - wz) * (1.0 if kappa > 0 else -1.0)  # + : turning too little
            integ[0] += e * DT
            u_in = 3.0 - (60.0 * e + 600.0 * integ[0])
            plant.step(10.0 if left_outer else u_in, u_in if left_outer else 10.0, DT)
        else:
            e_l, e_r = targets[0] - s[6], targets[1] - s[7]
            integ[0] += e_l * DT
            integ[1] += e_r * DT
            plant.step(feed[0] + 1.0 * e_l + 5.0 * integ[0],
                       feed[1] + 1.0 * e_r + 5.0 * integ[1], DT)
    return plant


@pytest.mark.parametrize("kappa", [1.0 / 8.0, -1.0 / 3.0])
def test_the_simulated_machine_agrees_with_the_envelope(kappa: float) -> None:
    """Outer valve at full stroke, the curvature held: the plant settles at v_max within
    0.1 % and at the envelope's load pressures within 0.5 %; held at 90 % of v_max, its
    outer spool is where the envelope says (within 0.01 of stroke), below full stroke."""
    v_max = max_speed(M, kappa)
    full = _settle_on_arc(kappa, full_outer=True, targets=(0.0, 0.0))
    vx, wz = full.body_velocity()
    assert vx == pytest.approx(v_max, rel=1e-3)
    assert wz / vx == pytest.approx(kappa, rel=1e-3)
    turn = steady_turn(M, v_max, kappa)
    assert full.state[PL] == pytest.approx(turn.left.pressure_pa, rel=5e-3)
    assert full.state[PR] == pytest.approx(turn.right.pressure_pa, rel=5e-3)

    slower = steady_turn(M, 0.9 * v_max, kappa)
    held = _settle_on_arc(kappa, full_outer=False, targets=(
        slower.left.motor_speed_radps, slower.right.motor_speed_radps),
        feed=(9.0 * slower.left.spool, 9.0 * slower.right.spool))  # 10 % off on purpose
    vx, wz = held.body_velocity()
    assert vx == pytest.approx(0.9 * v_max, rel=1e-3)
    outer, want = (held.state[XR], slower.right.spool) if kappa > 0 else \
        (held.state[XL], slower.left.spool)
    assert outer == pytest.approx(want, abs=0.01)
    assert 0.8 < outer < 0.99


def test_segment_warnings_name_each_undrivable_segment_once() -> None:
    # run-in 2 m, arc R = 8 m right through 1.2 rad, then straight on, at 0.3 m/s
    ref = Reference.from_spec(ReferenceSpec(kind="arc", speed_mps=0.3, radius_m=-8.0,
                                            turn_angle_rad=1.2, run_in_m=2.0))
    lines = segment_warnings(M, ref)
    assert len(lines) == 1
    assert lines[0].startswith("segment 1 (arc R = 8.00 m right, s = 2.00–11.60 m): "
                               "0.300 m/s")
    assert "drivable at most 0.213 m/s" in lines[0]
    # a lane change of two 5 m fillets at 0.25 m/s: both arcs, not the straights
    ref = Reference.from_spec(ReferenceSpec(kind="waypoints", speed_mps=0.25, radius_m=5.0,
                                            waypoints=((0, 0), (4, 0), (7, 1.5), (12, 1.5))))
    limits = segment_limits(M, ref.segments, ref.speed_mps)
    assert [lim.segment.curvature_1pm != 0.0 for lim in limits] == [True] * len(limits)
    assert len(limits) == sum(1 for s in ref.segments if s.curvature_1pm != 0.0) >= 2
    # the built-in curve (R = 12 m at 0.2 m/s, v_max 0.236 m/s) is drivable
    assert segment_warnings(M, Reference.from_spec(ReferenceSpec(
        kind="arc", speed_mps=0.2, radius_m=12.0, turn_angle_rad=0.4, run_in_m=0.4))) == []
    assert max_speed(M, 1.0 / 12.0) == pytest.approx(0.2362, abs=1e-4)


def test_a_cross_slope_and_asymmetry_move_the_envelope() -> None:
    """A right-hand resistance (a < 0) loads the outer track of a left turn: less speed."""
    base = max_speed(M, 0.125)
    assert max_speed(M, 0.125, resistance_asymmetry=-0.3) < base
    assert max_speed(M, 0.125, resistance_asymmetry=0.3) > base
    # the right (downhill, θ > 0) track carries more: a left turn loses speed
    assert max_speed(M, 0.125, cross_slope_rad=0.1) < max_speed(M, 0.125, cross_slope_rad=-0.1)
    assert np.isfinite(base)


FAST_ARC = """name = "fast-arc"
duration_s = 2.0
[reference]
kind = "arc"
speed_mps = 0.3
radius_m = -8.0
turn_angle_rad = 1.2
run_in_m = 2.0
"""
WARNING = ("scenario 'fast-arc': segment 1 (arc R = 8.00 m right, s = 2.00–11.60 m): "
           "0.300 m/s is beyond the valves' flow at that load; drivable at most 0.213 m/s")


def test_wecs_experiment_warns_once_per_undrivable_segment(tmp_path: pathlib.Path) -> None:
    from wecs_experiments import cli

    path = tmp_path / "fast.toml"
    path.write_text(FAST_ARC)
    plan = cli.plan(cli.build_parser().parse_args(
        ["--scenario", str(path), "--scenario", "curve", "--out", str(tmp_path / "o")]))
    assert [w for w in plan.warnings if "drivable" in w] == [WARNING]


def test_wecs_service_logs_the_warning_when_the_scenario_is_selected(
        tmp_path: pathlib.Path, caplog: pytest.LogCaptureFixture) -> None:
    from wecs_service.daemon.cli import main

    path = tmp_path / "fast.toml"
    path.write_text(FAST_ARC)
    with caplog.at_level(logging.WARNING, logger="wecs_service.daemon"):
        assert main(["--interface", "virtual", "--channel", f"t-{uuid.uuid4()}",
                     "--duration", "0.05", "--no-telemetry", "--scenario", str(path)]) == 0
    lines = [r.getMessage() for r in caplog.records if "drivable" in r.getMessage()]
    assert lines == [WARNING]


def test_the_supervisors_compiled_capacity_is_the_same_orifice_law() -> None:
    """guidance.speed_capacity (compiled, in the control cycle) = valve_speed_capacity."""
    from wecs_service.control.guidance import machine_constants, speed_capacity

    c = machine_constants(M)
    for p in (0.0, 1.725e6, 8.2e6, -4.8e6, 19.9e6):
        assert speed_capacity(c, p, True) == pytest.approx(
            max(0.0, valve_speed_capacity(M, p)), rel=1e-12, abs=1e-12)
        assert speed_capacity(c, p, False) == pytest.approx(
            max(0.0, -valve_speed_capacity(M, p, -1.0)), rel=1e-12, abs=1e-12)
