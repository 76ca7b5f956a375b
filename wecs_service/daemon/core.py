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

What it does, in ``docs/service.md`` (states, watchdogs, configuration) and
``docs/faults.md`` (every fault detector, its reaction and recovery):

- The state machine is the table :data:`~wecs_service.daemon.states.TRANSITIONS`
  (state × event → next state, action): every command, EStop, fault and the per-cycle
  events (sensors fresh, autostart) are looked up there; the core does what it says.
- Received frames go through :class:`~wecs_service.protocol.FrameValidator` (CRC, counter,
  DLC, ranges); rejected ones are counted there and never used. Commands and EStop act in
  :meth:`on_frame` at once, so the very next :meth:`cycle` reflects them.
- Watchdogs (in the supervised states READY and RUNNING): the last valid MotorSpeeds,
  Attitude or LoadPressures older than its ``*_timeout_s`` (strictly: ``t − t_rx >
  timeout``, with 1 ns slack against float rounding; LoadPressures counted from READY entry
  while none has arrived) → FAULT with the matching ``*_TIMEOUT`` bit, neutral in that same
  cycle. The fault detectors (:mod:`wecs_service.daemon.monitors`) likewise; RESET clears
  the latched bits only once their cause is gone (:meth:`ServiceCore._reset_blocker`).
- Outside RUNNING the ValveCommand is NEUTRAL with both spools 0, every cycle. In RUNNING
  the controller output (V) is scaled to spool fractions (u / u_max), clamped to ±1 and
  rate-limited to ``spool_rate_per_s · cycle_period_s`` per cycle
  (:func:`~wecs_service.daemon.output.limit_spool`); the reference time is ``t − t_start``,
  ``t_start`` the time RUNNING was entered.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any, Final

import can

from wecs_service.control.envelope import scenario_warnings
from wecs_service.control.nominal import NominalModel
from wecs_service.control.observer_kernel import load as load_observer_kernels
from wecs_service.control.walking import CONTROLLERS, WalkingController
from wecs_service.daemon import views
from wecs_service.daemon.config import ServiceConfig
from wecs_service.daemon.monitors import (
    E2EMonitor,
    PlausibilityMonitor,
    StreakCounter,
    TrackingMonitor,
)
from wecs_service.daemon.output import (
    NEUTRAL,
    CommandStats,
    CycleStats,
    ServiceFrames,
    ValveOutput,
    limit_spool,
)
from wecs_service.daemon.sensors import SENSOR_MESSAGES, SLACK_S, TIMEOUT_FAULTS, SensorInputs
from wecs_service.daemon.states import (
    COMMAND_EVENTS,
    TRANSITIONS,
    Action,
    Event,
    Transition,
    fault_names,
    states_where,
)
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

SPEED_LIMITED: Final = "speed limited (valve)"
"""The ``limit`` event's state while the supervisor holds the walking speed down."""

CONTROLLER_IDS: Final[dict[str, ControllerId]] = dict(zip(CONTROLLERS, ControllerId, strict=True))
"""Controller name → ``ControllerId`` on the bus."""
_FRESH_CHECKED: Final = states_where(Event.SENSORS_FRESH)
"""The states in which the core checks each cycle whether the sensors are fresh."""
_AUTOSTART_CHECKED: Final = states_where(Event.AUTOSTART)
SUPERVISED: Final = states_where(Event.FAULT)
"""The states in which the watchdogs run (READY, RUNNING: where a fault trips)."""

__all__ = ["CONTROLLER_IDS", "NEUTRAL", "SENSOR_MESSAGES", "TIMEOUT_FAULTS", "CommandStats",
           "CycleStats", "ServiceCore", "ValveOutput", "fault_names"]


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
        self.sensors = SensorInputs(config)
        # the compiled observer rules, loaded now whatever the controller: a later switch
        # to SMC-SO must not compile (or load numba's cache) inside a control cycle
        load_observer_kernels()
        self.codec = codec if codec is not None else default_codec()
        self.validator = FrameValidator(self.codec, config.max_delta_counter)
        self.frames = ServiceFrames(self.codec)
        self.scenario = scenario if scenario is not None else load_scenario(config.scenario)
        self.reference = Reference.from_spec(self.scenario.reference)
        """The scenario's reference, as written (the path from the scenario's start pose)."""
        self.run_reference = self.reference
        """The reference of the current (or last) run: :attr:`reference`, anchored at the
        machine's pose for a START that is not the first on this scenario."""
        self._at_path_start = True
        plant = config.machine  # the machine as configured ([machine]), never the simulator's
        self.machine = plant
        """The machine's parameters the controller's model, monitors and supervisor use."""
        self.nominal = NominalModel.from_params(plant)
        self._warn_infeasible()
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
        self._speed_limited = False
        self._faults = Fault.NONE
        self._bus_error = False
        self._latest = self.sensors.latest  # the same dict, read on the hot path
        self._estop: dict[int, float] = {}
        self._run_start = 0.0
        self._autostarted = False
        self._last_t: float | None = None
        self._next_status: float | None = None
        self._output = NEUTRAL
        self._ref: ReferenceSample | None = None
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
    def last_t(self) -> float | None:
        """Time of the last cycle, s (None before the first)."""
        return self._last_t

    @property
    def run_start(self) -> float:
        """When the current (or last) run entered RUNNING, s."""
        return self._run_start

    @property
    def stats(self) -> dict[str, MessageStats]:
        """Receive statistics per message name, plus ``"unknown"`` for unknown IDs."""
        return {**self.validator.stats, "unknown": self.validator.unknown}

    def age(self, name: str, t: float) -> float:
        """Time since the last valid ``name`` frame at ``t``, s (``inf`` if none yet)."""
        return self.sensors.age(name, t)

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
        if self.failed_sends.update(not ok):
            self._fault(Fault.BUS_ERROR, t,
                        f"bus: {self.failed_sends.streak} cycles in a row with a failed send")

    def report_cycle_timing(self, late: bool, t: float) -> None:
        """Whether the cycle at ``t`` s started late (runtime); call before :meth:`cycle`.

        ``late_cycles_fault`` late cycles in a row → CYCLE_OVERRUN, FAULT (in
        READY/RUNNING); isolated late cycles are only counted (``cycle_stats``).
        """
        tripped = self.late_cycles.update(late)
        self.cycle_stats.longest_late_streak = self.late_cycles.longest
        if tripped:
            self._fault(Fault.CYCLE_OVERRUN, t,
                        f"clock: {self.late_cycles.streak} late cycles in a row")

    def _event(self, event: Event, t: float, cause: str, bits: Fault = Fault.NONE) -> Transition:
        """Do what :data:`TRANSITIONS` says for ``event`` in the current state: latch ``bits``
        (:attr:`Action.LATCH`) and enter the next state. Returns the table's entry."""
        tr = TRANSITIONS[(self._state, event)]
        if tr.action is Action.LATCH:
            self._latch(bits, t, cause)
        if tr.target is not None:
            self._enter(tr.target, t, cause)
        return tr

    def _fault(self, bits: Fault, t: float, cause: str) -> None:
        """A fault detector tripped with ``bits``: in READY/RUNNING latch them and enter FAULT
        (valves neutral at once); elsewhere the table ignores it."""
        if TRANSITIONS[(self._state, Event.FAULT)].action is Action.LATCH:
            log.warning("fault: %s", cause)
        self._event(Event.FAULT, t, cause, bits)

    def _accept(self, result: Any, t: float) -> None:
        rejected = isinstance(result, Rejection)
        name = result.name
        if name in self._protected and self.e2e.frame(
                name, t, result.reason if rejected else None):
            self._fault(Fault.E2E_ERROR, t, f"E2E: {self.e2e.recent(name, t)} {name} "
                        f"frames rejected within {self.config.e2e_window_s} s")
        if rejected:
            log.debug("dropped frame: %s %s", result.reason.value, result.detail)
            return
        signals = result.signals
        if name in SENSOR_MESSAGES:
            self.sensors.store(name, signals, t)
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
        if self._state is not ServiceState.ESTOP:
            log.warning("emergency stop from %s", EStopSource(source).name)
        self._event(Event.ESTOP, t, cause, ESTOP_FAULT[EStopSource(source)])

    def _on_command(self, command: int, controller: int, t: float, origin: str = "CAN") -> str:
        """Act on one ServiceControl command; return why it was refused ("" if accepted)."""
        cmd = ServiceCommand(command)
        cause = f"{cmd.name} ({origin})"
        tr = TRANSITIONS[(self._state, COMMAND_EVENTS[cmd])]
        why = tr.reason(self._state)
        if tr.action is Action.CLEAR:
            why = self._reset_blocker(t)
            if not why:
                self._emit_faults(self._faults, Fault.NONE, t, cause)
                self._faults = Fault.NONE
                self._estop.clear()
                self.validator.resync()
        elif tr.action is Action.SELECT:
            name = CONTROLLERS[ControllerId(controller)]
            if name != self.controller.name:
                try:
                    self.controller = self._build_controller(name)
                    log.info("controller %s selected", name)
                except ValueError as exc:
                    why = str(exc)
        if not why and tr.target is not None:
            self._enter(tr.target, t, cause)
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
            tr = TRANSITIONS[(self._state, Event.SELECT_SCENARIO)]
            if tr.action is not Action.SELECT:
                return tr.reason(self._state)
            try:
                scenario = load_scenario(str(value))
                reference = Reference.from_spec(scenario.reference)
            except Exception as exc:  # noqa: BLE001 - ScenarioError and bad specs
                return f"scenario {value!r}: {exc}"
            self.scenario, self.reference = scenario, reference
            self._at_path_start = True
            log.info("scenario %s selected", scenario.name)
            self._warn_infeasible()
            return ""
        return f"unknown command {name!r}"

    def _latch(self, bits: Fault, t: float, cause: str) -> None:
        """Latch fault ``bits`` and report the change."""
        old = self._faults
        self._faults |= bits
        self._emit_faults(old, self._faults, t, cause)

    def _emit_faults(self, old: Fault, new: Fault, t: float, cause: str) -> None:
        if old != new:
            self._emit(ServiceEvent(t, "fault", fault_names(old), fault_names(new), cause))

    def _warn_infeasible(self) -> None:
        """One warning line per path segment of the scenario faster than the machine can
        drive at its curvature (the speed–curvature envelope, docs/model.md)."""
        for line in scenario_warnings(self.machine, self.scenario):
            log.warning("%s", line)

    @property
    def reference_sample(self) -> ReferenceSample | None:
        """The reference of the last RUNNING cycle (in path-following mode the one the
        controller followed); None before the first."""
        return self._ref

    def _emit_limit(self, t: float) -> None:
        """The event of the supervisor starting or ending a speed limit (docs/guidance.md)."""
        new = SPEED_LIMITED if self._speed_limited else "free"
        old = "free" if self._speed_limited else SPEED_LIMITED
        scale = self.controller.diag.speed_scale
        log.info("walking speed %s at t=%.3f s (scale %.3f)", new, t, scale)
        self._emit(ServiceEvent(t, "limit", old, new,
                                f"speed scale {scale:.3f} (valve capacity)"))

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
            if t - t_last < self.config.estop_release_s - SLACK_S:
                return f"EStop still active from {EStopSource(source).name}"
        stale = self.sensors.stale(self._faults, t)
        if stale:
            return f"{stale} not fresh"
        if self._faults & self.sensors.limits():
            return f"{fault_names(self._faults & self.sensors.limits())} still beyond its limit"
        if self._faults & Fault.E2E_ERROR and not self.e2e.quiet(t):
            return "E2E errors still above their threshold"
        if self._faults & Fault.CYCLE_OVERRUN and self.late_cycles.streak:
            return "control cycles still late"
        if self._faults & Fault.BUS_ERROR and self.failed_sends.streak:
            return "CAN sends still failing"
        return ""

    # -- the control cycle -------------------------------------------------------------

    def cycle(self, t: float) -> list[can.Message]:
        """Run one control cycle at time ``t`` s; return the frames to send now, encoded."""
        self.cycle_stats.count += 1
        period = self.config.cycle_period_s
        dt = period if self._last_t is None else t - self._last_t
        if not 0.0 < dt <= 10.0 * period:
            dt = period
        self._last_t = t
        if self._state in SUPERVISED:
            lost = self.sensors.timeouts(t)
            if lost:
                for name, bit in TIMEOUT_FAULTS.items():
                    if lost & bit:
                        self.validator.resync(name)
                log.warning("watchdog: %s", lost.name or int(lost))
                self._event(Event.FAULT, t, f"watchdog: {lost.name or int(lost)}", lost)
            over = self.sensors.limits()
            if over and over & ~self._faults:
                self._fault(over, t, f"limit: {fault_names(over)}")
        if (self._state in _FRESH_CHECKED and self.sensors.fresh("MotorSpeeds", t)
                and self.sensors.fresh("Attitude", t)):
            self._event(Event.SENSORS_FRESH, t, "sensors fresh")
        if (self.config.autostart and not self._autostarted
                and self._state in _AUTOSTART_CHECKED):
            self._event(Event.AUTOSTART, t, "autostart")
        self._output = self._control(t, dt) if self._state is ServiceState.RUNNING else NEUTRAL
        frames = [self.frames.valve(self._output, t)]
        if self._next_status is None or t >= self._next_status - SLACK_S:
            base = t if self._next_status is None else self._next_status
            self._next_status = base + self.config.status_period_s
            if self._next_status <= t:
                self._next_status = t + self.config.status_period_s
            frames.append(self.status_message(t))
        return frames

    def _control(self, t: float, dt: float) -> ValveOutput:
        m = self.sensors.measurement()
        ctrl = self.controller
        try:
            if self.scenario.control.path_following:
                u_left, u_right = ctrl.step_path(m, t - self._run_start, dt)
                self._ref = ctrl.path_sample
                if ctrl.speed_limited is not self._speed_limited:
                    self._speed_limited = not self._speed_limited
                    self._emit_limit(t)
            else:
                self._ref = self.run_reference.sample(t - self._run_start)
                u_left, u_right = ctrl.step(m, self._ref, dt)
        except Exception:  # a controller bug must stop the machine, not the service
            log.exception("controller %s raised", self.controller.name)
            u_left = u_right = math.nan
        if not (math.isfinite(u_left) and math.isfinite(u_right)):
            log.warning("controller output not finite: %r, %r", u_left, u_right)
            self._event(Event.FAULT, t, "controller output not finite", Fault.CONTROL_NONFINITE)
            return NEUTRAL
        step = self.config.spool_rate_per_s * self.config.cycle_period_s
        u_max = self.nominal.u_max
        prev = self._output
        out = ValveOutput(ValveMode.ACTIVE, limit_spool(u_left / u_max, prev.left, step),
                          limit_spool(u_right / u_max, prev.right, step))
        ref, spools = self._ref, (out.left, out.right)
        assert ref is not None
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
            self.sensors.ready_since = t
        if state is ServiceState.RUNNING:
            self._autostarted = True
            self._run_start = t
            self.run_reference = self._anchor_reference()
            x0, y0, _ = self.run_reference.start_pose
            self.tracking.start(x0, y0)
            self.plausibility.reset()
        if old is ServiceState.RUNNING or state is ServiceState.RUNNING:
            self.controller.reset()
            if self._speed_limited:
                self._speed_limited = False
                self._emit_limit(t)
        if state is ServiceState.RUNNING and self.scenario.control.path_following:
            self.controller.follow(self.run_reference)
        if state is not ServiceState.RUNNING:
            self._output = NEUTRAL
        log.info("%s -> %s at t=%.3f s", old.name, state.name, t)
        self._emit(ServiceEvent(t, "state", old.name, state.name, cause))

    # -- output ------------------------------------------------------------------------

    def _anchor_reference(self) -> Reference:
        """The reference of a run about to start.

        The first START after power-on or after a scenario is selected walks the scenario's
        path as written (the machine is taken to stand at its start, e.g. the origin with
        heading 0). Every later START (after a STOP, a fault or an E-stop mid-path) walks the
        same path anchored (:meth:`Reference.anchored`) at the pose the machine has then:
        the dead-reckoned position (:class:`TrackingMonitor`) and the measured heading, so it
        carries on from where it stands instead of steering back to the path's origin.
        """
        if self._at_path_start:
            self._at_path_start = False
            return self.reference
        attitude = self._latest.get("Attitude")
        heading = float(attitude[1]["Heading"]) if attitude is not None \
            else self.run_reference.start_pose[2]
        return self.reference.anchored((self.tracking.x_m, self.tracking.y_m, heading))

    def send_failed(self, msg: can.Message) -> None:
        """Tell the core that ``msg`` (from :meth:`cycle`) could not be sent (a failed
        ValveCommand is not resent: :meth:`ServiceFrames.send_failed`)."""
        self.frames.send_failed(msg)

    def status_message(self, t: float) -> can.Message:
        """A ServiceStatus frame of the current state, controller and faults."""
        return self.frames.status(self._state, self.faults,
                                  CONTROLLER_IDS[self.controller.name], t)

    def neutral_command(self, t: float) -> can.Message:
        """A NEUTRAL ValveCommand (spools 0) with the next counter, whatever the state."""
        self._output = NEUTRAL
        return self.frames.valve(NEUTRAL, t)

    def shutdown(self, t: float) -> list[can.Message]:
        """Leave service: back to INIT (controller reset); return [neutral command, status]."""
        self._event(Event.SHUTDOWN, t, "shutdown")
        return [self.neutral_command(t), self.status_message(t)]

    def snapshot(self, t: float | None = None) -> dict[str, Any]:
        """Plain-data view of the service for telemetry (ages at ``t``, default last cycle;
        :func:`~wecs_service.daemon.views.snapshot`)."""
        return views.snapshot(self, t)

    def telemetry_sample(self) -> CycleSample:
        """This cycle's telemetry sample (:func:`~wecs_service.daemon.views.cycle_sample`)."""
        return views.cycle_sample(self)

    def _build_controller(self, name: str) -> WalkingController:
        try:
            return WalkingController(name, self.nominal, machine=self.machine)
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"controller {name!r} cannot be built: {exc}") from exc

