"""The simulated vehicle node: frames, periods, E2E, valve watchdog, E-stop, faults, CLI."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import can
import pytest

from vehicle_sim.faults import (
    CrcFault,
    DelayFault,
    FaultInjector,
    FaultSpecError,
    FreezeFault,
    StickFault,
    StopFault,
    faults_from_spec,
    format_fault,
    parse_fault,
)
from vehicle_sim.node import VALVE_TIMEOUT_S, VehicleNode
from vehicle_sim.sensors import AttitudeReading
from vehicle_sim.vehicle import SensorSample
from wecs_service.protocol import (
    COUNTER_MODULUS,
    DecodedFrame,
    EStopSource,
    FrameValidator,
    Rejection,
    RejectReason,
    ServiceCommand,
    TxCounter,
    ValveMode,
    default_codec,
)
from wecs_service.scenario import FaultSpec, Scenario, ScenarioError, load_scenario

CODEC = default_codec()
DT = 1e-3
SCENARIO = replace(load_scenario("step"), faults=FaultSpec())


class Host:
    """Sends ValveCommand / EStop / ServiceControl frames to a node, as the service would."""

    def __init__(self, node: VehicleNode) -> None:
        self.node = node
        self.valve = TxCounter()
        self.estop = {s: TxCounter() for s in EStopSource}
        self.control = TxCounter()

    def valves(self, left: float, right: float, t: float,
               mode: ValveMode = ValveMode.ACTIVE) -> DecodedFrame | Rejection:
        data = CODEC.encode("ValveCommand", {"Mode": int(mode), "LeftSpool": left,
                                             "RightSpool": right}, self.valve.next())
        return self.node.on_frame(CODEC.frame_id("ValveCommand"), data, t)

    def estop_frame(self, active: bool, t: float,
                    source: EStopSource = EStopSource.HOST) -> DecodedFrame | Rejection:
        data = CODEC.encode("EStop", {"Active": int(active), "Source": int(source)},
                            self.estop[source].next())
        return self.node.on_frame(CODEC.frame_id("EStop"), data, t)

    def reset(self, t: float) -> DecodedFrame | Rejection:
        data = CODEC.encode("ServiceControl", {"Command": int(ServiceCommand.RESET),
                                               "Controller": 0}, self.control.next())
        return self.node.on_frame(CODEC.frame_id("ServiceControl"), data, t)


def run(node: VehicleNode, host: Host, n: int, k0: int = 0, spool: float | None = 0.3,
        ) -> list[tuple[float, can.Message]]:
    """``n`` periods from tick ``k0``; returns (end time of the step, frame) pairs."""
    out: list[tuple[float, can.Message]] = []
    for k in range(k0, k0 + n):
        t = k * DT
        if spool is not None:
            host.valves(spool, spool, t)
        out += [(t + DT, m) for m in node.step(t)]
    return out


def by_name(frames: list[tuple[float, can.Message]], name: str) -> list[tuple[float, can.Message]]:
    return [(t, m) for t, m in frames if m.arbitration_id == CODEC.frame_id(name)]


def decoded(msg: can.Message) -> DecodedFrame:
    result = CODEC.decode_message(msg)
    assert isinstance(result, DecodedFrame), result
    return result


# --- frames, periods, counters, CRC ------------------------------------------------------


def test_periods_counters_and_crc_over_100ms() -> None:
    node = VehicleNode(SCENARIO)
    frames = run(node, Host(node), 100)
    periods = {"MotorSpeeds": 1, "Attitude": 5, "LoadPressures": 10}
    rx = FrameValidator(CODEC)
    for name, period_ms in periods.items():
        got = by_name(frames, name)
        assert len(got) == 100 // period_ms
        stamps = [m.timestamp for _, m in got]
        assert stamps == pytest.approx([period_ms * 1e-3 * (i + 1) for i in range(len(got))])
        assert all(t == pytest.approx(m.timestamp) for t, m in got)  # sent when sampled
        counters = [decoded(m).counter for _, m in got]
        assert counters == [i % COUNTER_MODULUS for i in range(len(got))]
        for _, m in got:
            assert isinstance(rx.validate_message(m), DecodedFrame)  # CRC and sequence valid
            assert not m.is_extended_id and m.dlc == CODEC.message(name).length
    assert node.stats.sent == {"MotorSpeeds": 100, "Attitude": 20, "LoadPressures": 10}
    assert all(rx.stats[n].rejected_total == 0 for n in periods)


def test_frames_carry_the_sensor_values() -> None:
    node = VehicleNode(SCENARIO)
    frames = run(node, Host(node), 400, spool=0.5)
    speeds = decoded(by_name(frames, "MotorSpeeds")[-1][1]).signals
    truth = node.truth()
    assert speeds["LeftSpeed"] == pytest.approx(truth.omega_left, abs=0.15)
    assert speeds["RightSpeed"] > 0.5
    assert decoded(by_name(frames, "LoadPressures")[-1][1]).signals["LeftPressure"] > 0.5


def test_values_clamped_to_dbc_range_and_nan_not_sent() -> None:
    node = VehicleNode(SCENARIO)
    wild = SensorSample(t=0.0, motor_speeds=(100.0, -math.inf),
                        attitude=AttitudeReading(heading=4.0, yaw_rate=-3.0, pitch=1.0,
                                                 roll=-1.0),
                        pressures_mpa=(50.0, -50.0))
    node.vehicle.step = lambda *a, **k: wild  # type: ignore[method-assign]
    frames = [m for m in node.step(0.0)]
    got = {CODEC.name_of(m.arbitration_id): decoded(m).signals for m in frames}
    assert got["MotorSpeeds"] == {"LeftSpeed": 30.0, "RightSpeed": -30.0}
    assert got["Attitude"] == pytest.approx({"Heading": 3.2, "YawRate": -0.8192, "Pitch": 0.5115,
                                             "Roll": -0.512})
    assert got["LoadPressures"] == {"LeftPressure": 35.0, "RightPressure": -35.0}
    assert node.stats.saturated == 8
    nan_sample = SensorSample(t=wild.t, motor_speeds=(math.nan, 0.0),
                              attitude=wild.attitude, pressures_mpa=wild.pressures_mpa)
    node.vehicle.step = lambda *a, **k: nan_sample  # type: ignore[method-assign]
    names = [CODEC.name_of(m.arbitration_id) for m in node.step(DT)]
    assert "MotorSpeeds" not in names and node.stats.not_finite == 1


# --- receive path ------------------------------------------------------------------------


def test_valve_command_applied_and_neutral_mode() -> None:
    node = VehicleNode(SCENARIO)
    host = Host(node)
    assert node.spools(0.0) == (0.0, 0.0)  # nothing received yet: neutral
    assert isinstance(host.valves(0.25, -0.5, 0.0), DecodedFrame)
    assert node.spools(0.0) == (0.25, -0.5)
    host.valves(0.25, -0.5, DT, mode=ValveMode.NEUTRAL)
    assert node.spools(DT) == (0.0, 0.0)
    run(node, host, 300, k0=2, spool=0.4)
    assert node.truth().spool_left == pytest.approx(0.4, abs=0.01)


def test_valve_timeout_after_50ms() -> None:
    node = VehicleNode(SCENARIO)
    host = Host(node)
    run(node, host, 200, spool=0.4)  # last command at t = 0.199
    last = 0.199
    assert node.spools(last + VALVE_TIMEOUT_S - 1.5 * DT) == (0.4, 0.4)
    assert node.spools(last + VALVE_TIMEOUT_S) == (0.0, 0.0)
    run(node, host, 200, k0=200, spool=None)
    assert node.stats.valve_timeouts == 1
    assert abs(node.truth().spool_left) < 0.01 and abs(node.truth().spool_right) < 0.01
    host.valves(0.2, 0.2, 0.4)  # a valid command drives them again
    assert node.spools(0.4) == (0.2, 0.2)


def test_invalid_frames_dropped_and_counted() -> None:
    node = VehicleNode(SCENARIO)
    host = Host(node)
    host.valves(0.3, 0.3, 0.0)
    vid = CODEC.frame_id("ValveCommand")
    good = bytearray(CODEC.encode("ValveCommand", {"Mode": 1, "LeftSpool": -0.9,
                                                   "RightSpool": -0.9}, 1))
    bad_crc = bytes([good[0] ^ 0x01]) + bytes(good[1:])
    assert node.on_frame(vid, bad_crc, DT).reason is RejectReason.BAD_CRC  # type: ignore[union-attr]
    assert node.on_frame(vid, bytes(good[:4]), DT).reason is RejectReason.BAD_DLC  # type: ignore[union-attr]
    assert isinstance(node.on_frame(0x7AA, b"\x00", DT), Rejection)
    repeat = CODEC.encode("ValveCommand", {"Mode": 1, "LeftSpool": -0.9, "RightSpool": -0.9}, 0)
    assert node.on_frame(vid, repeat, DT).reason is RejectReason.REPEATED_COUNTER  # type: ignore[union-attr]
    ext = can.Message(arbitration_id=vid, data=good, is_extended_id=True)
    assert isinstance(node.on_message(ext, DT), Rejection)
    assert node.spools(DT) == (0.3, 0.3)  # none of them changed the command
    stats = node.validator.stats["ValveCommand"]
    assert stats.accepted == 1 and stats.rejected_total == 3
    assert node.validator.unknown.received == 2  # unknown ID, and the extended-ID frame


# --- emergency stop ----------------------------------------------------------------------


def test_estop_stops_motors_and_latches_until_release_or_reset() -> None:
    node = VehicleNode(SCENARIO)
    host = Host(node)
    run(node, host, 1500, spool=0.5)
    assert node.truth().omega_left > 2.0
    assert isinstance(host.estop_frame(True, 1.5), DecodedFrame)
    assert node.estop_active and node.spools(1.5) == (0.0, 0.0)
    run(node, host, 2500, k0=1500, spool=0.5)  # commands keep coming: ignored
    assert abs(node.truth().omega_left) < 0.1 and abs(node.truth().omega_right) < 0.1
    host.estop_frame(True, 4.0, EStopSource.OPERATOR)
    host.estop_frame(False, 4.0)  # host releases, operator still holds
    assert node.estop_active
    host.estop_frame(False, 4.0, EStopSource.OPERATOR)
    assert not node.estop_active and node.spools(4.0) == (0.5, 0.5)
    host.estop_frame(True, 4.1, EStopSource.SERVICE)
    host.reset(4.1)
    assert not node.estop_active
    assert node.stats.estops == 3


# --- faults ------------------------------------------------------------------------------


def _with(*faults: object) -> tuple[VehicleNode, list[tuple[float, can.Message]]]:
    node = VehicleNode(SCENARIO, faults)  # type: ignore[arg-type]
    return node, run(node, Host(node), 100)


def test_fault_stop() -> None:
    node, frames = _with(StopFault("MotorSpeeds", 0.05))
    stamps = [m.timestamp for _, m in by_name(frames, "MotorSpeeds")]
    assert max(stamps) < 0.05 and len(stamps) == 49
    assert len(by_name(frames, "Attitude")) == 20 and node.stats.suppressed == 51


def test_fault_crc_every_nth() -> None:
    node, frames = _with(CrcFault("Attitude", 0.05, every=3))
    bad = [round(m.timestamp * 1e3) for _, m in by_name(frames, "Attitude")
           if isinstance(CODEC.decode_message(m), Rejection)]
    assert bad == [50, 65, 80, 95]
    rx = FrameValidator(CODEC)
    for _, m in by_name(frames, "Attitude"):
        rx.validate_message(m)
    assert rx.stats["Attitude"].rejected[RejectReason.BAD_CRC] == 4
    assert node.stats.corrupted == 4
    _, frames = _with(CrcFault("MotorSpeeds", 0.09))
    bad = [round(m.timestamp * 1e3) for _, m in by_name(frames, "MotorSpeeds")
           if CODEC.decode_message(m).__class__ is Rejection]
    assert bad == list(range(90, 101))


def test_fault_freeze_keeps_counters() -> None:
    node = VehicleNode(SCENARIO, [FreezeFault("MotorSpeeds", 0.03)])
    frames = run(node, Host(node), 500, spool=0.6)
    speeds = [decoded(m) for _, m in by_name(frames, "MotorSpeeds")]
    before = {f.signals["LeftSpeed"] for f in speeds[5:29]}
    after = {f.signals["LeftSpeed"] for f in speeds[29:]}
    assert len(before) > 5 and len(after) == 1
    assert [f.counter for f in speeds] == [i % COUNTER_MODULUS for i in range(500)]
    assert node.truth().omega_left != pytest.approx(after.pop(), abs=0.1)  # truth moves on


def test_fault_delay() -> None:
    _, frames = _with(DelayFault("LoadPressures", 0.0, 0.02))
    got = by_name(frames, "LoadPressures")
    assert [(round(t * 1e3), round(m.timestamp * 1e3)) for t, m in got] == [
        (30, 10), (40, 20), (50, 30), (60, 40), (70, 50), (80, 60), (90, 70), (100, 80)]
    assert [decoded(m).counter for _, m in got] == list(range(8))


def test_fault_stick_valve() -> None:
    node = VehicleNode(SCENARIO, [StickFault("left", 0.2, 0.4)])
    host = Host(node)
    run(node, host, 200, spool=0.0)
    assert node.truth().spool_left == pytest.approx(0.0, abs=1e-6)
    run(node, host, 300, k0=200, spool=0.0)
    assert node.truth().spool_left == pytest.approx(0.4)
    assert node.truth().spool_right == pytest.approx(0.0, abs=1e-6)
    assert node.truth().omega_left > 1.0  # the stuck valve drives the motor


def test_parse_fault_grammar() -> None:
    assert parse_fault("stop:MotorSpeeds@2.0") == StopFault("MotorSpeeds", 2.0)
    assert parse_fault("stick:left@3.0=0.4") == StickFault("left", 3.0, 0.4)
    assert parse_fault("crc:Attitude@1.0") == CrcFault("Attitude", 1.0, 1)
    assert parse_fault("crc:Attitude@1s=4") == CrcFault("Attitude", 1.0, 4)
    assert parse_fault("freeze:MotorSpeeds@2") == FreezeFault("MotorSpeeds", 2.0)
    assert parse_fault("delay:LoadPressures@0=20ms") == DelayFault("LoadPressures", 0.0, 0.02)
    assert parse_fault("delay:LoadPressures@0=0.5s") == DelayFault("LoadPressures", 0.0, 0.5)
    assert parse_fault("delay:LoadPressures@0=7").delay_s == pytest.approx(0.007)  # type: ignore[union-attr]
    for f in (StopFault("Attitude", 0.1), StickFault("right", 1.5, -1.0),
              CrcFault("LoadPressures", 2.0, 7), DelayFault("MotorSpeeds", 0.0, 0.003),
              FreezeFault("LoadPressures", 9.0)):
        assert parse_fault(format_fault(f)) == f


@pytest.mark.parametrize("spec", [
    "", "stop", "stop:MotorSpeeds", "boom:MotorSpeeds@1", "stop:ValveCommand@1",
    "stop:MotorSpeeds@-1", "stop:MotorSpeeds@x", "stop:MotorSpeeds@1=3", "stick:middle@1=0.1",
    "stick:left@1", "stick:left@1=1.5", "crc:Attitude@1=0", "crc:Attitude@1=2.5",
    "delay:Attitude@1", "delay:Attitude@1=2000ms", "delay:Attitude@1=nan", "stop:Attitude@inf",
])
def test_parse_fault_errors_are_one_line(spec: str) -> None:
    with pytest.raises(FaultSpecError) as info:
        parse_fault(spec)
    assert "\n" not in str(info.value) and str(info.value)


def test_faults_from_scenario_table(tmp_path: Path) -> None:
    path = tmp_path / "f.toml"
    path.write_text(
        '[faults]\nstop_message = "Attitude"\nstop_time_s = 1\ncrc_message = "MotorSpeeds"\n'
        'crc_time_s = 2.0\ncrc_every = 5\nfreeze_message = "LoadPressures"\nfreeze_time_s = 3\n'
        'delay_message = "LoadPressures"\ndelay_ms = 20\nstick_side = "right"\n'
        'stick_time_s = 4\nstick_position = -0.25\n', encoding="utf-8")
    scenario = load_scenario(path)
    assert faults_from_spec(scenario.faults) == [
        StopFault("Attitude", 1.0), CrcFault("MotorSpeeds", 2.0, 5),
        FreezeFault("LoadPressures", 3.0), DelayFault("LoadPressures", 0.0, 0.02),
        StickFault("right", 4.0, -0.25)]
    assert faults_from_spec(Scenario().faults) == []
    node = VehicleNode(replace(SCENARIO, faults=scenario.faults))
    assert len(node.faults.faults) == 5
    assert not FaultInjector()


@pytest.mark.parametrize(("text", "problem"), [
    ('stop_message = "ValveCommand"', "faults.stop_message must be one of MotorSpeeds|"),
    ("crc_every = 0", "faults.crc_every must be >= 1, got 0"),
    ("stick_position = 1.5", "faults.stick_position must be in [-1, 1], got 1.5"),
    ('stick_side = "both"', "faults.stick_side must be one of left|right"),
    ("delay_ms = -1", "faults.delay_ms must be in [0, 1000]"),
    ("stop_time_s = -2", "faults.stop_time_s must be >= 0"),
    ("nope = 1", "unknown key 'faults.nope'"),
])
def test_scenario_fault_table_errors(tmp_path: Path, text: str, problem: str) -> None:
    path = tmp_path / "x.toml"
    path.write_text(f"[faults]\n{text}\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match=None) as info:
        load_scenario(path)
    assert problem in str(info.value)
