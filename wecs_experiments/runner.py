"""Closed-loop runs in simulated time (lockstep, no CAN): vehicle ↔ controller.

Each control period k at t_k = k·dt: the controller reads the latest valid sensor
samples (motor speeds every 1 ms, attitude every 5 ms, as on the bus), computes the
valve commands, and the vehicle holds them over [t_k, t_k+1] (zero-order hold). The same
order holds when the service and the vehicle node run over CAN.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

from vehicle_sim.params import PlantParams
from vehicle_sim.vehicle import Vehicle
from wecs_experiments.trace import Trace, trace_row
from wecs_service.control.laws import PIDGains
from wecs_service.control.nominal import NominalModel
from wecs_service.control.walking import Measurement, WalkingController
from wecs_service.reference import Reference
from wecs_service.scenario import Scenario

#: Control period, s (the paper's 1 kHz).
CONTROL_PERIOD_S = 1e-3

ProgressFn = Callable[[int], None]


def run_direct(
    scenario: Scenario,
    controller: str,
    *,
    duration_s: float | None = None,
    tuned: dict[str, PIDGains] | None = None,
    progress: ProgressFn | None = None,
    progress_every: int = 500,
) -> Trace:
    """Run one controller on one scenario; return the trace at the control rate.

    ``progress`` is called with the number of control periods done since the last call.
    The controller always keeps the *nominal* model; the vehicle uses the scenario's
    plant scales. ``scenario.control.path_following`` false runs the paper's structure
    (heading loop only, the reference sampled in time); true, the controller follows the
    path with the supervisor (docs/guidance.md), and the trace's reference is the one it
    followed.
    """
    duration = scenario.duration_s if duration_s is None else duration_s
    scenario = replace(scenario, duration_s=duration)
    vehicle = Vehicle(scenario)
    machine = PlantParams()
    nominal = NominalModel.from_params(machine)
    ctrl = WalkingController(controller, nominal, tuned=tuned, machine=machine)
    ref = Reference.from_spec(scenario.reference)
    follow = scenario.control.path_following
    if follow:
        ctrl.follow(ref)
    dt = CONTROL_PERIOD_S
    n = round(duration / dt)
    rows: list[tuple[float, ...]] = []  # one per period, in Trace.field_names() order
    record = rows.append
    meas = Measurement(0.0, 0.0, 0.0, 0.0)
    heading, yaw_rate, roll = 0.0, 0.0, 0.0
    pressures = (0.0, 0.0)
    for k in range(n):
        t = k * dt
        if follow:
            u_l, u_r = ctrl.step_path(meas, t, dt)
            r = ctrl.path_sample
            assert r is not None
        else:
            r = ref.sample(t)
            u_l, u_r = ctrl.step(meas, r, dt)
        record(trace_row(t, vehicle.pose(), r, ctrl.diag, u_l, u_r))
        sample = vehicle.step(u_l, u_r, dt)
        if sample.attitude is not None:
            att = sample.attitude
            heading, yaw_rate, roll = att.heading, att.yaw_rate, att.roll
        if sample.pressures_mpa is not None:
            pressures = sample.pressures_mpa
        assert sample.motor_speeds is not None
        meas = Measurement(sample.motor_speeds[0], sample.motor_speeds[1], heading, yaw_rate,
                           *pressures, roll)
        if progress is not None and (k + 1) % progress_every == 0:
            progress(progress_every)
    if progress is not None and n % progress_every:
        progress(n % progress_every)
    return Trace.from_rows(rows)
