"""``wecs-replay``: a record's telemetry back onto zenoh, in order, at its pace.

The record is 3 s of the lockstep service + vehicle (``record_via_can``, as in
``tests/test_export.py``); the replay goes to a zenoh router on a free loopback port and a
subscriber of that router collects what arrives.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from dashboard.model import FleetModel
from dashboard.views import build_view
from wecs_experiments.recorded_run import record_via_can
from wecs_service.daemon.record import TELEMETRY_FILE, read_telemetry
from wecs_service.records.replay import Replayer, replay_plan
from wecs_service.records.replay_cli import build_parser, main
from wecs_service.scenario import load_scenario
from wecs_service.telemetry import schema

ROBOT = "wecs-1"


@pytest.fixture(scope="module")
def record(tmp_path_factory: pytest.TempPathFactory) -> Path:
    directory = tmp_path_factory.mktemp("replay") / "rec"
    record_via_can(directory, load_scenario("step"), "smc-so", duration_s=3.0, robot_id=ROBOT)
    return directory


def _collect(session: zenoh.Session) -> tuple[list[tuple[str, bytes]], Any]:
    got: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber(
        "wecs/**", lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    return got, sub


def _expected(record: Path, robot_id: str, speed: float) -> list[tuple[str, dict[str, Any]]]:
    """The record's lines as they must arrive: the key's and payload's robot id renamed,
    the status tagged as a replay; nothing else changed."""
    out = []
    for line in read_telemetry(record / TELEMETRY_FILE):
        payload = {**line["payload"], "robot_id": robot_id}
        key = line["key"].replace(f"wecs/{ROBOT}/", f"wecs/{robot_id}/")
        if key.endswith("/status"):
            payload["replay"] = {"source": str(record), "speed": speed}
        out.append((key, payload))
    return out


def test_parser_alone() -> None:
    args = build_parser().parse_args(["rec", "--as", "r-2", "--speed", "4", "--from", "1.5",
                                      "--loop"])
    assert (args.record, args.robot_id, args.speed, args.from_s, args.loop) == (
        Path("rec"), "r-2", 4.0, 1.5, True)
    for bad in (["rec", "--speed", "0"], ["rec", "--from", "-1"], ["rec", "--as", "a/b"]):
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args(bad)
        assert exc.value.code == 2


def test_replay_into_a_subscriber_reproduces_the_payloads_in_order(
        record: Path, hub: tuple[zenoh.Session, str],
        capsys: pytest.CaptureFixture[str]) -> None:
    session, endpoint = hub
    got, _sub = _collect(session)
    time.sleep(0.2)  # the subscription reaches the router
    expected = _expected(record, "replay-7", 10.0)
    assert main([str(record), "--as", "replay-7", "--speed", "10",
                 "--zenoh-connect", endpoint]) == 0
    deadline = time.monotonic() + 10
    while len(got) < len(expected) and time.monotonic() < deadline:
        time.sleep(0.02)
    out = capsys.readouterr()
    assert out.err == ""
    assert [(k, json.loads(p)) for k, p in got] == expected
    state = [json.loads(p) for k, p in got if k.endswith("/telemetry/state")]
    assert all(schema.validate("state", p) == [] for p in state)
    assert sum(len(p["samples"]["t"]) for p in state) == 3000
    assert "put" in out.out


def test_pace_speed_from_and_loop() -> None:
    """The plan keeps the recorded spacing (÷ speed), starts at --from, loops."""
    lines = [{"key": f"wecs/r1/{'status' if i % 3 == 0 else 'telemetry/state'}",
              "recorded_at": 1000.0 + 0.1 * i, "payload": {"robot_id": "r1", "i": i}}
             for i in range(30)]
    plan = replay_plan(lines, from_s=1.0, speed=2.0, source="rec")
    assert [json.loads(p.payload)["i"] for p in plan] == list(range(10, 30))
    assert plan[0].offset_s == 0.0 and plan[-1].offset_s == pytest.approx(1.9)
    status = [json.loads(p.payload) for p in plan if p.key.endswith("/status")]
    assert all(s["replay"] == {"source": "rec", "speed": 2.0} for s in status)
    now = [0.0]
    put_at: list[float] = []

    def wait(dt: float) -> bool:
        now[0] += dt
        return len(put_at) >= 2 * len(plan)  # stop after two passes

    replayer = Replayer(plan, lambda k, p: put_at.append(now[0]), speed=2.0, loop=True,
                        clock=lambda: now[0], wait=wait)
    stats = replayer.run()
    assert stats.loops == 2 and stats.puts == 2 * len(plan)
    first = put_at[:len(plan)]
    assert first == pytest.approx([p.offset_s / 2.0 for p in plan])
    assert put_at[len(plan)] == pytest.approx((plan[-1].offset_s + 0.1) / 2.0)  # pass 2
    with pytest.raises(ValueError):
        replay_plan(lines, robot_id="bad id")


def test_pace_follows_the_acquisition_times(record: Path) -> None:
    """A version-2 record is paced by its data's own clock (``time_ns``), not by when the
    lines were written: the lockstep record spans its 3 simulated s, however long the CPU
    took to write it."""
    lines = read_telemetry(record / TELEMETRY_FILE)
    plan = replay_plan(lines)
    offsets = [p.offset_s for p in plan]
    assert offsets == sorted(offsets)
    # (the first line is the first state batch, which holds however many samples the
    # recorder's writer thread found queued: the offsets count from its last sample)
    state = [(p.offset_s, json.loads(p.payload)) for p in plan
             if p.key.endswith("/telemetry/state")]
    t_first = state[0][1]["samples"]["t"][-1]
    for offset, payload in state:
        assert offset == pytest.approx(payload["samples"]["t"][-1] - t_first, abs=1e-6)
    assert state[-1][1]["samples"]["t"][-1] == pytest.approx(2.999)


def test_truncated_record_plays_what_is_whole(record: Path, tmp_path: Path,
                                              hub: tuple[zenoh.Session, str],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    session, endpoint = hub
    cut = tmp_path / "cut"
    shutil.copytree(record, cut)
    data = (cut / TELEMETRY_FILE).read_bytes()
    at = data.index(b"\n", len(data) // 2) + 40  # inside the line after the middle
    (cut / TELEMETRY_FILE).write_bytes(data[:at])
    whole = data[:at].count(b"\n")
    got, _sub = _collect(session)
    time.sleep(0.2)
    assert main([str(cut), "--speed", "20", "--zenoh-connect", endpoint]) == 0
    deadline = time.monotonic() + 10
    while len(got) < whole and time.monotonic() < deadline:
        time.sleep(0.02)
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("wecs-replay: warning:"), err
    assert f"after line {whole}" in err[0]
    assert len(got) == whole


def test_not_a_record_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(tmp_path)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("wecs-replay: error:") and str(tmp_path) in err[0]


def test_dashboard_tags_a_replayed_robot(record: Path) -> None:
    fleet = FleetModel()
    plan = replay_plan(read_telemetry(record / TELEMETRY_FILE), robot_id="r9", source="rec")
    for item in plan:
        fleet.ingest(item.key, json.loads(item.payload), 0.0)
    robot = fleet.robot("r9")
    assert robot is not None and robot.state.total == 3000
    view = build_view(robot, 0.0)
    assert 'id="wecs-replay"' in view.state_html and "replay ×1" in view.state_html
    live = FleetModel()  # the same record, not replayed: no tag
    for line in read_telemetry(record / TELEMETRY_FILE):
        live.ingest(line["key"], line["payload"], 0.0)
    robot = live.robot(ROBOT)
    assert robot is not None and 'id="wecs-replay"' not in build_view(robot, 0.0).state_html


def test_window_csv_holds_the_plotted_window_at_full_rate(record: Path) -> None:
    """"Export the visible window as CSV": every state sample of the window, with units."""
    from dashboard.views import window_csv

    fleet = FleetModel()
    for line in read_telemetry(record / TELEMETRY_FILE):
        fleet.ingest(line["key"], line["payload"], 0.0)
    robot = fleet.robot(ROBOT)
    assert robot is not None
    view = build_view(robot, 0.0, window_s=2.0).finish(max_points=100)
    rows = window_csv(view.raw).splitlines()
    header = rows[0].split(",")
    assert header[:2] == ["t [s]", "omega_left [rad/s]"]
    assert header[-2:] == ["along_track_error [mm]", "cross_track_error [mm]"]
    t = [float(r.split(",")[0]) for r in rows[1:]]
    assert len(t) == 2000 and t[0] == pytest.approx(1.0) and t[-1] == pytest.approx(2.999)
    assert len(view.plots["speeds"][0]) <= 100  # the page shows decimated data
    column = header.index("u_left [1]")
    u = robot.state.since(view.t_end - 2.0, columns=("u_left",))[:, 0]
    assert [float(r.split(",")[column]) for r in rows[1:]] == pytest.approx(u.tolist())
    assert all(r.split(",")[-1] == "" for r in rows[1:])  # no truth: no tracking error
