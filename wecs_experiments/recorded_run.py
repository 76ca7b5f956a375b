"""A lockstep run through CAN written as a record directory: :func:`record_via_can`.

The loop of :func:`wecs_experiments.can_runner.run_via_can` (the real service core and
vehicle node on a ``virtual`` bus, ticked alternately in simulated time), with the
service's record (``wecs_service.daemon.record``, ``docs/recording.md``) attached as the
runtime attaches it: every frame the service receives (``R``) and sends (``T``) into
``can.log``, every control sample, event and status into ``telemetry.jsonl`` through a
:class:`~wecs_service.daemon.record.TelemetryRecorder`.

Time: the record's clock is simulated time on a Unix epoch, ``epoch_ns + t`` — the
acquisition time ``time_ns`` of the samples and events and the time stamps of the frames
— so a 10 s run is a record spanning 10 s whatever the CPU took, as a real-time one would.
The recorder's queue holds the whole run (its writer thread batches by wall time, and a
lockstep run is faster than real time): no sample is dropped.
"""

from __future__ import annotations

import math
import time
import uuid
from dataclasses import replace
from pathlib import Path

import can

from vehicle_sim.node import VehicleNode
from wecs_experiments.can_runner import RATE_LIMIT_OFF
from wecs_experiments.runner import CONTROL_PERIOD_S
from wecs_service.daemon.config import ServiceConfig
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.record import (
    CAN_FILE,
    TELEMETRY_FILE,
    Recording,
    TelemetryRecorder,
    can_writer,
)
from wecs_service.daemon.virtual_bus import LightVirtualBus
from wecs_service.scenario import Scenario


def record_via_can(directory: Path, scenario: Scenario, controller: str, *,
                   duration_s: float, robot_id: str = "wecs-1",
                   epoch_ns: int | None = None) -> Recording:
    """Run ``controller`` on ``scenario`` for ``duration_s`` simulated s and record it into
    ``directory`` (created; must not hold a record). Returns the (stopped) recording.

    ``epoch_ns``: Unix ns of t = 0 (default: now).
    """
    epoch = time.time_ns() if epoch_ns is None else epoch_ns
    now_ns = [epoch]
    directory.mkdir(parents=True, exist_ok=True)
    for name in (CAN_FILE, TELEMETRY_FILE):
        if (directory / name).exists():
            raise FileExistsError(f"{directory} already holds a record ({name})")
    dt = CONTROL_PERIOD_S
    n = round(duration_s / dt)
    telemetry = TelemetryRecorder(robot_id, directory / TELEMETRY_FILE,
                                  max_samples=n + 16, max_events=4096,
                                  wall_ns=lambda: now_ns[0])
    rec = Recording(directory, can_writer(directory / CAN_FILE, "vcan0"), telemetry)
    scenario = replace(scenario, duration_s=duration_s)
    config = ServiceConfig(spool_rate_per_s=RATE_LIMIT_OFF, robot_id=robot_id)
    core = ServiceCore(config.replace(controller=controller, autostart=True,
                                      cycle_period_s=dt), scenario=scenario)
    core.on_event = telemetry.push_event
    node = VehicleNode(scenario, period_s=dt)
    writer = rec.can_writer
    channel = f"wecs-record-{uuid.uuid4().hex}"
    rec.start()
    try:
        with LightVirtualBus(channel=channel, preserve_timestamps=True) as service_bus, \
                LightVirtualBus(channel=channel, preserve_timestamps=True) as vehicle_bus:
            outgoing = node.power_on(0.0)
            for k in range(n):
                t = k * dt
                now_ns[0] = epoch + round(t * 1e9)
                stamp = now_ns[0] * 1e-9
                for sensor in outgoing:
                    sensor.timestamp = stamp
                    vehicle_bus.send(sensor)
                while (got := service_bus.recv(timeout=0.0)) is not None:
                    writer.on_message_received(got)
                    core.on_frame(got.arbitration_id, bytes(got.data), t)
                for sent in core.cycle(t):
                    out = can.Message(timestamp=stamp, arbitration_id=sent.arbitration_id,
                                      is_extended_id=sent.is_extended_id, data=sent.data,
                                      is_rx=False)
                    writer.on_message_received(out)
                    service_bus.send(out)
                telemetry.on_cycle(core, t, math.nan)
                while (cmd := vehicle_bus.recv(timeout=0.0)) is not None:
                    node.on_frame(cmd.arbitration_id, cmd.data, t)
                outgoing = node.step(t)
                if k % 100 == 0:
                    file = getattr(writer, "file", None)
                    if file is not None:
                        file.flush()
    finally:
        writer.stop()
        rec.stop()
    return rec
