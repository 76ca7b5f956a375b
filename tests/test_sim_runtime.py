"""The vehicle node in real time (NodeRuntime) and the ``wecs-sim`` CLI, on virtual buses
(in-process only: nothing reaches a network)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import replace
from pathlib import Path

import can
import pytest

from vehicle_sim.node import VehicleNode
from vehicle_sim.node_cli import build_parser, bus_kwargs, main
from vehicle_sim.node_runtime import NodeRuntime
from wecs_service.protocol import FrameValidator, TxCounter, default_codec
from wecs_service.scenario import FaultSpec, load_scenario

CODEC = default_codec()
SCENARIO = replace(load_scenario("step"), faults=FaultSpec())


# --- real-time runtime and CLI (virtual bus: in-process only) -------------------------------


def test_runtime_on_virtual_bus() -> None:
    channel = f"wecs-test-{uuid.uuid4().hex}"
    node = VehicleNode(SCENARIO)
    with can.Bus(interface="virtual", channel=channel) as node_bus, \
            can.Bus(interface="virtual", channel=channel) as peer:
        runtime = NodeRuntime(node, node_bus, duration_s=0.5)
        runtime.start()
        counter, counts = TxCounter(), {0x110: 0, 0x120: 0, 0x130: 0}
        t_end = time.perf_counter() + 5.0
        while not runtime.wait(0.0) and time.perf_counter() < t_end:
            peer.send(CODEC.encode_message("ValveCommand", {"Mode": 1, "LeftSpool": 0.5,
                                                            "RightSpool": 0.5}, counter.next()))
            while (msg := peer.recv(timeout=0.0)) is not None:
                counts[msg.arbitration_id] = counts.get(msg.arbitration_id, 0) + 1
            time.sleep(1e-3)
        runtime.join(2.0)
    assert runtime.error is None and runtime.stats.ticks == 500
    assert counts[0x110] >= 450 and counts[0x120] >= 90 and counts[0x130] >= 45
    assert runtime.stats.received > 50
    assert node.truth().spool_left > 0.2  # the peer's commands reached the valves


@pytest.mark.parametrize(("stall_s", "duration_s", "unsent", "resyncs"),
                         [(0.3, 0.5, (240, 400), (0, 0)), (2.5, 1.5, (940, 1400), (1490, 1510))])
def test_runtime_runs_through_a_stall(stall_s: float, duration_s: float,
                                      unsent: tuple[int, int], resyncs: tuple[int, int]) -> None:
    """The process is not scheduled for ``stall_s`` (a clock that jumps at node time 0.1 s):
    the missed ticks still run, unsent, so node time keeps up with wall time; only what lies
    beyond MAX_CATCH_UP_S (1 s) is skipped (resyncs). Unsent: at least the ticks more
    than MAX_LAG_S (50 ms) behind; how many more depends on how fast this machine runs
    them back to back (at most every tick after the stall). The frames that are sent pass
    the E2E checks in order (no counter jump)."""
    offset = [0.0]

    def clock() -> float:
        return time.perf_counter() + offset[0]

    def stall(node: VehicleNode, t: float) -> None:
        if abs(t - 0.1) < 1e-9:
            offset[0] += stall_s

    channel = f"wecs-test-{uuid.uuid4().hex}"
    node = VehicleNode(SCENARIO)
    with can.Bus(interface="virtual", channel=channel) as node_bus, \
            can.Bus(interface="virtual", channel=channel) as peer:
        runtime = NodeRuntime(node, node_bus, duration_s=duration_s, clock=clock,
                              on_step=stall)
        runtime.run()
        sent = 0
        validator = FrameValidator(CODEC)
        while (msg := peer.recv(timeout=0.0)) is not None:
            sent += 1
            validator.validate(msg.arbitration_id, bytes(msg.data))
    stats = runtime.stats
    # the unsent ticks built no frames: every frame sent continues its counter sequence
    assert sum(s.rejected_total for s in validator.stats.values()) == 0
    assert stats.ticks == round(duration_s * 1000) and runtime.on_step is not None
    assert unsent[0] <= stats.unsent_ticks <= unsent[1], stats
    assert resyncs[0] <= stats.resyncs <= resyncs[1], stats
    # 1000 + 200 + 100 frames per second of sending ticks (MotorSpeeds, Attitude, LoadPressures)
    sending = stats.ticks - stats.unsent_ticks
    assert 1.2 * sending <= sent <= 1.35 * sending + 3


def test_commands_that_arrived_in_a_stall_reach_the_valves_at_their_arrival() -> None:
    """The peer commands every 1 ms; the node is not scheduled for 0.3 s (the clock jumps at
    node time 0.1 s) while 300 commands arrive, 1 ms apart (their bus timestamps). The
    catch-up ticks hand each to the node at its arrival: the valve watchdog (50 ms) never
    sees the stream die, and the spools follow the commands (at node time 0.25 s the one
    that arrived 150 ms into the stall, 0.451; all at once would give the last, 0.6)."""
    offset = [0.0]
    counter = TxCounter()

    def clock() -> float:
        return time.perf_counter() + offset[0]

    def command(spool: float, stamp: float | None = None) -> can.Message:
        msg = CODEC.encode_message("ValveCommand", {"Mode": 1, "LeftSpool": spool,
                                                    "RightSpool": spool}, counter.next())
        if stamp is not None:
            msg.timestamp = stamp
        return msg

    channel = f"wecs-test-{uuid.uuid4().hex}"
    node = VehicleNode(SCENARIO)
    timeouts_before: list[int] = []
    mid_stall: list[tuple[float, float]] = []
    with can.Bus(interface="virtual", channel=channel) as node_bus, \
            can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as peer:
        def hook(node: VehicleNode, t: float) -> None:
            if abs(t - 0.1) < 1e-9:
                timeouts_before.append(node.stats.valve_timeouts)
                offset[0] += 0.3
                now = time.time()
                for j in range(300):  # arrived during the stall, the last at 0.6
                    peer.send(command(0.3 + 0.001 * j + 0.001, now - 0.3 + 0.001 * j))
            elif t < 0.1 or t > 0.4:
                peer.send(command(0.6, time.time()))
            if abs(t - 0.25) < 1e-9:
                mid_stall.append(node.spools(t))

        runtime = NodeRuntime(node, node_bus, duration_s=0.5, clock=clock, on_step=hook)
        runtime.run()
    assert runtime.stats.unsent_ticks > 200  # it did catch up
    assert node.stats.valve_timeouts == timeouts_before[0]
    # ± 15 ms of commands: how long after its due time the stalled tick's hook ran
    assert mid_stall == [pytest.approx((0.451, 0.451), abs=0.015)]


def test_step_offset_moves_the_step_not_the_frames() -> None:
    """With ``step_offset_s`` every step of a sending tick begins at least that long after
    the tick's due time (the frames go out at the due time, as without offset), and the run
    is otherwise the same: every tick steps, the frames keep their E2E sequence."""
    offset_s = 4e-4
    origin: list[float] = []

    def clock() -> float:
        t = time.perf_counter()
        if not origin:
            origin.append(t)
        return t

    phases: list[float] = []

    def on_step(node: VehicleNode, t_end: float) -> None:
        due = origin[0] + (t_end - node.period_s)
        phases.append(time.perf_counter() - due)

    channel = f"wecs-test-{uuid.uuid4().hex}"
    node = VehicleNode(SCENARIO)
    with can.Bus(interface="virtual", channel=channel) as node_bus, \
            can.Bus(interface="virtual", channel=channel) as peer:
        runtime = NodeRuntime(node, node_bus, duration_s=0.3, clock=clock, on_step=on_step,
                              step_offset_s=offset_s)
        runtime.run()
        validator = FrameValidator(CODEC)
        while (msg := peer.recv(timeout=0.0)) is not None:
            validator.validate(msg.arbitration_id, bytes(msg.data))
    assert runtime.stats.ticks == 300 == len(phases)
    assert runtime.stats.unsent_ticks == 0 or runtime.stats.max_lateness_s > 0.05
    assert min(phases) >= offset_s  # the step never starts before its offset (on_step follows it)
    assert sum(s.rejected_total for s in validator.stats.values()) == 0
    with pytest.raises(ValueError, match="step_offset_s"):
        NodeRuntime(node, node_bus, step_offset_s=node.period_s)


def test_cli_parser_and_bus_kwargs() -> None:
    args = build_parser().parse_args(["--channel", "vcan0", "--fault", "stop:Attitude@1",
                                      "--fault", "stick:left@2=0.1"])
    assert bus_kwargs(args) == {"channel": "vcan0"}
    assert args.fault == ["stop:Attitude@1", "stick:left@2=0.1"]
    args = build_parser().parse_args(["-i", "socketcan", "-c", "can0", "-b", "1000000"])
    assert bus_kwargs(args) == {"interface": "socketcan", "channel": "can0", "bitrate": 1000000}


@pytest.mark.parametrize("argv", [
    ["--fault", "stop:Nothing@1"], ["--scenario", "no-such-scenario"], ["--duration", "-1"],
])
def test_cli_bad_arguments_exit_2_one_line(argv: list[str], capsys: pytest.CaptureFixture[str],
                                           ) -> None:
    assert main(["--interface", "virtual", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wecs-sim: error: ") and "\n" not in err


def test_cli_bad_flag_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--bogus"])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("wecs-sim: error: ") and "\n" not in err


def test_cli_runs_for_duration_on_virtual() -> None:
    assert main(["--interface", "virtual", "--channel", f"x-{uuid.uuid4().hex}",
                 "--duration", "0.2", "--fault", "crc:Attitude@0.1", "--log-level",
                 "WARNING"]) == 0


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_cli_signal_exits_cleanly(signum: int) -> None:
    script = Path(sys.executable).with_name("wecs-sim")
    proc = subprocess.Popen([str(script), "--interface", "virtual", "--channel", "sig-test"],
                            stderr=subprocess.PIPE, text=True, env={**os.environ})
    try:
        # wait until the node is up (its handlers are installed before this line is
        # logged), however long the imports take on a loaded machine
        assert proc.stderr is not None
        head = []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            line = proc.stderr.readline()
            head.append(line)
            if not line or " scenario " in line:
                break
        assert proc.poll() is None, "".join(head)
        time.sleep(0.3)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "ticks" in err
