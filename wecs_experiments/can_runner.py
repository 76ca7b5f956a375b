"""Closed-loop runs through CAN in simulated time: the real service core ↔ the vehicle node.

:func:`run_via_can` is :func:`~wecs_experiments.runner.run_direct` with the bus in the loop:
the service's :class:`~wecs_service.daemon.core.ServiceCore` (state machine, watchdogs, rate
limit, E2E) and the :class:`~vehicle_sim.node.VehicleNode` exchange encoded frames over one
python-can ``virtual`` channel (unique per run: two handles, one per node, nothing leaves the
process; :class:`~wecs_service.daemon.virtual_bus.LightVirtualBus`, which copies frames without
``deepcopy``), ticked alternately in simulated time, as fast as the CPU allows.

Each control period k at ``t = k·dt`` (the order of ``run_direct``):

1. the node sends the sensor frames it produced in the last step (the samples of ``t``;
   at k = 0 its power-on frames, so the service is READY and autostarts RUNNING at t = 0);
2. the service handle is drained (``recv(timeout=0)``) into ``core.on_frame``;
3. ``core.cycle(t)`` runs the controller; its frames (ValveCommand, ServiceStatus) are sent;
4. the node handle is drained into ``node.on_frame``;
5. the trace row of ``t`` is recorded; ``node.step(t)`` holds the valves over [t, t + dt].

Because RUNNING starts at t = 0 the service's reference time ``t − t_start`` equals ``t``,
so ``start_time_s`` of the scenario means the same instant in both runners.

Agreement with ``run_direct`` (``tests/test_via_can.py``). By default the service runs
with its defaults except the spool rate limit, set to :data:`RATE_LIMIT_OFF` (2 full
strokes per cycle, which can never bind), because ``run_direct`` has none. The only
differences left are the protocol's quantisation: motor speeds 0.001 rad/s, heading and yaw
rate 1e-4 rad(/s), pressures 0.01 MPa (already the sensor's resolution), valve spools 1e-4
of full stroke (1 mV). Tolerance, tested on 3 s of the built-in ``step`` and ``curve``
scenarios with SMC-SO (and ``step`` with PID): every ``mae_*_mm`` within 3 % or 0.1 mm
(whichever is larger), ``mae_heading_rad`` within 3 % or 2e-5 rad (PID: 1e-4 rad, its
limit cycle's phase; ``tests/test_via_can.py``), the settling time within
10 ms, and the position at every sample within 0.3 mm (SMC-SO) / 3 mm (PID) of the direct
run. Measured over 3 s: SMC-SO mae_x 4.988 vs 4.997 mm (step), 5.542 vs 5.606 mm (curve),
worst position deviation 0.025 / 0.09 mm; PID 1.2 mm (its command chatters, so the
quantisation is fed back harder). Over the full 20 s step / 25 s curve: SMC-SO 0.005 /
0.014 mm, mae_x 3.028 vs 3.030 mm (step).

With the service's real default limit (``config=ServiceConfig()``, 50 strokes/s) SMC-SO
stays within about 1 mm of the direct run (the limit binds only in the first milliseconds of
the speed step; the ±5 % settling time on ``curve`` may still jump, 0.14 → 3.0 s in one
measurement, as the speed grazes the band edge), while the PID, whose command chatters
at ~430 V/s, is changed much more (mae_x about +50 % on ``step``): a finding about the
rate limit, not about the bus.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable
from dataclasses import replace
from typing import Final

import can

from vehicle_sim.node import SPOOL_VOLTS, VehicleNode
from wecs_experiments.runner import CONTROL_PERIOD_S, ProgressFn
from wecs_experiments.trace import Trace, trace_row
from wecs_service.control.laws import PIDGains
from wecs_service.control.walking import WalkingController
from wecs_service.daemon.config import ServiceConfig
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.virtual_bus import LightVirtualBus
from wecs_service.reference import Reference
from wecs_service.scenario import Scenario
from wecs_service.telemetry.schema import ServiceEvent

RATE_LIMIT_OFF: Final = 2.0 / CONTROL_PERIOD_S
"""Spool rate limit that never binds: a full −1 → +1 reversal in one cycle, strokes/s."""


def _drain(bus: can.BusABC) -> list[can.Message]:
    """Every frame waiting on ``bus`` (non-blocking)."""
    out: list[can.Message] = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def run_via_can(
    scenario: Scenario,
    controller: str,
    *,
    duration_s: float | None = None,
    tuned: dict[str, PIDGains] | None = None,
    progress: ProgressFn | None = None,
    progress_every: int = 500,
    config: ServiceConfig | None = None,
    on_event: Callable[[ServiceEvent], None] | None = None,
) -> Trace:
    """Run ``controller`` on ``scenario`` through the service core, CAN and the vehicle node.

    Same arguments and result as :func:`~wecs_experiments.runner.run_direct` (trace at the
    control rate; ``u_left``/``u_right`` are the valve voltages the vehicle applied, i.e.
    the received spool command × 10 V). ``config`` is the service configuration (default:
    the defaults with the rate limit off, :data:`RATE_LIMIT_OFF`); its controller is always
    ``controller``, autostart always on and the cycle period 1 ms. ``tuned`` gives the gains of
    ``pid-tuned`` (otherwise the service loads its own). ``on_event`` receives the
    service's events (state, fault, command and limit changes). See the module docstring
    for the agreement with ``run_direct``.
    """
    duration = scenario.duration_s if duration_s is None else duration_s
    scenario = replace(scenario, duration_s=duration)
    base = config if config is not None else ServiceConfig(spool_rate_per_s=RATE_LIMIT_OFF)
    core = ServiceCore(base.replace(controller=controller, autostart=True,
                                    cycle_period_s=CONTROL_PERIOD_S), scenario=scenario)
    if tuned is not None:
        core.controller = WalkingController(controller, core.nominal, tuned=tuned,
                                            machine=core.machine)
    core.on_event = on_event
    node = VehicleNode(scenario, period_s=CONTROL_PERIOD_S)
    ref = Reference.from_spec(scenario.reference)
    dt = CONTROL_PERIOD_S
    n = round(duration / dt)
    rows: list[tuple[float, ...]] = []  # one per period, in Trace.field_names() order
    record = rows.append
    channel = f"wecs-via-can-{uuid.uuid4().hex}"
    with LightVirtualBus(channel=channel) as service_bus, \
            LightVirtualBus(channel=channel) as vehicle_bus:
        outgoing = node.power_on(0.0)
        for k in range(n):
            t = k * dt
            for msg in outgoing:
                vehicle_bus.send(msg)
            for msg in _drain(service_bus):
                core.on_frame(msg.arbitration_id, bytes(msg.data), t)
            for msg in core.cycle(t):
                service_bus.send(msg)
            for msg in _drain(vehicle_bus):
                node.on_frame(msg.arbitration_id, msg.data, t)
            spool_l, spool_r = node.spools(t)
            followed = core.reference_sample
            record(trace_row(t, node.pose(), followed if followed is not None and
                             scenario.control.path_following else ref.sample(t),
                             core.controller.diag,
                             spool_l * SPOOL_VOLTS, spool_r * SPOOL_VOLTS))
            outgoing = node.step(t)
            if progress is not None and (k + 1) % progress_every == 0:
                progress(progress_every)
    if progress is not None and n % progress_every:
        progress(n % progress_every)
    return Trace.from_rows(rows)
