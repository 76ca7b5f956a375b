"""The E2E counter monitor and the frame validator (split from tests/test_protocol.py,
whose helpers it uses; the codec fixture is conftest.py's)."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_protocol import _reason, raw_frame  # the shared helpers

from wecs_service.protocol import (
    COUNTER_MODULUS,
    Codec,
    CounterMonitor,
    CounterStatus,
    DecodedFrame,
    E2EState,
    EStopSource,
    FrameValidator,
    Rejection,
    RejectReason,
    TxCounter,
)

# -- counter monitor ------------------------------------------------------------------------


def test_counter_monitor_default_semantics() -> None:
    """Profile 1 counter 0..14 (delta mod 15), default max_delta 2."""
    monitor = CounterMonitor()
    assert monitor.max_delta == 2
    assert monitor.check(13) is CounterStatus.INITIAL  # first frame accepted
    assert monitor.check(14) is CounterStatus.OK
    assert monitor.check(0) is CounterStatus.OK  # wrap 14 -> 0
    assert monitor.check(0) is CounterStatus.REPEATED
    assert monitor.last == 0
    assert monitor.check(2) is CounterStatus.OK_SOME_LOST  # one lost frame: accepted
    assert monitor.lost == 1
    assert monitor.check(5) is CounterStatus.WRONG_SEQUENCE  # two lost: rejected
    assert monitor.check(6) is CounterStatus.OK  # resynced on 5
    assert monitor.check(5) is CounterStatus.WRONG_SEQUENCE  # going back is a jump of 14
    assert monitor.check(14) is CounterStatus.WRONG_SEQUENCE  # 5 -> 14: delta 9
    assert monitor.check(1) is CounterStatus.OK_SOME_LOST  # 14 -> 1 over the wrap: delta 2
    monitor.resync()
    assert monitor.check(9) is CounterStatus.INITIAL
    assert monitor.lost == 2
    assert all(s.accepted for s in (CounterStatus.INITIAL, CounterStatus.OK,
                                    CounterStatus.OK_SOME_LOST))
    assert not CounterStatus.REPEATED.accepted and not CounterStatus.WRONG_SEQUENCE.accepted
    assert CounterStatus.INITIAL.state is E2EState.OK
    assert CounterStatus.WRONG_SEQUENCE.state is E2EState.WRONG_SEQUENCE


def test_counter_monitor_max_delta_counts_lost_frames() -> None:
    monitor = CounterMonitor(max_delta=3)
    assert monitor.check(0) is CounterStatus.INITIAL
    assert monitor.check(3) is CounterStatus.OK_SOME_LOST  # two lost
    assert monitor.check(4) is CounterStatus.OK
    assert monitor.check(8) is CounterStatus.WRONG_SEQUENCE
    assert monitor.lost == 2
    one = CounterMonitor(max_delta=1)
    assert one.check(0) is CounterStatus.INITIAL
    assert one.check(2) is CounterStatus.WRONG_SEQUENCE


@pytest.mark.parametrize("max_delta", [0, 15, 16, -1])
def test_counter_monitor_rejects_bad_configuration(max_delta: int) -> None:
    with pytest.raises(ValueError):
        CounterMonitor(max_delta)
    with pytest.raises(ValueError):
        CounterMonitor().check(15)


@given(st.integers(0, COUNTER_MODULUS - 1), st.integers(1, 200))
def test_consecutive_counters_are_always_accepted(start: int, count: int) -> None:
    tx = TxCounter(start)
    monitor = CounterMonitor()
    assert all(monitor.check(tx.next()).accepted for _ in range(count))
    assert monitor.lost == 0


def test_tx_counter_wraps() -> None:
    tx = TxCounter(13)
    assert [tx.next() for _ in range(4)] == [13, 14, 0, 1]
    with pytest.raises(ValueError):
        TxCounter(15)


# -- validator ------------------------------------------------------------------------------


def test_validator_counts_and_follows_sequence_through_bad_values(codec: Codec) -> None:
    rx = FrameValidator(codec)
    ok = {"LeftSpeed": 1.0, "RightSpeed": 1.0}
    assert isinstance(rx.validate(0x110, codec.encode("MotorSpeeds", ok, 0)), DecodedFrame)
    bad_value = raw_frame(codec, "MotorSpeeds", {"LeftSpeed": 31_000}, counter=1)
    assert _reason(rx.validate(0x110, bad_value)) is RejectReason.OUT_OF_RANGE
    # The out-of-range frame had a valid CRC: its counter was followed, 2 is not a jump.
    assert isinstance(rx.validate(0x110, codec.encode("MotorSpeeds", ok, 2)), DecodedFrame)
    assert _reason(rx.validate(0x999, b"")) is RejectReason.UNKNOWN_ID
    assert rx.unknown.rejected == {RejectReason.UNKNOWN_ID: 1}
    flat = rx.stats["MotorSpeeds"].as_dict()
    assert flat["received"] == 3 and flat["accepted"] == 2 and flat["rejected_out_of_range"] == 1
    rx.reset_stats()
    assert rx.stats["MotorSpeeds"].received == 0 and rx.unknown.received == 0


def test_validator_follows_estop_counter_per_source(codec: Codec) -> None:
    rx = FrameValidator(codec)

    def estop(source: EStopSource, counter: int) -> DecodedFrame | Rejection:
        return rx.validate(0x010, codec.encode("EStop", {"Active": 1, "Source": source}, counter))

    assert isinstance(estop(EStopSource.HOST, 0), DecodedFrame)
    assert isinstance(estop(EStopSource.VEHICLE, 9), DecodedFrame)  # own sequence
    assert isinstance(estop(EStopSource.HOST, 1), DecodedFrame)
    assert isinstance(estop(EStopSource.VEHICLE, 10), DecodedFrame)
    assert _reason(estop(EStopSource.VEHICLE, 10)) is RejectReason.REPEATED_COUNTER


def test_validator_resync_and_max_delta(codec: Codec) -> None:
    rx = FrameValidator(codec, max_delta_counter=2)

    def frame(counter: int) -> bytes:
        return codec.encode("LoadPressures", {"LeftPressure": 1, "RightPressure": 2}, counter)

    assert isinstance(rx.validate(0x130, frame(0)), DecodedFrame)
    assert isinstance(rx.validate(0x130, frame(2)), DecodedFrame)  # one lost, accepted
    assert rx.stats["LoadPressures"].lost == 1
    rx.resync("LoadPressures")
    assert isinstance(rx.validate(0x130, frame(12)), DecodedFrame)  # accepted after resync
    with pytest.raises(ValueError):
        FrameValidator(codec, max_delta_counter=0)
