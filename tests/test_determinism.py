"""Golden values: the performance work (issue 6, docs/performance.md) changed no number.

The plant values below were computed with the code *before* any optimisation (commit
8cd3e85, CPython 3.11.7, x86-64, glibc 2.36) and pasted here; the optimised code must
reproduce them. The closed-loop values (``RUNS``, ``VIA_CAN_STEP_3S``) moved once,
deliberately, in issue 14: the sensor noise no longer comes from ``random.Random(seed)``
(which the batch had to replay with a compiled Mersenne Twister + Box–Muller clone) but
from one ``numpy.random.Generator`` per robot and sensor group, drawn in blocks on both
paths (``vehicle_sim.sensors.NoiseStreams``, docs/model.md "Sensor noise"). Same
distributions, other draws: the noise-dominated figures (lateral error of ``step``,
hundredths of a millimetre) changed by up to a factor 2.6, the others by a few per cent
(docs/results.md). They were recomputed with the code of that change (CPython 3.11.7,
numpy 2.4.6, x86-64) and pasted here. They moved a second time, deliberately, in issue
11: the heading filter estimates the gyro's bias (``law_kernels.heading_filter``, T_b =
5 s), which passes a little of the heading sensor's noise on (heading MAE of ``step``
SMC-SO 1.222e-4 → 1.245e-4 rad, X MAE 3.019 → 3.025 mm). The SMC-SO values moved a
third time, deliberately, in issue 11: the speed observers' load-pressure input is
normalised by the supply pressure, 20 MPa, no longer by 10 MPa
(``walking.SPEED_INPUT_SCALE``: at the old scale SMC-SO's inner-track speed loop
limit-cycled near standstill in tight turns). X MAE of ``step`` 3.025 → 2.951 mm, of
``curve`` 4.268 → 4.419 mm; the tuned PID did not move. They moved a fourth time,
deliberately, in issue 11: the load pressure is no longer an input of either observer
(``walking.SPEED_INPUT_SCALE``: in the reduced model the pressure follows the valve
command, so F̂(p) closed an inner loop that limit-cycled in sustained tight turns at any
scale tried). X MAE of ``step`` 2.951 → 2.991 mm, of ``curve`` 4.419 → 4.537 mm, Y MAE of
``curve`` 0.790 → 0.798 mm; the tuned PID did not move. All four moved, deliberately, in
issue 11: the M/T encoder no longer takes the count at the first sample for an edge
(``vehicle_sim/encoder_kernel.py``), so the first real edge is not timed from it (a motor
settling back across its starting boundary read −6.8 rad/s); every run's first readings
after standstill change, e.g. X MAE of ``step`` pid-tuned 6.89 → 6.78 mm, SMC-SO 2.991 →
2.979 mm, ``curve`` pid-tuned 7.97 → 7.85 mm. The SMC-SO ``curve`` values moved once more,
deliberately, in issue 11: the speed observers take the reference yaw rate as a third
input (``walking.SPEED_INPUT_SCALE``), X MAE 4.540 → 4.542 mm, Y MAE 0.798 → 0.794 mm;
``step`` (no turn, ω_z,ref = 0) did not move. The plant's ``roll_rad`` changed sign, deliberately,
in issue 11: the roll is now + with the right side down, as the Attitude frame defines it
(``wecs_service/wecs.dbc``; ``plant_kernel.roll_angle``). Doing less work (hoisted
constants, no per-stage list rebuilding, lighter accessors) keeps every floating-point
operation and its order, so the results are bit-for-bit the same; the tolerance of 1e-9
relative leaves room only for a different libm or Python version (3.12's ``sum()`` of
floats is compensated, for example), not for a changed equation. If one of these fails
by more than that, an optimisation changed the arithmetic: find it, don't update the
numbers.

Covered: a 3 s plant run with a varying command, step load and slip change (state vector
and every ``Truth`` field); a 2 s run with the spool end stops hit and a stuck spool; the
full-length lockstep runs of ``step`` and ``curve`` with SMC-SO and the tuned PID (every
metric and column sums of the trace, which also exercise the sensor models and their
noise); 3 s of ``step`` with SMC-SO through CAN. The closed-loop runs are in the paper's
structure (``[control] path_following = false``): the goldens predate the path-following
mode, which is the default since issue 11 and is tested in tests/test_guidance.py.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vehicle_sim.params import PlantParams
from vehicle_sim.plant import Plant
from wecs_experiments.can_runner import run_via_can
from wecs_experiments.metrics import compute_metrics
from wecs_experiments.runner import run_direct
from wecs_experiments.trace import Trace
from wecs_service.scenario import ControlSpec, DisturbanceSpec, Scenario, load_scenario

REL = 1e-9
ABS = 1e-15

PLANT_3S_STATE = [
    0.5237229503870916,
    0.13967948856998874,
    2.2179901386227936,
    -3.3632358627291032,
    8288115.855174228,
    -5820034.919308929,
    1.811156740377408,
    1.6275094078320247,
    2.927841749083152,
    3.485715853011649,
    0.1787430481932083,
    -0.0003177674357047825,
    0.014959128380663692,
]

PLANT_3S_TRUTH: dict[str, float | bool] = {
    't': 2.9999999999997806,
    'x_m': 0.1787430481932083,
    'y_m': -0.0003177674357047825,
    'heading_rad': 0.014959128380663692,
    'speed_mps': 0.0960877827929939,
    'yaw_rate_radps': -0.004547271970523865,
    'omega_left': 1.811156740377408,
    'omega_right': 1.6275094078320247,
    'theta_left': 2.927841749083152,
    'theta_right': 3.485715853011649,
    'pressure_left_pa': 8288115.855174228,
    'pressure_right_pa': -5820034.919308929,
    'spool_left': 0.5237229503870916,
    'spool_right': 0.13967948856998874,
    'track_speed_left_mps': 0.10142477746113486,
    'track_speed_right_mps': 0.0911405268385934,
    'pitch_rad': 0.0008860001424845992,
    'roll_rad': 0.00016736679931056363,
    'load_torque_left': 325.00537887478714,
    'load_torque_right': -10.809552322981293,
}

RUNS: dict[tuple[str, str], dict[str, dict[str, float | bool]]] = {
    ('step', 'smc-so'): {
        "metrics": {
            'settling_time_s': 0.14300000000000002,
            'mae_x_mm': 2.978828114745924,
            'rmse_x_mm': 3.260674458086246,
            'max_x_mm': 8.544110528510135,
            'mae_y_mm': 0.03334622165639377,
            'rmse_y_mm': 0.03934311926509258,
            'max_y_mm': 0.07058374026338446,
            'mae_heading_rad': 0.00012585860826058032,
            'rmse_heading_rad': 0.00015486127128025976,
            'max_heading_rad': 0.0004379809919350719,
            'mae_longitudinal_mm': 2.978828114745924,
            'rmse_longitudinal_mm': 3.260674458086246,
            'max_longitudinal_mm': 8.544110528510135,
            'mae_lateral_mm': 0.03334622165639377,
            'rmse_lateral_mm': 0.03934311926509258,
            'max_lateral_mm': 0.07058374026338446,
            'rmse_speed_radps': 0.15812605161733134,
            'control_tv_per_s': 24.04803472537888,
            'stable': True,
        },
        "sums": {
            'x': 37964.99083580583,
            'y': -0.6137579353841507,
            'heading': -0.2483563489127446,
            'u_left': 125803.17679925528,
            'u_right': 120444.30302920082,
            'f_hat_left': -142292.9378305435,
            'omega_left': 69655.59892206616,
        },
    },
    ('step', 'pid-tuned'): {
        "metrics": {
            'settling_time_s': 0.19100000000000006,
            'mae_x_mm': 6.776975232742077,
            'rmse_x_mm': 6.93081542403278,
            'max_x_mm': 9.194573546404072,
            'mae_y_mm': 0.022896081982097544,
            'rmse_y_mm': 0.027529312788715534,
            'max_y_mm': 0.05241218457027435,
            'mae_heading_rad': 7.880158714825316e-05,
            'rmse_heading_rad': 9.672036450907896e-05,
            'max_heading_rad': 0.00028192200271881155,
            'mae_longitudinal_mm': 6.776975232742077,
            'rmse_longitudinal_mm': 6.93081542403278,
            'max_longitudinal_mm': 9.194573546404072,
            'mae_lateral_mm': 0.022896081982097544,
            'rmse_lateral_mm': 0.027529312788715534,
            'max_lateral_mm': 0.05241218457027435,
            'rmse_speed_radps': 0.14896678297902322,
            'control_tv_per_s': 107.89570319282399,
            'stable': True,
        },
        "sums": {
            'x': 37890.924361867605,
            'y': -0.3827692866281212,
            'heading': -0.19743804415166472,
            'u_left': 125690.96505492672,
            'u_right': 120394.32077755581,
            'f_hat_left': 0.0,
            'omega_left': 69561.51477404899,
        },
    },
    ('curve', 'smc-so'): {
        "metrics": {
            'settling_time_s': 0.14200000000000002,
            'mae_x_mm': 4.5420801884451985,
            'rmse_x_mm': 4.822108316030465,
            'max_x_mm': 8.467129734379542,
            'mae_y_mm': 0.7940771929928433,
            'rmse_y_mm': 0.9570360334551393,
            'max_y_mm': 2.314633865693083,
            'mae_heading_rad': 0.00019116401666509304,
            'rmse_heading_rad': 0.00043703330612806504,
            'max_heading_rad': 0.00292208252261217,
            'mae_longitudinal_mm': 4.612186732260158,
            'rmse_longitudinal_mm': 4.903685671984672,
            'max_longitudinal_mm': 8.601014637217679,
            'mae_lateral_mm': 0.255624240285022,
            'rmse_lateral_mm': 0.35001915838117753,
            'max_lateral_mm': 0.8979428305204533,
            'rmse_speed_radps': 0.1562909824886737,
            'control_tv_per_s': 23.49782871797374,
            'stable': True,
        },
        "sums": {
            'x': 59320.871861986845,
            'y': 6263.969816146566,
            'heading': 4217.6356083477785,
            'u_left': 113147.40703188858,
            'u_right': 205947.82113384834,
            'f_hat_left': 164719.97501404496,
            'omega_left': 80737.62963632314,
        },
    },
    ('curve', 'pid-tuned'): {
        "metrics": {
            'settling_time_s': 0.19000000000000006,
            'mae_x_mm': 7.850575688008336,
            'rmse_x_mm': 8.126678735828989,
            'max_x_mm': 11.522614304995571,
            'mae_y_mm': 0.8798949946293698,
            'rmse_y_mm': 1.0838147589853433,
            'max_y_mm': 2.2016308448018496,
            'mae_heading_rad': 0.00010318230416924227,
            'rmse_heading_rad': 0.00017273310819779366,
            'max_heading_rad': 0.0014263624158346341,
            'mae_longitudinal_mm': 7.862330481444386,
            'rmse_longitudinal_mm': 8.138857151037646,
            'max_longitudinal_mm': 11.528313527572541,
            'mae_lateral_mm': 0.7321964093571705,
            'rmse_lateral_mm': 0.9882135306568354,
            'max_lateral_mm': 2.1715906631912545,
            'rmse_speed_radps': 0.1338679076171147,
            'control_tv_per_s': 107.22491034203424,
            'stable': True,
        },
        "sums": {
            'x': 59239.82340721236,
            'y': 6261.859050062586,
            'heading': 4217.317801460176,
            'u_left': 113093.74492378536,
            'u_right': 205964.521572531,
            'f_hat_left': 0.0,
            'omega_left': 80680.91866366315,
        },
    },
}

VIA_CAN_STEP_3S: dict[str, dict[str, float | bool]] = {
    "metrics": {
        'settling_time_s': 0.14300000000000002,
        'mae_x_mm': 4.328010864205817,
        'rmse_x_mm': 4.641608522677809,
        'max_x_mm': 8.54430897228448,
        'mae_y_mm': 0.008332062680419717,
        'rmse_y_mm': 0.011351860736914292,
        'max_y_mm': 0.021774558965101148,
        'mae_heading_rad': 0.00011817446243902177,
        'rmse_heading_rad': 0.00015029798140134095,
        'max_heading_rad': 0.0003091294350126291,
        'mae_longitudinal_mm': 4.328010864205817,
        'rmse_longitudinal_mm': 4.641608522677809,
        'max_longitudinal_mm': 8.54430897228448,
        'mae_lateral_mm': 0.008332062680419717,
        'rmse_lateral_mm': 0.011351860736914292,
        'max_lateral_mm': 0.021774558965101148,
        'rmse_speed_radps': 0.41924832738249157,
        'control_tv_per_s': 23.796718687475007,
        'stable': True,
    },
    "sums": {
        'x': 613.9579333397271,
        'y': 0.018912639057406467,
        'heading': -0.028614085768917996,
        'u_left': 15481.369000000002,
        'u_right': 15275.811,
    },
}


STUCK_2S_STATE = [
    -0.3999999999999999, 0.3, -8.719671245021588e-15, 0.0, -13610558.749967773,
    13013501.92661294, -0.5623339205863348, 0.294735087658444, 2.027845738438087,
    2.7878949826740453, 0.13433342680239954, -0.00026162390652683586, 0.022549859339604704,
]
STUCK_2S_SPEED = -0.007710405912471291
STUCK_2S_PITCH = 0.0003064659585384833


def _close(actual: float | bool, expected: float | bool) -> bool:
    if isinstance(expected, bool) or isinstance(actual, bool):
        return actual == expected
    if math.isnan(expected):
        return math.isnan(actual)
    return math.isclose(actual, expected, rel_tol=REL, abs_tol=ABS)


def _assert_all_close(actual: dict[str, float | bool], expected: dict[str, float | bool],
                      what: str) -> None:
    assert actual.keys() == expected.keys(), what
    wrong = {k: (actual[k], v) for k, v in expected.items() if not _close(actual[k], v)}
    assert not wrong, f"{what}: (actual, golden) differ: {wrong}"


def _indexed(values: list[float]) -> dict[str, float | bool]:
    return {f"state[{i}]": v for i, v in enumerate(values)}


def _sums(trace: Trace, names: dict[str, float | bool]) -> dict[str, float | bool]:
    return {name: float(np.sum(getattr(trace, name))) for name in names}


def test_plant_3s_matches_golden() -> None:
    """Varying commands on a rough floor with a step load (1.5 s) and a slip change (2 s)."""
    dist = DisturbanceSpec(roughness=1.0, load_torque_Nm=300.0, load_time_s=1.5,
                           load_side="left", slip_change_time_s=2.0, slip_change_scale=1.5)
    plant = Plant(PlantParams(), dist, seed=3)
    for k in range(3000):
        t = k * 1e-3
        plant.step(6.0 * math.sin(2 * math.pi * 0.7 * t) + 2.0,
                   5.0 * math.cos(2 * math.pi * 1.1 * t) + 2.5, 1e-3)
    _assert_all_close(_indexed(plant.state), _indexed(PLANT_3S_STATE), "state")
    truth = {k: float(v) for k, v in dataclasses.asdict(plant.truth()).items()}
    _assert_all_close(truth, PLANT_3S_TRUTH, "truth")


def test_plant_end_stops_and_stuck_spool_match_golden() -> None:
    """Full-stroke commands (spool end stops), then the right spool sticks at 0.3 (1 s)."""
    plant = Plant(PlantParams(), DisturbanceSpec(roughness=0.5), seed=5)
    for k in range(2000):
        if k == 1000:
            plant.stuck[1] = 0.3
        plant.step(9.5 if k < 600 else -4.0, 12.0 if k < 300 else 3.0, 1e-3)
    _assert_all_close(_indexed(plant.state), _indexed(STUCK_2S_STATE), "state")
    truth = plant.truth()
    assert _close(truth.speed_mps, STUCK_2S_SPEED)
    assert _close(truth.pitch_rad, STUCK_2S_PITCH)


def _paper(name: str) -> Scenario:
    """A built-in scenario in the paper's structure."""
    return dataclasses.replace(load_scenario(name), control=ControlSpec(path_following=False))


@pytest.mark.parametrize(("scenario", "controller"), list(RUNS))
def test_run_direct_full_duration_matches_golden(scenario: str, controller: str) -> None:
    sc = _paper(scenario)
    trace = run_direct(sc, controller)
    golden = RUNS[(scenario, controller)]
    _assert_all_close(compute_metrics(trace, sc.reference.start_time_s), golden["metrics"],
                      "metrics")
    _assert_all_close(_sums(trace, golden["sums"]), golden["sums"], "trace sums")


def test_run_via_can_matches_golden() -> None:
    sc = _paper("step")
    trace = run_via_can(sc, "smc-so", duration_s=3.0)
    _assert_all_close(compute_metrics(trace, sc.reference.start_time_s),
                      VIA_CAN_STEP_3S["metrics"], "metrics")
    _assert_all_close(_sums(trace, VIA_CAN_STEP_3S["sums"]), VIA_CAN_STEP_3S["sums"],
                      "trace sums")
