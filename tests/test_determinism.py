"""Golden values: the performance work (issue 6, docs/performance.md) changed no number.

The values below were computed with the code *before* any optimisation (commit 8cd3e85,
CPython 3.11.7, x86-64, glibc 2.36) and pasted here; the optimised code must reproduce them.
Doing less work (hoisted constants, no per-stage list rebuilding, lighter accessors) keeps
every floating-point operation and its order, so the results are bit-for-bit the same; the
tolerance of 1e-9 relative leaves room only for a different libm or Python version (3.12's
``sum()`` of floats is compensated, for example), not for a changed equation. If one of
these fails by more than that, an optimisation changed the arithmetic: find it, don't
update the numbers.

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
            'settling_time_s': 0.14500000000000002,
            'mae_x_mm': 3.0277834893192868,
            'rmse_x_mm': 3.3132034566499575,
            'max_x_mm': 8.648317187603602,
            'mae_y_mm': 0.012933508144473947,
            'rmse_y_mm': 0.016633359393651983,
            'max_y_mm': 0.03994562385915013,
            'mae_heading_rad': 0.00011806942245989774,
            'rmse_heading_rad': 0.00014583539200123378,
            'max_heading_rad': 0.00036242430131138955,
            'mae_longitudinal_mm': 3.0277834893192868,
            'rmse_longitudinal_mm': 3.3132034566499575,
            'max_longitudinal_mm': 8.648317187603602,
            'mae_lateral_mm': 0.012933508144473947,
            'rmse_lateral_mm': 0.016633359393651983,
            'max_lateral_mm': 0.03994562385915013,
            'rmse_speed_radps': 0.15889929434491715,
            'control_tv_per_s': 23.38876136451482,
            'stable': True,
        },
        "sums": {
            'x': 37964.033226705986,
            'y': -0.1963559723399066,
            'heading': -0.1871670785171805,
            'u_left': 125909.10128253569,
            'u_right': 120363.3772417781,
            'f_hat_left': -143748.1983016004,
            'omega_left': 69654.93598978946,
        },
    },
    ('step', 'pid-tuned'): {
        "metrics": {
            'settling_time_s': 0.19100000000000006,
            'mae_x_mm': 6.887163432193917,
            'rmse_x_mm': 7.034476587823901,
            'max_x_mm': 9.28514934348934,
            'mae_y_mm': 0.01097533065406593,
            'rmse_y_mm': 0.013733122336414329,
            'max_y_mm': 0.032278513087487304,
            'mae_heading_rad': 6.479487237445916e-05,
            'rmse_heading_rad': 8.122263790320254e-05,
            'max_heading_rad': 0.00023551806066785005,
            'mae_longitudinal_mm': 6.887163432193917,
            'rmse_longitudinal_mm': 7.034476587823901,
            'max_longitudinal_mm': 9.28514934348934,
            'mae_lateral_mm': 0.01097533065406593,
            'rmse_lateral_mm': 0.013733122336414329,
            'max_lateral_mm': 0.032278513087487304,
            'rmse_speed_radps': 0.14918586685942517,
            'control_tv_per_s': 106.22711555404739,
            'stable': True,
        },
        "sums": {
            'x': 37888.75840287983,
            'y': -0.17977305269353844,
            'heading': -0.15459953782554553,
            'u_left': 125758.51766129791,
            'u_right': 120308.69886590664,
            'f_hat_left': 0.0,
            'omega_left': 69560.93141181514,
        },
    },
    ('curve', 'smc-so'): {
        "metrics": {
            'settling_time_s': 0.14400000000000002,
            'mae_x_mm': 4.1606296066832655,
            'rmse_x_mm': 4.473657526527431,
            'max_x_mm': 8.586066966664527,
            'mae_y_mm': 0.6639049232286249,
            'rmse_y_mm': 0.8351851463136795,
            'max_y_mm': 2.1788987413051686,
            'mae_heading_rad': 0.00016267407199318837,
            'rmse_heading_rad': 0.0003179713058437159,
            'max_heading_rad': 0.0021234834423140723,
            'mae_longitudinal_mm': 4.215947830617148,
            'rmse_longitudinal_mm': 4.538774834215146,
            'max_longitudinal_mm': 8.586066966664527,
            'mae_lateral_mm': 0.2331708879634845,
            'rmse_lateral_mm': 0.33266935171999457,
            'max_lateral_mm': 0.870373536938444,
            'rmse_speed_radps': 0.15551391153026498,
            'control_tv_per_s': 23.69188807273901,
            'stable': True,
        },
        "sums": {
            'x': 59330.21395861425,
            'y': 6267.1490697791405,
            'heading': 4218.356274189029,
            'u_left': 113204.73502487689,
            'u_right': 205886.57034024165,
            'f_hat_left': 165361.2071686327,
            'omega_left': 80745.08388527966,
        },
    },
    ('curve', 'pid-tuned'): {
        "metrics": {
            'settling_time_s': 0.19100000000000006,
            'mae_x_mm': 7.973007689961728,
            'rmse_x_mm': 8.24168534860764,
            'max_x_mm': 11.66844174802062,
            'mae_y_mm': 0.856014106187054,
            'rmse_y_mm': 1.0605006998363373,
            'max_y_mm': 2.17320954479272,
            'mae_heading_rad': 0.00010464385597100688,
            'rmse_heading_rad': 0.00015220639824834302,
            'max_heading_rad': 0.0011846336465323167,
            'mae_longitudinal_mm': 7.9775863500209,
            'rmse_longitudinal_mm': 8.245494283812315,
            'max_longitudinal_mm': 11.653598464320051,
            'mae_lateral_mm': 0.7702998085762565,
            'rmse_lateral_mm': 1.0304674354027934,
            'max_lateral_mm': 2.251447397770154,
            'rmse_speed_radps': 0.13476588976634338,
            'control_tv_per_s': 107.29862666198552,
            'stable': True,
        },
        "sums": {
            'x': 59236.80583069151,
            'y': 6262.426625583561,
            'heading': 4217.484749789707,
            'u_left': 113138.18825962054,
            'u_right': 205881.8828713213,
            'f_hat_left': 0.0,
            'omega_left': 80679.24476914186,
        },
    },
}

VIA_CAN_STEP_3S: dict[str, dict[str, float | bool]] = {
    "metrics": {
        'settling_time_s': 0.14500000000000002,
        'mae_x_mm': 4.794477842731475,
        'rmse_x_mm': 5.090004319520338,
        'max_x_mm': 8.649466468420327,
        'mae_y_mm': 0.006824063582910961,
        'rmse_y_mm': 0.009221364166636933,
        'max_y_mm': 0.02031215367377596,
        'mae_heading_rad': 0.00013627625723667704,
        'rmse_heading_rad': 0.00015728535150791043,
        'max_heading_rad': 0.00033900219625668053,
        'mae_longitudinal_mm': 4.794477842731475,
        'rmse_longitudinal_mm': 5.090004319520338,
        'max_longitudinal_mm': 8.649466468420327,
        'mae_lateral_mm': 0.006824063582910961,
        'rmse_lateral_mm': 0.009221364166636933,
        'max_lateral_mm': 0.02031215367377596,
        'rmse_speed_radps': 0.42003308330843675,
        'control_tv_per_s': 23.010404161664678,
        'stable': True,
    },
    "sums": {
        'x': 612.7888576393252,
        'y': -0.0009997111276780907,
        'heading': -0.11376534474780739,
        'u_left': 15477.403,
        'u_right': 15261.238000000001,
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
