"""``wecs-service`` and ``wecs-sim`` as separate processes on udp_multicast, in a private netns.

DESIGN §3: udp_multicast only inside a network namespace created here, holding nothing but
``lo`` (with multicast on and a route for 224.0.0.0/4), so no packet can leave the machine.
Three processes run in it, each through ``ip netns exec``: the service, the simulated vehicle
and ``crossprocess_sniffer.py``, which timestamps (socket receive time), decodes (cantools +
DBC) and CRC-checks (its own CRC-8) every frame. Then the vehicle is SIGKILLed and the
service must drive the valves to neutral within its speed watchdog plus one cycle of the
last sensor frame, as seen by the sniffer.

The speed watchdog is set to :data:`SPEED_TIMEOUT_S` (50 ms, through ``--config``; the
attitude watchdog to 80 ms to stay above it) instead of the service's default 20 ms: the
virtual machines this runs on stall a process for 21–25 ms every few seconds even when idle
(``time.sleep(0.8 ms)`` overslept by 21–22 ms about once in 1,000–3,000 calls, under
``SCHED_FIFO`` too), so with 20 ms the closed loop faulted — correctly — before the kill in
most runs. The mechanism under test (no valid MotorSpeeds for the watchdog time → NEUTRAL,
FAULT/SPEED_TIMEOUT) is the same; the default 20 ms is checked to the exact cycle in
tests/test_service_core.py. Both processes run with ``--no-telemetry``: this test is about
the bus, and in the namespace no zenoh router can be reached (telemetry's own tests cover an
unreachable router).

Timing tolerance: the neutral command may come up to :data:`JITTER_S` (25 ms) later than
the nominal watchdog + 1 cycle; rates are checked to ±30 %. A run in which a process was
stalled for longer than the watchdog before the kill says nothing about the code and is
repeated, up to :data:`ATTEMPTS` runs; the last run is always checked. About 5 s per run.
The namespace is the ``netns`` fixture of ``tests/conftest.py`` (needs root).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import pytest

from vehicle_sim.params import PlantParams
from wecs_service.daemon.config import ServiceConfig
from wecs_service.protocol import COUNTER_MODULUS, Fault, ServiceState, ValveMode

GROUP = "239.74.163.2"
BIN = Path(sys.executable).parent
SNIFFER = Path(__file__).with_name("crossprocess_sniffer.py")
RUN_S = 2.0
"""How long the closed loop runs before the vehicle is killed, s."""
SPEED_TIMEOUT_S = 0.05
"""The service's speed watchdog in this test, s (see the module docstring)."""
ATTITUDE_TIMEOUT_S = 0.08
"""The attitude watchdog in this test, s: above the speed watchdog by more than the 5 ms
Attitude period, so that after the kill the speed watchdog fires first, as with the
defaults (20 / 50 ms)."""
CONFIG = ServiceConfig().replace(speed_timeout_s=SPEED_TIMEOUT_S,
                                 attitude_timeout_s=ATTITUDE_TIMEOUT_S)
"""The service's configuration in this test (the defaults but these two watchdogs)."""
JITTER_S = 0.025
"""Scheduling-jitter allowance on the neutral command after the kill, s."""
ATTEMPTS = 4
"""Runs tried when the machine stalled the processes before the kill (see the test)."""
RATE_TOL = 0.30
SPEED_REF = 0.2 / PlantParams().track_per_motor  # motor speed of 0.2 m/s, rad/s (≈ 3.57)


def _spawn(ns: str, argv: list[str], log: Path, *, pipe: bool = False,
           ) -> subprocess.Popen[str]:
    log.parent.mkdir(parents=True, exist_ok=True)
    # ``ip netns exec`` execs the command: the Popen pid is the program itself.
    with log.open("w") as err:
        return subprocess.Popen(["ip", "netns", "exec", ns, *argv],
                                stdout=subprocess.PIPE if pipe else subprocess.DEVNULL,
                                stderr=err, text=True)


def _stop(proc: subprocess.Popen[str], sig: int = signal.SIGTERM) -> None:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _rate(frames: list[dict[str, Any]], t0: float, t1: float) -> float:
    return sum(1 for f in frames if t0 <= f["t"] < t1) / (t1 - t0)


def _run_once(netns: str, tmp_path: Path) -> list[dict[str, Any]]:
    """Sniffer, service, sim; the sim is SIGKILLed after RUN_S; returns the recording."""
    out = tmp_path / "frames.jsonl"
    procs: list[subprocess.Popen[str]] = []
    try:
        sniffer = _spawn(netns, [sys.executable, str(SNIFFER), "--channel", GROUP, "--out",
                                 str(out), "--max-duration", "15"], tmp_path / "sniffer.log",
                         pipe=True)
        procs.append(sniffer)
        assert sniffer.stdout is not None and sniffer.stdout.readline().strip() == "ready"
        bus = ["--interface", "udp_multicast", "--channel", GROUP]
        config = tmp_path / "service.toml"
        config.write_text(f"speed_timeout_s = {SPEED_TIMEOUT_S}\n"
                          f"attitude_timeout_s = {ATTITUDE_TIMEOUT_S}\n")
        service = _spawn(netns, [str(BIN / "wecs-service"), *bus, "--controller", "smc-so",
                                 "--scenario", "step", "--autostart", "--no-telemetry",
                                 "--config", str(config)], tmp_path / "service.log")
        procs.append(service)
        # let the service come up first (it idles in INIT without sensors); wait for its
        # log line, however long the imports take on a loaded machine
        _wait_for_log(tmp_path / "service.log", "service running on", service)
        sim = _spawn(netns, [str(BIN / "wecs-sim"), *bus, "--scenario", "step",
                             "--no-telemetry"], tmp_path / "sim.log")
        procs.append(sim)
        _wait_for_log(tmp_path / "sim.log", " scenario ", sim)
        time.sleep(RUN_S)
        assert sim.poll() is None and service.poll() is None, (tmp_path / "sim.log").read_text()
        sim.send_signal(signal.SIGKILL)
        sim.wait(timeout=5)
        time.sleep(0.5)
        _stop(service)
        assert service.returncode == 0, (tmp_path / "service.log").read_text()[-2000:]
        _stop(sniffer)
    finally:
        for proc in procs:
            _stop(proc, signal.SIGKILL)
    return [json.loads(line) for line in out.read_text().splitlines()]


def _wait_for_log(path: Path, text: str, proc: subprocess.Popen[str],
                  timeout_s: float = 60.0) -> None:
    """Block until ``text`` appears in the process's log file (it is up), or fail."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors="replace"):
            return
        assert proc.poll() is None, path.read_text(errors="replace")[-2000:]
        time.sleep(0.05)
    raise AssertionError(f"{path.name}: no {text!r} within {timeout_s} s")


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
    return None


def test_service_and_sim_processes_on_udp_multicast(netns: str, tmp_path: Path) -> None:
    """The closed loop across processes, then the kill (see the module docstring).

    A run in which the machine (not the code) stalled a process for longer than the speed
    watchdog before the kill is repeated (up to ATTEMPTS runs); the last run is checked
    whatever happened.
    """
    for attempt in range(ATTEMPTS):
        records = _run_once(netns, tmp_path / f"run{attempt}")
        why = stall_before_kill(records)
        if why is None:
            break
        warnings.warn(f"attempt {attempt + 1}: {why}", stacklevel=1)
    check_recording(records)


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

    # E2E: every CRC valid; counters +1 mod 15 (a lost UDP datagram may break one step)
    for name, frames in by.items():
        if name == "ServiceStatus":
            continue
        assert all(f["crc_ok"] for f in frames), name
        counters = [f["counter"] for f in frames]
        steps = [(b - a) % COUNTER_MODULUS for a, b in zip(counters, counters[1:], strict=False)]
        assert sum(s != 1 for s in steps) <= max(1, len(steps) // 1000), (name, steps[:50])

    # rates in the steady part of the run
    w0, w1 = t_first + 0.5, t_last - 0.1
    rates = {}
    for name, hz in (("MotorSpeeds", 1000), ("Attitude", 200), ("LoadPressures", 100),
                     ("ValveCommand", 1000), ("ServiceStatus", 10)):
        rates[name] = rate = _rate(by[name], w0, w1)
        assert abs(rate - hz) <= RATE_TOL * hz, f"{name}: {rate:.1f} Hz, expected {hz}; " \
            + _summary(by)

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

    # the vehicle died at t_last: neutral within the watchdog + one cycle (+ jitter)
    config = CONFIG
    nominal = config.speed_timeout_s + config.cycle_period_s
    after = [v for v in by["ValveCommand"] if v["t"] > t_last]
    neutral = next(v for v in after if v["signals"]["LeftSpool"] == 0.0
                   and v["signals"]["RightSpool"] == 0.0)
    delay = neutral["t"] - t_last
    assert config.speed_timeout_s - 2e-3 <= delay <= nominal + JITTER_S, f"{delay * 1e3:.1f} ms"
    print(f"rates {', '.join(f'{k} {v:.1f} Hz' for k, v in rates.items())}; "
          f"neutral {delay * 1e3:.1f} ms after the last sensor frame")
    assert neutral["signals"]["Mode"] == ValveMode.NEUTRAL
    assert all(v["signals"]["LeftSpool"] == v["signals"]["RightSpool"] == 0.0
               for v in after if v["t"] >= neutral["t"])
    fault = next(s for s in by["ServiceStatus"] if s["t"] > t_last
                 and s["signals"]["State"] == ServiceState.FAULT)
    assert fault["signals"]["Faults"] & Fault.SPEED_TIMEOUT
    assert fault["t"] - t_last <= nominal + config.status_period_s + JITTER_S


def _synthetic(neutral_after_s: float, crc_ok: bool = True) -> list[dict[str, Any]]:
    """A recording as the sniffer would write it: vehicle dies at 5.0 s."""
    records: list[dict[str, Any]] = []
    t_kill = 5.0
    counters: dict[str, int] = {}

    def add(t: float, name: str, signals: dict[str, float], protected: bool = True) -> None:
        r: dict[str, Any] = {"t": 100.0 + t, "id": 0, "name": name, "signals": signals}
        if protected:
            r["crc_ok"] = crc_ok
            r["counter"] = counters.get(name, 0)
            counters[name] = (r["counter"] + 1) % COUNTER_MODULUS
        records.append(r)

    for k in range(5300):
        t = k * 1e-3
        if t <= t_kill:
            w = 0.0 if t < 0.5 else SPEED_REF
            add(t, "MotorSpeeds", {"LeftSpeed": w, "RightSpeed": w})
            if k % 5 == 0:
                add(t, "Attitude", {"Heading": 0.0, "YawRate": 0.0, "Pitch": 0.0, "Roll": 0.0})
            if k % 10 == 0:
                add(t, "LoadPressures", {"LeftPressure": 1.0, "RightPressure": 1.0})
        faulted = t > t_kill + neutral_after_s
        spool = 0.0 if faulted else 0.6
        add(t + 2e-4, "ValveCommand", {"Mode": 0 if faulted else 1, "LeftSpool": spool,
                                       "RightSpool": spool})
        if k % 100 == 0:
            add(t + 3e-4, "ServiceStatus", {"State": 3 if faulted else 2, "Controller": 3,
                                            "Faults": 1 if faulted else 0}, protected=False)
    return records


def test_recording_checks_pass_and_can_fail() -> None:
    """The assertions of the cross-process test accept a good recording and reject bad ones
    (so the real test can fail): a late neutral command, a bad CRC."""
    check_recording(_synthetic(0.051))
    with pytest.raises(AssertionError, match="ms"):
        check_recording(_synthetic(0.090))
    with pytest.raises(AssertionError, match="ms"):
        check_recording(_synthetic(0.030))  # sooner than the watchdog: not the watchdog
    with pytest.raises(AssertionError):
        check_recording(_synthetic(0.051, crc_ok=False))
