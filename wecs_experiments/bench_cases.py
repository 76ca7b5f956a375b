"""The measurements of ``wecs-bench`` (see ``docs/performance.md``).

Each function measures one figure ``reps`` times in this process and returns a
:class:`Figure`: the median over the repetitions as ``value``, every repetition and what
was measured in ``details``. Times are wall-clock (:func:`time.perf_counter`) unless a
name says ``cpu`` (:func:`time.process_time`, this process only, so a busy machine slows
the wall figures but hardly the CPU ones).

- :func:`control_cycle` — one service control cycle in-process, no bus: decode a
  MotorSpeeds, an Attitude and a LoadPressures frame through the
  :class:`~wecs_service.protocol.FrameValidator`, sample the reference, step SMC-SO on both
  loops (:meth:`~wecs_service.control.walking.WalkingController.step`), encode one
  ValveCommand. The frames are recorded once from a closed-loop lockstep run (so the
  observers grow as in a real run) and replayed into a fresh controller per repetition.
- the real-time figures (the service and the vehicle node in real time, the timer
  probe): :mod:`wecs_experiments.bench_realtime`.
- :func:`lockstep_rtf` — simulated s per wall s of ``run_direct`` / ``run_via_can``.
- :func:`batch_rate` — robot-seconds per wall second of ``wecs_experiments.batch``.
- :func:`solve_ivp_comparison` — the plant's fixed-step RK4 against SciPy's RK45.
- :func:`bus_load_figure` — the DBC's worst-case bus load at 1 Mbit/s.
"""

from __future__ import annotations

import gc
import math
import os
import platform
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vehicle_sim.params import PlantParams
from vehicle_sim.plant import Plant
from vehicle_sim.vehicle import Vehicle
from wecs_experiments.can_runner import run_via_can
from wecs_experiments.runner import CONTROL_PERIOD_S, run_direct
from wecs_service.control.nominal import NominalModel
from wecs_service.control.walking import Measurement, WalkingController
from wecs_service.protocol import DecodedFrame, FrameValidator, TxCounter, bus_load, default_codec
from wecs_service.reference import Reference
from wecs_service.scenario import PlantScales, Scenario, load_scenario

#: Scenario and controller of every closed-loop measurement.
SCENARIO = "step"
CONTROLLER = "smc-so"
#: Simulated length of the untimed warm-up run before the lockstep repetitions, s.
WARMUP_S = 0.05
#: Shortest batch run, s (the step scenario's metrics need samples after its 0.5 s step).
BATCH_MIN_S = 1.0


@dataclass
class Figure:
    """One measured figure: the median over repetitions, and how it was obtained."""

    value: float | None
    details: dict[str, Any] = field(default_factory=dict)


def median(values: Sequence[float]) -> float:
    """Median of ``values`` (NaN if empty)."""
    return float(statistics.median(values)) if values else math.nan


def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0..100, linear interpolation) of ``values``."""
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


def machine_info() -> dict[str, Any]:
    """What the figures were measured on."""
    usable: int | None
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        usable = os.cpu_count()
    model = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")),
                         "")
    except OSError:
        pass
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": model or platform.processor(),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "cpu_count": usable,
        "os_cpu_count": os.cpu_count(),
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
    }


# -- control cycle ---------------------------------------------------------------------

def _record_sensor_frames(scenario: Scenario, cycles: int) -> list[list[tuple[int, bytes]]]:
    """Per cycle, one MotorSpeeds, Attitude and LoadPressures frame (id, payload).

    From a closed-loop lockstep run of :data:`CONTROLLER` on ``scenario``: attitude and
    pressures keep their last sample between their (slower) periods, so every cycle
    decodes all three, each with the next E2E counter.
    """
    codec = default_codec()
    vehicle = Vehicle(scenario)
    nominal = NominalModel.from_params(PlantParams())
    ctrl = WalkingController(CONTROLLER, nominal)
    ref = Reference.from_spec(scenario.reference)
    counters = {name: TxCounter() for name in ("MotorSpeeds", "Attitude", "LoadPressures")}
    ids = {name: codec.frame_id(name) for name in counters}
    dt = CONTROL_PERIOD_S
    att = {"Heading": 0.0, "YawRate": 0.0, "Pitch": 0.0, "Roll": 0.0}
    pres = {"LeftPressure": 0.0, "RightPressure": 0.0}
    meas = Measurement(0.0, 0.0, 0.0, 0.0)
    frames: list[list[tuple[int, bytes]]] = []
    for k in range(cycles):
        u_l, u_r = ctrl.step(meas, ref.sample(k * dt), dt)
        sample = vehicle.step(u_l, u_r, dt)
        assert sample.motor_speeds is not None
        if sample.attitude is not None:
            a = sample.attitude
            att = {"Heading": a.heading, "YawRate": a.yaw_rate, "Pitch": a.pitch,
                   "Roll": a.roll}
        if sample.pressures_mpa is not None:
            pres = {"LeftPressure": sample.pressures_mpa[0],
                    "RightPressure": sample.pressures_mpa[1]}
        speeds = {"LeftSpeed": sample.motor_speeds[0], "RightSpeed": sample.motor_speeds[1]}
        meas = Measurement(speeds["LeftSpeed"], speeds["RightSpeed"], att["Heading"],
                           att["YawRate"], pres["LeftPressure"], pres["RightPressure"],
                           att["Roll"])
        frames.append([
            (ids[name], codec.encode(name, values, counters[name].next()))
            for name, values in (("MotorSpeeds", speeds), ("Attitude", att),
                                 ("LoadPressures", pres))
        ])
    return frames


def _replay_cycles(scenario: Scenario,
                   frames: list[list[tuple[int, bytes]]]) -> tuple[list[float], list[float]]:
    """Wall and CPU (this thread) time of every cycle, µs, of a fresh validator and
    controller fed with ``frames``."""
    codec = default_codec()
    validator = FrameValidator(codec)
    ctrl = WalkingController(CONTROLLER, NominalModel.from_params(PlantParams()))
    ref = Reference.from_spec(scenario.reference)
    u_max = ctrl.nominal.u_max
    tx = TxCounter()
    dt = CONTROL_PERIOD_S
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    times: list[float] = []
    cpu_times: list[float] = []
    latest: dict[str, dict[str, int | float]] = {}
    for k, cycle_frames in enumerate(frames):
        c0 = cpu_clock()
        t0 = clock()
        for arbitration_id, data in cycle_frames:
            result = validator.validate(arbitration_id, data)
            if isinstance(result, DecodedFrame):
                latest[result.name] = result.signals
        speeds, att, pres = latest["MotorSpeeds"], latest["Attitude"], latest["LoadPressures"]
        m = Measurement(float(speeds["LeftSpeed"]), float(speeds["RightSpeed"]),
                        float(att["Heading"]), float(att["YawRate"]),
                        float(pres["LeftPressure"]), float(pres["RightPressure"]),
                        float(att["Roll"]))
        u_l, u_r = ctrl.step(m, ref.sample(k * dt), dt)
        codec.encode("ValveCommand", {
            "Mode": 1,
            "LeftSpool": min(1.0, max(-1.0, u_l / u_max)),
            "RightSpool": min(1.0, max(-1.0, u_r / u_max)),
        }, tx.next())
        times.append((clock() - t0) * 1e-3)
        cpu_times.append((cpu_clock() - c0) * 1e-3)
    rejected = sum(s.rejected_total for s in validator.stats.values())
    if rejected:
        raise RuntimeError(f"control-cycle replay: {rejected} frames rejected")
    return times, cpu_times


def control_cycle(reps: int, cycles: int) -> tuple[Figure, Figure]:
    """p50 and p99 of one control cycle (µs), each the median over ``reps`` replays."""
    scenario = load_scenario(SCENARIO)
    frames = _record_sensor_frames(scenario, cycles)
    p50s, p99s, means, cpu_p50s, cpu_p99s = [], [], [], [], []
    for _ in range(reps):
        times, cpu_times = _replay_cycles(scenario, frames)
        p50s.append(percentile(times, 50))
        p99s.append(percentile(times, 99))
        means.append(statistics.fmean(times))
        cpu_p50s.append(percentile(cpu_times, 50))
        cpu_p99s.append(percentile(cpu_times, 99))
    details = {"reps_p50_us": p50s, "reps_p99_us": p99s, "reps_mean_us": means,
               "cpu_p50_us": median(cpu_p50s), "cpu_p99_us": median(cpu_p99s),
               "reps_cpu_p99_us": cpu_p99s, "cycles_per_rep": cycles, "scenario": SCENARIO,
               "controller": CONTROLLER}
    return Figure(median(p50s), details), Figure(median(p99s), details)


# -- lockstep real-time factor -------------------------------------------------------------

def lockstep_rtf(via_can: bool, reps: int, duration_s: float | None) -> Figure:
    """Simulated s per wall s of one lockstep run of :data:`CONTROLLER` on ``step``.

    A short run first (not timed: ``warmup_s`` in the details) loads the compiled kernels
    (numba's cache, once per process), which would otherwise weigh on the
    first repetition only.
    """
    scenario = load_scenario(SCENARIO)
    duration = scenario.duration_s if duration_s is None else duration_s
    run = run_via_can if via_can else run_direct
    w0 = time.perf_counter()
    run(scenario, CONTROLLER, duration_s=WARMUP_S)
    warmup_s = time.perf_counter() - w0
    wall, cpu = [], []
    for _ in range(reps):
        gc.collect()
        w0, c0 = time.perf_counter(), time.process_time()
        run(scenario, CONTROLLER, duration_s=duration)
        wall.append(duration / (time.perf_counter() - w0))
        cpu.append(duration / (time.process_time() - c0))
    return Figure(median(wall), {"reps_rtf": wall, "reps_rtf_cpu": cpu, "rtf_cpu": median(cpu),
                                 "simulated_s": duration, "scenario": SCENARIO,
                                 "controller": CONTROLLER, "warmup_s": warmup_s})


# -- batch ------------------------------------------------------------------------------------

def batch_rate(reps: int, robots: int, duration_s: float) -> Figure:
    """Robot-seconds simulated per wall second by :func:`wecs_experiments.batch.run_batch`.

    :data:`CONTROLLER` on ``robots`` robots of :data:`SCENARIO`, each with its own seed
    (roadway and sensor noise) and plant scales (seeded, ±20 %), 1 kHz control. The value
    is the rate of the lockstep loop (plant, sensors, controller, metrics); building the
    run — two 40,000-point roadway FFTs per robot, whatever the run's length — is
    reported apart (``setup_s``, and the rate of the whole call,
    ``end_to_end_robot_seconds_per_s``), since a short benchmark run would otherwise
    measure mostly the setup of a study. The run lasts at least :data:`BATCH_MIN_S`
    (the scenario's metrics start at its step time).
    """
    from wecs_experiments.batch import run_batch

    scenario = load_scenario(SCENARIO)
    duration = max(duration_s, BATCH_MIN_S)
    rng = np.random.default_rng(2026)
    scales = [PlantScales(*(float(v) for v in rng.uniform(0.8, 1.2, 5))) for _ in range(robots)]
    rates, loop_rates, setups, cpu = [], [], [], []
    for _ in range(reps):
        gc.collect()
        c0 = time.process_time()
        res = run_batch(scenario, CONTROLLER, robots, scales=scales, duration_s=duration)
        cpu.append(time.process_time() - c0)
        rates.append(res.robot_seconds_per_s)
        setups.append(res.setup_s)
        loop_rates.append(robots * duration / (res.wall_time_s - res.setup_s))
    details: dict[str, Any] = {
        "reps": loop_rates, "robots": robots, "simulated_s": duration, "scenario": SCENARIO,
        "controller": CONTROLLER, "setup_s": median(setups),
        "end_to_end_robot_seconds_per_s": median(rates), "reps_end_to_end": rates,
        "cpu_s": median(cpu),
    }
    if duration != duration_s:
        details["note"] = f"--batch-s raised to {BATCH_MIN_S:g} s (metrics start at the step)"
    return Figure(median(loop_rates), details)


# -- RK4 against solve_ivp ----------------------------------------------------------------------

#: Candidate relative tolerances of RK45, loosest first (atol = rtol × each state's scale).
RTOL_CANDIDATES = (1e-1, 3e-2, 1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7,
                   1e-7, 3e-8, 1e-8, 1e-9)
#: RK4 sub-step of the reference solution, s (1/32 of the plant's default 0.5 ms).
REFERENCE_SUBSTEP_S = 5e-4 / 32


def command_sequence(duration_s: float, seed: int = 11) -> list[tuple[float, float]]:
    """Valve commands (V) per 1 ms period: sinusoids plus seeded steps every 0.25 s,
    bounded to ±8 V so the spools never reach their end stops (where the plant clips the
    state, which no ODE solver does)."""
    rng = np.random.default_rng(seed)
    n = round(duration_s / CONTROL_PERIOD_S)
    steps = rng.uniform(-2.0, 2.0, size=(n // 250 + 1, 2))
    out = []
    for k in range(n):
        t = k * CONTROL_PERIOD_S
        base = 4.0 + 2.0 * math.sin(2.0 * math.pi * 0.7 * t)
        ul = base + steps[k // 250, 0]
        ur = base + 0.8 * math.sin(2.0 * math.pi * 1.3 * t) + steps[k // 250, 1]
        # Python floats, as the controller gives them (numpy scalars are slower)
        out.append((float(min(8.0, max(-8.0, ul))), float(min(8.0, max(-8.0, ur)))))
    return out


def _plant(substep_s: float = 5e-4) -> Plant:
    scenario = load_scenario(SCENARIO)
    return Plant(PlantParams(), scenario.disturbance, seed=scenario.seed, substep_s=substep_s)


def _run_rk4(plant: Plant, commands: list[tuple[float, float]]) -> np.ndarray:
    """States at the end of every period, the plant's own RK4 (``Plant.step``)."""
    out = np.empty((len(commands), len(plant.state)))
    for k, (ul, ur) in enumerate(commands):
        plant.step(ul, ur, CONTROL_PERIOD_S)
        out[k] = plant.state
    return out


def _run_solve_ivp(plant: Plant, commands: list[tuple[float, float]], rtol: float,
                   scale: np.ndarray) -> tuple[np.ndarray, int]:
    """The same plant, inputs held per period, integrated by RK45 period by period.

    The right-hand side is the fastest one the plant has: :meth:`Plant.derivatives_array`,
    the compiled equations of ``Plant.step`` (``plant_kernel.rhs``) on SciPy's array, one
    compiled call per evaluation. The solver restarts every period: the held command
    jumps there, as a zero-order hold does.
    """
    from scipy.integrate import solve_ivp

    dt = CONTROL_PERIOD_S
    y = np.asarray(plant.state, dtype=float)
    atol = rtol * scale
    out = np.empty((len(commands), y.shape[0]))
    nfev = 0
    derivatives = plant.derivatives_array

    def rhs(_t: float, yy: np.ndarray) -> np.ndarray:
        return derivatives(yy)

    for k, (ul, ur) in enumerate(commands):
        plant.t = k * dt
        plant.state = y.tolist()
        plant.hold_inputs(ul, ur)
        sol = solve_ivp(rhs, (k * dt, (k + 1) * dt), y, method="RK45", rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed at period {k}: {sol.message}")
        nfev += sol.nfev
        y = sol.y[:, -1]
        out[k] = y
    return out, nfev


def _timed(run: Callable[[Plant], Any], substep_s: float = 5e-4) -> tuple[Any, float, float]:
    """``run(plant)`` on a fresh plant (built outside the timing: the roadway's FFT);
    returns its result, wall time and CPU time (this process), s."""
    plant = _plant(substep_s)
    gc.collect()
    w0, c0 = time.perf_counter(), time.process_time()
    result = run(plant)
    return result, time.perf_counter() - w0, time.process_time() - c0


def _error(run: np.ndarray, ref: np.ndarray, scale: np.ndarray) -> float:
    """Largest error over the 1 ms grid and the states, each relative to its scale."""
    return float(np.max(np.abs(run - ref) / scale))


def solve_ivp_comparison(reps: int, duration_s: float) -> Figure:
    """Wall time of SciPy's RK45 over wall time of the plant's RK4, at equal accuracy.

    Both run the same compiled equations (``vehicle_sim.plant_kernel``) over
    ``duration_s`` with the same commands held per 1 ms period (:func:`command_sequence`):
    our RK4 is ``Plant.step`` (one compiled call per period, two 0.5 ms sub-steps), RK45
    calls :meth:`Plant.derivatives_array` (one compiled call per evaluation) from SciPy's
    Python stepper, which is the cost measured against ours. Accuracy is the largest error
    against an RK4 run at :data:`REFERENCE_SUBSTEP_S`, over the 1 ms grid and all states,
    each state relative to its largest magnitude in the reference. RK45's tolerance is the
    loosest of :data:`RTOL_CANDIDATES` (atol = rtol × that scale) whose error is at most
    ours.
    """
    commands = command_sequence(duration_s)

    def rk4(plant: Plant) -> np.ndarray:
        return _run_rk4(plant, commands)

    def rk45(rtol: float) -> Callable[[Plant], tuple[np.ndarray, int]]:
        return lambda plant: _run_solve_ivp(plant, commands, rtol, scale)

    reference, _, _ = _timed(rk4, REFERENCE_SUBSTEP_S)
    scale = np.maximum(np.max(np.abs(reference), axis=0), 1e-9)
    ours_wall, ours_cpu = [], []
    run = reference
    for _ in range(reps):
        run, wall, cpu = _timed(rk4)
        ours_wall.append(wall)
        ours_cpu.append(cpu)
    err_ours = _error(run, reference, scale)
    tried: dict[str, float] = {}
    chosen: float | None = None
    for rtol in RTOL_CANDIDATES:
        (run, _), _, _ = _timed(rk45(rtol))
        tried[f"{rtol:g}"] = _error(run, reference, scale)
        if tried[f"{rtol:g}"] <= err_ours:
            chosen = rtol
            break
    rtol = RTOL_CANDIDATES[-1] if chosen is None else chosen
    ivp_wall, ivp_cpu = [], []
    nfev = 0
    for _ in range(reps):
        (_, nfev), wall, cpu = _timed(rk45(rtol))
        ivp_wall.append(wall)
        ivp_cpu.append(cpu)
    details: dict[str, Any] = {
        "simulated_s": duration_s, "rk4_substep_s": 5e-4, "rk4_error": err_ours,
        "reference_substep_s": REFERENCE_SUBSTEP_S, "rk45_rtol": rtol,
        "rk45_atol": "rtol × max|state_i| of the reference", "rk45_errors_tried": tried,
        "rk45_nfev": nfev, "rk4_nfev": 4 * 2 * len(commands),
        "rk4_wall_s": median(ours_wall), "rk45_wall_s": median(ivp_wall),
        "rk4_cpu_s": median(ours_cpu), "rk45_cpu_s": median(ivp_cpu),
        "speedup_cpu": median(ivp_cpu) / median(ours_cpu), "reps": reps,
        "rk4_integrator": "Plant.step: plant_kernel.plant_period, one compiled call per period",
        "rk45_rhs": "Plant.derivatives_array: plant_kernel.rhs_array, compiled, per evaluation",
    }
    if chosen is None:
        details["note"] = "no candidate tolerance reached the RK4 accuracy; the tightest is used"
    return Figure(median(ivp_wall) / median(ours_wall), details)


# -- bus load -----------------------------------------------------------------------------------

def bus_load_figure() -> Figure:
    """Worst-case periodic bus load of ``wecs.dbc`` at 1 Mbit/s, %."""
    load = bus_load(default_codec().db, 1e6)
    return Figure(load["load_pct"], {"load_pct_with_fast": load["load_pct_with_fast"],
                                     "event_driven": load["event_driven"]})


__all__ = [
    "Figure", "batch_rate", "bus_load_figure", "command_sequence",
    "control_cycle", "lockstep_rtf", "machine_info", "median", "percentile",
    "solve_ivp_comparison",
]
