"""``wecs-demo``: the whole system in one command, in real time, with the dashboard.

Separate processes on one real CAN bus, as on the machine (``docs/dashboard.md``;
:class:`~dashboard.launcher.DemoProcesses` starts and supervises them):

- the CAN bus: SocketCAN ``vcan0`` when the kernel has it, else python-can-remote's server
  on ``127.0.0.1`` over a ``virtual`` channel (``--can``; the demo prints which);
- ``wecs-service`` (1 kHz, controller ``smc-so``, autostart, the service's default
  configuration or ``--service-config FILE``, remote control with the token) and
  ``wecs-sim`` (the simulated vehicle), each its own process on that bus;
- the zenoh **router**: this process listens on ``--zenoh-listen`` (default
  ``tcp/127.0.0.1:7447``, scouting off); every child is a client of it, and so can be a
  second ``wecs-dashboard``;
- ``wecs-dashboard`` (viser on ``--host``/``--port``, default ``http://127.0.0.1:8080``),
  5 nicer than the rest.

Remote control is enabled with a token printed once at start (or ``--token``). The demo
runs ``curve``, then loops through the built-in scenarios: when a run has lasted its
scenario's ``duration_s``, the service is stopped (READY, valves neutral), the vehicle
reset (``wecs-sim`` SIGUSR1: a fresh vehicle of the next scenario at the origin) and the
next scenario selected and started, all through the service's zenoh commands. A run that
ends otherwise (operator STOP, E-stop, fault) is left to the operator; a fault is printed
with what its event says (a timeout found while the service itself was late is a host
stall, not a dead sensor). A child that exits is reported by name with its exit status and
ends the demo (status 1) after the service has had a second to react (a dead vehicle: its
watchdog puts the valves at neutral, FAULT). Ctrl-C, SIGTERM or ``--duration`` stop
everything in order — the service first (NEUTRAL), then the vehicle, the page, the bus —
exit status 0. The service's loop rate (from its status) is printed every
``--report-every`` seconds and at the end.

``--record DIR`` is passed to ``wecs-service --record`` (``docs/recording.md``). The page
binds to ``127.0.0.1`` and the router to ``tcp/127.0.0.1:7447`` unless
``--host``/``--zenoh-listen`` say otherwise; another address is logged as a WARNING.
``wecs-soak`` runs the same processes; :class:`~dashboard.inprocess_demo.DemoSystem`
(service and vehicle as threads of one process, the earlier demo) stays for
``wecs-soak --in-process`` and in-process tests.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import secrets
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from dashboard.cli import add_web_args, warn_if_exposed_host
from dashboard.launcher import (
    CAN_CHOICES,
    DemoProcesses,
    LaunchError,
    ServiceLink,
    exit_text,
    realtime_allowed,
)
from wecs_service.cliargs import OneLineParser, handled_signals, sets_event
from wecs_service.logsetup import LogLevelError, add_log_level_arg, log_level, setup_logging
from wecs_service.scenario import builtin_scenarios, load_scenario
from wecs_service.telemetry.zconfig import ZenohConfigError

PROG = "wecs-demo"
RT_PRIORITY = 50
"""The demo's default SCHED_FIFO priority for the service, the vehicle and the CAN server
when allowed (the machine's, ``docs/service.md``): on a shared host the 1 kHz loops
otherwise lose the CPU to everything else (``docs/dashboard.md``, "Real time")."""
FIRST_SCENARIO = "curve"
log = logging.getLogger("wecs-demo")


def _say(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


def build_parser() -> argparse.ArgumentParser:
    """The ``wecs-demo`` argument parser."""
    p = OneLineParser(
        prog=PROG, description="WECS demo: service + simulated vehicle on a virtual "
        "CAN bus in real time, telemetry on zenoh, the dashboard in the browser.")
    add_web_args(p)
    p.add_argument("--zenoh-listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the demo's zenoh router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--robot-id", default="wecs-1", help="robot name (default wecs-1)")
    p.add_argument("--token", help="remote-control token (default: a random one, printed)")
    p.add_argument("--controller", default="smc-so", help="controller at start (smc-so)")
    p.add_argument("--duration", type=float, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--report-every", type=float, default=10.0, metavar="S",
                   help="print the service's loop rate every S seconds (default 10)")
    p.add_argument("--can", choices=CAN_CHOICES, default="auto",
                   help="the CAN bus: SocketCAN on --can-device if the kernel has it (auto), "
                   "else python-can-remote on 127.0.0.1 (default auto)")
    p.add_argument("--can-device", default="vcan0", metavar="DEV",
                   help="the SocketCAN device (default vcan0)")
    p.add_argument("--no-dashboard", dest="dashboard", action="store_false",
                   help="no page: the service and the vehicle only (e.g. for a wecs-dashboard "
                   "elsewhere)")
    p.add_argument("--rt-priority", type=int, metavar="0..99",
                   help="the service's control thread, the vehicle's tick thread and the CAN "
                   f"server under SCHED_FIFO at this priority, as on the machine (default "
                   f"{RT_PRIORITY} when this user may, i.e. root or CAP_SYS_NICE; 0: never)")
    p.add_argument("--service-config", metavar="FILE.toml",
                   help="wecs-service --config FILE: e.g. the watchdogs a stalling host "
                   "needs (docs/dashboard.md); default: the service's own defaults")
    p.add_argument("--record", metavar="DIR",
                   help="record the service's CAN traffic (DIR/can.log) and telemetry "
                   "(DIR/telemetry.jsonl), readable after a crash")
    add_log_level_arg(p, "WARNING")
    return p


def scenario_cycle(first: str = FIRST_SCENARIO) -> Iterator[str]:
    """``first``, then the built-in scenarios in turn, forever."""
    names = builtin_scenarios()
    order = [first] + [n for n in names if n != first]
    return itertools.cycle(order)


class ScenarioLoop:
    """The demo's scenario loop (see the module docstring), the same for the process and
    the in-process demo: when a run has lasted its scenario's ``duration_s`` the service
    is stopped, the vehicle made afresh and the next scenario selected and started; a
    FAULT or E-stop is announced once and left to the operator (or to :meth:`recover`).
    A subclass says how to read the service's state, send it a command and make a fresh
    vehicle."""

    def __init__(self, first: str, say: Callable[[str], None] | None = None) -> None:
        """Start with scenario ``first`` (already set). ``say`` gets the lines for the
        operator (default: stdout)."""
        self.say = _say if say is None else say
        self._names = scenario_cycle(first)
        self.current = next(self._names)
        self.duration_s = load_scenario(self.current).duration_s
        self._running_since: float | None = None
        self._last_state: str | None = None
        self.runs = 0
        self.recoveries = 0
        """Restarts after a fault by :meth:`recover`."""

    def state(self) -> str:
        """The service's state name (``ServiceState`` names)."""
        raise NotImplementedError

    def command(self, name: str, *args: str) -> str:
        """Send the service command ``name``; "" if accepted, else why not."""
        raise NotImplementedError

    def fresh_vehicle(self, name: str) -> str:
        """A fresh vehicle of scenario ``name``, at rest at its start; "" or why not."""
        raise NotImplementedError

    def fault_line(self, state: str) -> str:
        """The operator's line when the service enters FAULT or ESTOP."""
        raise NotImplementedError

    def poll(self) -> None:
        """Check the run; at the end of its duration move to the next scenario."""
        state, now = self.state(), time.monotonic()
        if state != self._last_state and state in ("FAULT", "ESTOP"):
            self.say(self.fault_line(state))
        self._last_state = state
        if state != "RUNNING":
            self._running_since = None
            return
        if self._running_since is None:
            self._running_since = now
            self.runs += 1
            log.info("run %d: scenario %s", self.runs, self.current)
        if now - self._running_since >= self.duration_s:
            why = self.command("stop")
            if why:
                log.warning("stop refused: %s", why)
                return
            self._switch()

    def recover(self) -> str:
        """After a FAULT or E-stop: RESET, a fresh vehicle, the next scenario, START — what
        the operator does from the page (the demo never does it by itself; ``wecs-soak
        --reset-after-fault`` does). Returns "" if restarted, else why not."""
        why = self.command("reset")
        if why:
            return f"reset refused: {why}"
        self.recoveries += 1
        return self._switch()

    def _switch(self) -> str:
        """From READY: a fresh vehicle of the next scenario, selected and started."""
        name = next(self._names)
        why = self.fresh_vehicle(name)
        if why:
            return why
        why = self.command("scenario", name) or self.command("start")
        self.current, self.duration_s = name, load_scenario(name).duration_s
        self._running_since = None
        if why:
            log.warning("scenario %s not started: %s", name, why)
        else:
            self.say(f"{PROG}: scenario {name} ({self.duration_s:g} s)")
        return why


class ProcessSequencer(ScenarioLoop):
    """The scenario loop of the process demo: the service's state from its zenoh status
    and events, its commands as zenoh queries, the vehicle reset by
    :meth:`DemoProcesses.reset_vehicle`."""

    def __init__(self, system: DemoProcesses, first: str,
                 say: Callable[[str], None] | None = None) -> None:
        """Drive ``system``, starting with scenario ``first`` (already set)."""
        assert system.link is not None
        self.system, self.link = system, system.link
        super().__init__(first, say)

    def state(self) -> str:
        return self.link.state or ""  # "" before its first status

    def command(self, name: str, *args: str) -> str:
        return self.link.command(name, *args)

    def fresh_vehicle(self, name: str) -> str:
        try:
            reset_to = self.system.reset_vehicle()
        except LaunchError as exc:
            return str(exc)
        if Path(reset_to).stem != Path(name).stem:
            log.warning("the vehicle reset to %s, the service runs %s", reset_to, name)
        return ""

    def fault_line(self, state: str) -> str:
        return (f"{PROG}: service {state}: {describe_fault(self.link)}; Reset, then "
                "Start, on the page (token required)")


def describe_fault(link: ServiceLink) -> str:
    """The latest fault event of the service in one line: its cause and, for a timeout,
    whether the service itself was late (a host stall) or kept its slots (the sensor went
    silent: a dead vehicle or its process stalled)."""
    event = next((e for e in reversed(link.events) if e.get("kind") == "fault"
                  and e.get("to")), None)
    faults = "|".join((link.status or {}).get("faults", []))
    if event is None:
        return faults or "no fault bits"
    text = f"{event.get('to')} ({event.get('cause', '')})"
    data = event.get("data") or {}
    if "service_late" in data:
        late_ms = 1e3 * max(data.get("lateness_s", 0.0), data.get("peak_lateness_s", 0.0))
        text += (f": the service itself was {late_ms:.1f} ms late — a host stall, not a "
                 "dead sensor" if data["service_late"] else
                 f": the service kept its slots (late {late_ms:.1f} ms at most) — the "
                 "sensor went silent")
    return text


class StatusMeter:
    """The service's loop rate between two reports, from its status (cycles, service t)."""

    def __init__(self, link: ServiceLink) -> None:
        """Measure the service seen through ``link``."""
        self.link = link
        self._first = self._last = self._point()

    def _point(self) -> tuple[float, int, int, int]:
        s = self.link.status or {}
        return (float(s.get("t", 0.0)), int(s.get("cycles", 0)), int(s.get("late_cycles", 0)),
                int(s.get("overruns", 0)))

    def report(self, final: bool = False) -> str:
        """One line: rate since the last report (not when ``final``), overall rate since
        the start of the meter, late cycles and overruns since then."""
        now = self._point()
        (t0, n0, l0, o0), (t1, n1, _, _) = self._first, self._last
        rate = (now[1] - n1) / max(now[0] - t1, 1e-9)
        overall = (now[1] - n0) / max(now[0] - t0, 1e-9)
        self._last = now
        window = "" if final else f"{rate:6.1f} Hz (since start "
        p99 = (self.link.status or {}).get("cycle_time_us_p99")
        return (f"service loop {window}{overall:6.1f} Hz{'' if final else ')'}: "
                f"{now[1] - n0} cycles, late {now[2] - l0}, overruns {now[3] - o0}"
                + ("" if p99 is None else f", cycle p99 {p99:.0f} µs"))


def rt_priority(args: argparse.Namespace) -> int | None:
    """The SCHED_FIFO priority of the real-time children: ``--rt-priority`` (0: none),
    else :data:`RT_PRIORITY` if this user may set it, else none."""
    if args.rt_priority is not None:
        return args.rt_priority or None
    return RT_PRIORITY if realtime_allowed() else None


def dashboard_args(args: argparse.Namespace) -> list[str]:
    """The ``wecs-dashboard`` flags of the demo's page."""
    return ["--host", args.host, "--port", str(args.port), "--window", str(args.window),
            "--max-points", str(args.max_points), "--exit-with-parent"]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the demo; return the exit status."""
    args = build_parser().parse_args(argv)
    try:  # the level (flag, else $WECS_LOG_LEVEL) goes to the children too
        args.log_level = log_level(args.log_level, "WARNING")
    except LogLevelError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    setup_logging(args.log_level)
    token = args.token or secrets.token_urlsafe(12)
    if args.rt_priority is not None and not 0 <= args.rt_priority <= 99:
        sys.stderr.write(f"{PROG}: error: --rt-priority must be 0..99, got {args.rt_priority}\n")
        return 2
    try:
        system = DemoProcesses(
            token=token, zenoh_listen=args.zenoh_listen, robot_id=args.robot_id,
            controller=args.controller, scenarios=list(_first_round()), can=args.can,
            can_device=args.can_device, service_config=args.service_config,
            record_dir=args.record, log_level=args.log_level, rt_priority=rt_priority(args),
            dashboard_args=dashboard_args(args) if args.dashboard else None, say=_say)
    except (ZenohConfigError, LaunchError, ValueError) as exc:
        sys.stderr.write(f"{PROG}: error: {' '.join(str(exc).split())}\n")
        return 2
    warn_if_exposed_host(args.host)
    stop = threading.Event()
    with handled_signals(sets_event(stop, log)):
        status = 0
        try:
            _say(f"{PROG}: CAN bus: {system.transport.describe()}")
            _say(f"{PROG}: real time: " + (f"SCHED_FIFO {system.rt_priority} (service, vehicle, "
                 "CAN server)" if system.rt_priority else "normal scheduling (no SCHED_FIFO)"))
            system.start()
            assert system.link is not None
            if system.url is not None:
                _say(f"{PROG}: dashboard {system.url}")
            _say(f"{PROG}: zenoh router {args.zenoh_listen} (robot {args.robot_id})")
            _say(f"{PROG}: remote-control token: {token}")
            _say(f"{PROG}: processes: " + ", ".join(
                f"{name} {child.pid}" for name, child in system.children.items()))
            if args.record is not None:
                _say(f"{PROG}: recording to {args.record}")
            _say(f"{PROG}: scenario {FIRST_SCENARIO}; Ctrl-C to stop")
            status = supervise(system, stop, args.duration, args.report_every)
        except LaunchError as exc:
            sys.stderr.write(f"{PROG}: error: {exc}\n")
            status = 1
        finally:
            codes = system.stop()
            bad = {k: v for k, v in codes.items() if v not in (0, None)}
            if bad and status == 0 and not stop.is_set():
                status = 1
            if bad:
                log.info("exit statuses: %s", bad)
    return status


def _first_round() -> list[str]:
    names = scenario_cycle(FIRST_SCENARIO)
    first = [next(names)]
    while (name := next(names)) != first[0]:
        first.append(name)
    return first


def supervise(system: DemoProcesses, stop: threading.Event, duration_s: float | None,
              report_every_s: float) -> int:
    """Run the scenario loop and watch the children until ``stop``, the duration, or a
    child's exit (reported by name and exit status; then 1 s for the service to react and
    status 1). Returns the exit status."""
    assert system.link is not None
    sequencer = ProcessSequencer(system, FIRST_SCENARIO)
    meter = StatusMeter(system.link)
    deadline = None if duration_s is None else time.monotonic() + duration_s
    next_report = time.monotonic() + report_every_s
    status = 0
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        if stop.wait(0.1):
            break
        gone = system.exited()
        if gone:
            for name, code in gone:
                sys.stderr.write(f"{PROG}: {name} exited with status {exit_text(code)}: "
                                 f"{system.children[name].tail(3)}\n")
            time.sleep(1.0)  # let the service's watchdog act, then say what it did
            state = system.link.state
            sys.stderr.write(f"{PROG}: service {state}" + (
                f": {describe_fault(system.link)}" if state in ("FAULT", "ESTOP") else "")
                + "; stopping\n")
            status = 1
            break
        sequencer.poll()
        if time.monotonic() >= next_report:
            next_report += report_every_s
            _say(f"{PROG}: {meter.report()}")
    _say(f"{PROG}: stopping; {meter.report(final=True)}")
    return status


if __name__ == "__main__":
    sys.exit(main())
