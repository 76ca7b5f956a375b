"""``wecs-demo``: the whole system in one command, in real time, with the dashboard.

One process with threads, plus the dashboard as a child process (``docs/dashboard.md``):

- a zenoh **router** session listening on ``--zenoh-listen`` (default
  ``tcp/127.0.0.1:7447``, scouting off): the hub other tools connect to, e.g. a second
  ``wecs-dashboard`` (a client of that endpoint by default);
- the **service** (:class:`~wecs_service.daemon.runtime.ServiceRuntime`, 1 kHz, controller
  ``smc-so``, autostart) and the **vehicle** (:class:`~vehicle_sim.node_runtime.NodeRuntime`)
  on one python-can ``virtual`` bus;
- the service's telemetry publisher and command server, and the simulator's truth
  publisher (:mod:`wecs_service.telemetry`, :mod:`vehicle_sim.truth_publisher`): zenoh
  clients of the router, over loopback TCP like any other process;
- the **dashboard**: ``wecs-dashboard`` in a child process (viser on ``--host``/``--port``,
  default ``http://127.0.0.1:8080``), a zenoh client of the router like any other, so it
  is fed only by zenoh and its work (plots, web server) does not compete with the two
  1 kHz threads for this interpreter's GIL. It exits with the demo.

Remote control is enabled with a token printed once at start (or ``--token``). The demo
runs ``curve``, then loops through the built-in scenarios: when a run has lasted its
scenario's ``duration_s``, the service is stopped, the vehicle reset (a fresh vehicle of
the next scenario at the origin) and the next scenario selected and started. A run that
ends otherwise (operator STOP, E-stop, fault) is left to the operator. Ctrl-C (or
``--duration``) stops everything cleanly, exit status 0; the service's measured loop rate
is printed every ``--report-every`` seconds and at the end.

``--record DIR`` records the service's CAN traffic and telemetry as ``wecs-service
--record`` does (``docs/recording.md``). The page binds to ``127.0.0.1`` and the router to
``tcp/127.0.0.1:7447`` unless ``--host``/``--zenoh-listen`` say otherwise; another address
is logged as a WARNING. :class:`DemoSystem` (everything but the page) is also what
``wecs-soak`` runs.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import NoReturn

import zenoh

from dashboard.cli import add_web_args, install_stop_signals, warn_if_exposed_host
from vehicle_sim.node import VehicleNode
from vehicle_sim.node_runtime import NodeRuntime
from vehicle_sim.truth_publisher import TruthPublisher
from vehicle_sim.vehicle import Vehicle
from wecs_service.daemon.config import FIELD_NAMES, ServiceConfig
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.record import RecordError, Recording
from wecs_service.daemon.runtime import ServiceRuntime
from wecs_service.daemon.virtual_bus import LightVirtualBus
from wecs_service.logsetup import LogLevelError, add_log_level_arg, log_level, setup_logging
from wecs_service.protocol import ServiceState
from wecs_service.scenario import builtin_scenarios, load_scenario
from wecs_service.telemetry.commands import RemotePolicy, wire_service
from wecs_service.telemetry.zconfig import ZenohConfigError, check_endpoint, make_config

PROG = "wecs-demo"
FIRST_SCENARIO = "curve"
DEMO_WATCHDOGS: dict[str, float | int] = {
    "speed_timeout_s": 0.1, "attitude_timeout_s": 0.15, "pressure_timeout_s": 0.3,
    "late_cycles_fault": 100}
"""The demo's sensor watchdogs, s, against the service's 20/50/100 ms on a dedicated
controller, and its late-cycle streak (100 late cycles in a row, ≈ the speed watchdog,
against 20): here the service shares one Python interpreter (GIL) with the simulator and
the publishers, on whatever else the machine runs. ``--strict-watchdogs`` keeps the
service's values. (Settings this version of the service does not have are left out.)"""
DASHBOARD_NICENESS = 5
"""The dashboard child runs this much nicer than the demo (set before it starts threads)."""
log = logging.getLogger("wecs-demo")


def _say(text: str) -> None:
    sys.stdout.write(text + "\n")
    sys.stdout.flush()


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``wecs-demo`` argument parser."""
    p = _Parser(prog=PROG, description="WECS demo: service + simulated vehicle on a virtual "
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
    p.add_argument("--strict-watchdogs", action="store_true",
                   help="keep the service's sensor watchdogs (20/50/100 ms) instead of the "
                   "demo's 100/150/300 ms")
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


class LoopMeter:
    """The service's loop rate between two reports (cycles per second of wall time)."""

    def __init__(self, runtime: ServiceRuntime) -> None:
        """Measure ``runtime``'s control cycles."""
        self.runtime = runtime
        self._t0 = self._t = time.monotonic()
        self._n0 = self._n = runtime.core.cycle_stats.count

    def report(self, final: bool = False) -> str:
        """One line: rate since the last report (not when ``final``), overall rate, late
        cycles, overruns, skipped slots, longest cycle."""
        stats = self.runtime.core.cycle_stats
        now, n = time.monotonic(), stats.count
        rate = (n - self._n) / max(now - self._t, 1e-9)
        overall = (n - self._n0) / max(now - self._t0, 1e-9)
        self._t, self._n = now, n
        window = "" if final else f"{rate:6.1f} Hz (since start "
        return (f"service loop {window}{overall:6.1f} Hz{'' if final else ')'}: {n} cycles, "
                f"late {stats.late}, overruns {stats.overruns}, skipped {stats.skipped}, "
                f"max cycle {stats.max_exec_s * 1e3:.2f} ms")


class Sequencer:
    """Runs the scenarios one after the other (see module docstring)."""

    def __init__(self, runtime: ServiceRuntime, node: VehicleNode, first: str,
                 say: Callable[[str], None] | None = None) -> None:
        """Drive ``runtime`` and ``node``, starting with scenario ``first`` (already set).
        ``say`` gets the lines for the operator (default: stdout)."""
        self.runtime, self.node = runtime, node
        self.say = _say if say is None else say
        self._names = scenario_cycle(first)
        self.current = next(self._names)
        self.duration_s = load_scenario(self.current).duration_s
        self._running_since: float | None = None
        self._last_state: ServiceState | None = None
        self.runs = 0
        self.recoveries = 0
        """Restarts after a fault by :meth:`recover`."""

    def poll(self) -> None:
        """Check the run; at the end of its duration move to the next scenario."""
        core = self.runtime.core
        state = core.state
        now = time.monotonic()
        if state is not self._last_state and state in (ServiceState.FAULT, ServiceState.ESTOP):
            faults = "|".join(f.name or "" for f in type(core.faults) if f and f in core.faults)
            self.say(f"{PROG}: service {state.name} ({faults or 'no fault bits'}): Reset, then "
                 "Start, on the page (token required)"
                 + ("; a watchdog fault here means this machine did not keep real time"
                    if "TIMEOUT" in faults else ""))
        self._last_state = state
        if state is not ServiceState.RUNNING:
            self._running_since = None
            return
        if self._running_since is None:
            self._running_since = now
            self.runs += 1
            log.info("run %d: scenario %s", self.runs, self.current)
        if now - self._running_since >= self.duration_s:
            self._next()

    def _next(self) -> None:
        name = next(self._names)
        stop = self.runtime.submit_command("stop").result(timeout=2.0)
        if stop:
            log.warning("stop refused: %s", stop)
            return
        self._switch(name)

    def recover(self) -> str:
        """After a FAULT or E-stop: RESET, then a fresh vehicle and the next scenario, and
        START — what the operator does from the page (the demo never does it by itself;
        ``wecs-soak --reset-after-fault`` does). Returns "" if restarted, else why not."""
        why = self.runtime.submit_command("reset").result(timeout=2.0)
        if why:
            return f"reset refused: {why}"
        self.recoveries += 1
        return self._switch(next(self._names))

    def _switch(self, name: str) -> str:
        """A fresh vehicle, scenario ``name`` selected and started (from READY)."""
        scenario = load_scenario(name)
        # Reset the vehicle: a fresh one of the next scenario, at rest at the origin. The
        # node's tick thread reads node.vehicle afresh every step; the swap happens while
        # the valves are neutral (READY). Built-in scenarios inject no faults.
        self.node.vehicle = Vehicle(scenario, self.node.vehicle.params)
        why = self.runtime.submit_command("scenario", name).result(timeout=2.0)
        why = why or self.runtime.submit_command("start").result(timeout=2.0)
        self.current, self.duration_s = name, scenario.duration_s
        self._running_since = None
        if why:
            log.warning("scenario %s not started: %s", name, why)
        else:
            self.say(f"{PROG}: scenario {name} ({scenario.duration_s:g} s)")
        return why


class DashboardProcess:
    """``wecs-dashboard`` in a child process, a zenoh client of the demo's router."""

    def __init__(self, args: argparse.Namespace, endpoint: str) -> None:
        """Serve on ``args.host``/``args.port``; connect to ``endpoint``."""
        self.argv = [sys.executable, "-m", "dashboard.cli", "--host", args.host,
                     "--port", str(args.port), "--window", str(args.window),
                     "--max-points", str(args.max_points), "--zenoh-connect", endpoint,
                     "--exit-with-parent", "--log-level", args.log_level or "WARNING"]
        self.proc: subprocess.Popen[str] | None = None
        self.url: str | None = None
        self.lines: list[str] = []
        self._ready = threading.Event()

    def start(self, timeout_s: float = 30.0) -> str:
        """Start it and return the page's URL (as it printed it); raises RuntimeError."""
        self.proc = subprocess.Popen(self.argv, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True, bufsize=1)
        try:  # the page may wait; the 1 kHz threads of this process may not
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, os.getpriority(os.PRIO_PROCESS, 0)
                           + DASHBOARD_NICENESS)
        except OSError:
            pass
        threading.Thread(target=self._read, name="wecs-demo-dashboard-out",
                         daemon=True).start()
        if not self._ready.wait(timeout_s) or self.url is None:
            self.stop()
            raise RuntimeError("the dashboard did not start: " + " | ".join(self.lines[-5:]))
        return self.url

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip()
            self.lines = (self.lines + [line])[-50:]
            if self.url is None and line.startswith("wecs-dashboard: http"):
                self.url = line.split()[1]
                self._ready.set()
            elif "WARNING" in line or "ERROR" in line or "Traceback" in line:
                sys.stderr.write(f"[dashboard] {line}\n")
        self._ready.set()

    def alive(self) -> bool:
        """True while the child runs."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        """SIGINT, then wait (kill after 10 s)."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class DemoSystem:
    """Everything of the demo but the page, in this process (see the module docstring).

    The zenoh router, the service (runtime, telemetry publisher, command server), the
    vehicle (node, runtime, truth publisher) on one virtual bus, and the recording if
    ``record_dir`` is given. Building it opens nothing but the buses and the record files;
    :meth:`start` opens the router and starts the threads, :meth:`stop` ends them all.
    """

    def __init__(self, *, token: str, zenoh_listen: str = "tcp/127.0.0.1:7447",
                 robot_id: str = "wecs-1", controller: str = "smc-so",
                 strict_watchdogs: bool = False, record_dir: str | None = None) -> None:
        """Build the parts. Raises ``ValueError`` (``ZenohConfigError``, ``RecordError``,
        a bad robot id or controller) with one line naming the problem."""
        check_endpoint(zenoh_listen)
        self.zenoh_listen = zenoh_listen
        self.router_conf = make_config([], [zenoh_listen])
        self.client_conf = make_config([zenoh_listen], [])
        channel = f"wecs-demo-{uuid.uuid4().hex[:8]}"
        config = ServiceConfig(interface="virtual", channel=channel, controller=controller,
                               scenario=FIRST_SCENARIO, autostart=True, robot_id=robot_id)
        if not strict_watchdogs:
            config = config.replace(**{k: v for k, v in DEMO_WATCHDOGS.items()
                                       if k in FIELD_NAMES})
        core = ServiceCore(config)
        self.recording = None if record_dir is None else \
            Recording.create(record_dir, robot_id, channel)
        self.router: zenoh.Session | None = None
        self.service_bus = LightVirtualBus(channel=channel)
        self.vehicle_bus = LightVirtualBus(channel=channel)
        writers = [] if self.recording is None else [self.recording.can_writer]
        self.runtime = ServiceRuntime(self.service_bus, core, log_writers=writers)
        self.publisher, self.server = wire_service(self.runtime, self.client_conf,
                                                   RemotePolicy(True, token))
        if self.recording is not None:
            self.recording.attach(self.runtime, self.server)
        self.node = VehicleNode(load_scenario(FIRST_SCENARIO))
        self.truth = TruthPublisher(robot_id, self.client_conf)
        self.node_rt = NodeRuntime(self.node, self.vehicle_bus, on_step=self.truth.on_step)
        self._started = False

    def start(self) -> None:
        """Open the router, start the publishers, the vehicle and the service.

        Raises ``RuntimeError`` if the router cannot listen (nothing is left running).
        """
        try:
            self.router = zenoh.open(self.router_conf)
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
            raise RuntimeError(f"cannot listen on {self.zenoh_listen}: {exc}") from None
        self._started = True
        self.publisher.start()
        self.truth.start()
        if self.recording is not None:
            self.recording.start()
        self.publisher.connected.wait(5.0)
        self.truth.connected.wait(5.0)
        self.node_rt.start()
        self.runtime.start()

    @property
    def error(self) -> BaseException | None:
        """The exception that ended the service's or the vehicle's thread, if any."""
        return self.runtime.error or self.node_rt.error

    def stop(self) -> None:
        """Stop the service (NEUTRAL), the vehicle, the publishers, the router; close the
        record files and the buses. Also when never started (files discarded then)."""
        if self._started:
            self.runtime.stop()
            self.node_rt.join(2.0)
            self.publisher.stop()
            self.truth.stop()
            if self.recording is not None:
                self.recording.stop()
            if self.router is not None:
                self.router.close()
        elif self.recording is not None:
            self.recording.discard()
        self.service_bus.shutdown()
        self.vehicle_bus.shutdown()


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
    try:
        system = DemoSystem(token=token, zenoh_listen=args.zenoh_listen,
                            robot_id=args.robot_id, controller=args.controller,
                            strict_watchdogs=args.strict_watchdogs, record_dir=args.record)
    except (ZenohConfigError, RecordError, ValueError) as exc:
        sys.stderr.write(f"{PROG}: error: {' '.join(str(exc).split())}\n")
        return 2
    warn_if_exposed_host(args.host)
    try:
        system.start()
    except RuntimeError as exc:
        system.stop()
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 1
    stop = threading.Event()
    previous = install_stop_signals(stop)
    runtime = system.runtime
    dashboard = DashboardProcess(args, args.zenoh_listen)
    status = 0
    try:
        url = dashboard.start()
        _say(f"{PROG}: dashboard {url}")
        _say(f"{PROG}: zenoh router {args.zenoh_listen} (robot {args.robot_id})")
        _say(f"{PROG}: remote-control token: {token}")
        if args.record is not None:
            _say(f"{PROG}: recording to {args.record}")
        _say(f"{PROG}: scenario {FIRST_SCENARIO}; Ctrl-C to stop")
        sequencer = Sequencer(runtime, system.node, FIRST_SCENARIO)
        meter = LoopMeter(runtime)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        next_report = time.monotonic() + args.report_every
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            if stop.wait(0.1):
                break  # Ctrl-C (the dashboard child gets it too and exits)
            if system.error is not None:
                sys.stderr.write(f"{PROG}: error: {system.error!r}\n")
                status = 1
                break
            if not dashboard.alive():
                sys.stderr.write(f"{PROG}: error: the dashboard exited: "
                                 + " | ".join(dashboard.lines[-5:]) + "\n")
                status = 1
                break
            sequencer.poll()
            if time.monotonic() >= next_report:
                next_report += args.report_every
                _say(f"{PROG}: {meter.report()}")
        _say(f"{PROG}: stopping; {meter.report(final=True)}")
    except RuntimeError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        status = 1
    finally:
        dashboard.stop()
        system.stop()
        for signum, handler in previous.items():
            signal.signal(signum, handler)  # type: ignore[arg-type]
    return status


if __name__ == "__main__":
    sys.exit(main())
