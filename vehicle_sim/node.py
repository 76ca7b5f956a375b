"""The simulated vehicle as a CAN node: valve commands in, sensor frames out (no threads).

:class:`VehicleNode` wraps a :class:`~vehicle_sim.vehicle.Vehicle` with what the vehicle's
I/O controller does on a real machine:

- **Receive** (:meth:`VehicleNode.on_frame`): every frame goes through a
  :class:`~wecs_service.protocol.FrameValidator` (DLC, E2E CRC, rolling counter, ranges);
  rejected frames are dropped and counted in ``node.validator.stats``. An accepted
  ``ValveCommand`` sets the spool commands (``Mode`` NEUTRAL → both spools 0).
- **Valve-amplifier watchdog**: when no valid ``ValveCommand`` arrived for
  :data:`VALVE_TIMEOUT_S` (50 ms) — or none ever did — the valves are commanded to neutral
  (0 V; the spool springs centre them), as a real proportional-valve amplifier does when its
  command stream dies. The next valid command drives them again.
- **Emergency stop**: an accepted ``EStop`` with ``Active = 1`` (any ``Source``) latches the
  valves at neutral, which stops the motors whatever ``ValveCommand`` says. The latch is kept
  per source: it is released when *every* source that raised it has sent ``Active = 0``, or
  at once by an accepted ``ServiceControl`` with ``Command = RESET``.
- **Transmit** (:meth:`VehicleNode.step`): the vehicle is advanced by one period (1 ms) with
  the valve voltages held (spool fraction × :data:`SPOOL_VOLTS`), and the sensor frames
  that fell due are returned: ``MotorSpeeds`` every 1 ms, ``Attitude`` every 5 ms,
  ``LoadPressures`` every 10 ms, each with its own rolling counter and E2E CRC, encoded only
  through the :class:`~wecs_service.protocol.Codec`. Values outside the DBC range are
  saturated to it first (as the DBC requires of senders); a frame with a NaN is not sent
  and is counted.
- **Faults** (:mod:`vehicle_sim.faults`): the scenario's ``[faults]`` table plus any passed
  in are applied to the outgoing frames and the valves.

Time: ``t`` arguments are the node's clock in seconds (simulated time in lockstep, seconds
since start in real time). ``step(t)`` covers the period ``[t, t + period_s]``; its frames
carry the samples and timestamps of ``t + period_s``, the end of the period.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Final

import can

from vehicle_sim.faults import FaultInjector, InjectedFault, faults_from_spec
from vehicle_sim.params import PlantParams
from vehicle_sim.plant import Pose, Truth
from vehicle_sim.sensors import AttitudeReading
from vehicle_sim.vehicle import SPEED_PERIOD_S, SensorSample, Vehicle
from wecs_service.protocol import (
    Codec,
    DecodedFrame,
    FrameEncodeError,
    FrameValidator,
    Rejection,
    ServiceCommand,
    TxCounter,
    ValveMode,
    default_codec,
)
from wecs_service.scenario import Scenario

VALVE_TIMEOUT_S: Final = 0.05
"""Valve-amplifier watchdog: no valid ValveCommand for this long → valves neutral, s."""
SPOOL_VOLTS: Final = 10.0
"""Valve drive voltage at full spool stroke, V (spool fraction 1.0 = 10 V)."""
SENSOR_MESSAGES: Final = ("MotorSpeeds", "Attitude", "LoadPressures")
"""The frames the node sends, in identifier (priority) order."""
_RELEASE_EPS_S: Final = 1e-9


@dataclass
class NodeStats:
    """What the node did since start (frame counts)."""

    sent: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSOR_MESSAGES, 0))
    """Frames returned for sending, per message (including corrupted and delayed ones)."""
    corrupted: int = 0
    """Frames sent with a deliberately wrong CRC (fault injection)."""
    suppressed: int = 0
    """Frames not sent because of a ``stop`` fault."""
    saturated: int = 0
    """Signal values clamped to their DBC range before encoding."""
    not_finite: int = 0
    """Frames not sent because a value was NaN."""
    encode_errors: int = 0
    """Frames the codec refused (should stay 0)."""
    valve_timeouts: int = 0
    """Times the valve watchdog expired and drove the valves to neutral."""
    estops: int = 0
    """Accepted EStop frames with Active = 1."""


def _sample_values(sample: SensorSample) -> dict[str, dict[str, float]]:
    """Physical signal values (DBC units) of the messages due in ``sample``."""
    out: dict[str, dict[str, float]] = {}
    if sample.motor_speeds is not None:
        left, right = sample.motor_speeds
        out["MotorSpeeds"] = {"LeftSpeed": left, "RightSpeed": right}
    if sample.attitude is not None:
        a = sample.attitude
        out["Attitude"] = {"Heading": a.heading, "YawRate": a.yaw_rate, "Pitch": a.pitch,
                           "Roll": a.roll}
    if sample.pressures_mpa is not None:
        pl, pr = sample.pressures_mpa
        out["LoadPressures"] = {"LeftPressure": pl, "RightPressure": pr}
    return out


class VehicleNode:
    """Simulated vehicle behind a CAN interface; pure apart from the vehicle's own state."""

    def __init__(
        self,
        scenario: Scenario,
        faults: Iterable[InjectedFault] | None = None,
        *,
        codec: Codec | None = None,
        params: PlantParams | None = None,
        valve_timeout_s: float = VALVE_TIMEOUT_S,
        period_s: float = SPEED_PERIOD_S,
    ) -> None:
        """Build the vehicle of ``scenario``.

        ``faults`` are injected on top of the scenario's ``[faults]`` table;
        ``valve_timeout_s`` is the valve watchdog time (s), ``period_s`` the step (s).
        """
        self.vehicle = Vehicle(scenario, params)
        self.codec = codec if codec is not None else default_codec()
        self.validator = FrameValidator(self.codec)
        self.faults = FaultInjector([*faults_from_spec(scenario.faults), *(faults or ())])
        self.valve_timeout_s = valve_timeout_s
        self.period_s = period_s
        self.stats = NodeStats()
        self._counters = {name: TxCounter() for name in SENSOR_MESSAGES}
        self._limits = {
            name: {
                s.name: (
                    -math.inf if s.minimum is None else float(s.minimum),
                    math.inf if s.maximum is None else float(s.maximum),
                )
                for s in self.codec.message(name).signals
                if s.name in self.codec.signal_names(name)
            }
            for name in SENSOR_MESSAGES
        }
        self._command: tuple[float, float] = (0.0, 0.0)
        self._last_command_t: float | None = None
        self._timed_out = True
        self._estop_sources: set[int] = set()
        self._delayed: list[tuple[float, int, can.Message]] = []  # heap (release, seq, msg)
        self._seq = 0

    # -- receive ---------------------------------------------------------------------------

    def on_frame(
        self, arbitration_id: int, data: bytes | bytearray | memoryview, t: float
    ) -> DecodedFrame | Rejection:
        """Validate one received frame (at node time ``t``, s) and act on it; never raises."""
        return self._handle(self.validator.validate(arbitration_id, data), t)

    def on_message(self, msg: can.Message, t: float) -> DecodedFrame | Rejection:
        """:meth:`on_frame` for a ``can.Message`` (also rejects extended/remote/FD frames)."""
        return self._handle(self.validator.validate_message(msg), t)

    def _handle(self, result: DecodedFrame | Rejection, t: float) -> DecodedFrame | Rejection:
        if isinstance(result, Rejection):
            return result
        sig = result.signals
        if result.name == "ValveCommand":
            if sig["Mode"] == ValveMode.ACTIVE:
                self._command = (float(sig["LeftSpool"]), float(sig["RightSpool"]))
            else:
                self._command = (0.0, 0.0)
            self._last_command_t = t
            self._timed_out = False
        elif result.name == "EStop":
            if sig["Active"]:
                self._estop_sources.add(int(sig["Source"]))
                self.stats.estops += 1
            else:
                self._estop_sources.discard(int(sig["Source"]))
        elif result.name == "ServiceControl" and sig["Command"] == ServiceCommand.RESET:
            self._estop_sources.clear()
        return result

    # -- state -----------------------------------------------------------------------------

    @property
    def estop_active(self) -> bool:
        """True while an emergency stop holds the valves at neutral."""
        return bool(self._estop_sources)

    def valve_timed_out(self, t: float) -> bool:
        """True if no valid ValveCommand arrived within the watchdog time before ``t`` (s)."""
        last = self._last_command_t
        return last is None or t - last >= self.valve_timeout_s - _RELEASE_EPS_S

    def spools(self, t: float) -> tuple[float, float]:
        """Spool commands (fraction of stroke, -1..1) the valve amplifiers apply at ``t``."""
        if self.estop_active or self.valve_timed_out(t):
            return 0.0, 0.0
        return self._command

    def truth(self) -> Truth:
        """The vehicle's true state (for metrics and telemetry)."""
        return self.vehicle.truth()

    def pose(self) -> Pose:
        """The vehicle's true pose and speeds (the light part of :meth:`truth`)."""
        return self.vehicle.pose()

    # -- transmit --------------------------------------------------------------------------

    def power_on(self, t: float) -> list[can.Message]:
        """The first frame of every sensor message, from the true state at ``t`` (s).

        A real I/O controller reports its sensors as soon as it is up, before the first
        period has elapsed: send these once, at start, before the first :meth:`step`. They
        are noise-free readings of the vehicle at rest (the encoder has no speed yet).
        """
        tr = self.vehicle.truth()
        sample = SensorSample(
            t=tr.t,
            motor_speeds=(0.0, 0.0),
            attitude=AttitudeReading(tr.heading_rad, tr.yaw_rate_radps, tr.pitch_rad,
                                     tr.roll_rad),
            pressures_mpa=(tr.pressure_left_pa * 1e-6, tr.pressure_right_pa * 1e-6),
        )
        frames = (self._frame(name, values, t) for name, values in _sample_values(sample).items())
        return [msg for msg in frames if msg is not None]

    def step(self, t: float, emit: bool = True) -> list[can.Message]:
        """Advance the vehicle over ``[t, t + period_s]``; return the frames to send now.

        The returned frames are the sensor frames due at ``t + period_s`` (minus stopped
        ones), followed by delayed frames whose release time has come. With ``emit=False``
        (a real-time runtime catching up on ticks it could not send in time) the vehicle and
        its sensors advance but no frame is built: none is returned and the E2E counters do
        not move, so the frames sent afterwards continue the counter sequence.
        """
        if self.valve_timed_out(t) and not self._timed_out:
            self._timed_out = True
            self.stats.valve_timeouts += 1
        t_end = t + self.period_s
        faults = self.faults  # empty (false) in most runs: then no fault is looked up
        if faults:
            for side, position in enumerate(faults.stuck_spools(t)):
                if position is not None:
                    self.vehicle.plant.stuck[side] = position
        left, right = self.spools(t)
        sample = self.vehicle.step(left * SPOOL_VOLTS, right * SPOOL_VOLTS, self.period_s)
        out: list[can.Message] = []
        if not emit:
            return out
        for name, values in _sample_values(sample).items():
            msg = self._frame(name, values, t_end)
            if msg is None:
                continue
            delay = faults.delay_s(name, t_end) if faults else 0.0
            if delay > 0.0:
                self._seq += 1
                heapq.heappush(self._delayed, (t_end + delay, self._seq, msg))
            else:
                out.append(msg)
        while self._delayed and self._delayed[0][0] <= t_end + _RELEASE_EPS_S:
            out.append(heapq.heappop(self._delayed)[2])
        return out

    def _frame(self, name: str, values: dict[str, float], t: float) -> can.Message | None:
        """Encode one sensor frame sampled at ``t`` (s), with its faults; None: not sent."""
        faults = self.faults
        if faults and faults.stopped(name, t):
            self.stats.suppressed += 1
            return None
        if faults:
            values = faults.freeze(name, values, t)
        clamped: dict[str, float] = {}
        for signal, value in values.items():
            low, high = self._limits[name][signal]
            if math.isnan(value):
                self.stats.not_finite += 1
                return None
            if not low <= value <= high:
                self.stats.saturated += 1
                value = min(max(value, low), high)
            clamped[signal] = value
        try:
            msg = self.codec.encode_message(name, clamped, self._counters[name].next(), t)
        except FrameEncodeError:
            self.stats.encode_errors += 1
            return None
        if faults and faults.corrupt(name, t):
            # Byte 0 is the E2E CRC of every protected frame (layout enforced by the codec
            # when it loads the DBC); inverting it can never give the right CRC.
            msg.data[0] ^= 0xFF
            self.stats.corrupted += 1
        self.stats.sent[name] += 1
        return msg


__all__ = ["SENSOR_MESSAGES", "SPOOL_VOLTS", "VALVE_TIMEOUT_S", "NodeStats",
           "VehicleNode"]
