"""``wecs-service --record DIR``: the CAN and telemetry records survive SIGKILL (issue 5).

The service and ``wecs-sim`` run as separate processes on python-can's ``udp_multicast``
bus inside a private network namespace holding nothing but ``lo`` (the pattern of
``tests/test_crossprocess.py``; multicast never reaches the machine's own network). The
service runs ``--no-telemetry`` (no zenoh in the namespace): the record does not need zenoh.
It runs with the demo's relaxed watchdogs (``dashboard.demo.DEMO_WATCHDOGS``, in a
``--config`` file): what is tested is the record of a closed-loop run, and on this shared
2-core machine the 20 ms speed watchdog would otherwise fault some runs early.
After ~3 s of closed loop the service is killed (SIGKILL) or stopped (SIGTERM), then both
files are read back with python-can and ``json``:

- SIGKILL: both readable, frames and telemetry up to ≤ :data:`MAX_LOSS_S` (1 s, the issue's
  bound; the writers flush every 0.5 s) before the kill;
- SIGTERM: complete up to the stop: the last ValveCommand in the log is NEUTRAL with spools
  0, the last status line says the service stopped.

Also unit tests of the pieces (line-only file, readers, directory errors). About 8 s per
process test.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from dashboard.demo import DEMO_WATCHDOGS
from wecs_service.daemon.cli import main as service_main
from wecs_service.daemon.config import FIELD_NAMES
from wecs_service.daemon.record import (
    CAN_FILE,
    TELEMETRY_FILE,
    LineFile,
    RecordError,
    Recording,
    read_can,
    read_telemetry,
)
from wecs_service.protocol import ValveMode, default_codec
from wecs_service.telemetry import schema

GROUP = "239.74.163.5"
BIN = Path(sys.executable).parent
RUN_S = 3.0
"""Closed-loop time before the kill, s."""
MAX_LOSS_S = 1.0
"""What a kill may lose at most (the issue's bound), s."""


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


@pytest.fixture
def netns() -> Iterator[str]:
    """A fresh network namespace with only ``lo``, multicast on; deleted afterwards."""
    name = f"wecs-rec-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    made = _ip("netns", "add", name)
    assert made.returncode == 0, f"ip netns add (needs root): {made.stderr.strip()}"
    try:
        for cmd in (["link", "set", "lo", "up"], ["link", "set", "lo", "multicast", "on"],
                    ["route", "add", "224.0.0.0/4", "dev", "lo"]):
            done = _ip("netns", "exec", name, "ip", *cmd)
            assert done.returncode == 0, f"ip {' '.join(cmd)}: {done.stderr}"
        links = _ip("netns", "exec", name, "ip", "-o", "link").stdout.splitlines()
        assert len(links) == 1 and ": lo:" in links[0], links
        yield name
    finally:
        _ip("netns", "delete", name)


def _spawn(ns: str, argv: list[str], log: Path) -> subprocess.Popen[str]:
    with log.open("w") as err:
        return subprocess.Popen(["ip", "netns", "exec", ns, *argv],
                                stdout=subprocess.DEVNULL, stderr=err, text=True)


def _wait_for_log(path: Path, text: str, proc: subprocess.Popen[str],
                  timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in path.read_text(errors="replace"):
            return
        assert proc.poll() is None, path.read_text(errors="replace")[-2000:]
        time.sleep(0.05)
    raise AssertionError(f"{path.name}: no {text!r} within {timeout_s} s")


def _end(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=5)


def _run(ns: str, tmp: Path, sig: signal.Signals) -> tuple[Path, float, int]:
    """Service (recording) + sim; ``sig`` to the service after RUN_S. Returns the record
    directory, the wall time just before the signal, s, and the service's exit code."""
    record = tmp / "rec"
    config = tmp / "service.toml"
    config.write_text("".join(f"{k} = {v}\n" for k, v in DEMO_WATCHDOGS.items()
                              if k in FIELD_NAMES))
    bus = ["--interface", "udp_multicast", "--channel", GROUP]
    service = _spawn(ns, [str(BIN / "wecs-service"), *bus, "--controller", "smc-so",
                          "--scenario", "step", "--autostart", "--no-telemetry",
                          "--config", str(config), "--record", str(record)],
                     tmp / "service.log")
    sim: subprocess.Popen[str] | None = None
    try:
        _wait_for_log(tmp / "service.log", "service running on", service)
        sim = _spawn(ns, [str(BIN / "wecs-sim"), *bus, "--scenario", "step",
                          "--no-telemetry"], tmp / "sim.log")
        _wait_for_log(tmp / "sim.log", " scenario ", sim)
        time.sleep(RUN_S)
        assert service.poll() is None, (tmp / "service.log").read_text()[-2000:]
        t_signal = time.time()
        service.send_signal(sig)
        code = service.wait(timeout=10)
    finally:
        _end(service)
        if sim is not None:
            _end(sim)
    return record, t_signal, code


def _active(valve_commands: list[can.Message]) -> int:
    """How many of the ValveCommands are ACTIVE (Mode 1)."""
    codec = default_codec()
    modes = [codec.decode_message(m) for m in valve_commands]
    return sum(1 for d in modes if getattr(d, "signals", {}).get("Mode") == ValveMode.ACTIVE)


def _faults(tmp: Path) -> str:
    """The service's fault lines, for a failure message (a fault ends the active run)."""
    text = (tmp / "service.log").read_text(errors="replace")
    return " | ".join(line for line in text.splitlines() if "fault" in line.lower())


def _running_status(records: list[dict[str, object]]) -> list[dict[str, object]]:
    return [r["payload"] for r in records  # type: ignore[misc]
            if str(r["key"]).endswith("/status")
            and r["payload"]["state"] == "RUNNING"]  # type: ignore[index]


def test_sigkill_leaves_both_records_readable_up_to_1s_before(netns: str,
                                                              tmp_path: Path) -> None:
    """SIGKILL after 3 s of closed loop: nothing readable is lost but the last ≤ 1 s."""
    record, t_kill, code = _run(netns, tmp_path, signal.SIGKILL)
    assert code == -signal.SIGKILL
    frames = read_can(record / CAN_FILE)
    codec = default_codec()
    valve_id = codec.frame_id("ValveCommand")
    sent = [m for m in frames if not m.is_rx and m.arbitration_id == valve_id]
    got = [m for m in frames if m.is_rx and m.arbitration_id == codec.frame_id("MotorSpeeds")]
    assert len(sent) > 1000 and len(got) > 1000, (len(sent), len(got))  # ~3 s at 1 kHz
    assert t_kill - MAX_LOSS_S <= frames[-1].timestamp <= t_kill + 0.05
    assert t_kill - MAX_LOSS_S <= sent[-1].timestamp
    # a closed-loop run was recorded: active valve commands (a fault the machine's load
    # may cause later, e.g. a watchdog, ends them; that is not what is tested here)
    assert _active(sent) > 100, _faults(tmp_path)
    lines = read_telemetry(record / TELEMETRY_FILE)
    state = [r for r in lines if str(r["key"]).endswith("/telemetry/state")]
    assert state and _running_status(lines)
    assert all(schema.validate("state", r["payload"]) == [] for r in state)
    assert t_kill - MAX_LOSS_S <= state[-1]["payload"]["wall_time"] <= t_kill + 0.05
    last_t = state[-1]["payload"]["samples"]["t"][-1]
    first_t = state[0]["payload"]["samples"]["t"][0]
    assert last_t - first_t > RUN_S - MAX_LOSS_S  # the samples span the run
    events = [r["payload"] for r in lines if str(r["key"]).endswith("/events")]
    assert [e["to"] for e in events if e["kind"] == "state"][-1] == "RUNNING"


def test_sigterm_leaves_both_records_complete(netns: str, tmp_path: Path) -> None:
    """SIGTERM: clean stop, exit 0; the record ends with the NEUTRAL valve commands."""
    record, t_term, code = _run(netns, tmp_path, signal.SIGTERM)
    assert code == 0, (tmp_path / "service.log").read_text()[-2000:]
    text = (record / CAN_FILE).read_text()
    assert text.endswith("\n")
    frames = read_can(record / CAN_FILE)
    codec = default_codec()
    valve_id = codec.frame_id("ValveCommand")
    sent = [m for m in frames if not m.is_rx and m.arbitration_id == valve_id]
    last = codec.decode_message(sent[-1])
    assert last.signals["Mode"] == ValveMode.NEUTRAL  # type: ignore[union-attr]
    assert last.signals["LeftSpool"] == 0 and last.signals["RightSpool"] == 0  # type: ignore[union-attr]
    assert sent[-1].timestamp >= t_term
    assert _active(sent) > 100, _faults(tmp_path)
    lines = read_telemetry(record / TELEMETRY_FILE)
    assert (record / TELEMETRY_FILE).read_text().endswith("\n")
    status = [r for r in lines if str(r["key"]).endswith("/status")]
    assert status[-1]["recorded_at"] >= t_term
    state = [r for r in lines if str(r["key"]).endswith("/telemetry/state")]
    assert state[-1]["payload"]["wall_time"] >= t_term
    assert _running_status(lines)


# -- the pieces, in process ---------------------------------------------------------------

def test_line_file_writes_only_whole_lines(tmp_path: Path) -> None:
    """Text reaches the file only up to the last newline at a flush; close writes the rest."""
    path = tmp_path / "x.txt"
    f = LineFile(path)
    f.write("abc\nde")
    assert path.read_text() == ""
    f.flush()
    assert path.read_text() == "abc\n" and f.tell() == 4
    f.write("f\ng")
    f.flush()
    assert path.read_text() == "abc\ndef\n"
    f.close()
    assert path.read_text() == "abc\ndef\ng"


def test_readers_ignore_a_cut_last_line(tmp_path: Path) -> None:
    """A last line without its newline (killed mid-write) is left out, the rest is read."""
    log = tmp_path / "can.log"
    log.write_text("(1.000000) can0 100#0102 T\n(1.001000) can0 110#0A0B0C R\n"
                   "(1.002000) can0 1")
    frames = read_can(log)
    assert [(m.timestamp, m.arbitration_id, bytes(m.data), m.is_rx) for m in frames] == [
        (1.0, 0x100, b"\x01\x02", False), (1.001, 0x110, b"\x0a\x0b\x0c", True)]
    tel = tmp_path / "telemetry.jsonl"
    line = json.dumps({"key": "wecs/r/status", "recorded_at": 2.0, "payload": {"a": 1}})
    tel.write_text(line + "\n" + line[:20])
    assert read_telemetry(tel) == [{"key": "wecs/r/status", "recorded_at": 2.0,
                                    "payload": {"a": 1}}]
    tel.write_text("{bad\n" + line + "\n")
    with pytest.raises(ValueError, match=r"telemetry.jsonl:1: not JSON"):
        read_telemetry(tel)


def test_recording_refuses_a_used_or_impossible_directory(tmp_path: Path) -> None:
    """A file in the way, or an earlier recording there: RecordError, nothing written."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RecordError, match=r"--record .*file/sub: cannot create"):
        Recording.create(blocker / "sub", "wecs-1")
    used = tmp_path / "used"
    used.mkdir()
    (used / TELEMETRY_FILE).write_text("keep\n")
    with pytest.raises(RecordError, match="already holds a recording"):
        Recording.create(used, "wecs-1")
    assert sorted(p.name for p in used.iterdir()) == [TELEMETRY_FILE]
    assert (used / TELEMETRY_FILE).read_text() == "keep\n"


def test_cli_bad_record_dir_is_one_line_and_exit_2(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """``--record`` under a plain file: exit 2, one line naming the directory."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code = service_main(["--interface", "virtual", "--channel", "rec-bad", "--no-telemetry",
                         "--record", str(blocker / "d"), "--duration", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("wecs-service: error: --record ") and "file/d" in err[0]


@pytest.mark.parametrize("zenoh", ["off", "unreachable"])
def test_cli_records_in_process_on_a_virtual_bus(tmp_path: Path, zenoh: str) -> None:
    """A short run without sensors: the files hold the service's frames and status lines,
    payloads valid against the schema, the frames' channel the bus channel; the same with
    zenoh off and with zenoh on but its router absent (the record shares the hooks)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nobody listens there
    flags = ["--no-telemetry"] if zenoh == "off" else \
        ["--zenoh-connect", f"tcp/127.0.0.1:{port}"]
    record = tmp_path / "r"
    code = service_main(["--interface", "virtual", "--channel", "rec-v", *flags,
                         "--record", str(record), "--duration", "0.5",
                         "--log-level", "ERROR"])
    assert code == 0
    frames = read_can(record / CAN_FILE)
    codec = default_codec()
    names = {codec.name_of(m.arbitration_id) for m in frames}
    assert {"ValveCommand", "ServiceStatus"} <= names
    assert {m.channel for m in frames} == {"rec-v"} and not any(m.is_rx for m in frames)
    lines = read_telemetry(record / TELEMETRY_FILE)
    kinds = {r["key"] for r in lines}
    assert kinds == {"wecs/wecs-1/telemetry/state", "wecs/wecs-1/status"}
    for r in lines:
        kind = "state" if r["key"].endswith("/state") else "status"
        assert schema.validate(kind, r["payload"]) == []
    assert lines[-1]["payload"]["state"] == "INIT"  # the last status, written at stop
    assert isinstance(frames[0], can.Message)


def test_telemetry_recorder_writes_the_publishers_payloads(tmp_path: Path) -> None:
    """Samples and events pushed as the control thread does come out as state, events and
    status lines, each valid against the schema, flushed while running, one last status."""
    from wecs_service.daemon.config import ServiceConfig
    from wecs_service.daemon.core import ServiceCore
    from wecs_service.daemon.record import TelemetryRecorder
    from wecs_service.telemetry.schema import ServiceEvent

    core = ServiceCore(ServiceConfig(robot_id="rec-1"))
    path = tmp_path / TELEMETRY_FILE
    t0_ns = 1_797_000_000_000_000_000
    clock = itertools.count(t0_ns, 1_000_000)  # 1 ms a reading: one per cycle, one per event
    rec = TelemetryRecorder("rec-1", path, batch_period_s=0.02, flush_period_s=0.05,
                            wall_ns=lambda: next(clock))
    rec.start()
    for k in range(120):
        core.cycle(k * 1e-3)
        rec.on_cycle(core, k * 1e-3, 1e-4)
    rec.push_event(ServiceEvent(0.05, "command", "remote", "start", "refused: token"))
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and "events" not in path.read_text():
        time.sleep(0.02)
    assert "wecs/rec-1/events" in path.read_text()  # on disk before the stop
    rec.stop()
    lines = read_telemetry(path)
    by_key: dict[str, list[dict[str, object]]] = {}
    for r in lines:
        by_key.setdefault(str(r["key"]), []).append(r["payload"])  # type: ignore[arg-type]
    assert set(by_key) == {"wecs/rec-1/telemetry/state", "wecs/rec-1/events",
                           "wecs/rec-1/status"}
    samples = [t for b in by_key["wecs/rec-1/telemetry/state"]
               for t in b["samples"]["t"]]  # type: ignore[index]
    assert len(samples) == 120 and rec.drops == 0 and rec.write_errors == 0
    stamps = [ns for b in by_key["wecs/rec-1/telemetry/state"]
              for ns in b["samples"]["time_ns"]]  # type: ignore[index]
    assert stamps == [t0_ns + k * 1_000_000 for k in range(120)]  # read once per cycle
    assert by_key["wecs/rec-1/events"] == [
        {"schema": schema.EVENT_SCHEMA, "robot_id": "rec-1", "t": 0.05,
         "time_ns": t0_ns + 120 * 1_000_000, "kind": "command",
         "from": "remote", "to": "start", "cause": "refused: token"}]
    for key, payloads in by_key.items():
        kind = key.rsplit("/", 1)[1]
        assert all(schema.validate(kind, p) == [] for p in payloads), key
    assert lines[-1]["key"] == "wecs/rec-1/status"
    # the status is copied every 50 cycles (the publisher's status_every): the 100th
    assert lines[-1]["payload"]["cycles"] == 100  # type: ignore[index]
    assert lines[-1]["payload"]["time_ns"] == t0_ns + 99 * 1_000_000  # type: ignore[index]


def test_demo_system_records_can_and_telemetry(tmp_path: Path) -> None:
    """``wecs-demo --record``'s parts in process, 1.5 s: frames both ways, all three
    telemetry topics, the state events up to RUNNING and the shutdown."""
    import socket

    from dashboard.demo import DemoSystem

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    record = tmp_path / "demo-rec"
    system = DemoSystem(token="t0k", zenoh_listen=f"tcp/127.0.0.1:{port}",
                        record_dir=str(record))
    system.start()
    try:
        time.sleep(1.5)
    finally:
        system.stop()
    frames = read_can(record / CAN_FILE)
    assert any(m.is_rx for m in frames) and any(not m.is_rx for m in frames)
    lines = read_telemetry(record / TELEMETRY_FILE)
    assert {str(r["key"]).rsplit("/", 1)[1] for r in lines} == {"state", "status", "events"}
    events = [r["payload"] for r in lines if str(r["key"]).endswith("/events")]
    states = [(e["from"], e["to"]) for e in events if e["kind"] == "state"]  # type: ignore[index]
    assert states[:2] == [("INIT", "READY"), ("READY", "RUNNING")]
    assert states[-1] == ("RUNNING", "INIT")  # the shutdown, recorded before the file closed


def test_cli_bus_failure_leaves_no_record_files(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """The bus cannot be opened (socketcan on a device that does not exist, or no
    socketcan at all here): exit 1, the new files deleted."""
    record = tmp_path / "r"
    code = service_main(["--interface", "socketcan", "--channel", "wecsnone0",
                         "--no-telemetry", "--record", str(record)])
    assert code == 1
    assert "cannot open CAN bus" in capsys.readouterr().err
    assert list(record.iterdir()) == []
