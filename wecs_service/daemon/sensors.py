"""The service's view of its sensors: :class:`SensorInputs`.

The latest valid frame of each sensor message (MotorSpeeds, Attitude, LoadPressures), its
age, the watchdogs on them and the limit bits each latest frame violates (checked once on
arrival, not in every cycle). Pure: the caller passes the time ``t`` (s). The watchdog and
limit rules are in ``docs/service.md`` ("Watchdogs and limits") and ``docs/faults.md``.
"""

from __future__ import annotations

import math
from typing import Any, Final

from wecs_service.control.walking import Measurement
from wecs_service.daemon.config import ServiceConfig
from wecs_service.daemon.monitors import limit_faults
from wecs_service.protocol import Fault

SENSOR_MESSAGES: Final = ("MotorSpeeds", "Attitude", "LoadPressures")
TIMEOUT_FAULTS: Final = {"MotorSpeeds": Fault.SPEED_TIMEOUT, "Attitude": Fault.ATTITUDE_TIMEOUT,
                         "LoadPressures": Fault.PRESSURE_TIMEOUT}
TIMEOUT_FIELDS: Final = {"MotorSpeeds": "speed_timeout_s", "Attitude": "attitude_timeout_s",
                         "LoadPressures": "pressure_timeout_s"}
"""Sensor message → the :class:`ServiceConfig` field of its watchdog time."""
SLACK_S: Final = 1e-9
"""Slack on time comparisons, s (against the rounding of ``k * 1e-3``)."""

Signals = dict[str, int | float]


class SensorInputs:
    """Latest valid sensor frames, their watchdogs and limit checks."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = config
        self.latest: dict[str, tuple[float, Signals]] = {}
        """Message name → (reception time s, decoded signals) of its latest valid frame."""
        self.over: dict[str, Fault] = {}
        """The limit bits each message's latest valid frame violates."""
        self.ready_since = -math.inf
        """When READY was last entered, s (the LoadPressures watchdog counts from it while
        none has arrived)."""
        self._fresh_within = {name: self.timeout(name) + SLACK_S for name in TIMEOUT_FIELDS}

    def timeout(self, name: str) -> float:
        """The watchdog time of sensor message ``name``, s."""
        return float(getattr(self.config, TIMEOUT_FIELDS[name]))

    def store(self, name: str, signals: Signals, t: float) -> None:
        """Keep the valid frame ``name`` received at ``t`` s and check its limits."""
        self.latest[name] = (t, signals)
        c = self.config
        self.over[name] = limit_faults(name, signals, speed_limit_radps=c.speed_limit_radps,
                                       pressure_limit_mpa=c.pressure_limit_mpa,
                                       tilt_limit_rad=c.tilt_limit_rad)

    def measurement(self) -> Measurement:
        """The controller's input from the latest MotorSpeeds and Attitude (both needed)
        and LoadPressures (0 MPa until one has arrived)."""
        speeds = self.latest["MotorSpeeds"][1]
        attitude = self.latest["Attitude"][1]
        pressures = self.latest.get("LoadPressures", (0.0, {}))[1]
        return Measurement(
            omega_left=float(speeds["LeftSpeed"]), omega_right=float(speeds["RightSpeed"]),
            heading=float(attitude["Heading"]), yaw_rate=float(attitude["YawRate"]),
            pressure_left=float(pressures.get("LeftPressure", 0.0)),
            pressure_right=float(pressures.get("RightPressure", 0.0)),
            roll=float(attitude["Roll"]),
        )

    def age(self, name: str, t: float) -> float:
        """Time since the last valid ``name`` frame at ``t``, s (``inf`` if none yet)."""
        latest = self.latest.get(name)
        return math.inf if latest is None else t - latest[0]

    def fresh(self, name: str, t: float) -> bool:
        """``age(name, t) <= timeout + slack``, with the bound taken once (the config is
        immutable)."""
        latest = self.latest.get(name)
        return latest is not None and t - latest[0] <= self._fresh_within[name]

    def timeouts(self, t: float) -> Fault:
        """The ``*_TIMEOUT`` bits of the sensors whose watchdog has expired at ``t``."""
        lost = Fault.NONE
        for name in ("MotorSpeeds", "Attitude"):
            if not self.fresh(name, t):
                lost |= TIMEOUT_FAULTS[name]
        pressure_age = self.age("LoadPressures", t)
        if math.isinf(pressure_age):  # none yet: the watchdog runs from READY entry
            pressure_age = t - self.ready_since
        if pressure_age > self.config.pressure_timeout_s + SLACK_S:
            lost |= Fault.PRESSURE_TIMEOUT
        return lost

    def stale(self, latched: Fault, t: float) -> str:
        """The first sensor whose ``*_TIMEOUT`` bit is in ``latched`` and is still not
        fresh at ``t`` ("" if none)."""
        for name, bit in TIMEOUT_FAULTS.items():
            if latched & bit and self.age(name, t) > self.timeout(name) + SLACK_S:
                return name
        return ""

    def limits(self) -> Fault:
        """Limit bits that the latest valid sensor frames violate (found on arrival)."""
        over = Fault.NONE
        for bit in self.over.values():
            if bit:  # no Flag arithmetic at all in a healthy cycle: it costs more than a test
                over |= bit
        return over


class CycleLateness:
    """How late the service's own cycles started: what a timeout fault's event carries
    besides its cause (docs/faults.md), so that a host that stalled every process (the
    service too) is told from a sensor that went silent while the service kept its slots."""

    def __init__(self, sensors: SensorInputs) -> None:
        self.sensors = sensors
        self.lateness_s = 0.0
        """The last cycle's start delay against its slot, s."""
        self._peak_s, self._peak_t = 0.0, -math.inf
        self._span_s = max(sensors.timeout(name) for name in TIMEOUT_FIELDS)

    def update(self, lateness_s: float, t: float) -> None:
        """The cycle at ``t`` s started ``lateness_s`` s after its slot."""
        self.lateness_s = lateness_s
        if lateness_s >= self._peak_s or t - self._peak_t > self._span_s:
            self._peak_s, self._peak_t = lateness_s, t

    def timeout_data(self, t: float, lost: Fault) -> dict[str, Any]:
        """The event data of the timeout fault ``lost`` found at ``t``.

        ``lateness_s``: this cycle's start delay, s; ``peak_lateness_s``: the largest start
        delay since at least the longest sensor timeout ago (a running maximum renewed
        after that span), s; ``service_late``: the larger of the two is at least half the
        shortest timeout exceeded, i.e. the service itself lost that much of the
        watchdog's span to not being scheduled; ``age_s``: each timed sensor's age, s
        (null: none yet).
        """
        sensors = self.sensors
        threshold = 0.5 * min((sensors.timeout(name) for name, bit in TIMEOUT_FAULTS.items()
                               if lost & bit), default=sensors.config.speed_timeout_s)
        peak = self._peak_s if t - self._peak_t <= self._span_s else self.lateness_s
        ages = {name: sensors.age(name, t) for name in TIMEOUT_FIELDS}
        return {"lateness_s": round(self.lateness_s, 6), "peak_lateness_s": round(peak, 6),
                "service_late": max(self.lateness_s, peak) >= threshold,
                "age_s": {k: None if math.isinf(v) else round(v, 6) for k, v in ages.items()}}
