"""The flight recorder (``record_dir`` / ``--record DIR``) survives SIGKILL and restarts
(issues 5 and 12).

The service and ``wecs-sim`` run as separate processes on python-can's ``udp_multicast``
bus inside a private network namespace holding nothing but ``lo`` (the ``netns`` fixture of
``tests/conftest.py``; multicast never reaches the machine's own network). The service runs
``--no-telemetry`` (no zenoh in the namespace): the record does not need zenoh. It runs with
the demo's relaxed watchdogs (``dashboard.inprocess_demo.DEMO_WATCHDOGS``, in a
``--config`` file):
what is tested is the record of a closed-loop run, and on this shared 2-core machine the
20 ms speed watchdog would otherwise fault some runs early. After ~3 s of closed loop the
service is killed (SIGKILL) or stopped (SIGTERM), then the run directory is read back with
python-can and ``json``:

- SIGKILL: readable, frames and telemetry up to ≤ :data:`MAX_LOSS_S` (1 s, the issue's
  bound; the writers flush every 0.5 s) before the kill;
- SIGTERM: complete up to the stop: the last ValveCommand in the log is NEUTRAL with spools
  0, the last status line says the service stopped;
- three SIGKILLs and restarts against one record directory (given as ``--record``, as
  ``WECS_RECORD_DIR`` and as ``record_dir`` in the ``--config`` file), parts rotating at
  0.02 MB: three run directories, each read with python-can's ``LogReader`` part by part and
  its telemetry line by line with ``json``; the earlier runs' files unchanged by the later
  starts.

Also unit tests of the pieces (line-only file, rotation, the size cap, run names in one
second, readers, directory errors). About 8 s per process run.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
import signal
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import can
import pytest

from dashboard.inprocess_demo import DEMO_WATCHDOGS
from dashboard.launcher import free_port
from wecs_service.daemon.cli import main as service_main
from wecs_service.daemon.config import FIELD_NAMES
from wecs_service.daemon.record import (
    CAN_FILE,
    CAN_PART,
    TELEMETRY_FILE,
    LineFile,
    RecordBudget,
    RecordError,
    Recording,
    RotatingLineFile,
    list_runs,
    new_run_dir,
    parts,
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


def _spawn(ns: str, argv: list[str], log: Path,
           env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    with log.open("w") as err:
        return subprocess.Popen(["ip", "netns", "exec", ns, *argv],
                                stdout=subprocess.DEVNULL, stderr=err, text=True,
                                env=None if env is None else {**os.environ, **env})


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


def _config(tmp: Path, extra: str = "") -> Path:
    """The demo's relaxed watchdogs (see the module docstring) and ``extra`` lines."""
    config = tmp / "service.toml"
    config.write_text("".join(f"{k} = {v}\n" for k, v in DEMO_WATCHDOGS.items()
                              if k in FIELD_NAMES) + extra)
    return config


BUS = ["--interface", "udp_multicast", "--channel", GROUP]


def _service(ns: str, log: Path, record: list[str], config: Path,
             env: dict[str, str] | None = None) -> subprocess.Popen[str]:
    return _spawn(ns, [str(BIN / "wecs-service"), *BUS, "--controller", "smc-so",
                       "--scenario", "step", "--autostart", "--no-telemetry",
                       "--config", str(config), *record], log, env)


def _only_new_run(record: Path, before: list[Path]) -> Path:
    runs = [r for r in list_runs(record) if r not in before]
    assert len(runs) == 1, runs
    return runs[0]


def _run(ns: str, tmp: Path, sig: signal.Signals) -> tuple[Path, float, int]:
    """Service (recording) + sim; ``sig`` to the service after RUN_S. Returns the run
    directory, the wall time just before the signal, s, and the service's exit code."""
    record = tmp / "rec"
    service = _service(ns, tmp / "service.log", ["--record", str(record)], _config(tmp))
    sim: subprocess.Popen[str] | None = None
    try:
        _wait_for_log(tmp / "service.log", "service running on", service)
        sim = _spawn(ns, [str(BIN / "wecs-sim"), *BUS, "--scenario", "step",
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
    return _only_new_run(record, []), t_signal, code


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
    assert record.parent.name == "rec" and [p.name for p in parts(record, "can")] == [CAN_FILE]
    frames = read_can(record)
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
    lines = read_telemetry(record)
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


def _digest(run: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(run.iterdir())}


def test_three_kills_and_restarts_leave_three_readable_records(netns: str,
                                                               tmp_path: Path) -> None:
    """Restart=on-failure, three times: the service is SIGKILLed and started again against
    the same record directory (given once as --record, once as WECS_RECORD_DIR, once as
    record_dir in --config), the vehicle running throughout. Every start succeeds and makes
    its own run directory; all three are read back — each CAN part with python-can's
    LogReader, each telemetry part line by line with json — and hold that run's frames
    (received and sent) and telemetry; the parts rotated (0.02 MB); no earlier run's file
    changed when the later ones started and ran."""
    record = tmp_path / "records"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    plain = _config(tmp_path / "a", "record_file_mb = 0.02\n")
    keyed = _config(tmp_path / "b", f'record_file_mb = 0.02\nrecord_dir = "{record}"\n')
    starts: list[tuple[list[str], Path, dict[str, str] | None]] = [
        (["--record", str(record)], plain, None),
        ([], plain, {"WECS_RECORD_DIR": str(record)}),
        ([], keyed, None),
    ]
    sim = _spawn(netns, [str(BIN / "wecs-sim"), *BUS, "--scenario", "step",
                         "--no-telemetry"], tmp_path / "sim.log")
    runs: list[Path] = []
    kills: list[tuple[float, float]] = []
    digests: list[dict[str, str]] = []
    try:
        _wait_for_log(tmp_path / "sim.log", " scenario ", sim)
        for k, (flags, config, env) in enumerate(starts):
            log = tmp_path / f"service{k}.log"
            before = list_runs(record)
            t_start = time.time()
            service = _service(netns, log, flags, config, env)
            try:
                _wait_for_log(log, "service running on", service)
                time.sleep(RUN_S)
                assert service.poll() is None, log.read_text()[-2000:]
                t_kill = time.time()
                service.send_signal(signal.SIGKILL)
                assert service.wait(timeout=10) == -signal.SIGKILL
            finally:
                _end(service)
            runs.append(_only_new_run(record, before))
            kills.append((t_start, t_kill))
            for earlier, digest in zip(runs, digests, strict=False):
                assert _digest(earlier) == digest, f"{earlier.name} changed by start {k}"
            digests.append(_digest(runs[-1]))
            assert f"recording to {runs[-1]}" in log.read_text()
    finally:
        _end(sim)
    assert list_runs(record) == runs and len(set(runs)) == 3  # in start order
    codec = default_codec()
    for run, (t_start, t_kill) in zip(runs, kills, strict=True):
        can_parts = parts(run, "can")
        assert len(can_parts) >= 2, (run, can_parts)  # ~3 s of CAN is ~200 kB
        frames = [m for part in can_parts for m in can.LogReader(str(part))]
        assert len(frames) == len(read_can(run))  # nothing cut: a kill leaves whole lines
        assert t_start <= frames[0].timestamp and frames[-1].timestamp <= t_kill + 0.05
        assert frames[-1].timestamp >= t_kill - MAX_LOSS_S
        sent = [m for m in frames if not m.is_rx]
        got = [m for m in frames if m.is_rx]
        assert len(sent) > 100 and len(got) > 100, (run.name, len(sent), len(got))
        assert {codec.name_of(m.arbitration_id) for m in sent} == {"ValveCommand",
                                                                    "ServiceStatus"}
        lines = []
        for part in parts(run, "telemetry"):
            with part.open(encoding="utf-8") as f:
                lines += [json.loads(line) for line in f]
        state = [r for r in lines if r["key"].endswith("/telemetry/state")]
        assert state and all(schema.validate("state", r["payload"]) == [] for r in state)
        assert t_start <= lines[0]["recorded_at"] and lines[-1]["recorded_at"] <= t_kill + 0.05
        assert lines[-1]["recorded_at"] >= t_kill - MAX_LOSS_S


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


def test_recording_refuses_an_impossible_directory_and_a_cap_below_two_parts(
        tmp_path: Path) -> None:
    """A file in the way, or a cap that cannot hold two parts: RecordError, nothing
    written; a directory holding earlier records (and other files) gets a new run."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(RecordError, match=r"^record_dir .*file/sub: cannot create"):
        Recording.create(blocker / "sub", "wecs-1")
    with pytest.raises(RecordError, match=r"record_total_mb \(1\) must be at least 2 × "):
        Recording.create(tmp_path / "small", "wecs-1", file_mb=1, total_mb=1)
    assert not (tmp_path / "small").exists()
    used = tmp_path / "used"
    (used / "20260101T000000Z").mkdir(parents=True)
    (used / "20260101T000000Z" / CAN_FILE).write_text("keep\n")
    (used / "notes.txt").write_text("mine\n")
    rec = Recording.create(used, "wecs-1")
    rec.discard()
    assert sorted(p.name for p in used.iterdir()) == ["20260101T000000Z", "notes.txt"]
    assert (used / "20260101T000000Z" / CAN_FILE).read_text() == "keep\n"


def test_run_directories_sort_by_start_even_within_one_second(tmp_path: Path) -> None:
    """Four starts in the same second and one in the next: five directories, none reused,
    named so that sorting them gives the start order."""
    second = datetime(2026, 12, 21, 12, 3, 5, tzinfo=UTC)
    made = [new_run_dir(tmp_path, second) for _ in range(4)]
    made.append(new_run_dir(tmp_path, datetime(2026, 12, 21, 12, 3, 6, tzinfo=UTC)))
    assert [p.name for p in made] == ["20261221T120305Z", "20261221T120305Z-001",
                                      "20261221T120305Z-002", "20261221T120305Z-003",
                                      "20261221T120306Z"]
    assert list_runs(tmp_path) == sorted(made) == made
    with pytest.raises(FileExistsError):
        LineFile(made[0] / CAN_FILE).close()
        LineFile(made[0] / CAN_FILE)  # an existing part is never reopened


def test_parts_rotate_by_size_and_the_total_is_capped_oldest_first(tmp_path: Path) -> None:
    """Parts close at the first flush past max_bytes; the cap deletes whole parts, oldest
    run first, never the ones being written nor files that are not parts; the readers
    read the parts of a run in order."""
    root = tmp_path / "rec"
    old = root / "20260101T000000Z"
    old.mkdir(parents=True)
    for k in range(3):
        (old / CAN_PART.format(k)).write_text("x" * 999 + "\n")
    (old / "README").write_text("not a part\n")
    budget = RecordBudget(root, total_bytes=4000)
    run = new_run_dir(root)
    out = RotatingLineFile(run, CAN_PART, max_bytes=1000, budget=budget)
    line = "(1.000000) vcan0 100#00 T\n"  # 26 bytes
    written = 0
    for k in range(200):
        out.write(line.replace("1.000000", f"{1 + k * 1e-3:.6f}"))
        written += len(line)
        if k % 10 == 9:
            out.flush()
            assert out.path.exists()
            on_disk = sum(p.stat().st_size for r in list_runs(root) for p in r.iterdir()
                          if p.name != "README")
            assert on_disk <= 4000 + 1000 + 260  # cap, plus the part being filled
    out.close()
    names = [p.name for p in parts(run, "can")]
    assert len(names) >= 2 and names == sorted(names)
    assert all(p.stat().st_size < 1000 + 260 for p in parts(run, "can"))
    assert (old / "README").read_text() == "not a part\n"  # never touched
    assert budget.deleted[:3] == [old / CAN_PART.format(k) for k in range(3)]  # oldest first
    assert not any(p == out.path for p in budget.deleted)
    kept = parts(run, "can")
    frames = read_can(run)
    assert len(frames) == sum(len(p.read_text().splitlines()) for p in kept)
    stamps = [m.timestamp for m in frames]
    assert stamps == sorted(stamps)  # parts read in order
    assert round(stamps[-1], 6) == round(1 + 199e-3, 6)  # the last part is there


def test_cli_bad_record_dir_is_one_line_and_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``--record`` under a plain file: exit 2, one line naming the directory; the same
    for ``record_dir`` from the environment and a cap below two parts."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code = service_main(["--interface", "virtual", "--channel", "rec-bad", "--no-telemetry",
                         "--record", str(blocker / "d"), "--duration", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("wecs-service: error: record_dir ") and "file/d" in err[0]
    monkeypatch.setenv("WECS_RECORD_TOTAL_MB", "10")
    code = service_main(["--interface", "virtual", "--channel", "rec-bad", "--no-telemetry",
                         "--record", str(tmp_path / "ok"), "--duration", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "record_total_mb (10) must be at least" in err[0]


@pytest.mark.parametrize("zenoh", ["off", "unreachable"])
def test_cli_records_in_process_on_a_virtual_bus(tmp_path: Path, zenoh: str) -> None:
    """A short run without sensors: the files hold the service's frames and status lines,
    payloads valid against the schema, the frames' channel the bus channel; the same with
    zenoh off and with zenoh on but its router absent (the record shares the hooks)."""
    port = free_port()  # closed again: nobody listens there
    flags = ["--no-telemetry"] if zenoh == "off" else \
        ["--zenoh-connect", f"tcp/127.0.0.1:{port}"]
    root = tmp_path / "r"
    code = service_main(["--interface", "virtual", "--channel", "rec-v", *flags,
                         "--record", str(root), "--duration", "0.5",
                         "--log-level", "ERROR"])
    assert code == 0
    record = _only_new_run(root, [])
    assert sorted(p.name for p in record.iterdir()) == [CAN_FILE, TELEMETRY_FILE]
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

    from dashboard.inprocess_demo import DemoSystem

    port = free_port()
    system = DemoSystem(token="t0k", zenoh_listen=f"tcp/127.0.0.1:{port}",
                        record_dir=str(tmp_path / "demo-rec"))
    system.start()
    try:
        time.sleep(1.5)
    finally:
        system.stop()
    record = _only_new_run(tmp_path / "demo-rec", [])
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
