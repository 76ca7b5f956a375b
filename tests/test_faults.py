"""Fault detection of the service core (docs/faults.md), in lockstep with fake frames.

Each test drives the real :class:`ServiceCore` one 1 ms cycle at a time with frames a fake
vehicle encodes, and asserts the documented reaction: the fault bit within the stated
time, state FAULT, the ValveCommand of that cycle NEUTRAL with spools 0, a fault event on
``core.on_event``, and the recovery rule of RESET. The detectors themselves
(:mod:`wecs_service.daemon.monitors`) are tested with reference values in
``tests/test_monitors.py``.
"""

from __future__ import annotations

from typing import Any

import pytest

from vehicle_sim.params import PlantParams
from wecs_service.daemon import ServiceConfig, ServiceCore
from wecs_service.daemon.monitors import expected_speed
from wecs_service.protocol import (
    COUNTER_MODULUS,
    DecodedFrame,
    Fault,
    FrameValidator,
    RejectReason,
    ServiceCommand,
    ServiceState,
    ValveMode,
    default_codec,
    frame_crc,
)
from wecs_service.telemetry.schema import ServiceEvent

CODEC = default_codec()
S = ServiceState
NEUTRAL = {"Mode": ValveMode.NEUTRAL, "LeftSpool": 0.0, "RightSpool": 0.0}
#: the fake readings below stay constant whatever the valves do: the plausibility checks
#: are held off except in the tests meant for them
NO_PLAUSIBILITY: dict[str, Any] = {"frozen_time_s": 1e3, "plausibility_time_s": 1e3}


class Loop:
    """A core fed each 1 ms cycle with MotorSpeeds, Attitude every 5 ms and LoadPressures
    every 10 ms (values settable), its frames decoded as the vehicle sees them."""

    def __init__(self, u: tuple[float, float] | None = None, **config: Any) -> None:
        self.core = ServiceCore(ServiceConfig(**config))
        self.events: list[ServiceEvent] = []
        self.core.on_event = self.events.append
        self.counters: dict[str, int] = {}
        self.ms = 0
        self.speeds = (5.0, 5.0)
        self.attitude = {"Heading": 0.0, "YawRate": 0.0, "Pitch": 0.0, "Roll": 0.0}
        self.pressures = (3.0, 3.0)
        self.sending = True
        self.rx = FrameValidator(CODEC)
        self.valves: list[dict[str, float]] = []
        if u is not None:
            self.core.controller.step = lambda m, ref, dt: u  # type: ignore[method-assign]
            self.core.controller.step_path = (  # type: ignore[method-assign]
                lambda m, t, dt: u)

    @property
    def t(self) -> float:
        return self.ms * 1e-3

    def frame(self, name: str, *, counter: int | None = None,
              **signals: float) -> tuple[int, bytes]:
        """A valid frame of ``name`` with the next counter (or ``counter``)."""
        return self.encode(name, signals, counter)

    def encode(self, name: str, signals: dict[str, float],
               counter: int | None = None) -> tuple[int, bytes]:
        """A valid frame of ``name`` carrying ``signals``, next counter (or ``counter``)."""
        if counter is None:
            counter = self.counters.get(name, 0)
            self.counters[name] = (counter + 1) % COUNTER_MODULUS
        return CODEC.frame_id(name), CODEC.encode(name, signals, counter)

    def deliver(self, frame: tuple[int, bytes]) -> None:
        self.core.on_frame(frame[0], frame[1], self.t)

    def sensors(self) -> None:
        if not self.sending:
            return
        self.deliver(self.frame("MotorSpeeds", LeftSpeed=self.speeds[0],
                                RightSpeed=self.speeds[1]))
        if self.ms % 5 == 0:
            self.deliver(self.encode("Attitude", self.attitude))
        if self.ms % 10 == 0:
            self.deliver(self.frame("LoadPressures", LeftPressure=self.pressures[0],
                                    RightPressure=self.pressures[1]))

    def step(self, n: int = 1) -> dict[str, float]:
        """``n`` cycles (sensor frames first); the last ValveCommand as decoded."""
        for _ in range(n):
            self.sensors()
            self.finish()
        return self.valves[-1]

    def finish(self) -> None:
        for msg in self.core.cycle(self.t):
            decoded = self.rx.validate_message(msg)
            assert isinstance(decoded, DecodedFrame)
            if decoded.name == "ValveCommand":
                self.valves.append(decoded.signals)
        self.ms += 1

    def start(self) -> Loop:
        self.step()
        assert self.core.state is S.READY
        self.deliver(self.frame("ServiceControl", Command=int(ServiceCommand.START),
                                Controller=0))
        self.step()
        assert self.core.state is S.RUNNING
        return self

    def reset(self) -> str:
        self.deliver(self.frame("ServiceControl", Command=int(ServiceCommand.RESET),
                                Controller=0))
        return self.core.command_stats.last_rejection if self.core.state is S.FAULT else ""

    def fault_events(self) -> list[ServiceEvent]:
        return [e for e in self.events if e.kind == "fault"]


def assert_faulted(loop: Loop, bit: Fault) -> None:
    """FAULT with ``bit`` latched, this cycle's command neutral, events emitted."""
    assert loop.core.state is S.FAULT
    assert bit in loop.core.faults
    assert loop.valves[-1] == NEUTRAL
    assert any(bit.name in e.new.split("|") for e in loop.fault_events()), loop.events
    assert any(e.kind == "state" and e.new == "FAULT" for e in loop.events)


def run_until_fault(loop: Loop, max_cycles: int) -> int:
    """Step until FAULT; return the cycles it took (fails after ``max_cycles``)."""
    for n in range(1, max_cycles + 1):
        loop.step()
        if loop.core.state is S.FAULT:
            return n
    raise AssertionError(f"no FAULT within {max_cycles} cycles: {loop.core.faults!r}")


# -- E2E: CRC, counters, DLC ------------------------------------------------------------


def _corrupt(frame: tuple[int, bytes], bit: int) -> tuple[int, bytes]:
    data = bytearray(frame[1])
    data[bit // 8] ^= 1 << (bit % 8)
    return frame[0], bytes(data)


def test_every_single_bit_flip_and_short_burst_is_caught_by_the_crc() -> None:
    """CRC-8 (poly 0x1D) detects every single-bit error and every burst ≤ 8 bits: each
    corrupted MotorSpeeds frame is rejected (BAD_CRC), never accepted."""
    loop = Loop()
    fid, data = loop.frame("MotorSpeeds", LeftSpeed=1.234, RightSpeed=-2.5)
    nbits = 8 * len(data)
    corrupted = [_corrupt((fid, data), b) for b in range(nbits)]
    for length in range(2, 9):
        for first in range(nbits - length + 1):
            frame = (fid, data)
            frame = _corrupt(frame, first)
            frame = _corrupt(frame, first + length - 1)  # burst: first and last bit flipped
            corrupted.append(frame)
    validator = FrameValidator(CODEC)
    for frame in corrupted:
        result = validator.validate(*frame)
        assert not isinstance(result, DecodedFrame), frame
    assert validator.stats["MotorSpeeds"].rejected == {RejectReason.BAD_CRC: len(corrupted)}


def test_isolated_bad_frames_are_dropped_and_counted_only() -> None:
    """5 bad frames (the threshold) in any 100 ms: no fault, the command is unchanged."""
    clean, dirty = Loop((3.0, 3.0), **NO_PLAUSIBILITY).start(), \
        Loop((3.0, 3.0), **NO_PLAUSIBILITY).start()
    for k in range(500):
        for loop in (clean, dirty):
            loop.sensors()
        if k % 20 == 0:  # one bad frame every 20 ms = 5 per 100 ms window
            dirty.deliver(_corrupt(dirty.frame("MotorSpeeds", LeftSpeed=5.0,
                                               RightSpeed=5.0), 20))
        clean.finish()
        dirty.finish()
    assert dirty.core.state is S.RUNNING and dirty.core.faults == Fault.NONE
    assert dirty.valves == clean.valves
    assert dirty.core.stats["MotorSpeeds"].rejected[RejectReason.BAD_CRC] == 25


@pytest.mark.parametrize("max_delta", [None, 1])
def test_one_lost_frame_does_not_reject_the_next_valid_one(max_delta: int | None) -> None:
    """One MotorSpeeds frame lost on the bus: with the default max_delta_counter (2) the
    next frame is accepted and used (OK_SOME_LOST, 1 lost, nothing rejected), every
    1 ms; with max_delta_counter = 1 (the old behaviour) it is rejected as WRONG_SEQUENCE."""
    config: dict[str, Any] = {} if max_delta is None else {"max_delta_counter": max_delta}
    loop = Loop((3.0, 3.0), **NO_PLAUSIBILITY, **config).start()
    loop.step(10)
    stats = loop.core.stats["MotorSpeeds"]
    assert stats.rejected_total == 0 and stats.lost == 0
    for k in range(5):  # five single losses, 20 ms apart
        loop.counters["MotorSpeeds"] = (loop.counters["MotorSpeeds"] + 1) % COUNTER_MODULUS
        loop.speeds = (5.0 + 0.25 * (k + 1), 5.0)
        loop.step()
        used = loop.core.snapshot()["sensors"]["MotorSpeeds"]["LeftSpeed"]
        if max_delta is None:
            assert used == loop.speeds[0]  # the frame after the loss is the one in use
        else:
            assert used == 5.0 + 0.25 * k  # rejected: the previous reading is kept
        loop.step(19)
    e2e = stats.e2e_counts()
    if max_delta is None:
        assert stats.rejected_total == 0 and stats.lost == 5
        assert e2e["ok_some_lost"] == 5 and e2e["wrong_sequence"] == 0
    else:
        assert stats.rejected == {RejectReason.COUNTER_JUMP: 5} and stats.lost == 0
        assert e2e["ok_some_lost"] == 0 and e2e["wrong_sequence"] == 5
    assert e2e["ok"] == stats.accepted - e2e["ok_some_lost"] and e2e["error"] == 0
    assert loop.core.state is S.RUNNING  # 5 in 100 ms is not above e2e_error_count


def _bad_frames(loop: Loop, kind: str) -> list[tuple[int, bytes]]:
    """One bad MotorSpeeds frame of ``kind`` (sent after the cycle's good one)."""
    if kind == "crc":
        return [_corrupt(loop.frame("MotorSpeeds", LeftSpeed=5.0, RightSpeed=5.0), 33)]
    if kind == "burst":
        frame = loop.frame("MotorSpeeds", LeftSpeed=5.0, RightSpeed=5.0)
        for bit in range(16, 24):
            frame = _corrupt(frame, bit)
        return [frame]
    last = (loop.counters["MotorSpeeds"] - 1) % COUNTER_MODULUS
    if kind == "repeated":
        return [loop.frame("MotorSpeeds", counter=last, LeftSpeed=5.0, RightSpeed=5.0)]
    if kind == "dlc":
        fid, data = loop.frame("MotorSpeeds", LeftSpeed=5.0, RightSpeed=5.0)
        return [(fid, data + b"\x00")]
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["crc", "burst", "repeated", "dlc"])
def test_bad_frame_rate_above_threshold_is_e2e_error(kind: str) -> None:
    """The 6th rejected MotorSpeeds frame within 100 ms latches E2E_ERROR at once."""
    loop = Loop((3.0, 3.0), **NO_PLAUSIBILITY).start()
    loop.step(20)
    for n in range(1, 7):
        loop.sensors()
        for frame in _bad_frames(loop, kind):
            loop.deliver(frame)
        assert (loop.core.state is S.FAULT) == (n == 6), n  # acted on in on_frame
        loop.finish()
    assert_faulted(loop, Fault.E2E_ERROR)
    assert loop.core.faults == Fault.E2E_ERROR
    # recovery: RESET refused while the window still holds > 5 errors, then accepted
    assert "E2E" in loop.reset()
    loop.step(100)
    assert loop.reset() == ""
    loop.step()
    assert loop.core.state is S.READY and loop.core.faults == Fault.NONE


def test_jumping_counter_stream_is_e2e_error() -> None:
    """A sender whose counter advances by 3 (two frames lost each time, beyond the default
    max_delta_counter 2) is rejected frame after frame (COUNTER_JUMP, WRONG_SEQUENCE); the
    6th rejection within 100 ms latches E2E_ERROR."""
    loop = Loop((3.0, 3.0), **NO_PLAUSIBILITY).start()
    loop.step(10)
    loop.sending = False
    fault_at = None
    for k in range(20):
        skip_two = (loop.counters["MotorSpeeds"] + 2) % COUNTER_MODULUS
        loop.counters["MotorSpeeds"] = skip_two
        loop.deliver(loop.frame("MotorSpeeds", LeftSpeed=5.0, RightSpeed=5.0))
        if loop.ms % 5 == 0:
            loop.deliver(loop.encode("Attitude", loop.attitude))
        loop.finish()
        if fault_at is None and loop.core.state is S.FAULT:
            fault_at = k
    assert fault_at == 5
    assert loop.core.faults == Fault.E2E_ERROR
    assert loop.core.stats["MotorSpeeds"].rejected[RejectReason.COUNTER_JUMP] >= 6


def test_unknown_id_flood_leaves_control_unchanged() -> None:
    """200 frames of unknown IDs per millisecond: counted, no fault, same commands."""
    clean = Loop(**NO_PLAUSIBILITY).start()
    dirty = Loop(**NO_PLAUSIBILITY).start()
    for _ in range(300):
        for loop in (clean, dirty):
            loop.sensors()
        for i in range(200):
            dirty.deliver((0x400 + i, bytes(8)))
        clean.finish()
        dirty.finish()
    assert dirty.core.state is S.RUNNING and dirty.core.faults == Fault.NONE
    assert dirty.valves == clean.valves
    assert dirty.core.stats["unknown"].rejected[RejectReason.UNKNOWN_ID] == 60_000


def _with_crc(name: str, data: bytes) -> bytes:
    data_id = CODEC.data_id(name)
    assert data_id is not None
    return bytes((frame_crc(data_id, data),)) + data[1:]


def test_out_of_range_stream_is_dropped_and_caught_by_the_watchdog() -> None:
    """CRC-valid frames with values outside the DBC range are dropped (not E2E errors);
    a MotorSpeeds stream of only such frames ends in SPEED_TIMEOUT after 20 ms."""
    loop = Loop((3.0, 3.0), **NO_PLAUSIBILITY).start()
    loop.step(10)
    loop.sending = False
    fid = CODEC.frame_id("MotorSpeeds")
    cycles = 0
    while loop.core.state is S.RUNNING:
        counter = loop.counters["MotorSpeeds"]
        loop.counters["MotorSpeeds"] = (counter + 1) % COUNTER_MODULUS
        raw = CODEC.message("MotorSpeeds").encode(
            {"LeftSpeed": 31.0, "RightSpeed": 0.0, "Counter": counter, "Crc": 0}, strict=False)
        loop.deliver((fid, _with_crc("MotorSpeeds", raw)))
        if loop.ms % 5 == 0:
            loop.deliver(loop.encode("Attitude", loop.attitude))
        if loop.ms % 10 == 0:
            loop.deliver(loop.frame("LoadPressures", LeftPressure=3.0, RightPressure=3.0))
        loop.finish()
        cycles += 1
    assert cycles == 21  # the last valid frame was 1 ms before; age 21 ms > 20 ms
    assert_faulted(loop, Fault.SPEED_TIMEOUT)
    assert loop.core.faults == Fault.SPEED_TIMEOUT
    assert loop.core.stats["MotorSpeeds"].rejected[RejectReason.OUT_OF_RANGE] == 21


# -- limits ------------------------------------------------------------------------------


@pytest.mark.parametrize(("what", "value", "bit"), [
    ("speed", 10.5, Fault.SPEED_LIMIT), ("pressure", 31.0, Fault.PRESSURE_LIMIT),
    ("pitch", 0.36, Fault.TILT_LIMIT), ("roll", -0.36, Fault.TILT_LIMIT),
])
def test_limit_faults_in_the_cycle_of_the_frame(what: str, value: float, bit: Fault) -> None:
    loop = Loop((3.0, 3.0), **NO_PLAUSIBILITY).start()
    loop.step(48)  # t = 50 ms next: every sensor sends in that slot
    inside = {"speed": 9.9, "pressure": 29.9, "pitch": 0.34, "roll": -0.34}[what]

    def set_value(v: float) -> None:
        if what == "speed":
            loop.speeds = (5.0, v)
        elif what == "pressure":
            loop.pressures = (v, 3.0)
        else:
            loop.attitude = {**loop.attitude, what.capitalize(): v}

    set_value(inside)
    loop.step(10)
    assert loop.core.state is S.RUNNING
    set_value(value)
    assert run_until_fault(loop, 10) == 1  # 50 + 10 ms: every sensor sent in this cycle
    assert_faulted(loop, bit)
    assert loop.core.faults == bit
    assert "limit" in loop.reset()  # still beyond: refused
    set_value(inside)
    loop.step(10)
    assert loop.reset() == ""
    loop.step()
    assert loop.core.state is S.READY


# -- tracking ----------------------------------------------------------------------------


def test_cross_track_error_beyond_the_bound_stops_the_machine() -> None:
    """Measured heading 0.3 rad off a straight reference at 5 rad/s (0.28 m/s): the
    dead-reckoned lateral drift is 0.28·sin 0.3 = 0.08274 m/s, so the 0.1 m bound is
    crossed 1.2086 s after RUNNING was entered (the heading bound 0.5 rad is not hit)."""
    loop = Loop((3.0, 3.0), cross_track_limit_m=0.1, **NO_PLAUSIBILITY)
    loop.attitude = {**loop.attitude, "Heading": 0.3}
    loop.start()
    t_run = loop.t - 1e-3
    run_until_fault(loop, 2000)
    assert loop.t - 1e-3 - t_run == pytest.approx(1.2086, abs=1.5e-3)
    assert_faulted(loop, Fault.TRACKING_LIMIT)
    assert loop.core.tracking.last.cross_track_m == pytest.approx(0.1, abs=1e-3)
    assert loop.reset() == ""  # cannot be re-checked standing: RESET clears it


def test_heading_error_beyond_the_bound_stops_the_machine_at_once() -> None:
    loop = Loop((3.0, 3.0), **NO_PLAUSIBILITY).start()
    loop.step(3)
    loop.attitude = {**loop.attitude, "Heading": -0.501}
    assert run_until_fault(loop, 10) == 1  # t = 5 ms: the next Attitude frame
    assert_faulted(loop, Fault.TRACKING_LIMIT)
    assert loop.core.faults == Fault.TRACKING_LIMIT


# -- plausibility (fake sensor; the stuck valve and frozen sensor of the simulated
# -- vehicle are in tests/test_faults_sim.py) ---------------------------------------------


def test_dead_speed_sensor_under_command_is_implausible() -> None:
    """Spool +0.3 at 3 MPa implies 0.3·6.25·sqrt(17/20) − 3·0.0625 = 1.5412 rad/s (the
    orifice law less the leakage); a noisy reading around 0 (alive but wrong) trips
    SENSOR_PLAUSIBILITY after 0.3 s of it."""
    loop = Loop((3.0, 3.0), frozen_time_s=1e3).start()
    assert expected_speed(PlantParams(), 0.3, 3.0) == pytest.approx(1.54116, abs=1e-5)
    t0 = loop.t
    k = 0
    while loop.core.state is S.RUNNING:
        loop.speeds = (0.01 * (-1) ** k, 1.73 + 0.01 * (-1) ** k)
        loop.step()
        k += 1
        assert k < 1000
    # the spool passes 0.1 after 2 cycles of the 0.05/cycle ramp; > 0.3 s after that
    assert loop.t - t0 == pytest.approx(0.304, abs=2e-3)
    assert_faulted(loop, Fault.SENSOR_PLAUSIBILITY)
    assert loop.core.faults == Fault.SENSOR_PLAUSIBILITY
    assert loop.reset() == ""


def test_speed_without_command_and_pressure_is_implausible() -> None:
    loop = Loop((0.0, 0.0), frozen_time_s=1e3)
    loop.pressures = (0.1, 0.1)
    loop.start()
    k = 0
    while loop.core.state is S.RUNNING:
        loop.speeds = (2.0 + 0.01 * (-1) ** k, 0.0)
        loop.step()
        k += 1
        assert k < 1000
    assert k == pytest.approx(302, abs=2)
    assert_faulted(loop, Fault.SENSOR_PLAUSIBILITY)


def test_frozen_speed_reading_under_command() -> None:
    loop = Loop((3.0, 3.0), plausibility_time_s=1e3).start()
    loop.speeds = (1.73, 1.73)  # plausible, but never changes
    n = run_until_fault(loop, 1000)
    assert n == pytest.approx(251, abs=3)  # frozen_time_s = 0.25 s
    assert_faulted(loop, Fault.SENSOR_PLAUSIBILITY)


# -- clock and bus (the runtime's side: tests/test_faults_bus.py) ------------------------


def test_late_cycles_counted_and_a_run_of_twenty_is_cycle_overrun() -> None:
    loop = Loop(**NO_PLAUSIBILITY).start()
    for _ in range(5):  # runs of 19 late cycles, then one on time: counted only
        for late in [True] * 19 + [False]:
            loop.core.report_cycle_timing(late, loop.t)
            loop.step()
    assert loop.core.state is S.RUNNING
    assert loop.core.cycle_stats.longest_late_streak == 19
    for _ in range(20):
        loop.core.report_cycle_timing(True, loop.t)
        loop.step()
    assert_faulted(loop, Fault.CYCLE_OVERRUN)
    event = next(e for e in loop.fault_events() if "CYCLE_OVERRUN" in e.new)
    assert event.data is not None and event.data["service_late"] is True
    assert loop.reset() == "control cycles still late"
    loop.core.report_cycle_timing(False, loop.t)
    assert loop.reset() == ""


def test_timeout_event_says_whether_the_service_itself_was_late() -> None:
    """A sensor that goes silent while the service keeps its slots: the SPEED_TIMEOUT
    event's data says the service was on time (lateness 0) with the sensor's age past
    20 ms. The same silence found by a cycle that started 22 ms late (a host stall that
    held the service too): ``service_late`` with that lateness."""
    for stall_s, late in ((0.0, False), (0.022, True)):
        loop = Loop(**NO_PLAUSIBILITY).start()
        loop.sending = False
        for _ in range(100):
            if loop.core.state is S.FAULT:
                break
            gap = loop.core.age("MotorSpeeds", loop.t)
            # the stall case: the cycle that finds the stale sensor is the late one
            lateness = stall_s if stall_s and gap > 0.015 else 0.0
            loop.core.report_cycle_timing(lateness > 5e-4, loop.t, lateness)
            loop.step()
        assert_faulted(loop, Fault.SPEED_TIMEOUT)
        event = next(e for e in loop.fault_events() if "SPEED_TIMEOUT" in e.new)
        assert event.data is not None
        assert event.data["service_late"] is late
        assert event.data["lateness_s"] == pytest.approx(stall_s)
        assert event.data["peak_lateness_s"] == pytest.approx(stall_s)
        assert event.data["age_s"]["MotorSpeeds"] > 0.020
        assert event.data["age_s"]["Attitude"] < 0.050  # its 50 ms watchdog not yet due


def test_send_failures_latch_bus_error_after_fifty_cycles() -> None:
    loop = Loop(**NO_PLAUSIBILITY).start()
    for _ in range(49):
        loop.step()
        loop.core.report_send_cycle(False, loop.t)
    assert loop.core.state is S.RUNNING and loop.core.faults == Fault.BUS_ERROR  # shown
    loop.step()
    loop.core.report_send_cycle(True, loop.t)  # one cycle through: the run starts over
    assert loop.core.faults == Fault.NONE
    for _ in range(50):
        loop.step()
        loop.core.report_send_cycle(False, loop.t)
    assert loop.core.state is S.FAULT
    assert loop.step() == NEUTRAL
    assert_faulted(loop, Fault.BUS_ERROR)
    loop.core.report_send_cycle(False, loop.t)
    assert loop.reset() == "CAN sends still failing"
    loop.core.report_send_cycle(True, loop.t)
    assert loop.reset() == ""
