"""ServiceRuntime on a real python-can ``virtual`` bus, in-process, in real time.

Each test uses its own channel. The runs last about a second; assertions are on counts,
contents and ordering, never on durations (the watchdogs are widened so that a loaded CI
machine cannot trip them).
"""

from __future__ import annotations

import math
import os
import signal
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import pytest

from wecs_service.daemon import (
    ManualClock,
    MonotonicClock,
    ServiceConfig,
    ServiceCore,
    ServiceRuntime,
)
from wecs_service.daemon.cli import main
from wecs_service.protocol import (
    COUNTER_MODULUS,
    DecodedFrame,
    FrameValidator,
    ServiceState,
    ValveMode,
    default_codec,
)

CODEC = default_codec()
VALVE = CODEC.frame_id("ValveCommand")
STATUS = CODEC.frame_id("ServiceStatus")
SPEEDS = CODEC.frame_id("MotorSpeeds")
RELAXED: dict[str, Any] = {
    "speed_timeout_s": 5.0, "attitude_timeout_s": 5.0, "pressure_timeout_s": 5.0,
    # the fake vehicle's readings never change (implausible, tests/test_faults.py), and
    # its thread shares the GIL with the control loop: those detectors are held off too
    "frozen_time_s": 1e3, "plausibility_time_s": 1e3, "late_cycles_fault": 10**6}


class FakeVehicle:
    """Valid sensor frames, one rolling counter per message."""

    def __init__(self) -> None:
        self.counters: dict[str, int] = {}

    def encode(self, name: str, **signals: float) -> tuple[int, bytes]:
        counter = self.counters.get(name, 0)
        self.counters[name] = (counter + 1) % COUNTER_MODULUS
        return CODEC.frame_id(name), CODEC.encode(name, signals, counter)

    def speeds(self) -> tuple[int, bytes]:
        return self.encode("MotorSpeeds", LeftSpeed=5.0, RightSpeed=5.0)

    def attitude(self) -> tuple[int, bytes]:
        return self.encode("Attitude", Heading=0.0, YawRate=0.0, Pitch=0.0, Roll=0.0)

    def pressures(self) -> tuple[int, bytes]:
        return self.encode("LoadPressures", LeftPressure=3.0, RightPressure=3.0)


def channel() -> str:
    """A fresh channel; it ends in digits on purpose: log writers turn a channel name into a
    channel number from its trailing digits (BLF: 16 bits), which must not break logging."""
    return f"wecs-test-{uuid.uuid4().hex}-{uuid.uuid4().int % 10**9:09d}"


class VehicleThread(threading.Thread):
    """Sends sensor frames (~every ms) and collects whatever the service sends."""

    def __init__(self, bus: can.BusABC, duration_s: float = 1.0) -> None:
        super().__init__(daemon=True)
        self.bus, self.duration_s = bus, duration_s
        self.fake = FakeVehicle()
        self.sent: list[can.Message] = []
        self.received: list[can.Message] = []
        self.halt = threading.Event()

    def send(self, frame: tuple[int, bytes]) -> None:
        msg = can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False)
        self.bus.send(msg)
        self.sent.append(msg)

    def run(self) -> None:
        end = time.monotonic() + self.duration_s
        k = 0
        while time.monotonic() < end and not self.halt.is_set():
            self.send(self.fake.speeds())
            if k % 5 == 0:
                self.send(self.fake.attitude())
            if k % 10 == 0:
                self.send(self.fake.pressures())
            self.drain()
            k += 1
            time.sleep(0.001)

    def drain(self, timeout: float = 0.0) -> None:
        while (msg := self.bus.recv(timeout)) is not None:
            self.received.append(msg)


def decode(msgs: list[can.Message], arbitration_id: int) -> list[dict[str, Any]]:
    out = []
    for msg in msgs:
        if msg.arbitration_id == arbitration_id:
            frame = CODEC.decode_message(msg)
            assert isinstance(frame, DecodedFrame), frame
            out.append(frame.signals)
    return out


def wait_for(predicate: Any, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.01)


def run_service(log_writers: list[can.Listener] | None = None,
                telemetry: Any = None, **config: Any) -> tuple[VehicleThread, ServiceRuntime]:
    ch = channel()
    service_bus = can.Bus(interface="virtual", channel=ch)
    vehicle_bus = can.Bus(interface="virtual", channel=ch)
    core = ServiceCore(ServiceConfig(autostart=True, **{**RELAXED, **config}))
    runtime = ServiceRuntime(service_bus, core, MonotonicClock(), log_writers or [],
                             telemetry=telemetry)
    vehicle = VehicleThread(vehicle_bus)
    runtime.start()
    vehicle.start()
    vehicle.join()
    # let the service take every frame sent, then stop it
    wait_for(lambda: sum(s.received for s in core.stats.values()) >= len(vehicle.sent))
    runtime.stop()
    vehicle.drain(timeout=0.05)
    service_bus.shutdown()
    vehicle_bus.shutdown()
    return vehicle, runtime


@pytest.mark.parametrize("trigger", ["clock", "frame"])
def test_sensor_frames_in_valve_commands_out(trigger: str) -> None:
    vehicle, runtime = run_service(controller="smc-so", scenario="curve", cycle_trigger=trigger)
    core = runtime.core
    assert core.stats["MotorSpeeds"].accepted == sum(m.arbitration_id == SPEEDS
                                                     for m in vehicle.sent)
    valves = decode(vehicle.received, VALVE)
    assert len(valves) > 100
    assert any(v["Mode"] == ValveMode.ACTIVE for v in valves)  # autostart reached RUNNING
    assert all(-1.0 <= v["LeftSpool"] <= 1.0 for v in valves)
    checker = FrameValidator(CODEC)  # the vehicle's view: E2E intact, no gap in the counters
    for msg in vehicle.received:
        assert isinstance(checker.validate_message(msg), DecodedFrame)
    assert checker.stats["ValveCommand"].lost == 0
    states = [s["State"] for s in decode(vehicle.received, STATUS)]
    assert ServiceState.RUNNING in states
    assert core.cycle_stats.count >= len(valves) - 3  # +3 neutral frames on stop


def _frame_triggered(send: Any, duration_s: float) -> tuple[list[float], ServiceRuntime]:
    """Run a frame-triggered service for ``duration_s`` while ``send(bus, fake)`` feeds it
    from a thread; return the cycle start times (runtime clock, s) and the runtime."""
    ch = channel()
    service_bus, vehicle_bus = (can.Bus(interface="virtual", channel=ch) for _ in range(2))
    starts: list[float] = []
    core = ServiceCore(ServiceConfig(cycle_trigger="frame", **RELAXED))
    runtime = ServiceRuntime(service_bus, core, MonotonicClock(),
                             cycle_hook=lambda _core, t, _exec: starts.append(t))
    feeder = threading.Thread(target=send, args=(vehicle_bus, FakeVehicle()), daemon=True)
    runtime.start()
    feeder.start()
    time.sleep(duration_s)
    runtime.stop()
    feeder.join()
    service_bus.shutdown()
    vehicle_bus.shutdown()
    return starts, runtime


def test_frame_trigger_without_frames_keeps_a_fallback_pace() -> None:
    """No sensor at all: cycles still run (the watchdogs need them), one per period plus
    ``late_threshold_s`` (1.5 ms), never faster."""
    starts, runtime = _frame_triggered(lambda bus, fake: None, 0.6)
    gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
    assert len(starts) >= 100 and min(gaps) >= 1.5e-3 - 1e-6
    assert runtime.core.stats["MotorSpeeds"].received == 0


def test_frame_trigger_follows_the_frames_but_no_faster_than_2_khz() -> None:
    """A flood of MotorSpeeds (far above 1 kHz) starts cycles at most every half period;
    frames sent every ~3 ms are all taken (fallback cycles in between). That each starts
    its cycle at its arrival is checked on a scripted clock
    (test_frame_trigger_takes_the_frames_sent_with_the_trigger_into_its_cycle): in real
    time the delay is a thread wake-up, which depends on the host (wecs-bench measures
    it), so it is not asserted here."""

    def flood(bus: can.BusABC, fake: FakeVehicle) -> None:
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            frame = fake.speeds()
            bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))

    starts, runtime = _frame_triggered(flood, 0.4)
    gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
    assert min(gaps) >= 0.5e-3 - 1e-6
    assert runtime.core.stats["MotorSpeeds"].received > 2 * len(starts)  # frames >> cycles

    sent: list[float] = []

    def slow(bus: can.BusABC, fake: FakeVehicle) -> None:
        for _ in range(60):
            frame = fake.speeds()
            bus.send(can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False))
            sent.append(time.perf_counter())
            time.sleep(3e-3)

    starts, runtime = _frame_triggered(slow, 0.4)
    assert runtime.core.stats["MotorSpeeds"].received == len(sent) == 60


class ScriptedBus(can.BusABC):
    """A bus whose frames arrive at scripted instants of a :class:`ManualClock`: ``recv``
    moves the clock to the next arrival (or by its timeout), so a frame-triggered loop
    runs deterministically, as fast as the CPU allows."""

    def __init__(self, clock: ManualClock, script: list[tuple[float, can.Message]]) -> None:
        super().__init__(channel="scripted")
        self.clock, self.script = clock, sorted(script, key=lambda item: item[0])
        self.sent: list[tuple[float, can.Message]] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        now = self.clock.now()
        if self.script and self.script[0][0] <= now + (timeout or 0.0):
            t, msg = self.script.pop(0)
            self.clock.set(max(now, t))
            return msg
        self.clock.advance(timeout or 0.0)
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((self.clock.now(), msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        raise NotImplementedError  # recv is overridden


def test_frame_trigger_takes_the_frames_sent_with_the_trigger_into_its_cycle() -> None:
    """MotorSpeeds and Attitude arrive together every 5 ms (as the node sends them): the
    cycle the MotorSpeeds frame starts already has that Attitude (heading k·0.01 rad),
    not the one of 5 ms before."""
    fake, clock, script = FakeVehicle(), ManualClock(), []
    for k in range(1, 41):
        t = 0.005 * k
        for frame in (fake.speeds(),
                      fake.encode("Attitude", Heading=0.01 * k, YawRate=0.0, Pitch=0.0,
                                  Roll=0.0), fake.pressures()):
            script.append((t, can.Message(arbitration_id=frame[0], data=frame[1],
                                          is_extended_id=False, timestamp=0.0)))
    bus = ScriptedBus(clock, script)
    seen: list[tuple[float, float]] = []

    def hook(core: ServiceCore, t: float, _exec: float) -> None:
        attitude = core.snapshot(t)["sensors"].get("Attitude")
        seen.append((t, math.nan if attitude is None else attitude["Heading"]))

    core = ServiceCore(ServiceConfig(cycle_trigger="frame", **RELAXED))
    runtime = ServiceRuntime(bus, core, clock, cycle_hook=hook)
    runtime.start()
    deadline = time.monotonic() + 60.0  # a guard against a hang, not a speed assertion
    while bus.script or clock.now() < 0.21:
        assert time.monotonic() < deadline and runtime.error is None, runtime.error
        time.sleep(0.005)
    runtime.stop()
    triggered = [(t, h) for t, h in seen if any(abs(t - 0.005 * k) < 1e-9
                                                for k in range(1, 41))]
    assert len(triggered) == 40  # one cycle at each arrival
    for t, heading in triggered:
        assert heading == pytest.approx(round(t / 0.005) * 0.01, abs=1e-4), (t, heading)


def test_stop_sends_neutral_commands_last() -> None:
    vehicle, _ = run_service()
    names = [CODEC.name_of(m.arbitration_id) for m in vehicle.received]
    assert names[-4:] == ["ValveCommand"] * 3 + ["ServiceStatus"]
    valves = decode(vehicle.received, VALVE)
    assert any(v["Mode"] == ValveMode.ACTIVE for v in valves)
    assert all(v == {"Mode": ValveMode.NEUTRAL, "LeftSpool": 0.0, "RightSpool": 0.0}
               for v in valves[-3:])
    assert decode(vehicle.received, STATUS)[-1]["State"] == ServiceState.INIT


def test_telemetry_hook_gets_snapshots_and_cannot_stop_control() -> None:
    snapshots: list[dict[str, Any]] = []

    def hook(snapshot: dict[str, Any]) -> None:
        snapshots.append(snapshot)
        if len(snapshots) == 20:
            raise RuntimeError("publisher broke")

    vehicle, runtime = run_service(telemetry=hook)
    assert len(snapshots) == 20  # disabled after it raised
    assert {"state", "faults", "output", "cycle", "rx"} <= snapshots[-1].keys()
    assert runtime.error is None
    assert runtime.core.cycle_stats.count > 200  # control went on


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_log_can_records_every_frame_received_and_sent(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    vehicle, runtime = run_service([can.Logger(path)])
    logged = list(can.LogReader(path))
    rx = [m for m in logged if m.is_rx]
    tx = [m for m in logged if not m.is_rx]
    assert [bytes(m.data) for m in rx] == [bytes(m.data) for m in vehicle.sent]
    assert [m.arbitration_id for m in rx] == [m.arbitration_id for m in vehicle.sent]
    assert [bytes(m.data) for m in tx] == [bytes(m.data) for m in vehicle.received]
    assert runtime.recorder is not None and runtime.recorder.dropped == 0


def test_send_errors_are_counted_and_do_not_break_the_counter_sequence() -> None:
    ch = channel()
    service_bus = can.Bus(interface="virtual", channel=ch)
    vehicle_bus = can.Bus(interface="virtual", channel=ch)
    real_send = service_bus.send
    calls = {"n": 0}

    def flaky_send(msg: can.Message, timeout: float | None = None) -> None:
        calls["n"] += 1
        if 50 <= calls["n"] < 60:
            raise can.CanOperationError("transmit buffer full")
        real_send(msg, timeout)

    service_bus.send = flaky_send  # type: ignore[method-assign]
    core = ServiceCore(ServiceConfig(autostart=True, **RELAXED))
    runtime = ServiceRuntime(service_bus, core, MonotonicClock())
    vehicle = VehicleThread(vehicle_bus, duration_s=0.5)
    runtime.start()
    vehicle.start()
    vehicle.join()
    runtime.stop()
    vehicle.drain(timeout=0.05)
    assert core.cycle_stats.send_errors == 10
    checker = FrameValidator(CODEC)
    for msg in vehicle.received:
        assert isinstance(checker.validate_message(msg), DecodedFrame)
    assert checker.stats["ValveCommand"].rejected_total == 0
    assert checker.stats["ValveCommand"].lost == 0
    service_bus.shutdown()
    vehicle_bus.shutdown()


def test_cli_sigterm_stops_cleanly_with_neutral_commands(tmp_path: Path) -> None:
    ch = channel()
    vehicle_bus = can.Bus(interface="virtual", channel=ch)
    vehicle = VehicleThread(vehicle_bus, duration_s=30.0)
    log_file = tmp_path / "cli.asc"

    def drive() -> None:
        # wait until the service answers with ACTIVE commands, then SIGTERM ourselves
        vehicle.start()
        wait_for(lambda: any(v["Mode"] == ValveMode.ACTIVE
                             for v in decode(list(vehicle.received), VALVE)), 20.0)
        os.kill(os.getpid(), signal.SIGTERM)

    driver = threading.Thread(target=drive, daemon=True)
    before = signal.getsignal(signal.SIGTERM)
    driver.start()
    status = main(["--interface", "virtual", "--channel", ch, "--autostart",
                   "--controller", "pid", "--log-can", str(log_file), "--duration", "60",
                   "--log-level", "WARNING"])
    vehicle.halt.set()
    vehicle.join()
    vehicle.drain(timeout=0.05)
    driver.join()
    assert status == 0
    valves = decode(vehicle.received, VALVE)
    assert valves[-1] == {"Mode": ValveMode.NEUTRAL, "LeftSpool": 0.0, "RightSpool": 0.0}
    assert any(m.arbitration_id == VALVE and not m.is_rx for m in can.LogReader(log_file))
    assert signal.getsignal(signal.SIGTERM) is before  # handler restored
    vehicle_bus.shutdown()


def test_request_stop_takes_no_lock() -> None:
    """A signal handler runs in the main thread between two bytecodes, perhaps while that
    thread holds the lock of the event run() waits on (inside Event.wait, or inside the
    Event.set of a first signal when a second comes). request_stop must not need it: with
    the lock held elsewhere it returns at once, and run() sees the request (before, a
    demo's parent-death SIGTERM arriving so left wecs-service hung in its stop)."""
    channel = f"wecs-test-{uuid.uuid4()}"
    with can.Bus(interface="virtual", channel=channel) as bus:
        runtime = ServiceRuntime(bus, ServiceCore(ServiceConfig()), MonotonicClock())
        asker = threading.Thread(target=runtime.request_stop)
        with runtime._stop_requested._cond:  # the lock an interrupted main thread may hold
            asker.start()
            asker.join(2.0)
            returned = not asker.is_alive()
        asker.join()
        assert returned and runtime.stop_requested
