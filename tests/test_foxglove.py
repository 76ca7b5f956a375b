"""``wecs-foxglove``: zenoh telemetry → a Foxglove WebSocket server, read by a client.

A zenoh router on a free loopback port carries a replay of a 3 s lockstep record (state,
status, events, in a loop) and the truth of a simulated vehicle (``TruthPublisher``).
``wecs-foxglove`` runs as its own process (port 0: any free one, read from its first
line). The client speaks the Foxglove WebSocket protocol v1: it offers the subprotocols
``foxglove.sdk.v1`` (the name foxglove-sdk's server accepts; it refuses the old name with
HTTP 400 "Missing expected sec-websocket-protocol header") and ``foxglove.websocket.v1``
(the same protocol under its former name), reads ``serverInfo`` and ``advertise``,
subscribes to every advertised channel and must receive at least one message on each.

The client subscribes 0.2 s after an advertisement, as an app does once a panel asks
for the topic: foxglove-sdk 0.30 can answer a subscription sent within microseconds of
the advertisement of a channel created while the client is connected with "Unknown
channel ID: N" (its own race: the advertisement goes out before the channel is in the
client's table; 1 run in ~4 here when subscribing at once). Such a status is answered
by subscribing again.
"""

from __future__ import annotations

import json
import re
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from websockets.sync.client import connect

from vehicle_sim.node import VehicleNode
from vehicle_sim.truth_publisher import TruthPublisher
from wecs_experiments.recorded_run import record_via_can
from wecs_service.daemon.record import TELEMETRY_FILE, read_telemetry
from wecs_service.records.foxglove_cli import build_parser
from wecs_service.records.replay import Replayer, replay_plan
from wecs_service.scenario import load_scenario
from wecs_service.telemetry.zconfig import make_config

BIN = Path(sys.executable).parent
ROBOT = "wecs-1"
EXPECTED = {f"/wecs/{ROBOT}/{t}" for t in (
    "pose", "status", "events", "plot/speeds", "plot/heading", "plot/valves", "plot/observer",
    "plot/reference", "plot/truth")}
SUBPROTOCOLS: list[Any] = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
"""What the client offers: the protocol's current name and its former one."""
SUBSCRIBE_AFTER_S = 0.2
"""The client subscribes this long after a channel's advertisement (see the module)."""
MESSAGE_DATA = 0x01
"""Opcode of a server's binary message-data frame (Foxglove WebSocket protocol v1)."""


def test_parser_alone() -> None:
    args = build_parser().parse_args(["--port", "0", "--decimate", "5"])
    assert (args.host, args.port, args.decimate) == ("127.0.0.1", 0, 5)
    for bad in (["--host", "0.0.0.0"], ["--host", "10.0.0.5"], ["--port", "70000"],
                ["--decimate", "0"]):
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args(bad)
        assert exc.value.code == 2


def _feed(session: zenoh.Session, endpoint: str, record: Path, stop: threading.Event,
          ) -> list[threading.Thread]:
    plan = replay_plan(read_telemetry(record / TELEMETRY_FILE), source=str(record))
    replayer = Replayer(plan, lambda k, p: session.put(k, p), loop=True,
                        clock=time.monotonic, wait=stop.wait)
    truth = TruthPublisher(ROBOT, make_config([endpoint], []))

    def vehicle() -> None:
        truth.start()
        node = VehicleNode(load_scenario("step"))
        k = 0
        while not stop.wait(0.002):
            for _ in range(2):
                node.step(k * node.period_s)
                k += 1
                truth.on_step(node, k * node.period_s)
        truth.stop()

    threads = [threading.Thread(target=replayer.run, daemon=True),
               threading.Thread(target=vehicle, daemon=True)]
    for t in threads:
        t.start()
    return threads


def test_foxglove_client_receives_every_advertised_channel(
        hub: tuple[zenoh.Session, str], tmp_path: Path) -> None:
    session, endpoint = hub
    record = tmp_path / "rec"
    record_via_can(record, load_scenario("step"), "smc-so", duration_s=3.0, robot_id=ROBOT)
    proc = subprocess.Popen([str(BIN / "wecs-foxglove"), "--port", "0",
                             "--zenoh-connect", endpoint, "--log-level", "WARNING"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    threads: list[threading.Thread] = []
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline()
        assert first.startswith("wecs-foxglove: ws://127.0.0.1:"), first
        url = first.split()[1]
        threads = _feed(session, endpoint, record, stop)
        channels: dict[int, dict[str, Any]] = {}
        subscribed: dict[int, int] = {}  # subscription id → channel id
        received: dict[int, int] = {}  # channel id → messages
        pending: list[tuple[float, int]] = []  # (when, channel id) to subscribe
        statuses: list[str] = []
        server_info: dict[str, Any] = {}
        with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                now = time.monotonic()
                due = [c for when, c in pending if when <= now]
                if due:
                    pending = [(w, c) for w, c in pending if w > now]
                    subs = [{"id": len(subscribed) + i + 1, "channelId": c}
                            for i, c in enumerate(due)]
                    subscribed.update({s["id"]: s["channelId"] for s in subs})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                try:
                    frame = ws.recv(timeout=0.05)
                except TimeoutError:
                    frame = None
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op["op"] == "serverInfo":
                        server_info = op
                    elif op["op"] == "advertise":
                        new = [c for c in op["channels"] if c["id"] not in channels]
                        channels.update({c["id"]: c for c in new})
                        pending += [(now + SUBSCRIBE_AFTER_S, c["id"]) for c in new]
                    elif op["op"] == "status":
                        statuses.append(op.get("message", ""))
                        unknown = re.match(r"Unknown channel ID: (\d+)", op.get("message", ""))
                        if unknown:  # the SDK's race (module docstring): ask again
                            pending.append((now + SUBSCRIBE_AFTER_S, int(unknown.group(1))))
                elif isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
                    sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                    channel = subscribed[sub_id]
                    received[channel] = received.get(channel, 0) + 1
                    assert log_time > 1_700_000_000 * 10**9  # Unix ns (acquisition time)
                topics = {c["topic"] for c in channels.values()}
                if topics >= EXPECTED and set(received) == set(channels):
                    break
        assert server_info.get("name") == "WECS"
        topics = {c["topic"]: c for c in channels.values()}
        assert set(topics) >= EXPECTED, sorted(topics)
        missing = [c["topic"] for i, c in channels.items() if i not in received]
        assert not missing, f"no message on {missing} (server status: {statuses})"
        assert topics[f"/wecs/{ROBOT}/pose"]["schemaName"] == "foxglove.FrameTransform"
        speeds = topics[f"/wecs/{ROBOT}/plot/speeds"]
        assert speeds["encoding"] == "json"
        props = json.loads(speeds["schema"])["properties"]
        assert props["omega_left"]["description"] == "rad/s"
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=10)
        proc.terminate()
        try:
            code = proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
    assert code == 0, proc.stderr.read() if proc.stderr else ""
