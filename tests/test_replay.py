"""A ``--log-can`` recording replays through ``python -m can.player`` into a fresh service.

Recording: the vehicle node and the service run in real time on one python-can
``virtual`` channel, the service logging every frame to a ``.asc`` file (as
``wecs-service --log-can run.asc`` does). Replay: python-can's own player (``can.player``,
the module behind ``python -m can.player``; its ``main()`` is called in-process, since a
``virtual`` channel exists only inside one process) plays the file onto a new channel
where a fresh service listens. The fresh service must accept every replayed sensor frame
(CRCs and counters intact), reject none, and reach RUNNING (autostart) on them.
"""

from __future__ import annotations

import sys
import time
import uuid
from pathlib import Path

import can
import can.player
import pytest

from vehicle_sim.node import VehicleNode
from vehicle_sim.node_runtime import NodeRuntime
from wecs_service.daemon import MonotonicClock, ServiceConfig, ServiceCore, ServiceRuntime
from wecs_service.protocol import ServiceState
from wecs_service.scenario import load_scenario

#: relaxed watchdogs: a loaded CI machine must not trip them during the real-time runs
RELAXED = {"speed_timeout_s": 5.0, "attitude_timeout_s": 5.0, "pressure_timeout_s": 5.0}


def _channel() -> str:
    return f"wecs-replay-{uuid.uuid4().hex[:8]}"


def _record(path: Path, seconds: float) -> None:
    ch = _channel()
    service_bus = can.Bus(interface="virtual", channel=ch)
    vehicle_bus = can.Bus(interface="virtual", channel=ch)
    core = ServiceCore(ServiceConfig(autostart=True, **RELAXED))
    service = ServiceRuntime(service_bus, core, MonotonicClock(), [can.Logger(path)])
    node = NodeRuntime(VehicleNode(load_scenario("step")), vehicle_bus)
    try:
        service.start()
        node.start()
        time.sleep(seconds)
    finally:
        node.stop()
        service.stop()
        vehicle_bus.shutdown()
        service_bus.shutdown()


def test_recording_replays_into_a_fresh_service(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "run.asc"
    _record(path, 1.0)
    recorded = [m for m in can.LogReader(path) if m.is_rx]
    speeds_id = 0x110
    n_speeds = sum(1 for m in recorded if m.arbitration_id == speeds_id)
    assert n_speeds > 100

    ch = _channel()
    bus = can.Bus(interface="virtual", channel=ch)
    fresh = ServiceCore(ServiceConfig(autostart=True, **RELAXED))
    runtime = ServiceRuntime(bus, fresh, MonotonicClock())
    states: list[ServiceState] = []
    runtime.start()
    try:
        monkeypatch.setattr(sys, "argv", ["can.player", "-i", "virtual", "-c", ch, str(path)])
        can.player.main()
        time.sleep(0.2)
        states.append(fresh.state)
    finally:
        runtime.stop()
        bus.shutdown()
    stats = fresh.stats["MotorSpeeds"]
    assert stats.accepted == n_speeds
    assert stats.rejected_total == 0
    for name in ("Attitude", "LoadPressures"):
        assert fresh.stats[name].rejected_total == 0
        assert fresh.stats[name].accepted > 0
    # autostart on the replayed sensor frames; the relaxed watchdogs have not yet seen
    # the end of the replay
    assert states == [ServiceState.RUNNING]
