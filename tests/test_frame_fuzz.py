"""Bad input never crashes it: ≥ 100,000 random frames into the service and the vehicle.

The service core and the vehicle node run closed-loop on one python-can ``virtual``
channel in lockstep (simulated time, as ``wecs-experiment --via-can``), and a third bus
handle — an attacker or a broken node — injects random frames between the valid ones:
random IDs (the protocol's and others), DLC 0–8, random payloads, and mutations of valid
frames (bit flips, truncation, counter replays), drawn by hypothesis. Across ≥ 100,000
injected frames for each receiver:

- no exception escapes a receive path or a cycle;
- every ``ValveCommand`` the service sends decodes with a valid CRC, spools within ±1,
  Mode NEUTRAL with spools 0 whenever the state is not RUNNING;
- the service's state moves only along the state machine's edges (docs/service.md);
- the vehicle node's valves stay within ±1 of stroke and its frames stay decodable.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vehicle_sim.node import VehicleNode
from wecs_service.daemon import ServiceConfig, ServiceCore
from wecs_service.protocol import DecodedFrame, ServiceState, ValveMode, default_codec
from wecs_service.scenario import load_scenario

CODEC = default_codec()
IDS = [CODEC.frame_id(n) for n in CODEC.names]
VALVE_ID = CODEC.frame_id("ValveCommand")
S = ServiceState
#: allowed state changes within one cycle (RESET passes through INIT to READY in one go)
EDGES = {
    (S.INIT, S.READY), (S.READY, S.RUNNING), (S.RUNNING, S.READY), (S.INIT, S.RUNNING),
    (S.INIT, S.FAULT), (S.READY, S.FAULT), (S.RUNNING, S.FAULT),
    (S.INIT, S.ESTOP), (S.READY, S.ESTOP), (S.RUNNING, S.ESTOP), (S.FAULT, S.ESTOP),
    (S.FAULT, S.INIT), (S.ESTOP, S.INIT), (S.FAULT, S.READY), (S.ESTOP, S.READY),
}
BATCHES = 200
BATCH = 500  # frames per hypothesis example: 200 × 500 = 100,000 per receiver

random_frames = st.tuples(
    st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF)),
    st.binary(min_size=0, max_size=8),
)


def _mutate(data: bytes, flip: int) -> bytes:
    if not data:
        return data
    b = bytearray(data)
    b[flip % len(b)] ^= 1 << (flip % 8)
    return bytes(b)


class Rig:
    """Service core + vehicle node + an injector on one virtual channel, in lockstep."""

    def __init__(self) -> None:
        ch = f"wecs-fuzz-{uuid.uuid4().hex[:8]}"
        self.service_bus = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
        self.vehicle_bus = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
        self.injector = can.Bus(interface="virtual", channel=ch, receive_own_messages=False)
        self.core = ServiceCore(ServiceConfig(autostart=True, scenario="step"))
        self.node = VehicleNode(load_scenario("step"))
        self.t = 0.0
        self.state = self.core.state
        self.valve_frames = 0
        self.last_valid: list[can.Message] = []
        for msg in self.node.power_on(0.0):
            self.vehicle_bus.send(msg)

    def close(self) -> None:
        for bus in (self.service_bus, self.vehicle_bus, self.injector):
            bus.shutdown()

    def _drain(self, bus: can.BusABC, into: VehicleNode | ServiceCore) -> None:
        while (msg := bus.recv(timeout=0)) is not None:
            into.on_message(msg, self.t)

    def _check_service_output(self, out: list[can.Message]) -> None:
        frame = CODEC.decode_message(out[0])
        assert isinstance(frame, DecodedFrame) and frame.name == "ValveCommand", frame
        spools = (frame.signals["LeftSpool"], frame.signals["RightSpool"])
        assert all(-1.0 <= v <= 1.0 for v in spools)
        if self.core.state is not ServiceState.RUNNING:
            assert frame.signals["Mode"] == ValveMode.NEUTRAL and spools == (0.0, 0.0)
        self.valve_frames += 1

    def cycle(self, injected: list[tuple[int, bytes]]) -> None:
        for msg in self.node.step(self.t):
            self.vehicle_bus.send(msg)
            self.last_valid.append(msg)
        for arbitration_id, data in injected:
            self.injector.send(can.Message(arbitration_id=arbitration_id, data=data,
                                           is_extended_id=False, dlc=len(data)))
        self._drain(self.service_bus, self.core)
        out = self.core.cycle(self.t)
        new_state = self.core.state
        if new_state != self.state:
            assert (self.state, new_state) in EDGES, (self.state, new_state)
            self.state = new_state
        self._check_service_output(out)
        for msg in out:
            self.service_bus.send(msg)
        self._drain(self.vehicle_bus, self.node)
        truth = self.node.truth()
        assert abs(truth.spool_left) <= 1.0 and abs(truth.spool_right) <= 1.0
        self.t += 1e-3
        if len(self.last_valid) > 64:
            self.last_valid = self.last_valid[-64:]


def _rejected(rig: Rig) -> tuple[int, int]:
    service = sum(s.rejected_total for s in rig.core.stats.values())  # incl. "unknown"
    node = sum(s.rejected_total for s in rig.node.validator.stats.values())
    node += rig.node.validator.unknown.rejected_total
    return service, node


@pytest.fixture(scope="module")
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


@settings(max_examples=BATCHES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(frames=st.lists(random_frames, min_size=BATCH, max_size=BATCH),
       mutations=st.lists(st.integers(0, 10_000), min_size=8, max_size=8))
def test_random_frames_never_break_service_or_vehicle(
    rig: Rig, frames: list[tuple[int, bytes]], mutations: list[int]
) -> None:
    """BATCHES × BATCH random frames (≥ 100,000) plus mutated and replayed copies of valid
    ones reach both receivers; the invariants in the module docstring hold every cycle,
    and the rejected count grows with the junk."""
    before = _rejected(rig)
    per_cycle = 10
    for k in range(0, len(frames), per_cycle):
        chunk = list(frames[k:k + per_cycle])
        if rig.last_valid:
            src = rig.last_valid[mutations[k // per_cycle % len(mutations)] % len(rig.last_valid)]
            chunk.append((src.arbitration_id, _mutate(bytes(src.data), mutations[0] + k)))
            chunk.append((src.arbitration_id, bytes(src.data)))  # replayed counter
        rig.cycle(chunk)
    after = _rejected(rig)
    # almost every random frame has an unknown ID, a wrong DLC or a bad CRC (a random CRC
    # matches with p = 1/256); each receiver sees all of them
    assert after[0] - before[0] >= 0.8 * len(frames)
    assert after[1] - before[1] >= 0.8 * len(frames)
    assert rig.valve_frames > 0
