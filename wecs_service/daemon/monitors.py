"""Fault detectors of the service, pure and explicit: fed by :class:`ServiceCore`, no I/O.

Each detector holds its own small state and answers "tripped or not" from what it is given
(times ``t`` in s, any monotonic origin). The core decides what a trip does (latch the
bit, FAULT, valves neutral, event); ``docs/faults.md`` lists every fault with its
detection time and recovery. Thresholds are :class:`~wecs_service.daemon.config.ServiceConfig`
fields, passed in explicitly so that each detector can be tested on its own.

- :class:`E2EMonitor`: rejected protected frames of one message in a sliding window
  (``E2E_ERROR``).
- :func:`limit_faults`: speed, pressure and tilt of a valid frame against their limits
  (``SPEED_LIMIT``, ``PRESSURE_LIMIT``, ``TILT_LIMIT``).
- :class:`TrackingMonitor`: dead-reckoned pose against the reference (``TRACKING_LIMIT``).
- :class:`PlausibilityMonitor`: frozen speed sensor; speed disagreeing with the flow the
  spool command and load pressure imply (stuck valve, wrong sensor) → ``SENSOR_PLAUSIBILITY``.
- :class:`StreakCounter`: consecutive late cycles (``CYCLE_OVERRUN``) and consecutive
  cycles with a failed send (``BUS_ERROR``).
- :class:`Backoff`: when to try reopening a failed bus next (0.1 s doubling to 5 s).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final, NamedTuple

from wecs_service.angles import wrap_angle
from wecs_service.control.valve import ValveMotor, valve_speed_capacity
from wecs_service.protocol import Fault, RejectReason

E2E_REASONS: Final = frozenset({RejectReason.BAD_CRC, RejectReason.REPEATED_COUNTER,
                                RejectReason.COUNTER_JUMP, RejectReason.BAD_DLC,
                                RejectReason.BAD_COUNTER})
"""Rejections that count for ``E2E_ERROR``: the frame's protection failed (CRC, counter) or
it cannot be checked (wrong DLC). Out-of-range and non-finite values of a frame whose CRC
was valid are dropped and counted by the validator but not here: that is the sender's
sensor, and a message that is all bad is caught by its watchdog."""
FROZEN_EPSILON_RADPS: Final = 5e-4
"""A motor speed reading changing by no more than this counts as unchanged, rad/s (half the
DBC resolution of 0.001 rad/s: "exactly the same value on the bus")."""
MIN_EXPECTED_RADPS: Final = 0.5
"""The no-response check needs the command to imply at least this motor speed, rad/s
(25 × the simulated sensor noise of 0.02 rad/s)."""
MOVING_RADPS: Final = 1.0
"""With the spool closed and no load pressure, a speed above this is implausible, rad/s."""
_SLACK_S: Final = 1e-9
"""Slack on window edges, s (against the rounding of ``k * 1e-3``)."""
PRESSURE_RISE_MPA: Final = 1.0
"""A load pressure rising by more than this in the spool's direction (and above 0) during a
no-response window restarts the window, MPa: the oil the valve passes is building pressure against a
stalled motor (breakaway, a pivot turn against the steering resistance), not lost. A valve
stuck closed passes no oil and a reversed one builds pressure the other way: neither rises."""
IDLE_PRESSURE_MPA: Final = 0.5
"""Load pressure below which the motor is taken as unloaded, MPa (walking needs ≈ 1.7)."""


class E2EMonitor:
    """Rejected protected frames per message in a sliding window of ``window_s`` seconds.

    Trips when more than ``max_errors`` rejections of one message fall within any window.
    """

    def __init__(self, max_errors: int, window_s: float) -> None:
        """``max_errors`` ≥ 0 (frames); ``window_s`` > 0 (s)."""
        self.max_errors = max_errors
        self.window_s = window_s
        self._times: dict[str, deque[float]] = {}
        self._unseen: set[str] = set()

    def frame(self, name: str, t: float, reason: RejectReason | None) -> bool:
        """One received frame of ``name`` at ``t`` s, accepted (``reason`` None) or not.

        Counts the E2E rejections (:data:`E2E_REASONS`); a COUNTER_JUMP right after a
        frame whose counter could not be read (bad CRC or DLC) is the same event (that frame
        is missing from the sequence) and is not counted again. True if the rate is too high.
        """
        unseen = name in self._unseen
        if reason in (RejectReason.BAD_CRC, RejectReason.BAD_DLC, RejectReason.BAD_COUNTER):
            self._unseen.add(name)
        else:
            self._unseen.discard(name)
        if reason is None or reason not in E2E_REASONS:
            return False
        if reason is RejectReason.COUNTER_JUMP and unseen:
            return False
        return self.reject(name, t)

    def reject(self, name: str, t: float) -> bool:
        """Count one rejected frame of ``name`` at ``t`` s; True if the rate is too high."""
        times = self._times.setdefault(name, deque())
        times.append(t)
        while times and times[0] <= t - self.window_s + _SLACK_S:
            times.popleft()
        return len(times) > self.max_errors

    def recent(self, name: str, t: float) -> int:
        """Rejections of ``name`` within the window ending at ``t`` s."""
        return sum(1 for x in self._times.get(name, ()) if x > t - self.window_s + _SLACK_S)

    def quiet(self, t: float) -> bool:
        """True if no message is above its threshold in the window ending at ``t`` s."""
        return all(self.recent(name, t) <= self.max_errors for name in self._times)


def limit_faults(
    name: str, signals: Mapping[str, int | float], *, speed_limit_radps: float,
    pressure_limit_mpa: float, tilt_limit_rad: float,
) -> Fault:
    """The limit bits that the valid frame ``name`` (decoded ``signals``) violates.

    MotorSpeeds: |LeftSpeed| or |RightSpeed| > ``speed_limit_radps`` (rad/s) → SPEED_LIMIT;
    LoadPressures: |Left/RightPressure| > ``pressure_limit_mpa`` (MPa) → PRESSURE_LIMIT;
    Attitude: |Pitch| or |Roll| > ``tilt_limit_rad`` (rad) → TILT_LIMIT. Strict ">".
    """
    if name == "MotorSpeeds":
        worst = max(abs(float(signals["LeftSpeed"])), abs(float(signals["RightSpeed"])))
        return Fault.SPEED_LIMIT if worst > speed_limit_radps else Fault.NONE
    if name == "LoadPressures":
        worst = max(abs(float(signals["LeftPressure"])), abs(float(signals["RightPressure"])))
        return Fault.PRESSURE_LIMIT if worst > pressure_limit_mpa else Fault.NONE
    if name == "Attitude":
        worst = max(abs(float(signals["Pitch"])), abs(float(signals["Roll"])))
        return Fault.TILT_LIMIT if worst > tilt_limit_rad else Fault.NONE
    return Fault.NONE


class TrackingError(NamedTuple):
    """Dead-reckoned pose error against the reference: cross-track (m, + = left of the
    path, along the reference heading's normal) and heading (rad, wrapped to ±π).
    (A NamedTuple: one is built every cycle, a frozen dataclass costs 3× as much.)"""

    cross_track_m: float
    heading_rad: float


class TrackingMonitor:
    """Dead reckoning from the measured track speeds and heading, compared with the reference.

    The pose starts at the start pose of the run's reference when RUNNING is entered
    (:meth:`start`; on a restart mid-path the core anchors that reference where this
    estimate stands, so it carries on); each
    cycle moves it by the mean track speed ``k·(ω_L + ω_R)/2`` (``k`` = track speed per
    motor speed, m/rad; the ICR model of the plant gives exactly this forward speed, slip
    ignored) along the measured heading. The error is taken like ``wecs_experiments.metrics``:
    cross-track ``e_d = −sin φ_ref·dx + cos φ_ref·dy`` against the reference sample of the
    same instant; longitudinal slip only shifts the pose along the track, not across it.
    """

    def __init__(self, track_per_motor_m: float, cross_track_limit_m: float,
                 heading_limit_rad: float) -> None:
        """``track_per_motor_m``: r/n_m, m/rad; limits in m and rad (> 0)."""
        self.k = track_per_motor_m
        self.cross_track_limit_m = cross_track_limit_m
        self.heading_limit_rad = heading_limit_rad
        self.x_m = 0.0
        self.y_m = 0.0
        self.last = TrackingError(0.0, 0.0)
        """The error of the last :meth:`update`."""
        self.worst_cross_track_m = 0.0
        """Largest |cross-track error| since :meth:`start`, m."""

    def start(self, x_m: float, y_m: float) -> None:
        """Restart dead reckoning at (``x_m``, ``y_m``) (the reference's start), m."""
        self.x_m, self.y_m = x_m, y_m
        self.last = TrackingError(0.0, 0.0)
        self.worst_cross_track_m = 0.0

    def update(self, omega_left: float, omega_right: float, heading: float, dt: float,
               x_ref: float, y_ref: float, heading_ref: float) -> Fault:
        """Advance by ``dt`` s (speeds rad/s, headings rad, reference position m);
        return TRACKING_LIMIT if an error is beyond its bound (strict ">")."""
        v = 0.5 * self.k * (omega_left + omega_right)
        self.x_m += v * math.cos(heading) * dt
        self.y_m += v * math.sin(heading) * dt
        dx, dy = self.x_m - x_ref, self.y_m - y_ref
        e_d = -math.sin(heading_ref) * dx + math.cos(heading_ref) * dy
        e_phi = wrap_angle(heading - heading_ref)
        self.last = TrackingError(e_d, e_phi)
        self.worst_cross_track_m = max(self.worst_cross_track_m, abs(e_d))
        if abs(e_d) > self.cross_track_limit_m or abs(e_phi) > self.heading_limit_rad:
            return Fault.TRACKING_LIMIT
        return Fault.NONE


def expected_speed(params: ValveMotor, spool: float, pressure_mpa: float) -> float:
    """Steady motor speed the valve's flow implies, rad/s (docs/model.md, eq. 6 with ṗ = 0).

    ``ω = (q − C_m·p)/D_m`` with the orifice law ``q = Q_rated·x·sqrt((P_s − sgn(x)·p)/P_s)``
    (0 once the load pressure reaches the supply): what the valve delivers less what the
    motor leaks at that load pressure; ``spool`` is the fraction of full stroke,
    ``pressure_mpa`` the load pressure in MPa. This is
    :func:`wecs_service.control.valve.valve_speed_capacity`, the law of the supervisor's
    capacity and of the speed–curvature envelope. The leakage is no small correction near
    the plausibility threshold: at 9 MPa it takes 9 % of the rated flow, all that a spool
    open 0.11 delivers there, so a machine holding its load at standstill with such a
    spool is at the speed the law gives (≈ 0), not 0.5 rad/s slower than it.
    """
    return valve_speed_capacity(params, pressure_mpa * 1e6, spool)


@dataclass
class _Side:
    """Timers of one side: since when each condition has held (None: it does not)."""

    last_speed: float = math.nan
    frozen_since: float | None = None
    no_response_since: float | None = None
    no_response_pressure: float = 0.0
    """Load pressure in the spool's direction when the no-response window (re)started, MPa."""
    moving_since: float | None = None


class PlausibilityMonitor:
    """Frozen and implausible motor speed readings, per side (left = 0, right = 1).

    Fed every RUNNING cycle with the spool command (fraction), the latest motor speed
    (rad/s) and load pressure (MPa). A side trips when, continuously:

    - *frozen*: the speed reading stays within :data:`FROZEN_EPSILON_RADPS` of one value for
      longer than ``frozen_time_s`` while |spool| > ``spool_min`` (a live sensor is never
      that still: noise and the roadway move it);
    - *no response*: |spool| > ``spool_min``, the flow it implies at the measured load
      pressure is at least :data:`MIN_EXPECTED_RADPS`, and the speed in the spool's
      direction is below ``speed_ratio`` × that speed (zero or the wrong sign) — for longer
      than ``time_s`` without the load pressure in the spool's direction rising by more than
      :data:`PRESSURE_RISE_MPA` (a stalled motor turns the oil into pressure: compressibility,
      ``ṗ = β·q/V``) — a stuck-closed or reversed valve, a dead or swapped sensor;
    - *moving without command*: |spool| < ``spool_min``/2, |pressure| <
      :data:`IDLE_PRESSURE_MPA` and |speed| > :data:`MOVING_RADPS` for longer than ``time_s``
      (a closed valve locks the motor hydraulically: turning it raises the pressure).
    """

    def __init__(self, params: ValveMotor, *, spool_min: float, speed_ratio: float,
                 time_s: float, frozen_time_s: float) -> None:
        """Thresholds: spool fraction, speed ratio (dimensionless), times in s."""
        self.params = params
        self.spool_min = spool_min
        self.speed_ratio = speed_ratio
        self.time_s = time_s
        self.frozen_time_s = frozen_time_s
        self._sides = (_Side(), _Side())
        self.reason = ""
        """Why the last trip happened (for the log and the event), "" if none."""

    def reset(self) -> None:
        """Forget every timer (called when RUNNING is entered)."""
        self._sides = (_Side(), _Side())
        self.reason = ""

    def update(self, t: float, spools: tuple[float, float], speeds: tuple[float, float],
               pressures_mpa: tuple[float, float]) -> bool:
        """Take one cycle at ``t`` s; True if a side is implausible (see the class doc)."""
        tripped = False
        for i, side in enumerate(self._sides):
            why = self._side(side, t, spools[i], speeds[i], pressures_mpa[i])
            if why:
                self.reason = f"{('left', 'right')[i]} {why}"
                tripped = True
        return tripped

    def _side(self, s: _Side, t: float, x: float, w: float, p: float) -> str:
        active = abs(x) > self.spool_min
        if abs(w - s.last_speed) > FROZEN_EPSILON_RADPS or not active:
            s.frozen_since = None
            s.last_speed = w
        elif s.frozen_since is None:
            s.frozen_since = t
        # the implied speed and the measured one, both in the spool's direction (a load
        # that drives the motor back through its leakage implies a negative speed: no check)
        expected = expected_speed(self.params, x, p)
        if x < 0.0:
            expected = -expected
        along = w if x >= 0.0 else -w
        no_response = (active and expected >= MIN_EXPECTED_RADPS
                       and along < self.speed_ratio * expected)
        p_along = p if x >= 0.0 else -p
        if not no_response:
            s.no_response_since = None
        elif s.no_response_since is None:
            s.no_response_since, s.no_response_pressure = t, p_along
        elif p_along > max(s.no_response_pressure, 0.0) + PRESSURE_RISE_MPA:
            s.no_response_since, s.no_response_pressure = t, p_along  # stalled, building
        moving = (abs(x) < 0.5 * self.spool_min and abs(p) < IDLE_PRESSURE_MPA
                  and abs(w) > MOVING_RADPS)
        s.moving_since = _since(s.moving_since, moving, t)
        if s.frozen_since is not None and t - s.frozen_since > self.frozen_time_s:
            return f"speed frozen at {w:.3f} rad/s for {t - s.frozen_since:.3f} s " \
                   f"with spool {x:+.2f}"
        if s.no_response_since is not None and t - s.no_response_since > self.time_s:
            return f"speed {w:.3f} rad/s where spool {x:+.2f} at {p:.2f} MPa implies " \
                   f"{expected:.2f} rad/s (for {t - s.no_response_since:.3f} s)"
        if s.moving_since is not None and t - s.moving_since > self.time_s:
            return f"speed {w:.3f} rad/s with spool {x:+.2f} and {p:.2f} MPa " \
                   f"(for {t - s.moving_since:.3f} s)"
        return ""


def _since(since: float | None, holds: bool, t: float) -> float | None:
    """Start time of a condition: kept while it holds, ``t`` when it starts, else None."""
    if not holds:
        return None
    return t if since is None else since


class StreakCounter:
    """Consecutive events (late cycles, failed sends): trips at ``limit`` in a row."""

    def __init__(self, limit: int) -> None:
        """``limit`` ≥ 1 events in a row."""
        self.limit = limit
        self.streak = 0
        """Current run of consecutive events."""
        self.longest = 0
        """Longest run seen."""

    def update(self, event: bool) -> bool:
        """Count one cycle (``event`` = late / failed); True once ``limit`` in a row."""
        self.streak = self.streak + 1 if event else 0
        self.longest = max(self.longest, self.streak)
        return self.streak >= self.limit


class Backoff:
    """Exponential back-off for reopening a bus: ``first_s`` doubling up to ``max_s``.

    :meth:`due` says whether an attempt is due at ``t`` s (the first one ``first_s`` after
    the first call); :meth:`attempted` schedules the next one; :meth:`reset` starts over.
    """

    def __init__(self, first_s: float, max_s: float) -> None:
        """Delays in s (0 < ``first_s`` ≤ ``max_s``)."""
        self.first_s = first_s
        self.max_s = max(first_s, max_s)
        self.delay_s = first_s
        """Wait before the next attempt, s."""
        self.next_t: float | None = None
        """Time of the next attempt, s (None until :meth:`due` is first called)."""

    def due(self, t: float) -> bool:
        """True if an attempt is due at ``t`` s."""
        if self.next_t is None:
            self.next_t = t + self.delay_s
        return t >= self.next_t - _SLACK_S

    def attempted(self, t: float) -> None:
        """An attempt was made at ``t`` s: the next one waits twice as long (capped)."""
        self.delay_s = min(self.max_s, 2.0 * self.delay_s)
        self.next_t = t + self.delay_s

    def reset(self) -> None:
        """Back to ``first_s`` (the bus works again)."""
        self.delay_s = self.first_s
        self.next_t = None
