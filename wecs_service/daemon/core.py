"""The service's logic, pure and bus-agnostic: :class:`ServiceCore`.

No threads, no sockets, no clock: the caller passes the time ``t`` (s, any origin, monotonic)
to every call. The real-time runtime (:mod:`wecs_service.daemon.runtime`) and a lockstep
driver (simulated time, e.g. ``wecs-experiment --via-can``) use it the same way::

    core = ServiceCore(ServiceConfig(controller="smc-so", scenario="curve", autostart=True))
    for k in range(n):
        t = k * 1e-3
        for arbitration_id, data in frames_received_since_last_cycle:
            core.on_frame(arbitration_id, data, t)        # or core.on_message(msg, t)
        for msg in core.cycle(t):                         # list[can.Message], encoded
            bus.send(msg)                                 # ValveCommand (+ ServiceStatus)

Stable API: ``on_frame(arbitration_id, data, t)``, ``on_message(msg, t)``,
``cycle(t) -> list[can.Message]`` (always a ValveCommand first, a ServiceStatus every
``status_period_s``, the first one in the first cycle), ``neutral_command(t)``,
``shutdown(t)``, ``send_failed(msg)``, ``report_bus_error(active)``,
``report_send_cycle(ok, t)``, ``report_cycle_timing(late, t)``, the read-only
``state``, ``faults``, ``controller_name``, ``output``, ``stats``, ``cycle_stats``,
``command_stats``, ``snapshot(t)``, and the attributes ``config``, ``scenario``,
``nominal`` and ``controller`` (a driver may replace the latter while not RUNNING).
For telemetry and remote control (``docs/telemetry.md``): ``telemetry_sample()`` (this
cycle's :class:`~wecs_service.telemetry.schema.CycleSample`), ``on_event`` (called with
every state and fault change) and ``operator_command(name, value, t)``.

State machine (see ``docs/service.md``)::

    INIT --MotorSpeeds and Attitude fresh--> READY --START / autostart--> RUNNING
    RUNNING --STOP--> READY;  READY/RUNNING --watchdog, detector, non-finite output--> FAULT
    any --EStop Active=1--> ESTOP;  FAULT/ESTOP --RESET, cause gone--> INIT (--> READY ...)

- Received frames go through :class:`~wecs_service.protocol.FrameValidator` (CRC, counter,
  DLC, ranges); rejected ones are counted there and never used. Commands and EStop act in
  :meth:`on_frame` at once, so the very next :meth:`cycle` reflects them.
- Watchdogs (READY and RUNNING): the last valid MotorSpeeds older than ``speed_timeout_s``,
  Attitude older than ``attitude_timeout_s``, or LoadPressures older than
  ``pressure_timeout_s`` (counted from READY entry while none has arrived) → FAULT with the
  matching ``*_TIMEOUT`` bit, neutral in that same cycle. "Older than" is strict:
  ``t − t_rx > timeout`` (with 1 ns slack against float rounding).
- Fault detectors (:mod:`wecs_service.daemon.monitors`, table in ``docs/faults.md``), in
  READY and RUNNING: E2E error rate per message (``E2E_ERROR``), speed / pressure / tilt
  limits of the latest valid frames, CYCLE_OVERRUN after ``late_cycles_fault`` late
  cycles in a row and BUS_ERROR (latched) after ``send_fail_cycles_fault`` cycles in a row
  with a failed send (both reported by the runtime); in RUNNING also TRACKING_LIMIT
  (dead-reckoned pose against the reference) and SENSOR_PLAUSIBILITY (frozen speed, speed
  disagreeing with the spool command). Each latches its bit and enters FAULT: neutral in
  that same cycle, an event on ``on_event``.
- RESET in FAULT/ESTOP succeeds only if the cause is gone at that moment: every EStop
  source released it (a frame with Active=0) or sent no Active=1 frame for
  ``estop_release_s``, the sensor of every latched ``*_TIMEOUT`` bit is fresh again, a
  latched limit's latest value is within its limit again, the E2E error count of every
  message is back within its threshold, the last cycle was on time (CYCLE_OVERRUN) and
  its frames were sent (BUS_ERROR). TRACKING_LIMIT and SENSOR_PLAUSIBILITY cannot be
  re-checked without moving: RESET clears them (the next START walks the path anchored
  where the machine stands, see below). Otherwise RESET is rejected (counted, logged) and
  the state stays latched.
- START only from READY; STOP only from RUNNING (a no-op in READY); SELECT_CONTROLLER only
  when not RUNNING. Rejected commands are counted in ``command_stats``.
- autostart issues one START the first time READY is reached, never again after a STOP or
  a RESET: restarting a 15 t machine after a fault stays an operator decision.
- Where a run's path begins: the first START after power-on or after a scenario is
  selected walks the scenario's path as written (the machine is taken to stand at its
  start, e.g. the origin with heading 0). Every later START (after a STOP, a fault or an
  E-stop mid-path) walks the same path anchored (:meth:`Reference.anchored`) at the pose
  the machine has then: the dead-reckoned position (:class:`TrackingMonitor`) and the
  measured heading — so it carries on from where it stands instead of steering back to
  the path's origin. ``run_reference`` is the reference of the current run.
- Outside RUNNING the ValveCommand is NEUTRAL with both spools 0, every cycle. In RUNNING
  the controller output (V) is scaled to spool fractions (u / u_max), clamped to ±1 and
  rate-limited to ``spool_rate_per_s · cycle_period_s`` per cycle; leaving RUNNING goes to
  0 at once and resets the controller. The reference time is ``t − t_start``, with
  ``t_start`` the time RUNNING was entered.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Final, NamedTuple

import can

from wecs_service.control.nominal import NominalModel
from wecs_service.control.observer_kernel import load as load_observer_kernels
from wecs_service.control.walking import CONTROLLERS, Measurement, WalkingController
from wecs_service.daemon.config import ServiceConfig
from wecs_service.daemon.monitors import (
    E2EMonitor,
    PlausibilityMonitor,
    StreakCounter,
    TrackingMonitor,
    limit_faults,
)
from wecs_service.machine import MachineParams
from wecs_service.protocol import (
    ESTOP_FAULT,
    Codec,
    ControllerId,
    EStopSource,
    Fault,
    FrameValidator,
    MessageStats,
    Rejection,
    ServiceCommand,
    ServiceState,
    ValveMode,
    default_codec,
)
from wecs_service.reference import Reference, ReferenceSample
from wecs_service.scenario import Scenario, load_scenario
from wecs_service.telemetry.schema import CycleSample, ServiceEvent

log = logging.getLogger(__name__)

CONTROLLER_IDS: Final[dict[str, ControllerId]] = dict(zip(CONTROLLERS, ControllerId, strict=True))
"""Controller name → ``ControllerId`` on the bus."""
SENSOR_MESSAGES: Final = ("MotorSpeeds", "Attitude", "LoadPressures")
TIMEOUT_FAULTS: Final = {"MotorSpeeds": Fault.SPEED_TIMEOUT, "Attitude": Fault.ATTITUDE_TIMEOUT,
                         "LoadPressures": Fault.PRESSURE_TIMEOUT}
_TIMEOUT_FIELDS: Final = {"MotorSpeeds": "speed_timeout_s", "Attitude": "attitude_timeout_s",
                          "LoadPressures": "pressure_timeout_s"}
_SLACK_S: Final = 1e-9
"""Slack on time comparisons, s (against the rounding of ``k * 1e-3``)."""


@dataclass
class CycleStats:
    """Control-cycle counts; ``count`` by the core, the rest by the real-time runtime.

    count: cycles run. late: cycles started more than ``late_threshold_s`` after their slot.
    overruns: cycles that ended after the next slot began. skipped: slots skipped to get
    back on the grid after an overrun. send_errors: ``bus.send`` failures (retried next
    cycle). max_lateness_s: largest start delay, s. max_exec_s: longest cycle, s.
    longest_late_streak: most late cycles in a row (by the core, from
    ``report_cycle_timing``). bus_reopens: bus reopen attempts (runtime).
    """

    count: int = 0
    late: int = 0
    overruns: int = 0
    skipped: int = 0
    send_errors: int = 0
    max_lateness_s: float = 0.0
    max_exec_s: float = 0.0
    longest_late_streak: int = 0
    bus_reopens: int = 0


class ValveOutput(NamedTuple):
    """The valve command of one cycle: mode and spools (fractions of full stroke, −1..1).
    (A NamedTuple: one is built every cycle, a frozen dataclass costs 3× as much.)"""

    mode: ValveMode = ValveMode.NEUTRAL
    left: float = 0.0
    right: float = 0.0


NEUTRAL: Final = ValveOutput()


@dataclass
class CommandStats:
    """ServiceControl commands acted on and refused; ``last_rejection`` says why."""

    accepted: int = 0
    rejected: int = 0
    last_rejection: str = ""


class ServiceCore:
    """State machine, watchdogs, limits and the walking controller of the service."""

    def __init__(
        self, config: ServiceConfig, *, scenario: Scenario | None = None,
        codec: Codec | None = None,
    ) -> None:
        """Build from ``config``; ``scenario`` overrides ``config.scenario`` (already loaded).

        Raises ``ValueError`` if the controller cannot be built (e.g. missing tuned gains)
        and :class:`~wecs_service.scenario.ScenarioError` for a bad scenario.
        """
        self.config = config
        self._fresh_within = {name: self._timeout(name) + _SLACK_S for name in _TIMEOUT_FIELDS}
        # the compiled observer rules, loaded now whatever the controller: a later switch
        # to SMC-SO must not compile (or load numba's cache) inside a control cycle
        load_observer_kernels()
        self.codec = codec if codec is not None else default_codec()
        self.validator = FrameValidator(self.codec)
        self.scenario = scenario if scenario is not None else load_scenario(config.scenario)
        self.reference = Reference.from_spec(self.scenario.reference)
        """The scenario's reference, as written (the path from the scenario's start pose)."""
        self.run_reference = self.reference
        """The reference of the current (or last) run: :attr:`reference`, anchored at the
        machine's pose for a START that is not the first on this scenario."""
        self._at_path_start = True
        plant = MachineParams()
        self.nominal = NominalModel.from_params(plant)
        c = config
        self.e2e = E2EMonitor(c.e2e_error_count, c.e2e_window_s)
        self.tracking = TrackingMonitor(plant.track_per_motor, c.cross_track_limit_m,
                                        c.heading_error_limit_rad)
        self.plausibility = PlausibilityMonitor(
            plant, spool_min=c.plausibility_spool_min, speed_ratio=c.plausibility_speed_ratio,
            time_s=c.plausibility_time_s, frozen_time_s=c.frozen_time_s)
        self.late_cycles = StreakCounter(c.late_cycles_fault)
        self.failed_sends = StreakCounter(c.send_fail_cycles_fault)
        self._protected = frozenset(n for n in self.codec.names
                                    if self.codec.data_id(n) is not None)
        self.controller = self._build_controller(config.controller)
        self.command_stats = CommandStats()
        self.cycle_stats = CycleStats()
        self._state = ServiceState.INIT
        self._faults = Fault.NONE
        self._bus_error = False
        self._latest: dict[str, tuple[float, dict[str, int | float]]] = {}
        self._over: dict[str, Fault] = {}
        """The limit bits each message's latest valid frame violates."""
        self._estop: dict[int, float] = {}
        self._ready_since = -math.inf
        self._run_start = 0.0
        self._autostarted = False
        self._last_t: float | None = None
        self._next_status: float | None = None
        self._output = NEUTRAL
        self._ref: ReferenceSample | None = None
        self._tx_counter = 0
        self._valve_id = self.codec.frame_id("ValveCommand")
        self._lateness_s = 0.0
        self._peak_lateness_s, self._peak_lateness_t = 0.0, -math.inf
        self._peak_span_s = max(self._timeout(name) for name in _TIMEOUT_FIELDS)
        self.on_event: Callable[[ServiceEvent], None] | None = None
        """Called with every state change and fault change (from the calling thread;
        must not block, e.g. ``TelemetryPublisher.push_event``)."""

    # -- read-only views ---------------------------------------------------------------

    @property
    def state(self) -> ServiceState:
        """Current state."""
        return self._state

    @property
    def faults(self) -> Fault:
        """Latched fault bits (cleared by a successful RESET), plus BUS_ERROR while reported."""
        return self._faults | (Fault.BUS_ERROR if self._bus_error else Fault.NONE)

    @property
    def controller_name(self) -> str:
        """Name of the selected controller (``pid``, ``pid-tuned``, ``smc``, ``smc-so``)."""
        return self.controller.name

    @property
    def output(self) -> ValveOutput:
        """The valve command of the last cycle."""
        return self._output

    @property
    def stats(self) -> dict[str, MessageStats]:
        """Receive statistics per message name, plus ``"unknown"`` for unknown IDs."""
        return {**self.validator.stats, "unknown": self.validator.unknown}

    def age(self, name: str, t: float) -> float:
        """Time since the last valid ``name`` frame at ``t``, s (``inf`` if none yet)."""
        latest = self._latest.get(name)
        return math.inf if latest is None else t - latest[0]

    # -- input -------------------------------------------------------------------------

    def on_frame(self, arbitration_id: int, data: bytes, t: float) -> None:
        """Take one received frame (ID, payload) at time ``t`` s; never raises."""
        self._accept(self.validator.validate(arbitration_id, data), t)

    def on_message(self, msg: can.Message, t: float) -> None:
        """:meth:`on_frame` for a ``can.Message`` (extended/remote/error/FD frames rejected)."""
        self._accept(self.validator.validate_message(msg), t)

    def report_bus_error(self, active: bool) -> None:
        """Set or clear the BUS_ERROR bit (informational: it does not change the state)."""
        self._bus_error = active

    def report_send_cycle(self, ok: bool, t: float) -> None:
        """The runtime's send result of the cycle at ``t`` s (True: every frame went out).

        Sets the informational BUS_ERROR bit while sends fail; ``send_fail_cycles_fault``
        failed cycles in a row latch BUS_ERROR and enter FAULT (in READY/RUNNING).
        """
        self._bus_error = not ok
        if self.failed_sends.update(not ok) and self._supervising():
            self._fault(Fault.BUS_ERROR, t,
                        f"bus: {self.failed_sends.streak} cycles in a row with a failed send")

    def report_cycle_timing(self, late: bool, t: float, lateness_s: float = 0.0) -> None:
        """Whether the cycle at ``t`` s started late (runtime); call before :meth:`cycle`.

        ``late_cycles_fault`` late cycles in a row → CYCLE_OVERRUN, FAULT (in
        READY/RUNNING); isolated late cycles are only counted (``cycle_stats``).
        ``lateness_s``: how late the cycle started against its slot, s; kept for the
        ``data`` of a timeout fault's event (:meth:`_timeout_data`).
        """
        self._lateness_s = lateness_s
        if lateness_s >= self._peak_lateness_s or t - self._peak_lateness_t > self._peak_span_s:
            self._peak_lateness_s, self._peak_lateness_t = lateness_s, t
        tripped = self.late_cycles.update(late)
        self.cycle_stats.longest_late_streak = self.late_cycles.longest
        if tripped and self._supervising():
            self._fault(Fault.CYCLE_OVERRUN, t,
                        f"clock: {self.late_cycles.streak} late cycles in a row",
                        {"lateness_s": round(lateness_s, 6), "service_late": True})

    def _supervising(self) -> bool:
        return self._state in (ServiceState.READY, ServiceState.RUNNING)

    def _fault(self, bits: Fault, t: float, cause: str,
               data: dict[str, Any] | None = None) -> None:
        """Latch ``bits`` and enter FAULT (ESTOP stays ESTOP); valves neutral at once.
        ``data`` goes with the fault event (e.g. CYCLE_OVERRUN: the service was late)."""
        log.warning("fault: %s", cause)
        self._latch(bits, t, cause, data)
        if self._state is not ServiceState.ESTOP:
            self._enter(ServiceState.FAULT, t, cause)

    def _accept(self, result: Any, t: float) -> None:
        rejected = isinstance(result, Rejection)
        name = result.name
        if name in self._protected and self.e2e.frame(
                name, t, result.reason if rejected else None) and self._supervising():
            self._fault(Fault.E2E_ERROR, t, f"E2E: {self.e2e.recent(name, t)} {name} "
                        f"frames rejected within {self.config.e2e_window_s} s")
        if rejected:
            log.debug("dropped frame: %s %s", result.reason.value, result.detail)
            return
        signals = result.signals
        if name in SENSOR_MESSAGES:
            self._latest[name] = (t, signals)
            c = self.config  # checked once per frame here, not in every cycle
            self._over[name] = limit_faults(name, signals,
                                            speed_limit_radps=c.speed_limit_radps,
                                            pressure_limit_mpa=c.pressure_limit_mpa,
                                            tilt_limit_rad=c.tilt_limit_rad)
        elif name == "EStop":
            self._on_estop(int(signals["Source"]), int(signals["Active"]) == 1, t)
        elif name == "ServiceControl":
            self._on_command(int(signals["Command"]), int(signals["Controller"]), t)

    def _on_estop(self, source: int, active: bool, t: float) -> None:
        if not active:
            self._estop.pop(source, None)
            return
        self._estop[source] = t
        cause = f"EStop from {EStopSource(source).name}"
        self._latch(ESTOP_FAULT[EStopSource(source)], t, cause)
        if self._state is not ServiceState.ESTOP:
            log.warning("emergency stop from %s", EStopSource(source).name)
            self._enter(ServiceState.ESTOP, t, cause)

    def _on_command(self, command: int, controller: int, t: float, origin: str = "CAN") -> str:
        """Act on one ServiceControl command; return why it was refused ("" if accepted)."""
        cmd = ServiceCommand(command)
        cause = f"{cmd.name} ({origin})"
        state = self._state
        why = ""
        if cmd is ServiceCommand.START:
            if state is ServiceState.READY:
                self._enter(ServiceState.RUNNING, t, cause)
            elif state is not ServiceState.RUNNING:
                why = f"START refused in {state.name}"
        elif cmd is ServiceCommand.STOP:
            if state is ServiceState.RUNNING:
                self._enter(ServiceState.READY, t, cause)
            elif state is not ServiceState.READY:
                why = f"STOP ignored in {state.name}"
        elif cmd is ServiceCommand.RESET:
            if state in (ServiceState.FAULT, ServiceState.ESTOP):
                why = self._reset_blocker(t)
                if not why:
                    self._emit_faults(self._faults, Fault.NONE, t, cause)
                    self._faults = Fault.NONE
                    self._estop.clear()
                    self.validator.resync()
                    self._enter(ServiceState.INIT, t, cause)
        elif cmd is ServiceCommand.SELECT_CONTROLLER:
            name = CONTROLLERS[ControllerId(controller)]
            if state is ServiceState.RUNNING:
                why = "SELECT_CONTROLLER refused while RUNNING"
            elif name != self.controller.name:
                try:
                    self.controller = self._build_controller(name)
                    log.info("controller %s selected", name)
                except ValueError as exc:
                    why = str(exc)
        if why:
            self.command_stats.rejected += 1
            self.command_stats.last_rejection = why
            log.warning("command %s rejected: %s", cmd.name, why)
        else:
            self.command_stats.accepted += 1
        return why

    def operator_command(self, name: str, value: str | None, t: float) -> str:
        """An operator command from outside the bus (remote control) at ``t`` s.

        ``name``: ``start``, ``stop``, ``reset``, ``estop`` (EStop source OPERATOR, acted
        on at once), ``controller`` or ``scenario`` (``value`` = the name; only when not
        RUNNING). Returns why it was refused, "" if accepted. Never raises.
        """
        if name == "estop":
            self._on_estop(int(EStopSource.OPERATOR), True, t)
            return ""
        simple = {"start": ServiceCommand.START, "stop": ServiceCommand.STOP,
                  "reset": ServiceCommand.RESET}
        if name in simple:
            return self._on_command(int(simple[name]), 0, t, "remote")
        if name == "controller":
            if value not in CONTROLLER_IDS:
                return f"unknown controller {value!r}"
            return self._on_command(int(ServiceCommand.SELECT_CONTROLLER),
                                    int(CONTROLLER_IDS[value]), t, "remote")
        if name == "scenario":
            if self._state is ServiceState.RUNNING:
                return "scenario change refused while RUNNING"
            try:
                scenario = load_scenario(str(value))
                reference = Reference.from_spec(scenario.reference)
            except Exception as exc:  # noqa: BLE001 - ScenarioError and bad specs
                return f"scenario {value!r}: {exc}"
            self.scenario, self.reference = scenario, reference
            self._at_path_start = True
            log.info("scenario %s selected", scenario.name)
            return ""
        return f"unknown command {name!r}"

    def _latch(self, bits: Fault, t: float, cause: str,
               data: dict[str, Any] | None = None) -> None:
        """Latch fault ``bits`` and report the change (with ``data``, if given)."""
        old = self._faults
        self._faults |= bits
        self._emit_faults(old, self._faults, t, cause, data)

    def _emit_faults(self, old: Fault, new: Fault, t: float, cause: str,
                     data: dict[str, Any] | None = None) -> None:
        if old != new:
            self._emit(ServiceEvent(t, "fault", fault_names(old), fault_names(new), cause,
                                    data))

    def _timeout_data(self, t: float, lost: Fault) -> dict[str, Any]:
        """What a timeout fault's event carries besides its cause (``docs/faults.md``):
        whether the service itself was late when it found the stale sensor, so that a
        host that stalled every process (the service too) is told from a sensor that
        went silent while the service kept its slots.

        ``lateness_s``: this cycle's start delay against its slot, s; ``peak_lateness_s``:
        the largest start delay since at least the longest sensor timeout ago (a running
        maximum renewed after that span), s; ``service_late``: the larger of the two is at
        least half the shortest timeout exceeded (``lost``), i.e. the service itself lost
        that much of the watchdog's span to not being scheduled; ``age_s``: each timed
        sensor's age, s (null: none yet).
        """
        threshold = 0.5 * min((self._timeout(name) for name, bit in TIMEOUT_FAULTS.items()
                               if lost & bit), default=self.config.speed_timeout_s)
        peak = self._peak_lateness_s if t - self._peak_lateness_t <= self._peak_span_s \
            else self._lateness_s
        ages = {name: self.age(name, t) for name in _TIMEOUT_FIELDS}
        return {"lateness_s": round(self._lateness_s, 6), "peak_lateness_s": round(peak, 6),
                "service_late": max(self._lateness_s, peak) >= threshold,
                "age_s": {k: None if math.isinf(v) else round(v, 6) for k, v in ages.items()}}

    def _emit(self, event: ServiceEvent) -> None:
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:  # noqa: BLE001 - an observer must not stop control
                log.exception("event hook failed; disabled")
                self.on_event = None

    def _reset_blocker(self, t: float) -> str:
        """Why a RESET cannot clear the latched state at ``t`` (empty if it can)."""
        for source, t_last in self._estop.items():
            if t - t_last < self.config.estop_release_s - _SLACK_S:
                return f"EStop still active from {EStopSource(source).name}"
        for name, bit in TIMEOUT_FAULTS.items():
            if self._faults & bit and self.age(name, t) > self._timeout(name) + _SLACK_S:
                return f"{name} not fresh"
        if self._faults & self._limits():
            return f"{fault_names(self._faults & self._limits())} still beyond its limit"
        if self._faults & Fault.E2E_ERROR and not self.e2e.quiet(t):
            return "E2E errors still above their threshold"
        if self._faults & Fault.CYCLE_OVERRUN and self.late_cycles.streak:
            return "control cycles still late"
        if self._faults & Fault.BUS_ERROR and self.failed_sends.streak:
            return "CAN sends still failing"
        return ""

    def _limits(self) -> Fault:
        """Limit bits that the latest valid sensor frames violate (found on arrival)."""
        over = Fault.NONE
        for bit in self._over.values():
            if bit:  # Flag arithmetic is slow (µs): none at all in a healthy cycle
                over |= bit
        return over

    # -- the control cycle -------------------------------------------------------------

    def cycle(self, t: float) -> list[can.Message]:
        """Run one control cycle at time ``t`` s; return the frames to send now, encoded."""
        self.cycle_stats.count += 1
        period = self.config.cycle_period_s
        dt = period if self._last_t is None else t - self._last_t
        if not 0.0 < dt <= 10.0 * period:
            dt = period
        self._last_t = t
        if self._state in (ServiceState.READY, ServiceState.RUNNING):
            lost = self._timeouts(t)
            if lost:
                cause = f"watchdog: {lost.name or int(lost)}"
                self._latch(lost, t, cause, self._timeout_data(t, lost))
                for name, bit in TIMEOUT_FAULTS.items():
                    if lost & bit:
                        self.validator.resync(name)
                log.warning("watchdog: %s", lost.name or int(lost))
                self._enter(ServiceState.FAULT, t, cause)
            over = self._limits() if self._supervising() else Fault.NONE
            if over and over & ~self._faults:
                self._fault(over, t, f"limit: {fault_names(over)}")
        if (self._state is ServiceState.INIT and self._fresh("MotorSpeeds", t)
                and self._fresh("Attitude", t)):
            self._enter(ServiceState.READY, t, "sensors fresh")
        if self._state is ServiceState.READY and self.config.autostart and not self._autostarted:
            self._enter(ServiceState.RUNNING, t, "autostart")
        self._output = self._control(t, dt) if self._state is ServiceState.RUNNING else NEUTRAL
        frames = [self._valve_message(self._output, t)]
        if self._next_status is None or t >= self._next_status - _SLACK_S:
            base = t if self._next_status is None else self._next_status
            self._next_status = base + self.config.status_period_s
            if self._next_status <= t:
                self._next_status = t + self.config.status_period_s
            frames.append(self.status_message(t))
        return frames

    def _timeout(self, name: str) -> float:
        return float(getattr(self.config, _TIMEOUT_FIELDS[name]))

    def _fresh(self, name: str, t: float) -> bool:
        """``age(name, t) <= timeout + slack``, with the bound taken once (:attr:`config`
        is immutable)."""
        latest = self._latest.get(name)
        return latest is not None and t - latest[0] <= self._fresh_within[name]

    def _timeouts(self, t: float) -> Fault:
        lost = Fault.NONE
        for name in ("MotorSpeeds", "Attitude"):
            if not self._fresh(name, t):
                lost |= TIMEOUT_FAULTS[name]
        pressure_age = self.age("LoadPressures", t)
        if math.isinf(pressure_age):  # none yet: the watchdog runs from READY entry
            pressure_age = t - self._ready_since
        if pressure_age > self.config.pressure_timeout_s + _SLACK_S:
            lost |= Fault.PRESSURE_TIMEOUT
        return lost

    def _control(self, t: float, dt: float) -> ValveOutput:
        speeds = self._latest["MotorSpeeds"][1]
        attitude = self._latest["Attitude"][1]
        pressures = self._latest.get("LoadPressures", (0.0, {}))[1]
        m = Measurement(
            omega_left=float(speeds["LeftSpeed"]), omega_right=float(speeds["RightSpeed"]),
            heading=float(attitude["Heading"]), yaw_rate=float(attitude["YawRate"]),
            pressure_left=float(pressures.get("LeftPressure", 0.0)),
            pressure_right=float(pressures.get("RightPressure", 0.0)),
        )
        self._ref = self.run_reference.sample(t - self._run_start)
        try:
            u_left, u_right = self.controller.step(m, self._ref, dt)
        except Exception:  # a controller bug must stop the machine, not the service
            log.exception("controller %s raised", self.controller.name)
            u_left = u_right = math.nan
        if not (math.isfinite(u_left) and math.isfinite(u_right)):
            self._latch(Fault.CONTROL_NONFINITE, t, "controller output not finite")
            log.warning("controller output not finite: %r, %r", u_left, u_right)
            self._enter(ServiceState.FAULT, t, "controller output not finite")
            return NEUTRAL
        step = self.config.spool_rate_per_s * self.config.cycle_period_s
        u_max = self.nominal.u_max
        prev = self._output
        out = ValveOutput(ValveMode.ACTIVE, _limit(u_left / u_max, prev.left, step),
                          _limit(u_right / u_max, prev.right, step))
        ref, spools = self._ref, (out.left, out.right)
        if self.tracking.update(m.omega_left, m.omega_right, m.heading, dt,
                                ref.x_m, ref.y_m, ref.heading_rad):
            e = self.tracking.last
            self._fault(Fault.TRACKING_LIMIT, t, f"tracking: cross-track {e.cross_track_m:+.3f}"
                        f" m, heading {e.heading_rad:+.3f} rad")
            return NEUTRAL
        if self.plausibility.update(t, spools, (m.omega_left, m.omega_right),
                                    (m.pressure_left, m.pressure_right)):
            self._fault(Fault.SENSOR_PLAUSIBILITY, t,
                        f"plausibility: {self.plausibility.reason}")
            return NEUTRAL
        return out

    def _enter(self, state: ServiceState, t: float, cause: str = "") -> None:
        old = self._state
        if state is old:
            return
        self._state = state
        if state is ServiceState.READY:
            self._ready_since = t
        if state is ServiceState.RUNNING:
            self._autostarted = True
            self._run_start = t
            self.run_reference = self._anchor_reference()
            x0, y0, _ = self.run_reference.start_pose
            self.tracking.start(x0, y0)
            self.plausibility.reset()
        if old is ServiceState.RUNNING or state is ServiceState.RUNNING:
            self.controller.reset()
        if state is not ServiceState.RUNNING:
            self._output = NEUTRAL
        log.info("%s -> %s at t=%.3f s", old.name, state.name, t)
        self._emit(ServiceEvent(t, "state", old.name, state.name, cause))

    # -- output ------------------------------------------------------------------------

    def _anchor_reference(self) -> Reference:
        """The reference of a run about to start (see the module docstring)."""
        if self._at_path_start:
            self._at_path_start = False
            return self.reference
        attitude = self._latest.get("Attitude")
        heading = float(attitude[1]["Heading"]) if attitude is not None \
            else self.run_reference.start_pose[2]
        return self.reference.anchored((self.tracking.x_m, self.tracking.y_m, heading))

    def _valve_message(self, out: ValveOutput, t: float) -> can.Message:
        signals = {"Mode": int(out.mode), "LeftSpool": out.left, "RightSpool": out.right}
        counter, self._tx_counter = self._tx_counter, (self._tx_counter + 1) % 16
        return self.codec.encode_message("ValveCommand", signals, counter, t)

    def send_failed(self, msg: can.Message) -> None:
        """Tell the core that ``msg`` (from :meth:`cycle`) could not be sent.

        A failed ValveCommand is not resent (it would be stale): if it is the last one
        issued, its E2E counter is handed out again, so the receiver sees no counter gap
        when the next cycle's fresh command goes through.
        """
        if msg.arbitration_id != self._valve_id:
            return
        decoded = self.codec.decode_message(msg)
        if decoded.counter is not None and decoded.counter == (self._tx_counter - 1) % 16:
            self._tx_counter = decoded.counter

    def status_message(self, t: float) -> can.Message:
        """A ServiceStatus frame of the current state, controller and faults."""
        signals = {"State": int(self._state), "Faults": int(self.faults),
                   "Controller": int(CONTROLLER_IDS[self.controller.name])}
        return self.codec.encode_message("ServiceStatus", signals, None, t)

    def neutral_command(self, t: float) -> can.Message:
        """A NEUTRAL ValveCommand (spools 0) with the next counter, whatever the state."""
        self._output = NEUTRAL
        return self._valve_message(NEUTRAL, t)

    def shutdown(self, t: float) -> list[can.Message]:
        """Leave service: back to INIT (controller reset); return [neutral command, status]."""
        self._enter(ServiceState.INIT, t, "shutdown")
        return [self.neutral_command(t), self.status_message(t)]

    def snapshot(self, t: float | None = None) -> dict[str, Any]:
        """Plain-data view of the service for telemetry (ages at ``t``, default last cycle)."""
        t = self._last_t if t is None else t
        now, out, running = (t or 0.0), self._output, self._state is ServiceState.RUNNING
        return {
            "t": t, "robot_id": self.config.robot_id, "state": self._state.name,
            "controller": self.controller.name, "scenario": self.scenario.name,
            "faults": int(self.faults),
            "fault_names": [f.name for f in Fault if f and f in self.faults],
            "output": {"mode": out.mode.name, "left": out.left, "right": out.right},
            "sensors": {name: dict(v[1]) for name, v in self._latest.items()},
            "ages_s": {name: self.age(name, now) for name in SENSOR_MESSAGES},
            "reference": None if self._ref is None else asdict(self._ref),
            "run_time_s": now - self._run_start if running else None,
            "diag": asdict(self.controller.diag), "cycle": asdict(self.cycle_stats),
            "commands": asdict(self.command_stats),
            "rx": {name: s.as_dict() for name, s in self.stats.items()},
        }

    def telemetry_sample(self) -> CycleSample:
        """This cycle's telemetry sample (cheap: one tuple; NaN where undefined)."""
        nan = math.nan
        speeds = self._latest.get("MotorSpeeds")
        attitude = self._latest.get("Attitude")
        d, out = self.controller.diag, self._output
        ref = self._ref if self._state is ServiceState.RUNNING else None
        return CycleSample._make((  # _make: tuple.__new__, skips the per-field __new__
            nan if self._last_t is None else self._last_t,
            float(speeds[1]["LeftSpeed"]) if speeds else nan,
            float(speeds[1]["RightSpeed"]) if speeds else nan,
            d.omega_ref_left, d.omega_ref_right,
            float(attitude[1]["Heading"]) if attitude else nan,
            ref.heading_rad if ref else nan, out.left, out.right,
            d.s_left, d.s_right, d.s_heading, d.f_hat_left, d.f_hat_right, d.f_hat_heading,
            d.neurons_left, d.neurons_right, d.neurons_heading,
            ref.x_m if ref else nan, ref.y_m if ref else nan, ref.speed_mps if ref else nan))

    def _build_controller(self, name: str) -> WalkingController:
        try:
            return WalkingController(name, self.nominal)
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"controller {name!r} cannot be built: {exc}") from exc


def fault_names(faults: Fault) -> str:
    """Names of the bits set in ``faults``, joined by ``|`` ("" for none)."""
    return "|".join(bit.name or "" for bit in Fault if bit in faults)


def _limit(target: float, previous: float, step: float) -> float:
    """``target`` clamped to ±1, moved from ``previous`` by at most ``step`` (fractions).

    ``min(1, max(−1, previous + min(step, max(−step, clamp(target) − previous))))``,
    written with comparisons (a builtin call per bound costs more than the arithmetic).
    """
    target = 1.0 if target > 1.0 else (-1.0 if target < -1.0 else target)
    move = target - previous
    move = step if move > step else (-step if move < -step else move)
    out = previous + move
    return 1.0 if out > 1.0 else (-1.0 if out < -1.0 else out)
