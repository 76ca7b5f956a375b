"""``wecs-export``: a record as MCAP (read back with the ``mcap`` reader) and as CSV.

The record is made by :func:`wecs_experiments.recorded_run.record_via_can`: 10 s of the
real service core and vehicle node in lockstep over a ``virtual`` CAN bus, with the
service's record writers attached (``can.log`` through python-can's writer, the
telemetry through :class:`~wecs_service.daemon.record.TelemetryRecorder`). The checks
read the record independently (``read_can``, ``read_telemetry``, cantools on the DBC).
"""

from __future__ import annotations

import csv
import json
import shutil
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import cantools
import pytest
from mcap.reader import make_reader

from wecs_experiments.recorded_run import record_via_can
from wecs_service.daemon.record import CAN_FILE, TELEMETRY_FILE, read_can, read_telemetry
from wecs_service.protocol import DBC_PATH
from wecs_service.records.export_cli import build_parser, main
from wecs_service.records.reader import load_record
from wecs_service.scenario import load_scenario

DURATION_S = 10.0
ROBOT = "wecs-1"


@pytest.fixture(scope="module")
def record(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 s of SMC-SO on ``step``, lockstep through CAN, recorded."""
    directory = tmp_path_factory.mktemp("export") / "rec"
    rec = record_via_can(directory, load_scenario("step"), "smc-so", duration_s=DURATION_S,
                         robot_id=ROBOT)
    assert rec.telemetry.drops == 0 and rec.telemetry.write_errors == 0
    return directory


def _read_mcap(path: Path) -> tuple[dict[str, Any], dict[str, list[tuple[int, dict[str, Any]]]]]:
    """(schema per topic, [(log_time, data)] per topic) of an MCAP file."""
    schemas: dict[str, Any] = {}
    messages: dict[str, list[tuple[int, dict[str, Any]]]] = defaultdict(list)
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for channel in summary.channels.values():
            assert channel.message_encoding == "json"
            assert channel.schema_id != 0, channel.topic  # every channel has a schema
            sch = summary.schemas[channel.schema_id]
            assert sch.encoding == "jsonschema" and sch.name
            schemas[channel.topic] = json.loads(sch.data)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            messages[channel.topic].append((message.log_time, json.loads(message.data)))
        counts = summary.statistics.channel_message_counts
        assert {summary.channels[c].topic: n for c, n in counts.items()} == {
            t: len(m) for t, m in messages.items()}
    return schemas, messages


def test_parser_alone() -> None:
    args = build_parser().parse_args(["rec", "--mcap", "x.mcap", "--csv", "out"])
    assert (args.record, args.mcap, args.csv) == (Path("rec"), Path("x.mcap"), Path("out"))
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([])
    assert exc.value.code == 2


def test_mcap_export_matches_the_record(record: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.mcap"
    assert main([str(record), "--mcap", str(out)]) == 0
    assert capsys.readouterr().err == ""  # a whole record: no warning
    schemas, messages = _read_mcap(out)
    lines = read_telemetry(record / TELEMETRY_FILE)
    frames = read_can(record / CAN_FILE)
    prefix = f"/wecs/{ROBOT}"

    # every channel's messages have only fields its schema describes, with units
    for topic, items in messages.items():
        props = schemas[topic]["properties"]
        assert all(set(data) <= set(props) for _, data in items), topic
        times = [t for t, _ in items]
        assert times == sorted(times), f"{topic}: times not monotonic"
    state_props = schemas[f"{prefix}/telemetry/state"]["properties"]
    assert "rad/s" in state_props["omega_left"]["description"]
    assert state_props["time_ns"]["type"] == "integer"

    # telemetry: one message per 1 kHz sample at its time_ns; status and events one each
    batches = [r["payload"] for r in lines if r["key"].endswith("/telemetry/state")]
    stamps = [ns for b in batches for ns in b["samples"]["time_ns"]]
    ts = [t for b in batches for t in b["samples"]["t"]]
    assert len(stamps) == round(DURATION_S * 1000)
    state = messages[f"{prefix}/telemetry/state"]
    assert len(state) == len(stamps)
    assert max(abs(t - ns) for (t, _), ns in zip(state, stamps, strict=True)) <= 1_000_000
    assert [d["t"] for _, d in state] == ts
    status = [r["payload"] for r in lines if r["key"].endswith("/status")]
    events = [r["payload"] for r in lines if r["key"].endswith("/events")]
    assert len(messages[f"{prefix}/status"]) == len(status) > 0
    assert [d["to"] for _, d in messages[f"{prefix}/events"]] == [e["to"] for e in events]
    assert all(abs(when - d["time_ns"]) <= 1_000_000
               for when, d in messages[f"{prefix}/events"])

    # CAN: per DBC message, every frame, at its recorded time, decoded as cantools does
    db = cantools.database.load_file(str(DBC_PATH))
    by_name: dict[str, list[Any]] = defaultdict(list)
    for frame in frames:
        by_name[db.get_message_by_frame_id(frame.arbitration_id).name].append(frame)
    assert set(by_name) >= {"MotorSpeeds", "Attitude", "LoadPressures", "ValveCommand",
                            "ServiceStatus"}
    assert Counter({n: len(f) for n, f in by_name.items()}) == Counter(
        {t.rsplit("/", 1)[1]: len(m) for t, m in messages.items() if "/can/" in t})
    for name, recorded in by_name.items():
        exported = messages[f"{prefix}/can/{name}"]
        for frame, (log_time, data) in zip(recorded, exported, strict=True):
            assert abs(log_time - frame.timestamp * 1e9) <= 1e6  # within 1 ms
            expected = db.decode_message(frame.arbitration_id, bytes(frame.data),
                                         decode_choices=False)
            assert data.pop("direction") == ("rx" if frame.is_rx else "tx")
            assert data == pytest.approx(expected), name
        units = schemas[f"{prefix}/can/{name}"]["properties"]
        if name == "MotorSpeeds":
            assert units["LeftSpeed"]["description"] == "rad/s"


def test_csv_export_one_file_per_channel(record: Path, tmp_path: Path) -> None:
    out = tmp_path / "csv"
    assert main([str(record), "--csv", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert f"{ROBOT}.telemetry.state.csv" in names and f"{ROBOT}.can.ValveCommand.csv" in names
    assert not [n for n in names if n.startswith(".")]  # no temporary file left
    with (out / f"{ROBOT}.telemetry.state.csv").open() as f:
        rows = list(csv.DictReader(f))
    lines = read_telemetry(record / TELEMETRY_FILE)
    samples = [s for r in lines if r["key"].endswith("/telemetry/state")
               for s in zip(r["payload"]["samples"]["time_ns"],
                            r["payload"]["samples"]["omega_left"], strict=True)]
    assert len(rows) == len(samples)
    assert [(int(r["log_time_ns"]), float(r["omega_left"])) for r in rows] == samples
    with (out / f"{ROBOT}.status.csv").open() as f:
        status = list(csv.DictReader(f))
    assert int(status[-1]["frames.MotorSpeeds.received"]) > 0


def _cut(path: Path, fraction: float) -> int:
    """Cut ``path`` in the middle of a line near ``fraction`` of its size (a kill while
    writing); return the number of whole lines left."""
    data = path.read_bytes()
    at = int(len(data) * fraction)
    while data[at - 1:at] == b"\n":
        at += 1  # inside a line, not just after one
    path.write_bytes(data[:at])
    return data[:at].count(b"\n")


def test_truncated_record_exports_up_to_its_last_whole_line(
        record: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = tmp_path / "cut"
    shutil.copytree(record, cut)
    whole_tel = _cut(cut / TELEMETRY_FILE, 0.6)
    whole_can = _cut(cut / CAN_FILE, 0.3)
    out = tmp_path / "cut.mcap"
    assert main([str(cut), "--mcap", str(out)]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("wecs-export: warning:"), err
    assert f"{TELEMETRY_FILE} after line {whole_tel}" in err[0]
    assert f"{CAN_FILE} after line {whole_can}" in err[0]
    _, messages = _read_mcap(out)
    loaded = load_record(cut)
    assert len(loaded.frames) == whole_can and len(loaded.telemetry) == whole_tel
    assert sum(len(m) for t, m in messages.items() if "/can/" in t) == whole_can
    kept = [r for r in read_telemetry(record / TELEMETRY_FILE)][:whole_tel]
    n_state = sum(len(r["payload"]["samples"]["t"]) for r in kept
                  if r["key"].endswith("/telemetry/state"))
    assert len(messages[f"/wecs/{ROBOT}/telemetry/state"]) == n_state


@pytest.mark.parametrize("make", ["empty", "missing", "file", "nested"])
def test_not_a_record_one_line_exit_2_nothing_written(
        make: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "target"
    if make == "empty":
        target.mkdir()
        (target / "notes.txt").write_text("hello\n")
    elif make == "file":
        target.write_text("not a directory\n")
    elif make == "nested":
        (target / "2026-12-21T11-00-00").mkdir(parents=True)
        (target / "2026-12-21T11-00-00" / TELEMETRY_FILE).write_text("")
    out = tmp_path / "x.mcap"
    assert main([str(target), "--mcap", str(out), "--csv", str(tmp_path / "csv")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("wecs-export: error:") and str(target) in err[0]
    if make == "nested":
        assert "2026-12-21T11-00-00" in err[0]
    assert not out.exists() and not (tmp_path / "csv").exists()


def test_bad_output_paths_exit_2(record: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(record)]) == 2
    assert main([str(record), "--mcap", str(tmp_path)]) == 2  # a directory
    assert main([str(record), "--mcap", str(tmp_path / "no" / "x.mcap")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 3 and all(e.startswith("wecs-export: error:") for e in err)


@pytest.mark.parametrize("fmt", ["mcap", "csv"])
def test_experiment_trace_files_hold_each_controllers_run(
        fmt: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``wecs-experiment --trace mcap|csv``: one file per controller, every control period
    at its simulated time, the values of the direct run (deterministic)."""
    from wecs_experiments import cli
    from wecs_experiments.runner import run_direct

    out = tmp_path / "exp"
    assert cli.main(["--scenario", "step", "--controllers", "pid,smc-so", "--duration", "1",
                     "--out", str(out), "--quiet", "--no-figures", "--trace", fmt]) == 0
    capsys.readouterr()
    for controller in ("pid", "smc-so"):
        direct = run_direct(load_scenario("step"), controller, duration_s=1.0)
        path = out / f"trace.{controller}.{fmt}"
        if fmt == "mcap":
            schemas, messages = _read_mcap(path)
            rows = messages[f"/trace/{controller}"]
            assert schemas[f"/trace/{controller}"]["properties"]["u_left"]["description"] == "V"
            assert [t for t, _ in rows] == [round(t * 1e9) for t in direct.t]
            x = [d["x"] for _, d in rows]
        else:
            with path.open() as f:
                table = list(csv.DictReader(f))
            assert [int(r["log_time_ns"]) for r in table] == [round(t * 1e9) for t in direct.t]
            x = [float(r["x"]) for r in table]
        assert x == pytest.approx(direct.x.tolist(), abs=0, rel=1e-15)


def test_rotated_parts_are_read_in_time_order(record: Path, tmp_path: Path) -> None:
    """A record split into rotated parts (``telemetry.jsonl.1`` + ``telemetry.jsonl``,
    ``can.log.1`` + ``can.log``) reads as the whole, in the order of the parts' times."""
    split = tmp_path / "split"
    split.mkdir()
    for name in (TELEMETRY_FILE, CAN_FILE):
        lines = (record / name).read_text().splitlines(keepends=True)
        half = len(lines) // 2
        (split / f"{name}.1").write_text("".join(lines[:half]))  # the older part
        (split / name).write_text("".join(lines[half:]))
    whole, parts = load_record(record), load_record(split)
    assert parts.telemetry == whole.telemetry and not parts.stopped
    assert [(f.timestamp, f.arbitration_id, bytes(f.data)) for f in parts.frames] == [
        (f.timestamp, f.arbitration_id, bytes(f.data)) for f in whole.frames]
