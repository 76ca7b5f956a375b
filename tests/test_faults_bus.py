"""Runtime side of the faults: send failures, bus reopen with back-off, late cycles.

The :class:`ServiceRuntime` runs on a :class:`ManualClock` (its loop advances the clock
one 1 ms slot per cycle, as fast as the CPU allows, so all times below are exact
simulated times) with a real python-can bus driver: :class:`FlakyBus`, a
``can.interfaces.virtual.VirtualBus`` whose ``send`` raises ``can.CanOperationError``
(as a bus-off controller or a full transmit queue does) while ``failing`` is set. A
``cycle_hook`` plays the vehicle: it sends sensor frames on a second handle of the same
channel each cycle, so the service is READY.
"""

from __future__ import annotations

import time
import uuid
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

from wecs_service.daemon import ManualClock, ServiceConfig, ServiceCore, ServiceRuntime
from wecs_service.daemon.clock import Clock
from wecs_service.protocol import COUNTER_MODULUS, Fault, ServiceState, default_codec

CODEC = default_codec()


class FlakyBus(VirtualBus):
    """A virtual bus whose ``send`` raises ``CanOperationError`` while ``failing``."""

    def __init__(self, channel: str, failing: bool = False) -> None:
        super().__init__(channel=channel)
        self.failing = failing
        self.sent = 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.failing:
            raise can.CanOperationError("bus-off (test)")
        super().send(msg, timeout)
        self.sent += 1


class LateClock(ManualClock):
    """A manual clock whose waits overshoot by ``lateness_s`` while ``late`` is set."""

    def __init__(self) -> None:
        super().__init__()
        self.late = False
        self.lateness_s = 1e-3

    def sleep_until(self, t: float) -> None:
        super().sleep_until(t + (self.lateness_s if self.late else 0.0))


class Vehicle:
    """Cycle hook: valid sensor frames every cycle on its own handle of the channel."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.counters: dict[str, int] = {}
        self.actions: dict[int, Any] = {}
        """Cycle number → callable run by the hook at that cycle."""
        self.k = 0

    def _send(self, name: str, **signals: float) -> None:
        counter = self.counters.get(name, 0)
        self.counters[name] = (counter + 1) % COUNTER_MODULUS
        self.bus.send(can.Message(arbitration_id=CODEC.frame_id(name), is_extended_id=False,
                                  data=CODEC.encode(name, signals, counter)))

    def hook(self, core: ServiceCore, t: float, exec_prev_s: float) -> None:
        self._send("MotorSpeeds", LeftSpeed=0.0, RightSpeed=0.0)
        self._send("Attitude", Heading=0.0, YawRate=0.0, Pitch=0.0, Roll=0.0)
        self._send("LoadPressures", LeftPressure=0.0, RightPressure=0.0)
        action = self.actions.get(self.k)
        if action is not None:
            action()
        self.k += 1


def run_cycles(runtime: ServiceRuntime, cycles: int) -> None:
    runtime.start()
    deadline = time.monotonic() + 120.0  # a guard against a hang, not a speed assertion
    while runtime.core.cycle_stats.count < cycles:
        assert time.monotonic() < deadline and runtime.error is None, runtime.error
        time.sleep(0.01)
    runtime.stop()


def build(clock: Clock, reopen: Any = None, **config: Any
          ) -> tuple[ServiceRuntime, FlakyBus, Vehicle, str]:
    channel = f"wecs-faults-{uuid.uuid4().hex}"
    bus = FlakyBus(channel)
    vehicle = Vehicle(channel)
    core = ServiceCore(ServiceConfig(**config))
    runtime = ServiceRuntime(bus, core, clock, cycle_hook=vehicle.hook, reopen=reopen)
    return runtime, bus, vehicle, channel


def test_send_failures_latch_bus_error_and_the_bus_is_reopened_with_backoff() -> None:
    """Sends fail from cycle 100 (t = 0.1 s): BUS_ERROR shows at once, is latched with
    FAULT at the 50th failed cycle (t = 0.149 s); reopen attempts follow 0.1, 0.2, 0.4 s
    apart (t = 0.249, 0.449, 0.849 s); the first two new buses fail too, the third works.
    RESET then clears the fault."""
    clock = ManualClock()
    opened: list[tuple[float, FlakyBus]] = []
    reopen_state: dict[str, Any] = {}

    def reopen() -> FlakyBus:
        new = FlakyBus(reopen_state["channel"], failing=len(opened) < 2)
        opened.append((round(reopen_state["runtime"].now(), 6), new))
        return new

    runtime, bus, vehicle, channel = build(clock, reopen)
    reopen_state.update(channel=channel, runtime=runtime)
    states: dict[int, tuple[ServiceState, Fault]] = {}

    def note() -> None:
        states[vehicle.k] = (runtime.core.state, runtime.core.faults)

    def fail() -> None:
        bus.failing = True

    vehicle.actions = {99: fail, 120: note, 148: note, 149: note,
                       1000: lambda: runtime.submit_command("reset"), 1005: note}
    run_cycles(runtime, 1100)
    vehicle.bus.shutdown()
    assert states[120] == (ServiceState.READY, Fault.BUS_ERROR)  # shown, not latched yet
    assert states[148] == (ServiceState.READY, Fault.BUS_ERROR)
    assert states[149] == (ServiceState.FAULT, Fault.BUS_ERROR)  # 50th failed cycle
    assert [t for t, _ in opened] == [0.249, 0.449, 0.849]
    assert runtime.core.cycle_stats.bus_reopens == 3
    assert opened[-1][1].sent > 200  # the working bus carried the rest of the run
    assert runtime.core.cycle_stats.send_errors >= 750
    assert states[1005][0] is ServiceState.READY and states[1005][1] == Fault.NONE
    assert runtime.bus is opened[-1][1]


def test_reopen_failures_are_counted_and_retried() -> None:
    clock = ManualClock()
    calls: list[float] = []
    runtime_box: list[ServiceRuntime] = []

    def reopen() -> FlakyBus:
        calls.append(round(runtime_box[0].now(), 6))
        raise can.CanInitializationError("no such device (test)")

    runtime, bus, vehicle, _ = build(clock, reopen)
    runtime_box.append(runtime)
    bus.failing = True
    run_cycles(runtime, 1700)
    vehicle.bus.shutdown()  # (the failing bus was shut down by the first reopen attempt)
    # failing from cycle 0: latched at t = 0.049 s once READY... the streak counts from 0;
    # the attempts back off 0.1 s doubling up to bus_reopen_max_s = 5 s. The loop may run
    # on past 1,700 cycles before stop() (it runs on a manual clock, as fast as it can):
    # every attempt made follows the same schedule
    expected, t, delay = [], 0.149, 0.1
    while t < 100.0:
        expected.append(round(t, 6))
        delay = min(2.0 * delay, 5.0)
        t += delay
    assert len(calls) >= 4 and calls == expected[:len(calls)], calls
    assert expected[:4] == [0.149, 0.349, 0.749, 1.549]
    assert runtime.reopen_errors == len(calls)
    assert runtime.error is None
    assert Fault.BUS_ERROR in runtime.core.faults


def test_without_reopen_the_runtime_retries_on_the_same_bus() -> None:
    runtime, bus, vehicle, _ = build(ManualClock())
    vehicle.actions = {99: lambda: setattr(bus, "failing", True),
                       199: lambda: setattr(bus, "failing", False)}
    run_cycles(runtime, 400)
    vehicle.bus.shutdown()
    bus.shutdown()
    assert runtime.core.state is ServiceState.INIT  # after stop()
    assert runtime.core.cycle_stats.send_errors >= 100
    assert runtime.bus is bus


@pytest.mark.parametrize(("run", "faulted"), [(19, False), (20, True)])
def test_a_run_of_late_cycles_is_cycle_overrun(run: int, faulted: bool) -> None:
    """Cycles 200.. start 1 ms late (LateClock): 19 in a row are counted, 20 (the default
    ``late_cycles_fault``) are CYCLE_OVERRUN."""
    clock = LateClock()
    runtime, _, vehicle, _ = build(clock)
    seen: dict[str, Any] = {}

    def late(on: bool) -> None:
        clock.late = on

    def note() -> None:
        seen["state"], seen["faults"] = runtime.core.state, runtime.core.faults

    vehicle.actions = {198: lambda: late(True), 198 + run: lambda: late(False),
                       260: note}
    run_cycles(runtime, 300)
    vehicle.bus.shutdown()
    runtime.bus.shutdown()
    stats = runtime.core.cycle_stats
    assert stats.late == run and stats.longest_late_streak == run
    if faulted:
        assert seen == {"state": ServiceState.FAULT, "faults": Fault.CYCLE_OVERRUN}
    else:
        assert seen == {"state": ServiceState.READY, "faults": Fault.NONE}


@pytest.mark.parametrize(("stall_ms", "skipped"), [(1.3, 0), (2.5, 1), (4.2, 3)])
def test_after_an_overrun_the_slot_in_progress_runs_and_only_past_slots_are_skipped(
        stall_ms: float, skipped: int) -> None:
    """Cycle 100 takes ``stall_ms`` (its hook moves the manual clock on, as a host stall
    does): one overrun; the slot in progress when it ends runs at once, late; only the
    slots whose whole period passed are skipped. Every slot of the simulated time but
    those holds a cycle."""
    clock = ManualClock()
    runtime, _, vehicle, _ = build(clock)
    vehicle.actions = {100: lambda: clock.advance(stall_ms * 1e-3)}
    runtime.start()
    deadline = time.monotonic() + 120.0  # a guard against a hang, not a speed assertion
    while clock.now() < 0.3:
        assert time.monotonic() < deadline and runtime.error is None, runtime.error
        time.sleep(0.01)
    runtime.stop()
    vehicle.bus.shutdown()
    runtime.bus.shutdown()
    stats = runtime.core.cycle_stats
    assert (stats.overruns, stats.skipped) == (1, skipped)
    # the cycle run in the slot in progress started late by what the stall overran it
    assert stats.max_lateness_s == pytest.approx((stall_ms - 1.0 - skipped) * 1e-3)
    assert stats.count == pytest.approx(round(clock.now() / 1e-3) - skipped, abs=1)


def test_wecs_service_hands_its_bus_factory_to_the_runtime(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    """``wecs-service`` passes ``reopen``: a factory building the same bus again."""
    from wecs_service.daemon import cli

    captured: dict[str, Any] = {}

    class Capturing(ServiceRuntime):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            captured.update(kwargs)
            super().__init__(*args, **kwargs)

    monkeypatch.setattr(cli, "ServiceRuntime", Capturing)
    channel = f"wecs-faults-cli-{uuid.uuid4().hex}"
    assert cli.main(["--interface", "virtual", "--channel", channel, "--duration", "0.2",
                     "--no-telemetry", "--log-level", "WARNING"]) == 0
    listener = can.Bus(interface="virtual", channel=channel)
    again = captured["reopen"]()
    try:
        assert isinstance(again, VirtualBus)
        again.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        msg = listener.recv(1.0)
        assert msg is not None and msg.arbitration_id == 0x123  # the same channel
    finally:
        again.shutdown()
        listener.shutdown()
