"""Zenoh telemetry of the service and the simulator, end to end on loopback.

Each test opens its own zenoh router on a free ``tcp/127.0.0.1`` port (multicast and gossip
off, see ``wecs_service.telemetry.zconfig``); the service runs on a python-can ``virtual``
bus fed by a small test vehicle thread (valid frames at 1 kHz; watchdogs relaxed so a
loaded machine cannot fault it). Assertions are on counts and contents, never on durations.
"""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest
import zenoh

from dashboard.launcher import free_port
from vehicle_sim.node import VehicleNode
from vehicle_sim.node_runtime import NodeRuntime
from vehicle_sim.params import PlantParams
from vehicle_sim.truth_publisher import TruthPublisher, common_mode_inertia
from wecs_service.daemon import ServiceConfig, ServiceCore, ServiceRuntime
from wecs_service.daemon.cli import main as service_main
from wecs_service.protocol import COUNTER_MODULUS, E2EState, default_codec
from wecs_service.scenario import load_scenario
from wecs_service.telemetry import schema
from wecs_service.telemetry.commands import RemotePolicy, wire_service
from wecs_service.telemetry.publisher import DropQueue, TelemetryPublisher
from wecs_service.telemetry.zconfig import (
    DEFAULT_ENDPOINT,
    ZenohConfigError,
    add_zenoh_args,
    config_from_args,
    make_config,
)

CODEC = default_codec()
RELAXED: dict[str, Any] = {
    "speed_timeout_s": 5.0, "attitude_timeout_s": 5.0, "pressure_timeout_s": 5.0,
    # the fake vehicle's readings never change (implausible, tests/test_faults.py), and
    # its thread shares the GIL with the control loop: those detectors are held off too
    "frozen_time_s": 1e3, "plausibility_time_s": 1e3, "late_cycles_fault": 10**6}
KINDS = {"telemetry/state": "state", "status": "status", "events": "events",
         "sim/truth": "truth"}


def free_endpoint() -> str:
    """A loopback TCP endpoint nobody listens on (yet)."""
    return f"tcp/127.0.0.1:{free_port()}"


def wait_for(predicate: Callable[[], bool], timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.01)


class Collector:
    """Everything published under ``wecs/**``: (key, decoded JSON, encoding, rx time)."""

    def __init__(self, session: zenoh.Session, pattern: str = "wecs/**") -> None:
        self.items: list[tuple[str, Any, str, float]] = []
        self.raw: list[bytes] = []
        self.sub = session.declare_subscriber(pattern, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        self.raw.append(raw)
        self.items.append((str(sample.key_expr), json.loads(raw), str(sample.encoding),
                           time.monotonic()))

    def of(self, topic: str) -> list[Any]:
        return [m for k, m, _, _ in list(self.items) if k.split("/", 2)[2] == topic]


class TestVehicle(threading.Thread):
    """Valid MotorSpeeds (1 ms), Attitude (5 ms), LoadPressures (10 ms) until halted."""

    __test__ = False

    def __init__(self, bus: can.BusABC) -> None:
        super().__init__(daemon=True)
        self.bus = bus
        self.halt = threading.Event()
        self.counters: dict[str, int] = {}

    def send(self, name: str, **signals: float) -> None:
        counter = self.counters.get(name, 0)
        self.counters[name] = (counter + 1) % COUNTER_MODULUS
        self.bus.send(can.Message(arbitration_id=CODEC.frame_id(name),
                                  data=CODEC.encode(name, signals, counter),
                                  is_extended_id=False))

    def run(self) -> None:
        k = 0
        while not self.halt.is_set():
            self.send("MotorSpeeds", LeftSpeed=5.0, RightSpeed=5.0)
            if k % 5 == 0:
                self.send("Attitude", Heading=0.0, YawRate=0.0, Pitch=0.0, Roll=0.0)
            if k % 10 == 0:
                self.send("LoadPressures", LeftPressure=3.0, RightPressure=3.0)
            while self.bus.recv(0.0) is not None:
                pass
            k += 1
            time.sleep(0.001)


class Service:
    """ServiceRuntime + TelemetryPublisher + CommandServer on a virtual bus."""

    def __init__(self, endpoint: str | None, *, policy: RemotePolicy | None = None,
                 robot_id: str = "test-1", **publisher_kwargs: Any) -> None:
        channel = f"wecs-tel-{uuid.uuid4().hex}"
        self.service_bus = can.Bus(interface="virtual", channel=channel)
        self.vehicle_bus = can.Bus(interface="virtual", channel=channel)
        config = ServiceConfig(robot_id=robot_id, **RELAXED)
        self.core = ServiceCore(config)
        self.runtime = ServiceRuntime(self.service_bus, self.core)
        self.publisher: TelemetryPublisher | None = None
        if endpoint is not None:
            conf = make_config([endpoint], [])
            self.publisher, self.commands = wire_service(
                self.runtime, conf, policy or RemotePolicy(), **publisher_kwargs)
        self.vehicle = TestVehicle(self.vehicle_bus)

    def __enter__(self) -> Service:
        if self.publisher is not None:
            self.publisher.start()
        self.vehicle.start()
        self.runtime.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.runtime.stop()
        self.vehicle.halt.set()
        self.vehicle.join()
        if self.publisher is not None:
            self.publisher.stop()
        self.service_bus.shutdown()
        self.vehicle_bus.shutdown()


# -- schema and config (pure) ------------------------------------------------------------

def test_columns_and_validator() -> None:
    nan = float("nan")
    n = len(schema.STATE_COLUMNS) - 1
    rows: list[tuple[Any, ...]] = [(0.1, *[nan] * n), (0.2, *[1.0] * n)]
    cols = schema.columns(rows, schema.STATE_COLUMNS)
    assert cols["t"] == [0.1, 0.2] and cols["x_ref"] == [None, 1.0]
    payload = {"schema": schema.STATE_SCHEMA, "robot_id": "r1", "seq": 1,
               "samples": {**cols, "time_ns": [1_797_000_000_000_000_000,
                                               1_797_000_000_001_000_000]}}
    assert schema.validate("state", json.loads(json.dumps(payload, allow_nan=False))) == []
    # version 2 needs the acquisition times; version 1 (old records) did not have them
    untimed = {**payload, "samples": cols}
    assert schema.validate("state", untimed) == ["missing column 'time_ns'"]
    assert schema.validate("state", {**untimed, "schema": "wecs.telemetry.state/1"}) == []
    floats = {**payload, "samples": {**cols, "time_ns": [1.5, 2.5]}}
    assert schema.validate("state", floats) == [
        "column 'time_ns' must hold integers >= 0 (Unix ns)"]
    short = {**payload, "samples": {**cols, "time_ns": [1]}}
    assert schema.validate("state", short) == ["column 'time_ns' has 1 values, 't' 2"]
    event = {"schema": schema.EVENT_SCHEMA, "robot_id": "r1", "t": 1.0, "kind": "state",
             "from": "READY", "to": "RUNNING", "cause": "autostart"}
    assert schema.validate("events", event) == ["missing field 'time_ns'"]
    assert schema.validate("events", {**event, "time_ns": 5}) == []
    assert schema.validate("events", {**event, "schema": "wecs.event/1"}) == []
    broken = {**payload, "samples": {**cols, "u_left": [1.0]}}
    assert any("different lengths" in p for p in schema.validate("state", broken))
    missing = {k: v for k, v in payload.items() if k != "seq"}
    assert schema.validate("state", missing) == ["missing field 'seq'"]
    assert schema.validate("status", {"schema": "x"})  # many problems
    assert schema.validate("reply", {"accepted": True, "reason": "ok"}) == []
    assert schema.validate("command", {"nonce": "n", "time": 1.0, "value": None}) == []
    with pytest.raises(ValueError):
        schema.key("bad/id", "status")
    with pytest.raises(ValueError):
        schema.validate("nonsense", {})


def test_drop_queue_drops_oldest_and_counts() -> None:
    q: DropQueue[int] = DropQueue(3)
    for i in range(5):
        q.push(i)
    assert q.drain() == [2, 3, 4] and q.dropped == 2 and q.drain() == []


def _conf(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def test_zenoh_config_rules(tmp_path: Path) -> None:
    default = make_config()
    assert _conf(default, "mode") == "client"
    assert _conf(default, "connect/endpoints") == [DEFAULT_ENDPOINT]
    assert _conf(default, "listen/endpoints") == []
    for conf in (default, make_config([], ["tcp/127.0.0.1:7447"])):
        assert _conf(conf, "scouting/multicast/enabled") is False
        assert _conf(conf, "scouting/gossip/enabled") is False
        assert _conf(conf, "transport/shared_memory/enabled") is False
    hub = make_config(["tcp/127.0.0.1:7448"], ["tcp/127.0.0.1:7447"])
    assert _conf(hub, "mode") == "router"
    assert _conf(hub, "connect/endpoints") == ["tcp/127.0.0.1:7448"]
    for bad in (["tcp/0.0.0.0:7447"], ["tcp/[::]:7447"], ["nonsense"]):
        with pytest.raises(ZenohConfigError):
            make_config([], bad)
    file = tmp_path / "z.json5"
    file.write_text('{mode: "peer", listen: {endpoints: ["tcp/127.0.0.1:7449"]}, '
                    'scouting: {multicast: {enabled: true}, gossip: {enabled: true}}}')
    from_file = make_config([], [], str(file))
    assert _conf(from_file, "mode") == "peer"
    assert _conf(from_file, "listen/endpoints") == ["tcp/127.0.0.1:7449"]
    assert _conf(from_file, "scouting/multicast/enabled") is False  # forced off
    assert _conf(from_file, "scouting/gossip/enabled") is False
    assert _conf(from_file, "transport/shared_memory/enabled") is False
    file.write_text('{mode: "peer"}')  # zenoh's peer default would listen on [::]:0
    with pytest.raises(ZenohConfigError, match="explicit listen"):
        make_config([], [], str(file))
    import argparse

    parser = argparse.ArgumentParser()
    add_zenoh_args(parser)
    args = parser.parse_args(["--zenoh-connect", "tcp/127.0.0.1:1,tcp/127.0.0.1:2",
                              "--zenoh-connect", "tcp/127.0.0.1:3"])
    assert _conf(config_from_args(args), "connect/endpoints") == [
        "tcp/127.0.0.1:1", "tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]


# -- the service's telemetry -------------------------------------------------------------

def test_state_status_events_arrive_valid_and_complete(hub: tuple[zenoh.Session, str]) -> None:
    session, endpoint = hub
    collector = Collector(session)
    t_before_ns = time.time_ns()
    with Service(endpoint) as svc:
        assert svc.publisher is not None
        wait_for(svc.publisher.connected.is_set)
        wait_for(lambda: len(collector.of("telemetry/state")) > 0)
        window_start = time.monotonic()
        n0 = len(collector.of("telemetry/state"))
        time.sleep(2.0)
        window = time.monotonic() - window_start
        n1 = len(collector.of("telemetry/state"))
        assert svc.runtime.submit_command("start").result(5.0) == ""
        wait_for(lambda: any(m["to"] == "RUNNING" for m in collector.of("events")))
        time.sleep(0.3)
    publisher = svc.publisher
    assert publisher is not None
    pushed = svc.core.cycle_stats.count
    wait_for(lambda: sum(len(m["samples"]["t"]) for m in collector.of("telemetry/state"))
             >= pushed - publisher.drops)
    assert (n1 - n0) / window >= 50.0  # batch rate over ~2 s

    for key, message, encoding, _ in collector.items:
        topic = key.split("/", 2)[2]
        assert key.startswith("wecs/test-1/")
        assert encoding.startswith("application/json")
        assert schema.validate(KINDS[topic], message) == [], (topic, message)
    states = collector.of("telemetry/state")
    assert [m["seq"] for m in states] == list(range(1, len(states) + 1))
    times = [t for m in states for t in m["samples"]["t"]]
    assert publisher.drops == 0 and len(times) == pushed  # every 1 kHz sample, once
    assert times == sorted(times)
    # acquisition times (Unix ns, system clock) beside the run time: one per sample, read
    # in the cycle (so before its batch was put: ≤ the batch's wall_time), in cycle order,
    # all within this test's run
    stamps = [ns for m in states for ns in m["samples"]["time_ns"]]
    assert len(stamps) == len(times) and stamps == sorted(stamps)
    assert all(m["samples"]["time_ns"][-1] <= m["wall_time"] * 1e9 + 1e6 for m in states)
    assert t_before_ns <= stamps[0] and stamps[-1] <= time.time_ns()
    running = [i for m in states for i, x in enumerate(m["samples"]["x_ref"]) if x is not None]
    assert running  # the reference columns are filled while RUNNING

    status = collector.of("status")
    assert len(status) >= 5
    assert {s["state"] for s in status} >= {"READY", "RUNNING"}
    last = status[-1]
    assert last["controller"] == "smc-so" and last["scenario"] == "step"
    assert last["frames"]["MotorSpeeds"]["received"] > 100
    assert last["loop_rate_hz"] > 0 and last["cycle_time_us_p99"] > 0
    assert last["remote_control"] is False

    assert all(t_before_ns <= s["time_ns"] <= time.time_ns() for s in status)
    assert all(t_before_ns <= e["time_ns"] <= time.time_ns() for e in collector.of("events"))
    events = [(e["kind"], e["from"], e["to"]) for e in collector.of("events")]
    assert ("state", "INIT", "READY") in events
    assert ("state", "READY", "RUNNING") in events
    assert ("command", "remote", "start") not in events  # a local submit is no query
    assert events[-1] == ("state", "RUNNING", "INIT")  # shutdown, flushed at stop


def test_liveliness_tokens_of_service_and_sim(hub: tuple[zenoh.Session, str]) -> None:
    session, endpoint = hub
    seen: list[tuple[str, str]] = []
    liveliness = session.liveliness().declare_subscriber(
        "wecs/*/alive/**", lambda s: seen.append((str(s.kind), str(s.key_expr))),
        history=True)
    truth = TruthPublisher("test-1", make_config([endpoint], []))
    truth.start()
    with Service(endpoint) as svc:
        assert svc.publisher is not None
        wait_for(lambda: ("SampleKind.PUT", "wecs/test-1/alive/service") in seen)
        wait_for(lambda: ("SampleKind.PUT", "wecs/test-1/alive/sim") in seen)
        alive = [str(r.ok.key_expr) for r in session.liveliness().get("wecs/test-1/alive/**",
                                                                      timeout=5.0) if r.ok]
        assert sorted(alive) == ["wecs/test-1/alive/service", "wecs/test-1/alive/sim"]
    truth.stop()
    wait_for(lambda: ("SampleKind.DELETE", "wecs/test-1/alive/service") in seen)
    wait_for(lambda: ("SampleKind.DELETE", "wecs/test-1/alive/sim") in seen)
    liveliness.undeclare()


def test_stalled_subscriber_does_not_slow_control(hub: tuple[zenoh.Session, str]) -> None:
    """Cycle counts with and without a stalled subscriber, in interleaved windows of one run
    (so the machine's changing load hits both alike)."""
    session, endpoint = hub
    stall = threading.Event()
    stalls = []

    def stalled(sample: zenoh.Sample) -> None:
        if stall.is_set():  # blocks the router's own receive thread (indirect=False)
            stalls.append(1)
            time.sleep(0.2)

    sub = session.declare_subscriber("wecs/**", zenoh.handlers.Callback(stalled,
                                                                         indirect=False))
    totals = {False: [0, 0], True: [0, 0]}  # stalled? -> [cycles, late]
    with Service(endpoint, max_samples=8) as svc:  # tiny queue: drops forced
        publisher = svc.publisher
        assert publisher is not None
        wait_for(publisher.connected.is_set)
        stats = svc.core.cycle_stats
        for k in range(8):
            on = k % 2 == 1
            stall.set() if on else stall.clear()
            count, late = stats.count, stats.late
            time.sleep(0.4)
            totals[on][0] += stats.count - count
            totals[on][1] += stats.late - late
        stall.clear()
        published = publisher.published["state"]
        wait_for(lambda: publisher.published["state"] > published)  # the publisher goes on
    sub.undeclare()
    (free, free_late), (held, held_late) = totals[False], totals[True]
    assert stalls
    # Generous (this machine's timing is noisy): a control thread held up by publishing
    # would run a handful of cycles in a stalled window, nearly all late.
    assert held >= 0.5 * free
    assert held_late / held <= free_late / free + 0.3
    assert publisher.samples.dropped > 0 and publisher.drops > 0


def test_zenoh_unreachable_control_runs_drops_counted(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING)
    nobody = free_endpoint()
    with Service(nobody, retry_period_s=0.2) as svc:
        assert svc.publisher is not None
        time.sleep(1.0)
        assert svc.runtime.submit_command("start").result(5.0) == ""
        wait_for(lambda: svc.publisher is not None and svc.publisher.drops > 500)
        assert svc.core.state.name == "RUNNING"
    assert svc.publisher is not None
    assert svc.core.cycle_stats.count > 500
    assert svc.publisher.open_failures >= 2 and not svc.publisher.connected.is_set()
    assert svc.publisher.published["state"] == 0
    assert "cannot open zenoh session" in caplog.text


def test_router_down_and_back(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    endpoint = free_endpoint()
    router = zenoh.open(make_config([], [endpoint]))
    first = Collector(router)
    with Service(endpoint) as svc:
        publisher = svc.publisher
        assert publisher is not None
        wait_for(lambda: len(first.of("telemetry/state")) > 5)
        router.close()
        wait_for(lambda: publisher.outages == 1)
        drops = publisher.drops
        wait_for(lambda: publisher.drops > drops + 200)  # dropped while down, counted
        count = svc.core.cycle_stats.count
        wait_for(lambda: svc.core.cycle_stats.count > count + 200)  # control runs on
        router = zenoh.open(make_config([], [endpoint]))
        second = Collector(router)
        wait_for(lambda: len(second.of("telemetry/state")) > 5, timeout_s=20.0)
    router.close()
    assert "router unreachable" in caplog.text


def test_publisher_hook_failure_never_stops_control(hub: tuple[zenoh.Session, str]) -> None:
    _, endpoint = hub
    with Service(endpoint) as svc:
        def broken(core: ServiceCore, t: float, exec_s: float) -> None:
            raise ZeroDivisionError

        svc.runtime.cycle_hook = broken
        count = svc.core.cycle_stats.count
        wait_for(lambda: svc.core.cycle_stats.count > count + 100)
        assert svc.runtime.cycle_hook is None and svc.runtime.error is None


# -- the simulator's truth ---------------------------------------------------------------

def test_truth_batches_and_disturbance_definition(hub: tuple[zenoh.Session, str]) -> None:
    session, endpoint = hub
    collector = Collector(session, "wecs/*/sim/truth")
    truth = TruthPublisher("sim-1", make_config([endpoint], []))
    truth.start()
    wait_for(truth.connected.is_set)
    node = VehicleNode(load_scenario("step"))
    n = 600
    t_before_ns = time.time_ns()
    for k in range(n):  # stepped here, not in real time: the queue takes it all
        node.step(k * node.period_s)
        truth.on_step(node, (k + 1) * node.period_s)
    last = node.truth()
    t_after_ns = time.time_ns()
    truth.stop()
    wait_for(lambda: sum(len(m["samples"]["t"]) for m in collector.of("sim/truth")) >= n)
    batches = collector.of("sim/truth")
    assert all(schema.validate("truth", m) == [] for m in batches)
    assert all(e.startswith("application/json") for _, _, e, _ in collector.items)
    cols = {c: [v for m in batches for v in m["samples"][c]] for c in schema.TRUTH_COLUMNS}
    assert len(cols["t"]) == n and truth.drops == 0
    stamps = [ns for m in batches for ns in m["samples"]["time_ns"]]  # read in on_step
    assert len(stamps) == n and stamps == sorted(stamps)
    assert t_before_ns <= stamps[0] and stamps[-1] <= t_after_ns
    j = common_mode_inertia(PlantParams())
    assert cols["disturbance_left"][-1] == pytest.approx(-last.load_torque_left / j)
    assert cols["x"][-1] == pytest.approx(last.x_m)


def test_node_runtime_on_step_hook_feeds_truth(hub: tuple[zenoh.Session, str]) -> None:
    session, endpoint = hub
    collector = Collector(session, "wecs/*/sim/truth")
    truth = TruthPublisher("sim-2", make_config([endpoint], []))
    truth.start()
    bus = can.Bus(interface="virtual", channel=f"wecs-tel-{uuid.uuid4().hex}")
    runtime = NodeRuntime(VehicleNode(load_scenario("step")), bus, duration_s=0.3,
                          on_step=truth.on_step)
    runtime.start()
    assert runtime.wait(30.0)
    truth.stop()
    bus.shutdown()
    wait_for(lambda: sum(len(m["samples"]["t"]) for m in collector.of("sim/truth"))
             + truth.drops >= runtime.stats.ticks)
    assert runtime.stats.ticks == 300


# -- command lines -----------------------------------------------------------------------

def test_wecs_service_cli_publishes(hub: tuple[zenoh.Session, str]) -> None:
    session, endpoint = hub
    collector = Collector(session)
    channel = f"wecs-tel-{uuid.uuid4().hex}"
    status = service_main(["--interface", "virtual", "--channel", channel, "--duration",
                           "1.0", "--robot-id", "cli-1", "--zenoh-connect", endpoint])
    assert status == 0
    wait_for(lambda: len(collector.of("status")) > 0)
    assert all(k.startswith("wecs/cli-1/") for k, _, _, _ in collector.items)
    assert collector.of("status")[-1]["state"] == "INIT"


@pytest.mark.parametrize("argv", [
    ["--zenoh-listen", "tcp/0.0.0.0:7447"],
    ["--allow-remote-control", "--no-telemetry"],
    ["--robot-id", "a/b"],
])
def test_wecs_service_cli_refuses_bad_zenoh_settings(
        argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    channel = f"wecs-tel-{uuid.uuid4().hex}"
    assert service_main(["--interface", "virtual", "--channel", channel, *argv]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_wecs_sim_cli_flags() -> None:
    from vehicle_sim.node_cli import build_parser, sim_config

    args = build_parser().parse_args(["--robot-id", "r7", "--zenoh-connect",
                                      "tcp/127.0.0.1:7"])
    config = sim_config(args, env={})
    assert config.telemetry and config.robot_id == "r7"
    assert config.zenoh_connect == "tcp/127.0.0.1:7"
    assert _conf(config_from_args(args), "connect/endpoints") == ["tcp/127.0.0.1:7"]
    assert not sim_config(build_parser().parse_args(["--no-telemetry"]), env={}).telemetry


def test_status_counts_e2e_states_per_protected_message() -> None:
    """The status ``frames`` carry, per E2E-protected message, the frames by check state
    (one lost MotorSpeeds frame is OK_SOME_LOST, a repeated one REPEATED, a cut one ERROR);
    the schema accepts it and refuses an entry with a state missing."""
    codec = default_codec()
    core = ServiceCore(ServiceConfig(robot_id="e2e-1"))
    fid = codec.frame_id("MotorSpeeds")
    zero = {"LeftSpeed": 0.0, "RightSpeed": 0.0}
    for t, counter in enumerate((0, 1, 3, 3, 4)):  # 2 lost, 3 repeated
        core.on_frame(fid, codec.encode("MotorSpeeds", zero, counter), t * 1e-3)
    core.on_frame(fid, codec.encode("MotorSpeeds", zero, 5)[:-1], 0.005)  # DLC 5
    pub = TelemetryPublisher("e2e-1", make_config())
    for k in range(pub.status_every):
        core.cycle(k * 1e-3)
        pub.on_cycle(core, k * 1e-3, 1e-4)
    status = pub.status_message()
    assert schema.validate("status", status) == []
    frames = status["frames"]
    assert frames["MotorSpeeds"]["e2e"] == {"ok": 3, "ok_some_lost": 1, "repeated": 1,
                                            "wrong_sequence": 0, "error": 1}
    assert frames["MotorSpeeds"]["received"] == 6 and frames["MotorSpeeds"]["invalid"] == 2
    assert "e2e" not in frames["ServiceStatus"] and "e2e" not in frames["unknown"]
    assert set(frames["Attitude"]["e2e"]) == set(schema.E2E_STATES)
    assert schema.E2E_STATES == tuple(state.value for state in E2EState)
    del frames["MotorSpeeds"]["e2e"]["error"]
    assert schema.validate("status", status) != []
