"""ServiceCore in lockstep (no bus, no threads): state machine, watchdogs, limits, frames."""

from __future__ import annotations

import json
import math
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from wecs_service.control.walking import Diagnostics
from wecs_service.daemon import ManualClock, ServiceConfig, ServiceCore
from wecs_service.protocol import (
    COUNTER_MODULUS,
    ControllerId,
    DecodedFrame,
    EStopSource,
    Fault,
    FrameValidator,
    RejectReason,
    ServiceCommand,
    ServiceState,
    ValveMode,
    default_codec,
    faults_of,
    frame_crc,
)

CODEC = default_codec()
S = ServiceState


class FakeVehicle:
    """Encodes valid frames with one rolling counter per message (and per EStop source)."""

    def __init__(self) -> None:
        self.counters: dict[Any, int] = {}
        self.last: dict[str, tuple[int, bytes]] = {}

    def encode(self, name: str, key: Any = None, **signals: float) -> tuple[int, bytes]:
        counter = self.counters.get((name, key), 0)
        self.counters[(name, key)] = (counter + 1) % COUNTER_MODULUS
        frame = (CODEC.frame_id(name), CODEC.encode(name, signals, counter))
        self.last[name] = frame
        return frame

    def speeds(self, left: float = 5.0, right: float = 5.0) -> tuple[int, bytes]:
        return self.encode("MotorSpeeds", LeftSpeed=left, RightSpeed=right)

    def attitude(self, heading: float = 0.0, yaw_rate: float = 0.0) -> tuple[int, bytes]:
        return self.encode("Attitude", Heading=heading, YawRate=yaw_rate, Pitch=0.0, Roll=0.0)

    def pressures(self, left: float = 3.0, right: float = 3.0) -> tuple[int, bytes]:
        return self.encode("LoadPressures", LeftPressure=left, RightPressure=right)

    def estop(self, active: int = 1, source: EStopSource = EStopSource.HOST) -> tuple[int, bytes]:
        return self.encode("EStop", int(source), Active=active, Source=int(source))

    def control(self, command: ServiceCommand, controller: int = 0) -> tuple[int, bytes]:
        return self.encode("ServiceControl", Command=int(command), Controller=controller)


class Rig:
    """A core, a fake vehicle on the nominal schedule (speeds 1 ms, attitude 5 ms,
    pressures 10 ms) and a manual clock, stepped one 1 ms cycle at a time."""

    def __init__(self, **config: Any) -> None:
        # the fake readings stay constant whatever the valves do, which the plausibility
        # monitor rightly calls frozen/implausible (tests/test_faults.py): held off here
        config = {"frozen_time_s": 1e3, "plausibility_time_s": 1e3, **config}
        self.core = ServiceCore(ServiceConfig(**config))
        self.vehicle = FakeVehicle()
        self.clock = ManualClock()
        self.ms = 0
        self.sending = {"MotorSpeeds": True, "Attitude": True, "LoadPressures": True}
        self.rx = FrameValidator(CODEC)  # the vehicle's receive side
        self.valves: list[dict[str, float]] = []
        self.statuses: list[dict[str, float]] = []

    @property
    def t(self) -> float:
        return self.ms * 1e-3

    def deliver(self, frame: tuple[int, bytes]) -> None:
        self.core.on_frame(frame[0], frame[1], self.t)

    def command(self, command: ServiceCommand, controller: int = 0) -> None:
        self.deliver(self.vehicle.control(command, controller))

    def sensors(self) -> None:
        v = self.vehicle
        if self.sending["MotorSpeeds"]:
            self.deliver(v.speeds())
        if self.sending["Attitude"] and self.ms % 5 == 0:
            self.deliver(v.attitude())
        if self.sending["LoadPressures"] and self.ms % 10 == 0:
            self.deliver(v.pressures())

    def step(self, n: int = 1, sensors: bool = True) -> dict[str, float]:
        """Run ``n`` cycles (sensor frames first in each); return the last ValveCommand."""
        for _ in range(n):
            self.clock.set(self.t)
            if sensors:
                self.sensors()
            self.finish_cycle()
        return self.valves[-1]

    def finish_cycle(self) -> None:
        msgs = self.core.cycle(self.t)
        assert msgs[0].arbitration_id == CODEC.frame_id("ValveCommand")
        for msg in msgs:
            decoded = self.rx.validate_message(msg)
            assert isinstance(decoded, DecodedFrame), decoded
            target = self.valves if decoded.name == "ValveCommand" else self.statuses
            target.append(decoded.signals)
        self.ms += 1


def is_neutral(valve: dict[str, float]) -> bool:
    return valve == {"Mode": ValveMode.NEUTRAL, "LeftSpool": 0.0, "RightSpool": 0.0}


def running_rig(u: tuple[float, float] | None = None, **config: Any) -> Rig:
    """A rig in RUNNING after one cycle; with ``u``, the controller always outputs it (V)."""
    rig = Rig(**config)
    rig.step()
    assert rig.core.state is S.READY
    if u is not None:
        fix_controller(rig.core, u)
    rig.command(ServiceCommand.START)
    rig.step()
    assert rig.core.state is S.RUNNING
    return rig


def fix_controller(core: ServiceCore, u: tuple[float, float]) -> None:
    """Make the controller output ``u`` (V) from now on (in either structure)."""
    core.controller.step = lambda m, ref, dt: u  # type: ignore[method-assign]
    core.controller.step_path = lambda m, t, dt: u  # type: ignore[method-assign]


# -- state machine ---------------------------------------------------------------------


def test_init_until_speeds_and_attitude_are_fresh() -> None:
    rig = Rig()
    assert rig.core.state is S.INIT
    assert is_neutral(rig.step(5, sensors=False))
    rig.sending["Attitude"] = False
    rig.step(3)
    assert rig.core.state is S.INIT  # speeds alone are not enough
    rig.deliver(rig.vehicle.attitude())
    valve = rig.step()
    assert rig.core.state is S.READY
    assert is_neutral(valve)


def test_ready_to_running_on_start_and_back_on_stop() -> None:
    rig = Rig()
    rig.step(10)
    assert rig.core.state is S.READY
    assert all(is_neutral(v) for v in rig.valves)
    rig.command(ServiceCommand.START)
    assert rig.core.state is S.RUNNING
    assert rig.step()["Mode"] == ValveMode.ACTIVE
    rig.step(50)
    rig.command(ServiceCommand.STOP)
    assert rig.core.state is S.READY
    assert is_neutral(rig.step())
    assert rig.core.controller.diag == Diagnostics()  # reset on STOP
    assert is_neutral(rig.step(20))  # and stays so


def test_autostart_once_not_after_stop() -> None:
    rig = Rig(autostart=True)
    rig.step()
    assert rig.core.state is S.RUNNING  # INIT -> READY -> RUNNING in the first fresh cycle
    assert rig.valves[-1]["Mode"] == ValveMode.ACTIVE
    rig.command(ServiceCommand.STOP)
    rig.step(20)
    assert rig.core.state is S.READY


def test_start_refused_outside_ready() -> None:
    rig = Rig()
    rig.command(ServiceCommand.START)
    assert rig.core.state is S.INIT
    assert rig.core.command_stats.rejected == 1
    assert "INIT" in rig.core.command_stats.last_rejection
    assert is_neutral(rig.step(3, sensors=False))


def test_reference_time_starts_when_running_is_entered() -> None:
    rig = Rig()
    rig.step(1500)
    rig.command(ServiceCommand.START)
    rig.step()
    ref = rig.core.snapshot()["reference"]
    assert ref["t"] == pytest.approx(0.0, abs=1e-12)
    assert ref["speed_mps"] == 0.0  # before the scenario's start_time_s (0.5 s)
    rig.step(600)
    ref = rig.core.snapshot()["reference"]
    assert ref["t"] == pytest.approx(0.6, abs=1e-9)
    assert ref["speed_mps"] == pytest.approx(rig.core.scenario.reference.speed_mps)


# -- watchdogs -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "timeout_ms", "bit"),
    [("MotorSpeeds", 20, Fault.SPEED_TIMEOUT), ("Attitude", 50, Fault.ATTITUDE_TIMEOUT),
     ("LoadPressures", 100, Fault.PRESSURE_TIMEOUT)],
)
def test_watchdog_faults_in_the_first_cycle_past_the_timeout(
    name: str, timeout_ms: int, bit: Fault
) -> None:
    rig = running_rig((5.0, 5.0))
    rig.step(300 - rig.ms)
    rig.step()  # t = 300 ms: every sensor sends in this slot; the last ``name`` frame
    rig.sending[name] = False
    rig.step(timeout_ms - 1)  # ages 1 .. timeout - 1 ms
    assert rig.core.state is S.RUNNING
    valve = rig.step()  # age == timeout: still fine ("older than" is strict)
    assert rig.core.state is S.RUNNING and valve["Mode"] == ValveMode.ACTIVE
    valve = rig.step()  # age == timeout + 1 ms: FAULT, neutral in this very cycle
    assert rig.t == pytest.approx(0.300 + (timeout_ms + 1) * 1e-3 + 1e-3)
    assert rig.core.state is S.FAULT
    assert is_neutral(valve)
    assert rig.core.faults == bit
    assert rig.statuses  # periodic status carries the fault
    rig.step(100)
    assert rig.statuses[-1]["State"] == S.FAULT and faults_of(rig.statuses[-1]) == bit


def test_pressure_watchdog_runs_from_ready_if_none_ever_arrived() -> None:
    rig = Rig()
    rig.sending["LoadPressures"] = False
    rig.step()
    assert rig.core.state is S.READY
    rig.step(100)  # up to 100 ms after READY entry
    assert rig.core.state is S.READY
    rig.step()
    assert rig.core.state is S.FAULT
    assert rig.core.faults == Fault.PRESSURE_TIMEOUT


def test_fault_latches_until_reset_with_fresh_sensors() -> None:
    rig = running_rig()
    rig.sending["MotorSpeeds"] = False
    rig.step(25)
    assert rig.core.state is S.FAULT
    rig.command(ServiceCommand.RESET)  # cause not gone: refused
    assert rig.core.state is S.FAULT
    assert rig.core.command_stats.last_rejection == "MotorSpeeds not fresh"
    rig.sending["MotorSpeeds"] = True
    rig.step(200)  # sensors are back: still latched
    assert rig.core.state is S.FAULT and all(is_neutral(v) for v in rig.valves[-200:])
    rig.command(ServiceCommand.START)
    assert rig.core.state is S.FAULT
    rig.command(ServiceCommand.RESET)
    assert rig.core.state is S.INIT and rig.core.faults == Fault.NONE
    rig.step()
    assert rig.core.state is S.READY


def test_non_finite_controller_output_faults_at_once() -> None:
    rig = running_rig((2.0, 2.0))
    rig.step(5)
    fix_controller(rig.core, (math.nan, 1.0))
    valve = rig.step()
    assert rig.core.state is S.FAULT and is_neutral(valve)
    assert rig.core.faults == Fault.CONTROL_NONFINITE
    rig.command(ServiceCommand.RESET)  # nothing else latched: the cause is gone
    rig.step()
    assert rig.core.state is S.READY


def test_controller_exception_faults() -> None:
    rig = running_rig()

    def boom(*args: Any) -> tuple[float, float]:
        raise ZeroDivisionError("bug")

    rig.core.controller.step = boom  # type: ignore[method-assign,assignment]
    rig.core.controller.step_path = boom  # type: ignore[method-assign,assignment]
    assert is_neutral(rig.step())
    assert rig.core.state is S.FAULT and rig.core.faults == Fault.CONTROL_NONFINITE


# -- emergency stop --------------------------------------------------------------------


def test_estop_acts_in_the_same_cycle_and_latches() -> None:
    rig = running_rig((5.0, 5.0))
    rig.step(30)
    assert rig.valves[-1]["LeftSpool"] > 0
    rig.deliver(rig.vehicle.estop(1, EStopSource.OPERATOR))
    valve = rig.step()
    assert rig.core.state is S.ESTOP and is_neutral(valve)
    assert rig.core.faults == Fault.ESTOP_OPERATOR
    for _ in range(5):  # repeated every 10 ms while asserted
        rig.deliver(rig.vehicle.estop(1, EStopSource.OPERATOR))
        rig.step(10)
    rig.command(ServiceCommand.RESET)  # still asserted (last frame 10 ms ago)
    assert rig.core.state is S.ESTOP
    assert "OPERATOR" in rig.core.command_stats.last_rejection
    rig.deliver(rig.vehicle.estop(0, EStopSource.OPERATOR))
    rig.step(100)
    assert rig.core.state is S.ESTOP  # a release alone never clears it
    assert all(is_neutral(v) for v in rig.valves[-150:])
    rig.command(ServiceCommand.START)
    assert rig.core.state is S.ESTOP
    rig.command(ServiceCommand.RESET)
    assert rig.core.state is S.INIT and rig.core.faults == Fault.NONE
    rig.step()
    assert rig.core.state is S.READY


def test_estop_reset_after_the_frames_stopped() -> None:
    rig = Rig()
    rig.step(5)
    rig.deliver(rig.vehicle.estop(1, EStopSource.HOST))
    rig.step(99)  # last Active=1 frame 99 ms ago: not yet released
    rig.command(ServiceCommand.RESET)
    assert rig.core.state is S.ESTOP
    rig.step(1)  # 100 ms = estop_release_s
    rig.command(ServiceCommand.RESET)
    assert rig.core.state is S.INIT


@pytest.mark.parametrize("state", [S.INIT, S.READY, S.FAULT])
def test_estop_from_any_state(state: ServiceState) -> None:
    rig = Rig()
    if state is not S.INIT:
        rig.step()
    if state is S.FAULT:
        rig.sending["MotorSpeeds"] = False
        rig.step(25)
    assert rig.core.state is state
    rig.deliver(rig.vehicle.estop(1, EStopSource.VEHICLE))
    assert is_neutral(rig.step())
    assert rig.core.state is S.ESTOP
    assert Fault.ESTOP_VEHICLE in rig.core.faults


# -- invalid frames --------------------------------------------------------------------


def _with_crc(name: str, data: bytes) -> bytes:
    data_id = CODEC.data_id(name)
    assert data_id is not None
    return bytes((frame_crc(data_id, data),)) + data[1:]


def _raw(name: str, counter: int, **signals: float) -> bytes:
    """A frame encoded without range checks, CRC fixed (so only the range is wrong)."""
    data = CODEC.message(name).encode({**signals, "Counter": counter, "Crc": 0}, strict=False)
    return _with_crc(name, data)


def junk_after(frame: tuple[int, bytes], name: str) -> list[tuple[int, bytes]]:
    """Invalid frames to follow the valid ``frame`` of ``name``; none disturbs the counter."""
    fid, data = frame
    counter = CODEC.decode(fid, data).counter
    assert counter is not None
    repeated = CODEC.encode(name, {"LeftSpeed": 29.0, "RightSpeed": -29.0}, counter)
    return [
        (fid, bytes((data[0] ^ 0x5A,)) + data[1:]),  # bad CRC
        (fid, data + b"\x00"),  # wrong DLC
        (fid, data[:-1]),  # wrong DLC
        (fid, repeated),  # repeated counter, other values
        (fid, _raw(name, counter, LeftSpeed=32.0, RightSpeed=0.0)),  # out of range
        (0x123, data),  # unknown ID
    ]


def test_invalid_frames_are_dropped_counted_and_never_change_the_command() -> None:
    clean, dirty = running_rig(), running_rig(e2e_error_count=10_000)  # E2E_ERROR off
    for _ in range(400):
        for rig in (clean, dirty):
            rig.sensors()
        speeds = dirty.vehicle.last["MotorSpeeds"]
        for frame in junk_after(speeds, "MotorSpeeds"):
            dirty.deliver(frame)
        clean.finish_cycle()
        dirty.finish_cycle()
    assert dirty.valves == clean.valves
    assert dirty.core.state is S.RUNNING
    rejected = dirty.core.stats["MotorSpeeds"].rejected
    assert rejected[RejectReason.BAD_CRC] == 400
    assert rejected[RejectReason.BAD_DLC] == 800
    assert rejected[RejectReason.REPEATED_COUNTER] == 400
    assert rejected[RejectReason.OUT_OF_RANGE] == 400
    assert dirty.core.stats["unknown"].rejected[RejectReason.UNKNOWN_ID] == 400
    assert clean.core.stats["MotorSpeeds"].rejected_total == 0


def test_jumping_counter_frame_is_dropped() -> None:
    rig = running_rig()
    fid = CODEC.frame_id("MotorSpeeds")
    counter = rig.vehicle.counters[("MotorSpeeds", None)]
    rig.deliver((fid, CODEC.encode("MotorSpeeds", {"LeftSpeed": 29.0, "RightSpeed": 29.0},
                                   (counter + 5) % COUNTER_MODULUS)))
    rig.step(3)
    stats = rig.core.stats["MotorSpeeds"]
    assert stats.rejected[RejectReason.COUNTER_JUMP] >= 1
    assert rig.core.snapshot()["sensors"]["MotorSpeeds"]["LeftSpeed"] == 5.0
    assert rig.core.state is S.RUNNING


def test_invalid_estop_and_command_frames_do_nothing() -> None:
    rig = running_rig()
    fid, data = rig.vehicle.estop(1)
    rig.deliver((fid, bytes((data[0] ^ 1,)) + data[1:]))
    fid, data = rig.vehicle.control(ServiceCommand.STOP)
    rig.deliver((fid, data[:-1]))
    rig.step(5)
    assert rig.core.state is S.RUNNING


# -- limits ----------------------------------------------------------------------------


def test_clamp_and_rate_limit_but_neutral_at_once() -> None:
    rig = running_rig((100.0, -100.0))  # 10x full scale
    rig.step(24)
    lefts = [v["LeftSpool"] for v in rig.valves[-25:]]
    rights = [v["RightSpool"] for v in rig.valves[-25:]]
    assert lefts[:20] == pytest.approx([0.05 * (i + 1) for i in range(20)])
    assert rights[:20] == pytest.approx([-0.05 * (i + 1) for i in range(20)])
    assert lefts[20:] == [1.0] * 5 and rights[20:] == [-1.0] * 5
    fix_controller(rig.core, (0.0, 0.0))
    assert rig.step()["LeftSpool"] == pytest.approx(0.95)  # ramps down while RUNNING
    rig.command(ServiceCommand.STOP)
    assert is_neutral(rig.step())  # but leaving RUNNING is immediate


def test_rate_limit_is_configurable() -> None:
    rig = running_rig((10.0, 3.0), spool_rate_per_s=10.0)
    rig.step(39)
    valves = rig.valves[-40:]
    assert valves[0]["LeftSpool"] == pytest.approx(0.01)
    assert valves[29]["RightSpool"] == pytest.approx(0.3)
    assert valves[39]["LeftSpool"] == pytest.approx(0.4)


def test_select_controller_only_when_not_running() -> None:
    rig = Rig()
    rig.step()
    rig.command(ServiceCommand.SELECT_CONTROLLER, int(ControllerId.PID))
    assert rig.core.controller_name == "pid"
    rig.step(100)
    assert rig.statuses[-1]["Controller"] == ControllerId.PID
    rig.command(ServiceCommand.START)
    rig.command(ServiceCommand.SELECT_CONTROLLER, int(ControllerId.SMC))
    assert rig.core.controller_name == "pid"
    assert "RUNNING" in rig.core.command_stats.last_rejection
    rig.command(ServiceCommand.STOP)
    rig.command(ServiceCommand.SELECT_CONTROLLER, int(ControllerId.SMC))
    assert rig.core.controller_name == "smc"


# -- frames out ------------------------------------------------------------------------


def test_valve_every_cycle_status_every_100_ms_with_continuous_counters() -> None:
    rig = running_rig(controller="smc-so", scenario="curve")
    rig.step(998)
    assert len(rig.valves) == 1000
    assert len(rig.statuses) == 10
    stats = rig.rx.stats["ValveCommand"]
    assert stats.accepted == 1000 and stats.rejected_total == 0 and stats.lost == 0
    assert all(-1.0 <= v[k] <= 1.0 for v in rig.valves for k in ("LeftSpool", "RightSpool"))


def test_failed_valve_send_reuses_its_counter() -> None:
    core = ServiceCore(ServiceConfig())
    first = core.cycle(0.0)[0]
    core.send_failed(first)
    second = core.cycle(0.001)[0]
    assert CODEC.decode_message(second).counter == CODEC.decode_message(first).counter


def test_shutdown_and_snapshot() -> None:
    rig = running_rig()
    rig.step(50)
    snap = rig.core.snapshot()
    json.dumps(snap)  # plain data
    assert snap["state"] == "RUNNING" and snap["robot_id"] == "wecs-1"
    assert snap["cycle"]["count"] == rig.ms
    assert snap["rx"]["MotorSpeeds"]["accepted"] == rig.ms
    frames = rig.core.shutdown(rig.t)
    assert [CODEC.name_of(m.arbitration_id) for m in frames] == ["ValveCommand", "ServiceStatus"]
    valve = CODEC.decode_message(frames[0])
    assert isinstance(valve, DecodedFrame) and valve.signals["Mode"] == ValveMode.NEUTRAL
    assert rig.core.state is S.INIT


# -- property: whatever arrives, the command stays in range ----------------------------

_IDS = [CODEC.frame_id(n) for n in CODEC.names] + [0x7FF, 0x001]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(_IDS), st.binary(min_size=0, max_size=8),
                          st.integers(0, 3)), min_size=1, max_size=60),
       st.sampled_from(["pid", "smc", "smc-so"]))
def test_valve_command_always_in_range(junk: list[tuple[int, bytes, int]], name: str) -> None:
    rig = Rig(controller=name, autostart=True)
    for i in range(150):
        rig.sensors()
        for fid, data, when in junk:
            if when == i % 4:
                rig.deliver((fid, data))
        if i % 37 == 0:
            rig.command(ServiceCommand.START)
        rig.finish_cycle()
        valve = rig.valves[-1]
        assert -1.0 <= valve["LeftSpool"] <= 1.0 and -1.0 <= valve["RightSpool"] <= 1.0
        if rig.core.state is not S.RUNNING or valve["Mode"] == ValveMode.NEUTRAL:
            assert valve["LeftSpool"] == 0.0 and valve["RightSpool"] == 0.0


def test_on_message_rejects_extended_frames() -> None:
    rig = Rig()
    fid, data = rig.vehicle.speeds()
    rig.core.on_message(can.Message(arbitration_id=fid, data=data, is_extended_id=True), 0.0)
    assert rig.core.stats["unknown"].rejected_total + \
        rig.core.stats["MotorSpeeds"].rejected_total == 1
