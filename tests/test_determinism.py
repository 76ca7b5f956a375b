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
SMC-SO 1.222e-4 → 1.245e-4 rad, X MAE 3.019 → 3.025 mm). Doing less work (hoisted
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
    'roll_rad': -0.00016736679931056363,
    'load_torque_left': 325.00537887478714,
    'load_torque_right': -10.809552322981293,
}

RUNS: dict[tuple[str, str], dict[str, dict[str, float | bool]]] = {
    ('step', 'smc-so'): {
        "metrics": {
            'settling_time_s': 0.14400000000000002,
            'mae_x_mm': 3.025263629795673,
            'rmse_x_mm': 3.314255060871174,
            'max_x_mm': 8.627294947270165,
            'mae_y_mm': 0.03364031007131028,
            'rmse_y_mm': 0.039668468181184725,
            'max_y_mm': 0.07090314129216103,
            'mae_heading_rad': 0.00012449968865991788,
            'rmse_heading_rad': 0.0001532437212368084,
            'max_heading_rad': 0.000437182414684357,
            'mae_longitudinal_mm': 3.025263629795673,
            'rmse_longitudinal_mm': 3.314255060871174,
            'max_longitudinal_mm': 8.627294947270165,
            'mae_lateral_mm': 0.03364031007131028,
            'rmse_lateral_mm': 0.039668468181184725,
            'max_lateral_mm': 0.07090314129216103,
            'rmse_speed_radps': 0.15753369644873957,
            'control_tv_per_s': 23.786987623843988,
            'stable': True,
        },
        "sums": {
            'x': 37964.084915165935,
            'y': -0.6196042557891805,
            'heading': -0.2525547841028254,
            'u_left': 125800.94065039691,
            'u_right': 120447.03297801553,
            'f_hat_left': -142291.8771876265,
            'omega_left': 69655.14371012546,
        },
    },
    ('step', 'pid-tuned'): {
        "metrics": {
            'settling_time_s': 0.19100000000000006,
            'mae_x_mm': 6.885706245139832,
            'rmse_x_mm': 7.036988998971,
            'max_x_mm': 9.299021158586385,
            'mae_y_mm': 0.02329440230282942,
            'rmse_y_mm': 0.02784148365013346,
            'max_y_mm': 0.05260952421567075,
            'mae_heading_rad': 7.85390956162927e-05,
            'rmse_heading_rad': 9.648822415577507e-05,
            'max_heading_rad': 0.0002822618062537555,
            'mae_longitudinal_mm': 6.885706245139832,
            'rmse_longitudinal_mm': 7.036988998971,
            'max_longitudinal_mm': 9.299021158586385,
            'mae_lateral_mm': 0.02329440230282942,
            'rmse_lateral_mm': 0.02784148365013346,
            'max_lateral_mm': 0.05260952421567075,
            'rmse_speed_radps': 0.14867427061257937,
            'control_tv_per_s': 107.94721825554525,
            'stable': True,
        },
        "sums": {
            'x': 37888.8022864317,
            'y': -0.3988610659491689,
            'heading': -0.19895219707381212,
            'u_left': 125684.25095572267,
            'u_right': 120381.3823157225,
            'f_hat_left': 0.0,
            'omega_left': 69559.64680778692,
        },
    },
    ('curve', 'smc-so'): {
        "metrics": {
            'settling_time_s': 0.14400000000000002,
            'mae_x_mm': 4.2681758787263435,
            'rmse_x_mm': 4.5761131196171565,
            'max_x_mm': 8.556254632916739,
            'mae_y_mm': 0.7476732314896551,
            'rmse_y_mm': 0.9146062222197993,
            'max_y_mm': 2.3377429761375357,
            'mae_heading_rad': 0.00018883438566418248,
            'rmse_heading_rad': 0.0004096109057705174,
            'max_heading_rad': 0.0026953112448188273,
            'mae_longitudinal_mm': 4.337484767712868,
            'rmse_longitudinal_mm': 4.656484263654113,
            'max_longitudinal_mm': 8.556254632916739,
            'mae_lateral_mm': 0.22234101570244474,
            'rmse_lateral_mm': 0.3073599316713696,
            'max_lateral_mm': 0.8003875828488348,
            'rmse_speed_radps': 0.15770541363847398,
            'control_tv_per_s': 23.114437184062922,
            'stable': True,
        },
        "sums": {
            'x': 59327.58132640197,
            'y': 6265.106010291475,
            'heading': 4217.7865601295325,
            'u_left': 113139.39135453278,
            'u_right': 205959.5574726346,
            'f_hat_left': 166084.29118787972,
            'omega_left': 80740.44841069238,
        },
    },
    ('curve', 'pid-tuned'): {
        "metrics": {
            'settling_time_s': 0.19000000000000006,
            'mae_x_mm': 7.968038140950799,
            'rmse_x_mm': 8.239966679574069,
            'max_x_mm': 11.636043622797132,
            'mae_y_mm': 0.8797422953948,
            'rmse_y_mm': 1.083376793755875,
            'max_y_mm': 2.1998293585457906,
            'mae_heading_rad': 0.00010284053886487901,
            'rmse_heading_rad': 0.00017246470470017297,
            'max_heading_rad': 0.0014257721266754215,
            'mae_longitudinal_mm': 7.977225066316165,
            'rmse_longitudinal_mm': 8.249049160372715,
            'max_longitudinal_mm': 11.63320125776585,
            'mae_lateral_mm': 0.7518675800690033,
            'rmse_lateral_mm': 1.0119012340607052,
            'max_lateral_mm': 2.214811254864137,
            'rmse_speed_radps': 0.1335210335244605,
            'control_tv_per_s': 107.29563569622567,
            'stable': True,
        },
        "sums": {
            'x': 59236.9408210485,
            'y': 6261.859066703375,
            'heading': 4217.317354368061,
            'u_left': 113083.68315023734,
            'u_right': 205955.2533111435,
            'f_hat_left': 0.0,
            'omega_left': 80678.88739751946,
        },
    },
}

VIA_CAN_STEP_3S: dict[str, dict[str, float | bool]] = {
    "metrics": {
        'settling_time_s': 0.14400000000000002,
        'mae_x_mm': 4.7244739722291,
        'rmse_x_mm': 5.024774480153894,
        'max_x_mm': 8.627284153562277,
        'mae_y_mm': 0.007941019103048938,
        'rmse_y_mm': 0.01081555300228167,
        'max_y_mm': 0.02092357468416028,
        'mae_heading_rad': 0.00011565090770050607,
        'rmse_heading_rad': 0.00014693388375836637,
        'max_heading_rad': 0.00029823746178919155,
        'mae_longitudinal_mm': 4.7244739722291,
        'rmse_longitudinal_mm': 5.024774480153894,
        'max_longitudinal_mm': 8.627284153562277,
        'mae_lateral_mm': 0.007941019103048938,
        'rmse_lateral_mm': 0.01081555300228167,
        'max_lateral_mm': 0.02092357468416028,
        'rmse_speed_radps': 0.4191855277700899,
        'control_tv_per_s': 23.569427771108575,
        'stable': True,
    },
    "sums": {
        'x': 612.9663769419235,
        'y': 0.01808117125744402,
        'heading': -0.029570911188922758,
        'u_left': 15472.486,
        'u_right': 15268.378,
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
