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
numpy 2.4.6, x86-64) and pasted here. Doing less work (hoisted constants, no per-stage
list rebuilding, lighter accessors) keeps every floating-point operation and its order,
so the results are bit-for-bit the same; the tolerance of 1e-9 relative leaves room only
for a different libm or Python version (3.12's ``sum()`` of floats is compensated, for
example), not for a changed equation. If one of these fails by more than that, an
optimisation changed the arithmetic: find it, don't update the numbers.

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
            'mae_x_mm': 3.018934022279308,
            'rmse_x_mm': 3.308496438793201,
            'max_x_mm': 8.62725886999305,
            'mae_y_mm': 0.034092638916064795,
            'rmse_y_mm': 0.040218523143621066,
            'max_y_mm': 0.072326906199076,
            'mae_heading_rad': 0.00012221429600611994,
            'rmse_heading_rad': 0.00015043434862632764,
            'max_heading_rad': 0.0004305693399480056,
            'mae_longitudinal_mm': 3.018934022279308,
            'rmse_longitudinal_mm': 3.308496438793201,
            'max_longitudinal_mm': 8.62725886999305,
            'mae_lateral_mm': 0.034092638916064795,
            'rmse_lateral_mm': 0.040218523143621066,
            'max_lateral_mm': 0.072326906199076,
            'rmse_speed_radps': 0.15747123693914908,
            'control_tv_per_s': 23.789220377001158,
            'stable': True,
        },
        "sums": {
            'x': 37964.20834820632,
            'y': -0.6309778517171096,
            'heading': -0.2503891360573002,
            'u_left': 125800.14202199629,
            'u_right': 120446.73634094239,
            'f_hat_left': -142281.78028951416,
            'omega_left': 69655.25785059348,
        },
    },
    ('step', 'pid-tuned'): {
        "metrics": {
            'settling_time_s': 0.19100000000000006,
            'mae_x_mm': 6.88300270517451,
            'rmse_x_mm': 7.034288620333208,
            'max_x_mm': 9.298357416467784,
            'mae_y_mm': 0.02382535637188177,
            'rmse_y_mm': 0.028451032123503008,
            'max_y_mm': 0.052427205780769086,
            'mae_heading_rad': 7.669351047603429e-05,
            'rmse_heading_rad': 9.427939894253463e-05,
            'max_heading_rad': 0.0002789975957410749,
            'mae_longitudinal_mm': 6.88300270517451,
            'rmse_longitudinal_mm': 7.034288620333208,
            'max_longitudinal_mm': 9.298357416467784,
            'mae_lateral_mm': 0.02382535637188177,
            'rmse_lateral_mm': 0.028451032123503008,
            'max_lateral_mm': 0.052427205780769086,
            'rmse_speed_radps': 0.14867388583475621,
            'control_tv_per_s': 107.9364797265439,
            'stable': True,
        },
        "sums": {
            'x': 37888.855026494755,
            'y': -0.4132804239455133,
            'heading': -0.197410276336766,
            'u_left': 125684.94476176746,
            'u_right': 120380.55469261191,
            'f_hat_left': 0.0,
            'omega_left': 69559.62732076205,
        },
    },
    ('curve', 'smc-so'): {
        "metrics": {
            'settling_time_s': 0.14400000000000002,
            'mae_x_mm': 4.284008494978725,
            'rmse_x_mm': 4.590836529367105,
            'max_x_mm': 8.55572412289284,
            'mae_y_mm': 0.7465351781567878,
            'rmse_y_mm': 0.9134462180511859,
            'max_y_mm': 2.3379304259441014,
            'mae_heading_rad': 0.00018656915628572363,
            'rmse_heading_rad': 0.0004073515455503772,
            'max_heading_rad': 0.0026871487337238598,
            'mae_longitudinal_mm': 4.352697618752663,
            'rmse_longitudinal_mm': 4.670499238865433,
            'max_longitudinal_mm': 8.55572412289284,
            'mae_lateral_mm': 0.22491458997338976,
            'rmse_lateral_mm': 0.3108068409814087,
            'max_lateral_mm': 0.806930290820961,
            'rmse_speed_radps': 0.157618893896022,
            'control_tv_per_s': 23.127738051727704,
            'stable': True,
        },
        "sums": {
            'x': 59327.19343345736,
            'y': 6265.133599847809,
            'heading': 4217.78890615625,
            'u_left': 113138.7825511012,
            'u_right': 205958.58206280286,
            'f_hat_left': 166085.9572329081,
            'omega_left': 80740.05210058692,
        },
    },
    ('curve', 'pid-tuned'): {
        "metrics": {
            'settling_time_s': 0.19000000000000006,
            'mae_x_mm': 7.968829624759913,
            'rmse_x_mm': 8.24110129757387,
            'max_x_mm': 11.640049795790475,
            'mae_y_mm': 0.8789165875647406,
            'rmse_y_mm': 1.08253693648152,
            'max_y_mm': 2.200972454343142,
            'mae_heading_rad': 0.00010102979725439056,
            'rmse_heading_rad': 0.00017042134300131106,
            'max_heading_rad': 0.001417934797396758,
            'mae_longitudinal_mm': 7.977800425842787,
            'rmse_longitudinal_mm': 8.249923722372614,
            'max_longitudinal_mm': 11.637347723587158,
            'mae_lateral_mm': 0.7527093022689393,
            'rmse_lateral_mm': 1.0131117365592646,
            'max_lateral_mm': 2.2152148775186458,
            'rmse_speed_radps': 0.13351988332167733,
            'control_tv_per_s': 107.30156225734837,
            'stable': True,
        },
        "sums": {
            'x': 59236.92143181212,
            'y': 6261.877889267259,
            'heading': 4217.317789661097,
            'u_left': 113084.50858728006,
            'u_right': 205953.8250550576,
            'f_hat_left': 0.0,
            'omega_left': 80678.8199926915,
        },
    },
}

VIA_CAN_STEP_3S: dict[str, dict[str, float | bool]] = {
    "metrics": {
        'settling_time_s': 0.14400000000000002,
        'mae_x_mm': 4.723693991527171,
        'rmse_x_mm': 5.024559350531958,
        'max_x_mm': 8.627378333032583,
        'mae_y_mm': 0.007447946756755546,
        'rmse_y_mm': 0.010176913562639,
        'max_y_mm': 0.01982090073833248,
        'mae_heading_rad': 0.00011333447038738873,
        'rmse_heading_rad': 0.00014395223107164997,
        'max_heading_rad': 0.00029407484028331663,
        'mae_longitudinal_mm': 4.723693991527171,
        'rmse_longitudinal_mm': 5.024559350531958,
        'max_longitudinal_mm': 8.627378333032583,
        'mae_lateral_mm': 0.007447946756755546,
        'rmse_lateral_mm': 0.010176913562639,
        'max_lateral_mm': 0.01982090073833248,
        'rmse_speed_radps': 0.41914926418645526,
        'control_tv_per_s': 23.57422969187674,
        'stable': True,
    },
    "sums": {
        'x': 612.9683170317577,
        'y': 0.01644346762714933,
        'heading': -0.033335035314078304,
        'u_left': 15471.802000000001,
        'u_right': 15269.080000000002,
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
