"""The demo as the machine is built: service, vehicle and dashboard as separate processes.

:class:`DemoProcesses` starts, supervises and stops what ``wecs-demo`` runs
(``docs/dashboard.md``, "What the demo runs"), each child with the entry point and the flags
a user would type:

- the **CAN bus** (:func:`choose_transport`): SocketCAN (``vcan0``) when the kernel has it
  (or when asked: ``can="socketcan"``), else python-can-remote's server
  (``python -m can_remote``) bound to ``127.0.0.1`` on a free port over a python-can
  ``virtual`` channel, which the other processes reach as
  ``--interface remote --channel ws://127.0.0.1:PORT/``;
- ``wecs-service`` (the defaults of its configuration, ``--config FILE`` if given; remote
  control with a token file readable only by this user) and ``wecs-sim`` (SIGUSR1 resets
  its vehicle to the next scenario of ``--reset-cycle``), both zenoh clients of
- the zenoh **router**: a session of this process listening on ``zenoh_listen``
  (multicast scouting and gossip off, an explicit loopback endpoint:
  :mod:`wecs_service.telemetry.zconfig`); there is no ``zenohd`` on PyPI;
- ``wecs-dashboard`` (optional), 5 nicer than the rest.

Supervision: every child runs in a session of its own (Ctrl-C on the terminal reaches only
this process, which stops the children in order), with ``PR_SET_PDEATHSIG`` = SIGTERM, so a
child whose parent dies — even by SIGKILL — is told to stop (each stops cleanly on SIGTERM;
the service sends NEUTRAL first). :meth:`DemoProcesses.exited` names every child that ended
with its exit status. :meth:`DemoProcesses.stop` stops them in the order of the machine:
the service (valves to NEUTRAL), then the vehicle, the dashboard, the CAN server, and
finally closes the router; a child that does not stop in time is killed, and every child's
process group is killed after it, so nothing is left behind.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import zenoh

from wecs_service.telemetry import schema
from wecs_service.telemetry.zconfig import check_endpoint, make_config

log = logging.getLogger("wecs-demo")

CAN_CHOICES: Final = ("auto", "socketcan", "remote")
"""``--can``: SocketCAN if the kernel has the device (auto), else python-can-remote."""
PR_SET_PDEATHSIG: Final = 1
"""``prctl`` option: the signal a child gets when its parent thread dies (Linux)."""
DASHBOARD_NICENESS: Final = 5
"""The dashboard child runs this much nicer than the demo."""
STOP_TIMEOUT_S: Final = 10.0
"""How long a child may take to stop before it is killed, s."""
SERVICE_UP_S: Final = 90.0
"""How long the service may take to publish its first status (imports, numba's cache), s."""


def realtime_allowed() -> bool:
    """True if this process may use ``SCHED_FIFO`` (root or ``CAP_SYS_NICE``): tried on a
    short-lived thread of its own, which then ends."""
    allowed: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            allowed.append(True)
        except (AttributeError, OSError):
            allowed.append(False)

    thread = threading.Thread(target=probe, name="wecs-demo-rt-probe")
    thread.start()
    thread.join()
    return bool(allowed and allowed[0])


def rt_priorities(priority: int) -> dict[str, int]:
    """The SCHED_FIFO priorities of the demo for its ``priority`` (at least 4):

    - ``wecs-service``: its control thread (``--rt-priority``), ``priority``;
    - ``wecs-sim``: its tick thread (``--rt-priority``), one below;
    - ``can-server``: every thread of the CAN server, two below;
    - ``process``: every other thread of the service and the vehicle (telemetry, zenoh,
      a vehicle reset), three below.

    Strictly ordered, because threads of one FIFO priority never preempt each other: the
    vehicle's tick or the server relaying a burst must not hold the CPU the service's
    cycle is due on (on the machine the vehicle is another computer and the bus is
    hardware), and no helper thread (zenoh's runtime, the publishers) may keep a loop
    thread from its CPU. The helpers are real-time all the same, below the loops: a
    helper under normal scheduling that holds the GIL would be preempted by any other
    load on the machine while the loop thread of its process waits for that GIL (a stall
    of the 1 kHz loop by priority inversion)."""
    if priority < 4:
        raise LaunchError(f"rt priority {priority}: at least 4 (three levels below it are "
                          "used too)")
    return {"wecs-service": priority, "wecs-sim": priority - 1, "can-server": priority - 2,
            "process": priority - 3}


class LaunchError(RuntimeError):
    """A child could not be started or did not come up (one line)."""


def _libc_prctl() -> Callable[..., int] | None:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None


_PRCTL = _libc_prctl()  # resolved in the parent: the child only calls it


def _preexec(parent: int, rt_priority: int | None = None) -> Callable[[], None]:
    """A ``preexec_fn``: SIGTERM to the child when ``parent`` (this thread) dies (if it
    already died between fork and here, exit at once); with ``rt_priority``, the child
    under ``SCHED_FIFO`` at that priority, all its threads (``chrt -f N``: inherited
    through exec and by every thread it starts)."""

    def preexec() -> None:
        if _PRCTL is not None:
            _PRCTL(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent:
            os._exit(1)
        if rt_priority is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))

    return preexec


def entry_point(name: str, module: str) -> list[str]:
    """The console script ``name`` next to this interpreter, else ``python -m module``."""
    script = Path(sys.executable).with_name(name)
    return [str(script)] if script.exists() else [sys.executable, "-m", module]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def exit_text(code: int) -> str:
    """``0``, ``1``, ``-9 (SIGKILL)``: an exit status as the demo reports it."""
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"{code} ({signal.Signals(-code).name})"
    return str(code)


def has_netdev(name: str) -> bool:
    """True if the kernel has the network device ``name`` (e.g. ``vcan0``)."""
    return Path("/sys/class/net", name).exists()


@dataclass(frozen=True)
class CanTransport:
    """How the processes share one CAN bus: the python-can flags and, for
    python-can-remote, the server's command line."""

    kind: str
    """``socketcan`` or ``remote``."""
    interface: str
    channel: str
    server_argv: tuple[str, ...] = ()
    port: int = 0

    @property
    def bus_args(self) -> list[str]:
        """``--interface I --channel C`` for ``wecs-service`` and ``wecs-sim``."""
        return ["--interface", self.interface, "--channel", self.channel]

    def describe(self) -> str:
        """One line for the operator."""
        if self.kind == "socketcan":
            return f"SocketCAN {self.channel}"
        return (f"python-can-remote {self.channel} (its server on 127.0.0.1:{self.port}, "
                "a python-can 'virtual' channel; no vcan0 on this machine)")


def choose_transport(can: str = "auto", device: str = "vcan0",
                     port: int | None = None) -> CanTransport:
    """The transport for ``can`` (:data:`CAN_CHOICES`). Raises :class:`LaunchError` when
    ``socketcan`` is asked for and ``device`` does not exist."""
    if can not in CAN_CHOICES:
        raise LaunchError(f"--can {can!r}: choose from {', '.join(CAN_CHOICES)}")
    if can == "socketcan" or (can == "auto" and has_netdev(device)):
        if not has_netdev(device):
            raise LaunchError(f"--can socketcan: no network device {device!r} (create it: "
                              f"ip link add dev {device} type vcan && ip link set up "
                              f"{device})")
        return CanTransport("socketcan", "socketcan", device)
    port = free_port() if port is None else port
    argv = (sys.executable, "-m", "can_remote", "--interface", "virtual", "--channel",
            f"wecs-{uuid.uuid4().hex[:8]}", "--host", "127.0.0.1", "--port", str(port))
    return CanTransport("remote", "remote", f"ws://127.0.0.1:{port}/", argv, port)


class Child:
    """One child process: started in its own session with the parent-death signal, its
    output (stdout and stderr together) read line by line into :attr:`lines`."""

    def __init__(self, name: str, argv: Sequence[str], *, niceness: int = 0,
                 rt_priority: int | None = None,
                 on_line: Callable[[Child, str], None] | None = None) -> None:
        """``name`` is how the demo reports it; ``rt_priority``: the whole child under
        SCHED_FIFO; ``on_line`` sees every output line (from the reader thread)."""
        self.name, self.argv, self.niceness = name, list(argv), niceness
        self.rt_priority = rt_priority
        self.on_line = on_line
        self.proc: subprocess.Popen[str] | None = None
        self.lines: deque[str] = deque(maxlen=200)
        self.reported = False
        self._reader: threading.Thread | None = None

    @property
    def pid(self) -> int | None:
        """The child's process id (None before :meth:`start`)."""
        return None if self.proc is None else self.proc.pid

    def start(self) -> None:
        """Start it (from the thread that will outlive it: the main thread)."""
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        try:
            self.proc = subprocess.Popen(
                self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True, bufsize=1, env=env,
                start_new_session=True,
                preexec_fn=_preexec(os.getpid(), self.rt_priority))
        except OSError as exc:
            raise LaunchError(f"cannot start {self.name}: {exc}") from None
        if self.niceness:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, self.proc.pid,
                               os.getpriority(os.PRIO_PROCESS, 0) + self.niceness)
        self._reader = threading.Thread(target=self._read, name=f"wecs-demo-{self.name}",
                                        daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for raw in self.proc.stdout:
            line = raw.rstrip()
            self.lines.append(line)
            if self.on_line is not None:
                self.on_line(self, line)

    def returncode(self) -> int | None:
        """The exit status, or None while it runs."""
        return None if self.proc is None else self.proc.poll()

    def tail(self, n: int = 5) -> str:
        """The last ``n`` output lines, joined by `` | ``."""
        return " | ".join(list(self.lines)[-n:])

    def send(self, signum: int) -> None:
        """Send ``signum`` if it runs."""
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signum)

    def stop(self, signum: int = signal.SIGTERM, timeout_s: float = STOP_TIMEOUT_S) -> int | None:
        """Send ``signum``, wait ``timeout_s`` (then SIGKILL), kill what is left of its
        process group; return the exit status (None if never started)."""
        if self.proc is None:
            return None
        self.send(signum)
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s: killed", self.name, timeout_s)
            self.proc.kill()
            self.proc.wait()
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # anything it left in its session
        if self._reader is not None:
            self._reader.join(timeout=2.0)
        return self.proc.returncode


class ServiceLink:
    """The service as seen on zenoh from this process: its latest ``status``, its
    ``events`` and operator commands (queries with the token)."""

    def __init__(self, session: zenoh.Session, robot_id: str, token: str) -> None:
        """Subscribe on ``session`` to ``robot_id``'s status and events."""
        from dashboard.zenoh_io import Commander

        self.robot_id, self.token = robot_id, token
        self.status: dict[str, Any] | None = None
        self.state: str | None = None
        self.events: deque[dict[str, Any]] = deque(maxlen=1000)
        self.on_event: Callable[[dict[str, Any]], None] | None = None
        self.status_seen = threading.Event()
        self._lock = threading.Lock()
        self._commander = Commander(session, timeout_s=3.0)
        self._subs = [
            session.declare_subscriber(schema.key(robot_id, "status"), self._on_status),
            session.declare_subscriber(schema.key(robot_id, "events"), self._on_event)]

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.status, self.state = status, status.get("state")
        self.status_seen.set()

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            event = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._lock:
            self.events.append(event)
            if event.get("kind") == "state":
                self.state = event.get("to")
        if self.on_event is not None:
            self.on_event(event)

    def command(self, name: str, value: str | None = None) -> str:
        """Send ``name`` (``start``, ``stop``, ``reset``, ``scenario``, ...); return "" if
        accepted, else why not."""
        result = self._commander.send(self.robot_id, name, self.token, value)
        if result.accepted:
            with self._lock:  # the reply comes after the control thread acted on it
                self.state = {"start": "RUNNING", "stop": "READY"}.get(name, self.state)
        return "" if result.accepted else result.reason

    def wait_state(self, states: Sequence[str], timeout_s: float) -> bool:
        """Wait until the state is one of ``states``; True if it is."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.state in states:
                return True
            time.sleep(0.02)
        return self.state in states

    def close(self) -> None:
        """Undeclare the subscribers."""
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()


class DemoProcesses:
    """Start, supervise and stop the demo's processes (see the module docstring)."""

    def __init__(self, *, token: str, zenoh_listen: str = "tcp/127.0.0.1:7447",
                 robot_id: str = "wecs-1", controller: str = "smc-so",
                 scenarios: Sequence[str] = ("curve", "step"), can: str = "auto",
                 can_device: str = "vcan0", service_config: str | None = None,
                 record_dir: str | None = None, log_level: str = "WARNING",
                 rt_priority: int | None = None,
                 dashboard_args: Sequence[str] | None = None,
                 say: Callable[[str], None] | None = None) -> None:
        """Describe the children; nothing starts yet. ``scenarios``: the first one runs
        first, a vehicle reset moves to the next (cycled). ``dashboard_args``: the
        ``wecs-dashboard`` flags (None: no dashboard). ``rt_priority``: the service, the
        CAN server and the vehicle run under SCHED_FIFO (:func:`rt_priorities`: every
        thread of each as ``chrt -f`` would start it, the loop threads of the service and
        the vehicle higher through their ``--rt-priority``). ``say`` gets the lines for the
        operator. Raises ``ValueError`` (``ZenohConfigError``, :class:`LaunchError`)."""
        check_endpoint(zenoh_listen)
        self.zenoh_listen, self.robot_id, self.token = zenoh_listen, robot_id, token
        self.say = say if say is not None else log.warning
        self.transport = choose_transport(can, can_device)
        self.router_conf = make_config([], [zenoh_listen])
        self._dir = tempfile.mkdtemp(prefix="wecs-demo-")
        token_file = Path(self._dir, "token")
        token_file.touch(mode=0o600)
        token_file.write_text(token + "\n", encoding="utf-8")
        connect = ["--zenoh-connect", zenoh_listen, "--robot-id", robot_id,
                   "--log-level", log_level]
        names = list(scenarios)
        service = [*entry_point("wecs-service", "wecs_service.daemon.cli"),
                   *self.transport.bus_args, "--controller", controller,
                   "--scenario", names[0], "--autostart", "--allow-remote-control",
                   "--remote-token-file", str(token_file), *connect]
        if service_config is not None:
            service += ["--config", service_config]
        if record_dir is not None:
            service += ["--record", record_dir]
        sim = [*entry_point("wecs-sim", "vehicle_sim.node_cli"), *self.transport.bus_args,
               "--scenario", names[0], "--reset-cycle", ",".join(names[1:] + names[:1]),
               *connect]
        prio = {} if rt_priority is None else rt_priorities(rt_priority)
        if prio:
            service += ["--rt-priority", str(prio["wecs-service"])]
            sim += ["--rt-priority", str(prio["wecs-sim"])]
        self.rt_priority = rt_priority
        self._resets: deque[str] = deque()
        self._reset_done = threading.Condition()
        self.children: dict[str, Child] = {}
        if self.transport.server_argv:
            self.children["can-server"] = Child("can-server", self.transport.server_argv,
                                                rt_priority=prio.get("can-server"))
        self.children["wecs-service"] = Child("wecs-service", service, on_line=self._line,
                                              rt_priority=prio.get("process"))
        self.children["wecs-sim"] = Child("wecs-sim", sim, on_line=self._line,
                                          rt_priority=prio.get("process"))
        self.url: str | None = None
        self._url_seen = threading.Event()
        if dashboard_args is not None:
            self.children["wecs-dashboard"] = Child(
                "wecs-dashboard", [*entry_point("wecs-dashboard", "dashboard.cli"),
                                   *dashboard_args, "--zenoh-connect", zenoh_listen,
                                   "--log-level", log_level],
                niceness=DASHBOARD_NICENESS, on_line=self._line)
        self.router: zenoh.Session | None = None
        self.link: ServiceLink | None = None

    # -- output of the children --------------------------------------------------------

    def _line(self, child: Child, line: str) -> None:
        if child.name == "wecs-sim" and line.startswith("wecs-sim: reset: scenario "):
            with self._reset_done:
                self._resets.append(line.rsplit(" ", 1)[1])
                self._reset_done.notify_all()
            return
        if child.name == "wecs-dashboard" and self.url is None \
                and line.startswith("wecs-dashboard: http"):
            self.url = line.split()[1]
            self._url_seen.set()
            return
        # the children log at the demo's --log-level already; the CAN server (not ours)
        # logs its connections at INFO whatever it is told, so only its problems are shown
        if child.name != "can-server" or any(
                word in line for word in ("WARNING", "ERROR", "Traceback", "rror")):
            sys.stderr.write(f"[{child.name}] {line}\n")

    # -- start -------------------------------------------------------------------------

    def start(self, up_timeout_s: float = SERVICE_UP_S) -> None:
        """Open the router, start the dashboard (its start overlaps the rest), the CAN
        server, the service, the vehicle; return when the service is READY or RUNNING and
        the page printed its URL.
        Raises :class:`LaunchError` (then :meth:`stop` cleans up)."""
        try:
            self.router = zenoh.open(self.router_conf)
        except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
            raise LaunchError(f"cannot listen on {self.zenoh_listen}: {exc}") from None
        self.link = ServiceLink(self.router, self.robot_id, self.token)
        dashboard = self.children.get("wecs-dashboard")
        if dashboard is not None:  # it needs nothing but the router: its start overlaps
            dashboard.start()
        server = self.children.get("can-server")
        if server is not None:
            server.start()
            self._wait_port(server, self.transport.port, 20.0)
        service = self.children["wecs-service"]
        service.start()
        self._wait(service, self.link.status_seen.is_set, up_timeout_s, "its first status")
        sim = self.children["wecs-sim"]
        sim.start()
        self._wait(sim, lambda: self.link is not None and self.link.state in
                   ("READY", "RUNNING", "FAULT", "ESTOP"), up_timeout_s,
                   "the service READY on its sensors")
        if dashboard is not None:
            self._wait(dashboard, self._url_seen.is_set, up_timeout_s, "its URL")

    def _wait(self, child: Child, done: Callable[[], bool], timeout_s: float,
              what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not done():
            code = child.returncode()
            if code is not None:
                child.reported = True
                raise LaunchError(f"{child.name} exited with status {exit_text(code)}: "
                                  f"{child.tail()}")
            if time.monotonic() > deadline:
                raise LaunchError(f"{child.name}: no {what} within {timeout_s:g} s: "
                                  f"{child.tail()}")
            time.sleep(0.05)

    def _wait_port(self, child: Child, port: int, timeout_s: float) -> None:
        def listening() -> bool:
            with socket.socket() as s:
                s.settimeout(0.2)
                return s.connect_ex(("127.0.0.1", port)) == 0

        self._wait(child, listening, timeout_s, f"listener on 127.0.0.1:{port}")

    # -- while it runs -----------------------------------------------------------------

    def pid(self, name: str) -> int | None:
        """The process id of child ``name`` (None if not started or unknown)."""
        child = self.children.get(name)
        return None if child is None else child.pid

    def exited(self) -> list[tuple[str, int]]:
        """Children that ended since the last call: (name, exit status), each once."""
        out = []
        for child in self.children.values():
            code = child.returncode()
            if code is not None and not child.reported:
                child.reported = True
                out.append((child.name, code))
        return out

    def reset_vehicle(self, timeout_s: float = 10.0) -> str:
        """A fresh vehicle of the next scenario (SIGUSR1 to ``wecs-sim``); return its
        scenario name once the simulator says it is done. Raises :class:`LaunchError`."""
        sim = self.children["wecs-sim"]
        with self._reset_done:
            self._resets.clear()
            sim.send(signal.SIGUSR1)
            if not self._reset_done.wait_for(lambda: bool(self._resets), timeout_s):
                raise LaunchError(f"wecs-sim did not reset within {timeout_s:g} s")
            return self._resets.popleft()

    # -- stop --------------------------------------------------------------------------

    def stop(self) -> dict[str, int | None]:
        """Stop everything in the machine's order (see the module docstring); return each
        child's exit status. Safe to call more than once, also after a failed start."""
        codes: dict[str, int | None] = {}
        for name, signum in (("wecs-service", signal.SIGTERM), ("wecs-sim", signal.SIGTERM),
                             ("wecs-dashboard", signal.SIGINT),
                             ("can-server", signal.SIGINT)):
            child = self.children.get(name)
            if child is not None:
                codes[name] = child.stop(signum)
        if self.link is not None:
            self.link.close()
            self.link = None
        if self.router is not None:
            with contextlib.suppress(Exception):
                self.router.close()
            self.router = None
        shutil.rmtree(self._dir, ignore_errors=True)
        return codes
