"""SMC-SO stays stable with the plant ±30 % off its nominal model and under a step load.

The controller keeps the nominal model while the simulated vehicle's mass (and yaw
inertia), bulk modulus and leakage are scaled by 0.7 or 1.3 (issue 2). Each run must stay
bounded (``stable``), keep its observer's neuron count within N_max and its weights within
their projection bound, and still walk: the walking speed at the end is within 10 % of
the reference on the straight, within 20 % in the curve — there the outer track's valve
is near full stroke already (steering resistance), and with 1.3× the mass plus the step
load the machine physically cannot hold 0.2 m/s (the valve saturates; not a control
failure). Runs are shortened to keep CI quick; the step load arrives at 3 s.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from wecs_experiments.metrics import compute_metrics
from wecs_experiments.runner import run_direct
from wecs_service.control.walking import HEADING_OBSERVER, SPEED_OBSERVER
from wecs_service.scenario import DisturbanceSpec, PlantScales, load_scenario

DURATION_S = 6.0

CASES = [
    ("mass", 0.7), ("mass", 1.3),
    ("bulk_modulus", 0.7), ("bulk_modulus", 1.3),
    ("leakage", 0.7), ("leakage", 1.3),
]


@pytest.mark.parametrize(("which", "scale"), CASES)
@pytest.mark.parametrize("scenario_name", ["step", "curve"])
def test_smc_so_stable_under_parameter_error(which: str, scale: float, scenario_name: str) -> None:
    sc = load_scenario(scenario_name)
    sc = replace(
        sc,
        plant=replace(PlantScales(), **{f"{which}_scale": scale}),
        disturbance=replace(sc.disturbance, load_torque_Nm=300.0, load_time_s=3.0,
                            load_side="both"),
    )
    trace = run_direct(sc, "smc-so", duration_s=DURATION_S)
    m = compute_metrics(trace, sc.reference.start_time_s)
    assert m["stable"], m
    for col, cfg in (
        (trace.neurons_left, SPEED_OBSERVER),
        (trace.neurons_right, SPEED_OBSERVER),
        (trace.neurons_heading, HEADING_OBSERVER),
    ):
        assert 1 <= col.max() <= cfg.max_neurons
    # F̂ = Σ w_j h_j with h_j ≤ 1 and |w_j| ≤ max_weight
    bound = SPEED_OBSERVER.max_weight * SPEED_OBSERVER.max_neurons
    assert max(abs(trace.f_hat_left).max(), abs(trace.f_hat_right).max()) < bound
    tail = trace.t > DURATION_S - 1.0
    speed = float(trace.speed[tail].mean())
    tol = 0.10 if scenario_name == "step" else 0.20
    assert math.isclose(speed, sc.reference.speed_mps, rel_tol=tol), speed


def test_flat_floor_step_load_rejected() -> None:
    """A 600 N·m step on both motors (≈ 2× the rolling load) is absorbed: the speed
    returns to within 5 % of the reference within 2 s and the run stays bounded."""
    sc = replace(
        load_scenario("step"),
        disturbance=DisturbanceSpec(roughness=0.0, load_torque_Nm=600.0, load_time_s=2.0),
    )
    trace = run_direct(sc, "smc-so", duration_s=5.0)
    m = compute_metrics(trace, sc.reference.start_time_s)
    assert m["stable"]
    late = trace.t > 4.0
    assert abs(float(trace.speed[late].mean()) - 0.2) < 0.01
