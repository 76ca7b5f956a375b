"""The in-process demo: the service and the simulated vehicle as threads of one process
on one virtual bus (:class:`DemoSystem`, the earlier ``wecs-demo``), its scenario loop
(:class:`Sequencer`, as :mod:`dashboard.demo` runs it over zenoh), its loop meter and the
dashboard as a child process. Kept as the baseline of ``wecs-soak --in-process``
(``docs/soak.md``) and for in-process tests; ``wecs-demo`` itself runs separate processes
(:mod:`dashboard.demo`).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable

import zenoh

from dashboard.demo import FIRST_SCENARIO, PROG, ScenarioLoop
from vehicle_sim.node import VehicleNode
from vehicle_sim.node_runtime import NodeRuntime
from vehicle_sim.truth_publisher import TruthPublisher
from vehicle_sim.vehicle import Vehicle
from wecs_service.daemon.config import FIELD_NAMES, ServiceConfig
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.record import Recording
from wecs_service.daemon.runtime import ServiceRuntime
from wecs_service.daemon.virtual_bus import LightVirtualBus
from wecs_service.scenario import load_scenario
from wecs_service.telemetry.commands import RemotePolicy, wire_service
from wecs_service.telemetry.zconfig import check_endpoint, make_config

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


class Sequencer(ScenarioLoop):
    """The scenario loop (:class:`dashboard.demo.ScenarioLoop`) of the in-process demo: the
    service's runtime and the vehicle node in this process."""

    def __init__(self, runtime: ServiceRuntime, node: VehicleNode, first: str,
                 say: Callable[[str], None] | None = None) -> None:
        """Drive ``runtime`` and ``node``, starting with scenario ``first`` (already set)."""
        self.runtime, self.node = runtime, node
        super().__init__(first, say)

    def state(self) -> str:
        return self.runtime.core.state.name

    def command(self, name: str, *args: str) -> str:
        return self.runtime.submit_command(name, *args).result(timeout=2.0)

    def fresh_vehicle(self, name: str) -> str:
        # a fresh vehicle of the next scenario, at rest at its start: the node's tick
        # thread reads node.vehicle afresh every step; the swap happens while the valves
        # are neutral (READY). Built-in scenarios inject no faults.
        self.node.vehicle = Vehicle(load_scenario(name), self.node.vehicle.params)
        return ""

    def fault_line(self, state: str) -> str:
        core = self.runtime.core
        faults = "|".join(f.name or "" for f in type(core.faults) if f and f in core.faults)
        return (f"{PROG}: service {state} ({faults or 'no fault bits'}): Reset, then "
                "Start, on the page (token required)"
                + ("; a watchdog fault here means this machine did not keep real time"
                   if "TIMEOUT" in faults else ""))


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
