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
- :func:`realtime_loop` — :class:`~wecs_service.daemon.runtime.ServiceRuntime` and
  :class:`~vehicle_sim.node_runtime.NodeRuntime` in real time on one python-can
  ``virtual`` channel (in-process, so both share one interpreter and its GIL).
- :func:`timer_wakeup` — the machine's own floor under those figures: a thread that only
  sleeps to 1 ms slots, under the real-time run's scheduling policy and CPU.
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
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from vehicle_sim.node import VehicleNode
from vehicle_sim.node_runtime import NodeRuntime
from vehicle_sim.params import PlantParams
from vehicle_sim.plant import Plant
from vehicle_sim.vehicle import Vehicle
from wecs_experiments.can_runner import run_via_can
from wecs_experiments.runner import CONTROL_PERIOD_S, run_direct
from wecs_service.control.nominal import NominalModel
from wecs_service.control.walking import Measurement, WalkingController
from wecs_service.daemon.clock import MonotonicClock
from wecs_service.daemon.config import ServiceConfig
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.realtime import set_realtime
from wecs_service.daemon.runtime import ServiceRuntime
from wecs_service.daemon.virtual_bus import LightVirtualBus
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
                           att["YawRate"], pres["LeftPressure"], pres["RightPressure"])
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
                        float(pres["LeftPressure"]), float(pres["RightPressure"]))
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


# -- real time on a virtual bus ----------------------------------------------------------

class _StampingBus(LightVirtualBus):
    """A ``virtual`` bus handle that notes ``perf_counter()`` after every send of ``watch``.

    The stamp is taken when ``send`` returns: on a virtual channel the frame is then in
    every other handle's receive queue, i.e. on the wire.
    """

    def __init__(self, channel: str, watch: int,
                 tag: Callable[[], int] | None = None) -> None:
        super().__init__(channel=channel)
        self.watch = watch
        self.tag = tag
        self.stamps: list[tuple[float, int]] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        super().send(msg, timeout)
        if msg.arbitration_id == self.watch:
            self.stamps.append((time.perf_counter(), self.tag() if self.tag else 0))


class _FirstReadingClock:
    """``time.perf_counter`` that remembers its first reading (the node's tick origin)."""

    def __init__(self) -> None:
        self.first: float | None = None

    def __call__(self) -> float:
        t = time.perf_counter()
        if self.first is None:
            self.first = t
        return t


@dataclass(frozen=True)
class RealtimeResult:
    """Per window of a real-time run: loop latency p50/p99 (µs) and deadline-miss ratio."""

    p50_us: list[float]
    p99_us: list[float]
    miss_ratio: list[float]
    details: dict[str, Any]


#: A wake-up (or cycle start) this late after its slot is a deadline miss, s.
LATE_S = 5e-4


def timer_wakeup(duration_s: float, rt_priority: int | None = None,
                 cpu: int | None = None) -> tuple[Figure, Figure]:
    """p99 lateness (µs) and the share of wake-ups later than :data:`LATE_S` of a thread
    that does nothing but sleep to the next 1 ms slot (``time.sleep`` to an absolute
    grid, as a clock-paced ``ServiceRuntime``), for ``duration_s``, under ``SCHED_FIFO``
    ``rt_priority`` if given and pinned to ``cpu`` if given — the real-time run's
    configuration. No work, no GIL contention: what the operating system and the
    machine under it add to every real-time figure (``cyclictest`` measures the same in
    C). A slot already past when the thread wakes counts late too, as a control cycle
    would be."""
    lateness: list[float] = []
    policy: dict[str, Any] = {}

    def probe() -> None:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        policy["sched_fifo"] = bool(rt_priority) and set_realtime(int(rt_priority or 0),
                                                                  "timer probe")
        period = CONTROL_PERIOD_S
        t0 = time.perf_counter()
        for k in range(1, round(duration_s / period) + 1):
            slot = t0 + k * period
            wait = slot - time.perf_counter()
            if wait > 0.0:
                time.sleep(wait)
            lateness.append(time.perf_counter() - slot)

    thread = threading.Thread(target=probe, name="timer-probe")
    thread.start()
    thread.join()
    us = [x * 1e6 for x in lateness]
    late = sum(1 for x in lateness if x > LATE_S) / len(lateness) if lateness else math.nan
    details = {"wakeups": len(us), "p50_us": percentile(us, 50), "p99_us": percentile(us, 99),
               "p999_us": percentile(us, 99.9), "max_us": max(us, default=math.nan),
               "late_ratio": late, "duration_s": duration_s, "cpu": cpu,
               "rt_priority": rt_priority, **policy}
    return Figure(details["p99_us"], details), Figure(late, details)


def realtime_loop(duration_s: float, windows: int, phase_us: float = 100.0,
                  switch_interval_s: float | None = None,
                  spin_us: float = 0.0, step_offset_us: float = 0.0,
                  rt_priority: int | None = None,
                  cycle_trigger: str = "clock", cpu: int | None = None) -> RealtimeResult:
    """Service and vehicle node in real time on a ``virtual`` bus for ``duration_s``.

    Loop latency of a control cycle: from the node's ``send`` of the MotorSpeeds frame the
    cycle used (the last one the service's validator had accepted when the cycle ran) to
    the return of the service's ``send`` of that cycle's ValveCommand. With
    ``cycle_trigger="clock"`` the service's slot grid is started ``phase_us`` after a node
    tick (the node sends its sensor frames at the start of each tick): without that
    alignment the latency would include up to one period of phase. With ``"frame"`` the
    MotorSpeeds arrival starts the cycle and ``phase_us`` does not matter.
    ``step_offset_us`` moves the node's plant step into the period (NodeRuntime), so that
    the two threads — one interpreter, one GIL — take turns instead of the service
    waiting for the step; ``rt_priority`` runs both under ``SCHED_FIFO``; ``cpu`` pins
    both to that CPU (they never run Python at the same time anyway, and a wake-up on
    the same CPU needs no inter-processor interrupt, which costs ≈ 100 µs on these VMs). Deadline
    misses: cycles that started more than 0.5 ms after their slot (``ServiceRuntime``'s
    ``cycle_stats.late``; with the frame trigger the slot is the frame's arrival).

    The run is split into ``windows`` equal windows (the repetitions); the first 0.2 s
    (start-up, READY → RUNNING) are left out of the latency.
    """
    old_switch = sys.getswitchinterval()
    old_cpus = os.sched_getaffinity(0)
    if switch_interval_s is not None:
        sys.setswitchinterval(switch_interval_s)
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})  # this thread; the two threads it starts inherit it
    try:
        result = _realtime_loop(duration_s, windows, phase_us, spin_us * 1e-6,
                                step_offset_us * 1e-6, rt_priority, cycle_trigger)
    finally:
        sys.setswitchinterval(old_switch)
        os.sched_setaffinity(0, old_cpus)
    result.details["cpu"] = cpu
    return result


def _realtime_loop(duration_s: float, windows: int, phase_us: float,
                   spin_s: float, step_offset_s: float,
                   rt_priority: int | None, cycle_trigger: str) -> RealtimeResult:
    codec = default_codec()
    scenario = load_scenario(SCENARIO)
    channel = f"wecs-bench-{uuid.uuid4().hex}"
    period = CONTROL_PERIOD_S
    config = ServiceConfig(controller=CONTROLLER, autostart=True, cycle_period_s=period,
                           late_threshold_s=5e-4, cycle_trigger=cycle_trigger)
    core = ServiceCore(config, scenario=scenario)
    speeds_stats = core.validator.stats["MotorSpeeds"]
    service_bus = _StampingBus(channel, codec.frame_id("ValveCommand"),
                               tag=lambda: speeds_stats.accepted)
    vehicle_bus = _StampingBus(channel, codec.frame_id("MotorSpeeds"))
    node_clock = _FirstReadingClock()
    node_rt = NodeRuntime(VehicleNode(scenario, period_s=period), vehicle_bus,
                          clock=node_clock, spin_s=spin_s, step_offset_s=step_offset_s,
                          rt_priority=rt_priority)
    service_rt = ServiceRuntime(service_bus, core, MonotonicClock(spin_s=spin_s),
                                rt_priority=rt_priority)
    stats = core.cycle_stats
    cpu0 = time.process_time()
    try:
        node_rt.start()
        while node_clock.first is None:
            time.sleep(1e-4)
        # start the service's grid phase_us after a node tick, a few ticks from now
        origin = node_clock.first
        ticks = math.ceil((time.perf_counter() + 5e-3 - origin) / period)
        start = origin + ticks * period + phase_us * 1e-6
        MonotonicClock().sleep_until(start)
        service_start = time.perf_counter()
        service_rt.start()
        marks = [(0, 0)]  # (cycles, late) at each window end
        policies: dict[str, str] = {}
        for i in range(1, windows + 1):
            pause = service_start + duration_s * i / windows - time.perf_counter()
            time.sleep(max(0.0, pause))
            marks.append((stats.count, stats.late))
            if i == 1:
                policies = _thread_policies(("wecs-control", "wecs-sim-tick"))
    finally:
        service_rt.stop()
        node_rt.join(timeout=2.0)
        service_bus.shutdown()
        vehicle_bus.shutdown()
    cpu = time.process_time() - cpu0
    if node_rt.error is not None:
        raise RuntimeError(f"vehicle node failed: {node_rt.error!r}")
    if service_rt.error is not None:
        raise RuntimeError(f"service failed: {service_rt.error!r}")
    sent = [t for t, _ in vehicle_bus.stamps]
    lat: list[tuple[float, float]] = []  # (time since service start, latency µs)
    stale = 0
    for t_valve, used in service_bus.stamps:
        t_rel = t_valve - service_start
        if used == 0 or used > len(sent) or t_rel < 0.2 or t_rel > duration_s:
            continue
        latency = (t_valve - sent[used - 1]) * 1e6
        stale += latency > period * 1e6
        lat.append((t_rel, latency))
    edges = [duration_s * i / windows for i in range(windows + 1)]
    p50, p99, miss = [], [], []
    for i in range(windows):
        chunk = [v for t, v in lat if edges[i] <= t < edges[i + 1]]
        p50.append(percentile(chunk, 50))
        p99.append(percentile(chunk, 99))
        cycles = marks[i + 1][0] - marks[i][0]
        miss.append((marks[i + 1][1] - marks[i][1]) / cycles if cycles else math.nan)
    all_lat = [v for _, v in lat]
    rx = core.validator.stats["MotorSpeeds"]
    details = {
        "duration_s": duration_s, "windows": windows, "phase_us": phase_us,
        "spin_us": spin_s * 1e6, "step_offset_us": step_offset_s * 1e6,
        "rt_priority": rt_priority, "cycle_trigger": cycle_trigger,
        "thread_policies": policies,
        "switch_interval_s": sys.getswitchinterval(),
        "pooled_p50_us": percentile(all_lat, 50), "pooled_p99_us": percentile(all_lat, 99),
        "pooled_max_us": max(all_lat, default=math.nan),
        "latency_samples": len(all_lat), "stale_cycles": stale,
        "cycles": stats.count, "late_cycles": stats.late, "overruns": stats.overruns,
        "skipped_slots": stats.skipped, "max_lateness_us": stats.max_lateness_s * 1e6,
        "max_exec_us": stats.max_exec_s * 1e6, "send_errors": stats.send_errors,
        "service_state": core.state.name,
        "motor_speeds_sent": len(sent), "motor_speeds_accepted": rx.accepted,
        "motor_speeds_rejected": rx.rejected_total,
        "node_ticks": node_rt.stats.ticks, "node_late_ticks": node_rt.stats.late_ticks,
        "node_resyncs": node_rt.stats.resyncs,
        "process_cpu_s_per_wall_s": cpu / duration_s,
    }
    return RealtimeResult(p50, p99, miss, details)


def _thread_policies(names: Sequence[str]) -> dict[str, str]:
    """Scheduling policy (``SCHED_FIFO``, ``SCHED_OTHER``, …) of the running threads
    ``names`` of this process, as the kernel has them (Linux)."""
    known = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR",
                                         "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)}
    out = {}
    for thread in threading.enumerate():
        if thread.name in names and thread.native_id is not None:
            try:
                policy = os.sched_getscheduler(thread.native_id)
            except OSError:
                continue
            out[thread.name] = known.get(policy, str(policy))
    return out


# -- lockstep real-time factor -------------------------------------------------------------

def lockstep_rtf(via_can: bool, reps: int, duration_s: float | None) -> Figure:
    """Simulated s per wall s of one lockstep run of :data:`CONTROLLER` on ``step``.

    A short run first (not timed: ``warmup_s`` in the details) loads the compiled kernels
    (numba's cache, ≈ 0.3–0.4 s once per process), which would otherwise weigh on the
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
    run — two 40,000-point roadway FFTs per robot, ≈ 6 ms per robot whatever the run's
    length — is reported apart (``setup_s``, and the rate of the whole call,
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
        # Python floats, as the controller gives them (numpy scalars: ≈ 2.5× slower)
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
        "rk4_integrator": "Plant.step: plant_kernel.rk4_period, one compiled call per period",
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
    "Figure", "RealtimeResult", "batch_rate", "bus_load_figure", "command_sequence",
    "control_cycle", "lockstep_rtf", "machine_info", "median", "percentile", "realtime_loop",
    "solve_ivp_comparison",
]
