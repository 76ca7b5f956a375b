"""``wecs-demo``'s processes on one real bus: the closed loop, a killed vehicle, no orphans.

What is tested is what the demo runs: ``wecs-demo --no-dashboard`` (the launcher of
:mod:`dashboard.launcher`: the CAN bus — SocketCAN ``vcan0`` if the kernel has it, else
python-can-remote's server on 127.0.0.1 —, ``wecs-service``, ``wecs-sim``, zenoh on a free
loopback port), plus a third process on the same bus, ``crossprocess_sniffer.py``, which
timestamps, decodes (cantools + DBC) and CRC-checks (AUTOSAR E2E Profile 1) every frame.
Then the vehicle process is SIGKILLed: the service must drive the valves to neutral within
its speed watchdog plus one cycle of the last sensor frame, as seen on the bus, and go to
FAULT/SPEED_TIMEOUT; the demo must report the dead child by name with its exit status,
exit 1, and leave no process behind.

Nothing here depends on the host keeping time. The machines this runs on stall processes
for 20–25 ms about once in a thousand sleeps, and CI's, when loaded, for 85–165 ms and
runs the 1 kHz loop at 550–720 Hz (measured on its runs: the service's and the vehicle's
CPU-bound threads share 2 cores with the CAN server). So:

- the service runs with the watchdogs of ``tests/vm_watchdogs.toml`` (the file gives their
  derivation), not the 20 ms default, so that a stall of the host is not a sensor loss;
- the watchdog's promptness is checked in the service's own schedule, which a slow host
  cannot stretch: after the last sensor frame the service sends at most
  ⌈watchdog / cycle⌉ + 2 ACTIVE commands (one per cycle, the last cycle inside the
  watchdog, one in flight), then NEUTRAL; on the bus's clock the neutral comes no sooner
  than the watchdog (so it is the watchdog) and no later than the watchdog + one cycle +
  :data:`HOST_ALLOWANCE_S`;
- a rate is checked from above at its nominal value (a slow host cannot make frames
  faster than their schedule), from below only to :data:`RATE_FLOOR` of it (the stream is
  periodic at its configured rate, not event-driven); the sensor groups' rates are checked
  against each other (one tick loop sends them: a slow host drops whole ticks);
- a run in which a stream stalled for longer than the watchdog before the kill (so the
  service faulted, correctly, before it) says nothing about the code and is repeated, up
  to :data:`ATTEMPTS` runs; the last run is always checked.

The rate and latency figures of a host that keeps time are measured by ``wecs-soak`` and
``wecs-bench`` (docs/soak.md), not asserted here.

The other tests: Ctrl-C stops every child in order (exit 0, every pid gone), and a demo
killed with SIGKILL leaves no child either (each gets SIGTERM from the kernel through
``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import pytest

from dashboard.launcher import free_port
from vehicle_sim.params import PlantParams
from wecs_service.daemon.config import load_config
from wecs_service.protocol import COUNTER_MODULUS, Fault, ServiceState, ValveMode

BIN = Path(sys.executable).parent
SNIFFER = Path(__file__).with_name("crossprocess_sniffer.py")
RUN_S = 3.0
"""How long the closed loop runs before the vehicle is killed, s."""
WATCHDOGS = Path(__file__).with_name("vm_watchdogs.toml")
CONFIG = load_config(config_file=WATCHDOGS, env={})
"""The service's configuration in this test: its defaults with the watchdogs of
``vm_watchdogs.toml``, as the demo runs it with ``--service-config`` that file."""
HOST_ALLOWANCE_S = 0.2
"""How much later than watchdog + one cycle the neutral command may be seen on the bus's
clock, s: the longest stall measured on CI (165 ms) and a margin. The tight bound is the
count of commands (see the module docstring)."""
IN_FLIGHT = 2
"""ACTIVE commands after the last sensor frame beyond ⌈watchdog / cycle⌉: the cycle that
read the frame and one whose command was on its way when the frame reached the bus."""
ATTEMPTS = 4
"""Runs tried when the machine stalled the processes before the kill (see the test)."""
RATE_CEIL = 1.05
"""A stream's rate over its nominal at most (frames are sent by a schedule; a late one is
caught up, never doubled)."""
RATE_FLOOR = 0.25
"""A stream's rate over its nominal at least (see the module docstring)."""
GROUP_TOL = 0.1
"""Relative tolerance on the ratio of two sensor groups' rates."""
SPEED_REF = 0.2 / PlantParams().track_per_motor  # motor speed of 0.2 m/s, rad/s (≈ 3.57)
STARTUP_S = 120.0
"""How long the demo may take to come up on a loaded machine (imports, numba's cache), s."""


class Demo:
    """``wecs-demo`` in a subprocess, its output (stdout and stderr) read line by line."""

    def __init__(self, *extra: str) -> None:
        script = BIN / "wecs-demo"
        argv = [str(script)] if script.exists() else [sys.executable, "-m", "dashboard.demo"]
        self.proc = subprocess.Popen(
            [*argv, "--no-dashboard", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}",
             "--duration", "90", "--report-every", "1000", "--service-config", str(WATCHDOGS),
             *extra],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip())
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, pattern: str, timeout_s: float = STARTUP_S) -> re.Match[str]:
        """The first output line matching ``pattern`` (waits for it), or fail."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines:
                    if (m := regex.search(line)) is not None:
                        return m
                if self.proc.poll() is not None and not self._cond.wait(0.5):
                    break
                if time.monotonic() > deadline:
                    break
                self._cond.wait(0.1)
        raise AssertionError(f"no {pattern!r} from wecs-demo:\n" + "\n".join(self.lines[-30:]))

    def bus(self) -> tuple[str, str]:
        """(interface, channel) of the demo's CAN bus, as it printed it."""
        m = self.wait_line(r"CAN bus: (SocketCAN|python-can-remote) (\S+)")
        return ("socketcan" if m.group(1) == "SocketCAN" else "remote"), m.group(2)

    def pids(self) -> dict[str, int]:
        """The children's process ids, as it printed them."""
        m = self.wait_line(r"processes: (.*)$")
        return {name: int(pid) for name, pid in
                (item.rsplit(" ", 1) for item in m.group(1).split(", "))}

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0) -> int:
        """Send ``sig`` if it runs; wait; return the exit status (killed after timeout)."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError("wecs-demo did not stop:\n"
                                 + "\n".join(self.lines[-30:])) from None

    def text(self) -> str:
        """Everything it printed."""
        with self._cond:
            return "\n".join(self.lines)


def _rate(frames: list[dict[str, Any]], t0: float, t1: float) -> float:
    return sum(1 for f in frames if t0 <= f["t"] < t1) / (t1 - t0)


def alive(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"


def wait_gone(pids: list[int], timeout_s: float = 15.0) -> list[int]:
    """Wait until none of ``pids`` is alive; return those still alive after the timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        left = [p for p in pids if alive(p)]
        if not left:
            return []
        time.sleep(0.1)
    return [p for p in pids if alive(p)]


def _sniffer(interface: str, channel: str, out: Path, log: Path) -> subprocess.Popen[str]:
    """The sniffer on the demo's bus, once its CAN server accepts it (retried)."""
    deadline = time.monotonic() + STARTUP_S
    while True:
        with log.open("w") as err:
            proc = subprocess.Popen([sys.executable, str(SNIFFER), "--interface", interface,
                                     "--channel", channel, "--out", str(out),
                                     "--max-duration", "60"],
                                    stdout=subprocess.PIPE, stderr=err, text=True)
        assert proc.stdout is not None
        if proc.stdout.readline().strip() == "ready":
            return proc
        proc.wait(timeout=10)
        if time.monotonic() > deadline:
            raise AssertionError("the sniffer could not open the bus: " + log.read_text())
        time.sleep(0.05)


def _run_once(tmp_path: Path) -> tuple[list[dict[str, Any]], Demo, int, dict[str, int]]:
    """The demo and the sniffer; the vehicle is SIGKILLed RUN_S after the closed loop
    started; returns the recording, the demo (exited), its exit status and its children."""
    tmp_path.mkdir(parents=True, exist_ok=True)
    out = tmp_path / "frames.jsonl"
    demo = Demo()
    sniffer = None
    try:
        interface, channel = demo.bus()
        sniffer = _sniffer(interface, channel, out, tmp_path / "sniffer.log")
        pids = demo.pids()
        demo.wait_line(r"scenario curve; Ctrl-C to stop")
        time.sleep(RUN_S)
        assert demo.proc.poll() is None, demo.text()
        os.kill(pids["wecs-sim"], signal.SIGKILL)
        code = demo.proc.wait(timeout=30)  # it reports the child and stops by itself
    finally:
        demo.stop(signal.SIGKILL)
        if sniffer is not None:
            sniffer.send_signal(signal.SIGTERM)
            sniffer.wait(timeout=30)
    return [json.loads(line) for line in out.read_text().splitlines()], demo, code, pids


def stall_before_kill(records: list[dict[str, Any]]) -> str | None:
    """Why the run says nothing about the code: a process of the closed loop was not
    scheduled for longer than the service's speed watchdog before the kill (a machine
    overloaded by other work), or None."""
    limit = CONFIG.speed_timeout_s
    sensors = [r["t"] for r in records if r.get("name") == "MotorSpeeds"]
    if len(sensors) < 2:
        return None
    for name in ("MotorSpeeds", "ValveCommand"):
        t = [r["t"] for r in records if r.get("name") == name and r["t"] <= sensors[-1]]
        gap = max((b - a for a, b in zip(t, t[1:], strict=False)), default=0.0)
        if gap > limit:
            return f"{name} stream stalled for {gap * 1e3:.0f} ms before the kill"
    early = [r for r in records if r.get("name") == "ServiceStatus" and r["t"] <= sensors[-1]
             and r["signals"]["State"] == ServiceState.FAULT]
    if early:
        return f"the service was in FAULT {sensors[-1] - early[0]['t']:.2f} s before the kill"
    return None


def test_demo_processes_closed_loop_and_killed_vehicle(tmp_path: Path) -> None:
    """The closed loop across processes, then the kill (see the module docstring).

    A run in which the machine (not the code) stalled a process for longer than the speed
    watchdog before the kill is repeated (up to ATTEMPTS runs); the last run is checked
    whatever happened.
    """
    for attempt in range(ATTEMPTS):
        records, demo, code, pids = _run_once(tmp_path / f"run{attempt}")
        why = stall_before_kill(records)
        if why is None:
            break
        warnings.warn(f"attempt {attempt + 1}: {why}", stacklevel=1)
    check_recording(records)
    text = demo.text()
    assert code == 1, text
    assert "wecs-sim exited with status -9 (SIGKILL)" in text, text
    assert re.search(r"service FAULT: SPEED_TIMEOUT", text), text
    assert wait_gone(list(pids.values())) == [], (pids, text)


def test_ctrl_c_stops_every_child_in_order_and_exits_0() -> None:
    """SIGINT: exit 0, every child gone; the service stopped before the vehicle (the
    service's NEUTRAL on stop is checked by tests/test_service_bus.py)."""
    demo = Demo()
    pids = demo.pids()
    demo.wait_line(r"scenario curve; Ctrl-C to stop")
    assert all(alive(p) for p in pids.values()), pids
    assert demo.stop(signal.SIGINT) == 0, demo.text()
    assert wait_gone(list(pids.values()), 1.0) == [], (pids, demo.text())
    assert "exited with status" not in demo.text(), demo.text()


def test_killed_demo_leaves_no_orphan() -> None:
    """SIGKILL to the demo itself (no chance to clean up): the kernel's parent-death
    signal stops every child all the same."""
    demo = Demo()
    pids = demo.pids()
    demo.wait_line(r"scenario curve; Ctrl-C to stop")
    demo.stop(signal.SIGKILL)
    assert wait_gone(list(pids.values())) == [], pids


def _summary(by: dict[str, list[dict[str, Any]]]) -> str:
    """Largest gap per message and the service's state sequence, for failure messages."""
    gaps = {name: max((b["t"] - a["t"] for a, b in zip(f, f[1:], strict=False)), default=0.0)
            for name, f in by.items()}
    states: list[tuple[float, int, int]] = []
    for status in by.get("ServiceStatus", []):
        sig = status["signals"]
        if not states or states[-1][1:] != (sig["State"], sig["Faults"]):
            states.append((round(status["t"] - by["ServiceStatus"][0]["t"], 3), sig["State"],
                           sig["Faults"]))
    return (f"max gaps (ms): { {k: round(v * 1e3, 1) for k, v in gaps.items()} }; "
            f"(t, State, Faults): {states}")


def check_recording(records: list[dict[str, Any]]) -> None:
    """The assertions on what the sniffer saw (see the module docstring)."""
    assert not [r for r in records if "error" in r]
    by: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by.setdefault(r["name"], []).append(r)
    sensors = [r for r in records if r["name"] in ("MotorSpeeds", "Attitude", "LoadPressures")]
    assert sensors, "no sensor frame from wecs-sim"
    t_first, t_last = sensors[0]["t"], sensors[-1]["t"]
    assert t_last - t_first > RUN_S - 1.0

    # E2E: every CRC valid; counters +1 mod 15 (Profile 1; a lost frame may break one step)
    for name, frames in by.items():
        if name == "ServiceStatus":
            continue
        assert all(f["crc_ok"] for f in frames), name
        counters = [f["counter"] for f in frames]
        steps = [(b - a) % COUNTER_MODULUS for a, b in zip(counters, counters[1:], strict=False)]
        assert sum(s != 1 for s in steps) <= max(1, len(steps) // 1000), (name, steps[:50])

    # rates in the steady part of the run (see the module docstring)
    w0, w1 = t_first + 0.5, t_last - 0.1
    rates = {}
    nominal_hz = {"MotorSpeeds": 1000, "Attitude": 200, "LoadPressures": 100,
                  "ValveCommand": 1000, "ServiceStatus": 10}
    for name, hz in nominal_hz.items():
        rates[name] = rate = _rate(by[name], w0, w1)
        assert RATE_FLOOR * hz <= rate <= RATE_CEIL * hz + 2 / (w1 - w0), \
            f"{name}: {rate:.1f} Hz, expected {hz}; " + _summary(by)
    for name in ("Attitude", "LoadPressures"):
        ratio = rates[name] / rates["MotorSpeeds"]
        expected = nominal_hz[name] / nominal_hz["MotorSpeeds"]
        assert abs(ratio - expected) <= GROUP_TOL * expected, (name, ratio, expected)

    # closed loop: RUNNING, ACTIVE valve commands, speeds from 0 to the reference
    assert any(s["signals"]["State"] == ServiceState.RUNNING for s in by["ServiceStatus"])
    active = [v for v in by["ValveCommand"] if t_last - 1.0 <= v["t"] <= t_last - 0.005]
    assert active and all(v["signals"]["Mode"] == ValveMode.ACTIVE for v in active), \
        _summary(by)
    speeds = by["MotorSpeeds"]
    early = [s for s in speeds if s["t"] < t_first + 0.3]
    late = [s for s in speeds if s["t"] >= t_last - 1.0]
    assert all(abs(s["signals"]["LeftSpeed"]) < 0.5 for s in early)
    for side in ("LeftSpeed", "RightSpeed"):
        mean = sum(s["signals"][side] for s in late) / len(late)
        assert abs(mean - SPEED_REF) < 0.15 * SPEED_REF, (side, mean, SPEED_REF)

    # the vehicle died at t_last: neutral within the watchdog + one cycle, counted in the
    # service's cycles (the records are in the order the bus carried them) and, loosely, on
    # the bus's clock (see the module docstring)
    config = CONFIG
    nominal = config.speed_timeout_s + config.cycle_period_s
    last_sensor = max(i for i, r in enumerate(records) if r is sensors[-1])
    after = [r for r in records[last_sensor + 1:] if r["name"] == "ValveCommand"]
    neutral_at = next(i for i, v in enumerate(after) if v["signals"]["LeftSpool"] == 0.0
                      and v["signals"]["RightSpool"] == 0.0)
    neutral = after[neutral_at]
    max_active = math.ceil(config.speed_timeout_s / config.cycle_period_s - 1e-9) + IN_FLIGHT
    assert neutral_at <= max_active, \
        f"{neutral_at} ACTIVE commands after the last sensor frame (≤ {max_active})"
    delay = neutral["t"] - t_last
    assert config.speed_timeout_s - 2e-3 <= delay <= nominal + HOST_ALLOWANCE_S, \
        f"{delay * 1e3:.1f} ms"
    print(f"rates {', '.join(f'{k} {v:.1f} Hz' for k, v in rates.items())}; neutral "
          f"{delay * 1e3:.1f} ms and {neutral_at} commands after the last sensor frame")
    assert neutral["signals"]["Mode"] == ValveMode.NEUTRAL
    assert all(v["signals"]["LeftSpool"] == v["signals"]["RightSpool"] == 0.0
               for v in after if v["t"] >= neutral["t"])
    fault = next(s for s in by["ServiceStatus"] if s["t"] > t_last
                 and s["signals"]["State"] == ServiceState.FAULT)
    assert fault["signals"]["Faults"] & Fault.SPEED_TIMEOUT
    assert fault["t"] - t_last <= nominal + config.status_period_s + HOST_ALLOWANCE_S


def _synthetic(neutral_after_s: float, crc_ok: bool = True,
               silent_s: float = 0.0) -> list[dict[str, Any]]:
    """A recording as the sniffer would write it: the vehicle dies at 5.0 s; the service
    sends one command per 1 ms cycle, NEUTRAL from ``neutral_after_s`` after the last sensor
    frame, and none in the ``silent_s`` before (a service that stopped cycling)."""
    records: list[dict[str, Any]] = []
    t_kill = 5.0
    t_neutral = t_kill + neutral_after_s
    counters: dict[str, int] = {}

    def add(t: float, name: str, signals: dict[str, float], protected: bool = True) -> None:
        r: dict[str, Any] = {"t": 100.0 + t, "id": 0, "name": name, "signals": signals}
        if protected:
            r["crc_ok"] = crc_ok
            r["counter"] = counters.get(name, 0)
            counters[name] = (r["counter"] + 1) % COUNTER_MODULUS
        records.append(r)

    for k in range(round((t_neutral + 0.4) / 1e-3)):
        t = k * 1e-3
        if t <= t_kill:
            w = 0.0 if t < 0.5 else SPEED_REF
            add(t, "MotorSpeeds", {"LeftSpeed": w, "RightSpeed": w})
            if k % 5 == 0:
                add(t, "Attitude", {"Heading": 0.0, "YawRate": 0.0, "Pitch": 0.0, "Roll": 0.0})
            if k % 10 == 0:
                add(t, "LoadPressures", {"LeftPressure": 1.0, "RightPressure": 1.0})
        faulted = t > t_neutral - 1e-9
        spool = 0.0 if faulted else 0.6
        if not t_neutral - silent_s < t < t_neutral - 1e-9:
            add(t + 2e-4, "ValveCommand", {"Mode": 0 if faulted else 1, "LeftSpool": spool,
                                           "RightSpool": spool})
        if k % 100 == 0:
            add(t + 3e-4, "ServiceStatus", {"State": 3 if faulted else 2, "Controller": 3,
                                            "Faults": 1 if faulted else 0}, protected=False)
    return records


def test_recording_checks_pass_and_can_fail() -> None:
    """The assertions of the cross-process test accept a good recording and reject bad ones
    (so the real test can fail): a neutral command after more cycles than the watchdog
    allows, one sooner than the watchdog, one in time by count but far too late on the
    clock (the service stopped cycling), a bad CRC."""
    timeout, period = CONFIG.speed_timeout_s, CONFIG.cycle_period_s
    check_recording(_synthetic(timeout + period))
    with pytest.raises(AssertionError, match="ACTIVE commands"):
        check_recording(_synthetic(timeout + 10 * period))
    with pytest.raises(AssertionError, match="ms"):
        check_recording(_synthetic(timeout - 10 * period))  # sooner: not the watchdog
    with pytest.raises(AssertionError, match="ms"):
        check_recording(_synthetic(timeout + period + HOST_ALLOWANCE_S + 0.05,
                                   silent_s=HOST_ALLOWANCE_S + 0.05))
    with pytest.raises(AssertionError):
        check_recording(_synthetic(timeout + period, crc_ok=False))
