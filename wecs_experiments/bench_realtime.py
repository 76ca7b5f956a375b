"""The real-time measurements of ``wecs-bench`` (see ``docs/performance.md``).

- :func:`realtime_loop` — :class:`~wecs_service.daemon.runtime.ServiceRuntime` and
  :class:`~vehicle_sim.node_runtime.NodeRuntime` in real time on one python-can
  ``virtual`` channel (in-process, so both share one interpreter and its GIL): loop
  latency and deadline misses.
- :func:`timer_wakeup` — the machine's own floor under those figures: a thread that only
  sleeps to 1 ms slots, under the real-time run's scheduling policy and CPU.

The in-process and lockstep figures are in :mod:`wecs_experiments.bench_cases`.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can

from vehicle_sim.node import VehicleNode
from vehicle_sim.node_runtime import NodeRuntime
from wecs_experiments.bench_cases import CONTROLLER, SCENARIO, Figure, percentile
from wecs_experiments.runner import CONTROL_PERIOD_S
from wecs_service.daemon.clock import MonotonicClock
from wecs_service.daemon.config import ServiceConfig
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.realtime import set_realtime
from wecs_service.daemon.runtime import ServiceRuntime
from wecs_service.daemon.virtual_bus import LightVirtualBus
from wecs_service.protocol import default_codec
from wecs_service.scenario import load_scenario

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
    the same CPU needs no inter-processor interrupt). Deadline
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
