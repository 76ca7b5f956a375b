"""LightVirtualBus: python-can's virtual bus with a cheaper copy — same frames delivered."""

from __future__ import annotations

import uuid

import can
import pytest
from can.interfaces.virtual import VirtualBus
from hypothesis import given, settings
from hypothesis import strategies as st

from wecs_service.daemon.virtual_bus import LightVirtualBus

FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc",
          "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator", "channel")


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    extended = draw(st.booleans())
    fd = draw(st.booleans())
    data = draw(st.binary(min_size=0, max_size=64 if fd else 8))
    if fd:  # CAN FD payload lengths
        size = next(n for n in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
                    if n >= len(data))
        data = data + bytes(size - len(data))
    return can.Message(
        timestamp=draw(st.floats(0, 1e9)),
        arbitration_id=draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF)),
        is_extended_id=extended, data=data, is_fd=fd,
        bitrate_switch=fd and draw(st.booleans()),
        error_state_indicator=fd and draw(st.booleans()),
    )


def _pair(cls: type[VirtualBus], channel: str = "",
          **kwargs: object) -> tuple[VirtualBus, VirtualBus]:
    channel = channel or f"wecs-test-{uuid.uuid4().hex}"
    return cls(channel=channel, **kwargs), VirtualBus(channel=channel)


@settings(max_examples=200, deadline=None)
@given(frames())
def test_delivers_what_the_virtual_bus_delivers(msg: can.Message) -> None:
    got = []
    channel = f"wecs-test-{uuid.uuid4().hex}"
    for cls in (VirtualBus, LightVirtualBus):
        sender, receiver = _pair(cls, channel, preserve_timestamps=True)
        try:
            sender.send(msg)
            rx = receiver.recv(timeout=0.0)
            assert rx is not None and receiver.recv(timeout=0.0) is None
            assert sender.recv(timeout=0.0) is None  # no own frames by default
            got.append(rx)
        finally:
            sender.shutdown()
            receiver.shutdown()
    plain, light = got
    for name in FIELDS:
        assert getattr(light, name) == getattr(plain, name), name
    assert light.timestamp == plain.timestamp == msg.timestamp
    assert light.is_rx and light.channel == channel


def test_copy_is_independent_and_own_frames_are_marked_tx() -> None:
    sender, receiver = _pair(LightVirtualBus, receive_own_messages=True)
    try:
        msg = can.Message(arbitration_id=0x101, is_extended_id=False, data=[1, 2, 3])
        sender.send(msg)
        rx, own = receiver.recv(timeout=0.0), sender.recv(timeout=0.0)
        assert rx is not None and own is not None
        rx.data[0] = 99  # a receiver that mutates its frame changes nobody else's
        assert own.data == bytearray([1, 2, 3]) and msg.data == bytearray([1, 2, 3])
        assert rx.is_rx and not own.is_rx
        assert rx.timestamp > 0  # stamped at send (preserve_timestamps off)
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_full_queue_and_closed_bus_raise() -> None:
    channel = f"wecs-test-{uuid.uuid4().hex}"
    sender = LightVirtualBus(channel=channel)
    receiver = VirtualBus(channel=channel, rx_queue_size=1)
    try:
        msg = can.Message(arbitration_id=0x101, is_extended_id=False, data=[1])
        sender.send(msg, timeout=0.01)
        with pytest.raises(can.CanOperationError, match="one or more recipients"):
            sender.send(msg, timeout=0.01)
    finally:
        receiver.shutdown()
        sender.shutdown()
    with pytest.raises(can.CanOperationError):
        sender.send(msg)


def test_poll_returns_frames_in_order_then_none_and_honours_filters() -> None:
    channel = f"wecs-test-{uuid.uuid4().hex}"
    sender, receiver = LightVirtualBus(channel=channel), LightVirtualBus(channel=channel)
    try:
        assert receiver.recv(timeout=0) is None and receiver.recv(timeout=0.0) is None
        for i in range(5):
            sender.send(can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=[i]))
        got = [receiver.recv(timeout=0) for _ in range(6)]
        assert [m.arbitration_id for m in got[:5] if m is not None] == [0x100 + i
                                                                        for i in range(5)]
        assert got[5] is None
        receiver.set_filters([{"can_id": 0x102, "can_mask": 0x7FF}])
        for i in range(5):
            sender.send(can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=[i]))
        # python-can's recv(0) looks at one frame and drops it if it does not match
        polled = [receiver.recv(timeout=0) for _ in range(5)]
        assert [m.arbitration_id for m in polled if m is not None] == [0x102]
        assert receiver.recv(timeout=0.01) is None  # with a timeout: python-can's recv
    finally:
        sender.shutdown()
        receiver.shutdown()
    with pytest.raises(can.CanOperationError):
        receiver.recv(timeout=0)
