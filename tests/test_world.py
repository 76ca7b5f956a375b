"""The simulated world's sources of lateral error (docs/model.md "Cross slope, resistance
asymmetry, gyro bias"): each scenario key changes what its physics says it changes, in the
single plant and identically in the batch.

Reference values are closed forms of the steady state: with both motors held at the same
speed by a speed loop, the tracks run straight (ω_z = 0, no steering resistance), so each
motor's load pressure is p_i = (B_m ω + R_i·r/(n_m η))/D_m with R_i = f_i·N_i.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from vehicle_sim.params import PlantParams
from vehicle_sim.plant import PHI, PL, PR, WL, WR, XL, Plant, X, Y
from vehicle_sim.plant_kernel import PHI as B_PHI
from vehicle_sim.plant_kernel import TL
from vehicle_sim.plant_kernel import XL as B_XL
from vehicle_sim.vehicle import Vehicle
from wecs_experiments.batch import run_batch
from wecs_experiments.batch_params import BatchRoadway, robot_params
from wecs_experiments.batch_plant import BatchPlant
from wecs_experiments.runner import run_direct
from wecs_service.machine import G, track_normal_loads
from wecs_service.scenario import (
    ControlSpec,
    DisturbanceSpec,
    PlantScales,
    ScenarioError,
    load_scenario,
    parse_scenario,
)

P = PlantParams()
OMEGA = 3.57  # rad/s: 0.2 m/s walking
DT = 1e-3


def _walk_straight(dist: DisturbanceSpec, seconds: float = 6.0) -> Plant:
    """Both motors held at OMEGA by a PI loop each (V per rad/s), on a flat floor."""
    plant = Plant(P, dist)
    int_l = int_r = 0.0
    for _ in range(round(seconds / DT)):
        s = plant.state
        e_l, e_r = OMEGA - s[WL], OMEGA - s[WR]
        int_l += e_l * DT
        int_r += e_r * DT
        plant.step(3.0 * e_l + 30.0 * int_l, 3.0 * e_r + 30.0 * int_r, DT)
    return plant


def _steady_pressure(rolling_n: float) -> float:
    """p = (B_m ω + R·r/(n_m η))/D_m, Pa, at ω = OMEGA."""
    return (P.viscous_damping * OMEGA + rolling_n * P.track_per_motor / P.reducer_efficiency
            ) / P.motor_displacement


def test_level_floor_pressures_are_the_rolling_load() -> None:
    plant = _walk_straight(DisturbanceSpec(0.0))
    want = _steady_pressure(P.rolling_coeff * P.weight / 2.0)  # 1.725 MPa
    assert want == pytest.approx(1.7246e6, rel=1e-4)
    assert plant.state[PL] == pytest.approx(want, rel=1e-6)
    assert plant.state[PR] == pytest.approx(want, rel=1e-6)


def test_cross_slope_loads_the_downhill_track_and_pushes_the_machine_downhill() -> None:
    theta = 0.1  # left side higher: the right track is downhill
    level = _walk_straight(DisturbanceSpec(0.0))
    slope = _walk_straight(DisturbanceSpec(0.0, cross_slope_rad=theta))
    # N_L,R = W cos θ/2 ∓ W sin θ h/B = 73 207.4 ∓ 9 181.6 N = 64 025.8 / 82 389.0 N
    w = P.mass * G
    n_l = w * math.cos(theta) / 2 - w * math.sin(theta) * P.cg_height / P.track_gauge
    n_r = w * math.cos(theta) / 2 + w * math.sin(theta) * P.cg_height / P.track_gauge
    assert (n_l, n_r) == pytest.approx(track_normal_loads(P, theta), rel=1e-12)
    assert n_r - n_l == pytest.approx(18_363.1, abs=0.1)
    s = slope.state
    assert s[PR] == pytest.approx(_steady_pressure(P.rolling_coeff * n_r), rel=1e-6)
    assert s[PL] == pytest.approx(_steady_pressure(P.rolling_coeff * n_l), rel=1e-6)
    # downhill up by 0.21 MPa, uphill down by 0.22 MPa (0.43 MPa between them)
    assert s[PR] - level.state[PR] > 0.2e6
    assert level.state[PL] - s[PL] > 0.2e6
    assert s[PR] - s[PL] == pytest.approx(0.4285e6, rel=1e-3)
    # lateral creep k_s·tan θ per metre walked, downhill (−y); no yaw from it
    walked = slope.state[X]
    assert s[Y] == pytest.approx(-P.slip_per_traction * math.tan(theta) * walked, rel=0.1)
    assert s[Y] < -2e-3
    assert level.state[Y] == 0.0
    assert abs(s[PHI]) < 2e-4
    # the attitude sensor's roll sees the cross slope (roll + = the right side down)
    assert slope.tilt()[1] == pytest.approx(theta, abs=1e-12)


def test_resistance_asymmetry_loads_the_more_resisted_track() -> None:
    a = 0.3  # the left track resists 30 % more, the right 30 % less
    plant = _walk_straight(DisturbanceSpec(0.0, resistance_asymmetry=a))
    half = P.weight / 2.0
    s = plant.state
    assert s[PL] == pytest.approx(_steady_pressure(P.rolling_coeff * (1 + a) * half), rel=1e-6)
    assert s[PR] == pytest.approx(_steady_pressure(P.rolling_coeff * (1 - a) * half), rel=1e-6)
    # 2a·f·W/2·r/(n η)/D_m = 1.03 MPa between the sides
    assert s[PL] - s[PR] == pytest.approx(1.03e6, rel=2e-3)


@pytest.mark.parametrize("a", [0.3, -0.3])
def test_equal_valve_commands_turn_toward_the_more_resisted_side(a: float) -> None:
    """Open loop, both valves at 60 %: the more loaded motor passes less oil (orifice law,
    leakage), runs slower, and the machine turns toward it (+ heading = left)."""
    plant = Plant(P, DisturbanceSpec(0.0, resistance_asymmetry=a))
    even = Plant(P, DisturbanceSpec(0.0))
    for _ in range(4000):
        plant.step(6.0, 6.0, DT)
        even.step(6.0, 6.0, DT)
    assert even.state[PHI] == 0.0
    turned = plant.state[PHI]
    assert math.copysign(1.0, turned) == math.copysign(1.0, a)
    assert abs(turned) > 1e-3
    slower = WL if a > 0 else WR
    faster = WR if a > 0 else WL
    assert plant.state[slower] < plant.state[faster]
    assert plant.body_velocity()[1] * a > 0.0


def test_gyro_bias_shows_in_the_yaw_rate_sample() -> None:
    """Same seed, same noise draws: every attitude sample's yaw rate differs by the bias,
    heading untouched."""
    bias = 0.01
    base = load_scenario("step")
    plain = Vehicle(base)
    biased = Vehicle(replace(base, sensors=replace(base.sensors, yaw_rate_bias_radps=bias)))
    n = 0
    for _ in range(200):
        a = plain.step(2.0, 2.0)
        b = biased.step(2.0, 2.0)
        if a.attitude is None:
            assert b.attitude is None
            continue
        assert b.attitude is not None
        n += 1
        assert b.attitude.yaw_rate - a.attitude.yaw_rate == pytest.approx(bias, abs=1e-15)
        assert b.attitude.heading == a.attitude.heading
    assert n == 40


WORLD = DisturbanceSpec(roughness=1.0, cross_slope_rad=0.12, resistance_asymmetry=-0.2,
                        load_torque_Nm=300.0, load_time_s=1.0, load_side="left")


def test_batch_plant_open_loop_matches_scalar_plant_on_the_tilted_floor() -> None:
    scales = [PlantScales(), PlantScales(1.3, 0.7, 1.2, 0.8, 1.3)]
    seeds = [1, 11]
    bp = BatchPlant(P, robot_params(scales, P, WORLD), BatchRoadway(1.0, seeds, 3.0),
                    np.arange(2), WORLD)
    plants = [Plant(P.scaled(s), WORLD, seed=seed) for s, seed in zip(scales, seeds,
                                                                      strict=True)]
    rng = np.random.default_rng(5)
    for k in range(1500):
        u = np.vstack([7.0 + 2.0 * np.sin(k * 0.004) + rng.normal(0, 1.0, 2),
                       5.0 + 3.0 * np.cos(k * 0.003) + rng.normal(0, 1.0, 2)])
        bp.step(u)
        for i, p in enumerate(plants):
            p.step(float(u[0, i]), float(u[1, i]), DT)
    for i, p in enumerate(plants):
        st = p.state
        assert bp.s[B_XL:B_XL + 8, i].tolist() == st[XL:XL + 8]  # the same kernel: exact
        assert bp.s[TL:TL + 2, i].tolist() == st[8:10]
        assert bp.s[B_PHI, i] == st[PHI]
        assert (bp.x[i], bp.y[i]) == (st[10], st[11])
    # the floor did act: the tilted robots are off the level robot's track
    assert abs(plants[0].state[Y]) > 1e-4


def test_batch_agrees_with_run_direct_with_all_three_keys() -> None:
    """As tests/test_batch.py: every trace field within 1e-6 of the single run. In the
    paper's structure (heading loop only), which the batch runs alike; what is tested here
    is the plant and the sensors on the tilted, uneven floor with the biased gyro."""
    sc = replace(load_scenario("curve"), control=ControlSpec(path_following=False))
    sc = replace(sc, disturbance=replace(sc.disturbance, cross_slope_rad=-0.1,
                                         resistance_asymmetry=0.25),
                 sensors=replace(sc.sensors, yaw_rate_bias_radps=0.004))
    scales = [PlantScales(), PlantScales(0.7, 1.3, 0.8, 1.2, 0.7)]
    seeds = [3, 17]
    res = run_batch(sc, "smc-so", 2, scales=scales, seeds=seeds, duration_s=3.0,
                    record=[0, 1])
    refs = []
    for i in range(2):
        ref = run_direct(replace(sc, plant=scales[i], seed=seeds[i]), "smc-so",
                         duration_s=3.0)
        got = res.traces[("smc-so", i)]
        for name in ("x", "y", "heading", "speed", "omega_left", "omega_right",
                     "omega_ref_left", "omega_ref_right", "u_left", "u_right",
                     "f_hat_left", "f_hat_right", "f_hat_heading"):
            np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=0,
                                       atol=1e-6, err_msg=name)
        refs.append(ref)
    # and the keys changed the run: the same robot on a level, even floor commands otherwise
    level = run_direct(replace(load_scenario("curve"), plant=scales[0], seed=seeds[0],
                               control=sc.control), "smc-so", duration_s=3.0)
    assert np.max(np.abs(np.asarray(refs[0].u_left) - np.asarray(level.u_left))) > 0.1


@pytest.mark.parametrize(("table", "key", "value", "words"), [
    ("disturbance", "cross_slope_rad", 0.3, "must be in [-0.25, 0.25]"),
    ("disturbance", "resistance_asymmetry", 1.0, "must be in (-1, 1)"),
    ("disturbance", "resistance_asymmetry", -1.0, "must be in (-1, 1)"),
    ("sensors", "yaw_rate_bias_radps", -0.2, "must be in [-0.1, 0.1]"),
    ("sensors", "yaw_rate_bias_radps", True, "must be a number"),
])
def test_bad_world_keys_are_one_line_errors(table: str, key: str, value: object,
                                            words: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_scenario({table: {key: value}}, "x.toml")
    assert str(err.value).startswith(f"x.toml: {table}.{key} ")
    assert words in str(err.value)


def test_world_keys_parse() -> None:
    sc = parse_scenario({"disturbance": {"cross_slope_rad": -0.2, "resistance_asymmetry": 0.5},
                         "sensors": {"yaw_rate_bias_radps": 0.002}}, "x.toml")
    assert sc.disturbance.cross_slope_rad == -0.2
    assert sc.disturbance.resistance_asymmetry == 0.5
    assert sc.sensors.yaw_rate_bias_radps == 0.002
