"""The codec against the DBC: encode/decode round trips and fuzzing of the decoder
(split from tests/test_protocol.py, whose helpers it uses).
"""

from __future__ import annotations

import math
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_protocol import (  # the shared helpers (the codec fixture: conftest.py)
    EXPECTED_IDS,
    SETTINGS,
    _reason,
    with_crc,
)

from wecs_service.protocol import (
    COUNTER_MODULUS,
    Codec,
    DecodedFrame,
    FrameEncodeError,
    Rejection,
    RejectReason,
    default_codec,
    frame_crc,
)

# -- round trip -----------------------------------------------------------------------------


def _value_strategy(signal: Any) -> st.SearchStrategy[float]:
    if signal.choices:
        return st.sampled_from(sorted(int(k) for k in signal.choices))
    if signal.scale == 1 and signal.offset == 0:
        return st.integers(int(signal.minimum), int(signal.maximum))
    return st.floats(signal.minimum, signal.maximum, allow_nan=False, allow_infinity=False)


def _message_strategy() -> st.SearchStrategy[tuple[str, dict[str, float], int]]:
    codec = default_codec()

    def for_message(name: str) -> st.SearchStrategy[tuple[str, dict[str, float], int]]:
        message = codec.message(name)
        values = st.fixed_dictionaries(
            {s: _value_strategy(message.get_signal_by_name(s)) for s in codec.signal_names(name)}
        )
        return st.tuples(st.just(name), values, st.integers(0, COUNTER_MODULUS - 1))

    return st.sampled_from(codec.names).flatmap(for_message)


@SETTINGS
@given(_message_strategy())
def test_round_trip_within_one_scale_step(case: tuple[str, dict[str, float], int]) -> None:
    codec = default_codec()
    name, signals, counter = case
    data = codec.encode(name, signals, counter)
    assert len(data) == codec.message(name).length
    result = codec.decode(codec.frame_id(name), data)
    assert isinstance(result, DecodedFrame), result
    assert result.counter == (counter if codec.is_protected(name) else None)
    for key, value in signals.items():
        scale = codec.message(name).get_signal_by_name(key).scale
        assert abs(result.signals[key] - value) <= scale * (0.5 + 1e-6), key


@SETTINGS
@given(
    st.floats(-1.2, 1.2) | st.sampled_from([math.nan, math.inf, -math.inf, 1.0, -1.0]),
    st.floats(-1.2, 1.2),
    st.integers(0, 2),
)
def test_encode_range_check_agrees_with_cantools_strict(
    left: float, right: float, mode: int
) -> None:
    codec = default_codec()
    signals = {"Mode": mode, "LeftSpool": left, "RightSpool": right}
    try:
        reference = codec.message("ValveCommand").encode(
            {**signals, "Crc": 0, "Counter": 4}, strict=True
        )
    except Exception:  # noqa: BLE001 - any cantools refusal
        reference = None
    if reference is None:
        with pytest.raises(FrameEncodeError):
            codec.encode("ValveCommand", signals, 4)
    else:
        assert codec.encode("ValveCommand", signals, 4)[1:] == reference[1:]


# -- fuzzing the decoder --------------------------------------------------------------------


def _assert_accepted_frame_is_valid(codec: Codec, arbitration_id: int, data: bytes) -> None:
    name = codec.name_of(arbitration_id)
    assert name is not None
    message: Any = codec.message(name)
    assert len(data) == message.length
    if codec.is_protected(name):
        assert data[0] == frame_crc(codec.data_id(name) or 0, data)
    raw = message.decode(data, decode_choices=False)
    for signal in message.signals:
        assert signal.minimum - 1e-9 <= raw[signal.name] <= signal.maximum + 1e-9


@SETTINGS
@given(
    st.integers(-10, 0x800) | st.sampled_from(sorted(EXPECTED_IDS.values())),
    st.binary(max_size=8),
)
def test_decode_never_raises_on_random_frames(arbitration_id: int, data: bytes) -> None:
    codec = default_codec()
    result = codec.decode(arbitration_id, data)
    assert isinstance(result, DecodedFrame | Rejection)
    if isinstance(result, DecodedFrame):
        _assert_accepted_frame_is_valid(codec, arbitration_id, data)


@SETTINGS
@given(st.sampled_from(sorted(EXPECTED_IDS.values())), st.data())
def test_decode_accepts_random_payload_with_right_crc_iff_in_range(
    arbitration_id: int, draw: st.DataObject
) -> None:
    codec = default_codec()
    name = codec.name_of(arbitration_id)
    assert name is not None
    message: Any = codec.message(name)
    data = draw.draw(st.binary(min_size=message.length, max_size=message.length))
    if codec.is_protected(name):
        data = with_crc(codec, name, data)
        if data[1] & 0x0F == 15:  # not a Profile 1 counter: rejected before the values
            assert _reason(codec.decode(arbitration_id, data)) is RejectReason.BAD_COUNTER
            return
    raw = message.decode(data, decode_choices=False)
    in_range = all(
        s.minimum - 1e-9 <= raw[s.name] <= s.maximum + 1e-9
        and (not s.choices or raw[s.name] in s.choices)
        for s in message.signals
    )
    result = codec.decode(arbitration_id, data)
    assert isinstance(result, DecodedFrame) == in_range
    if not in_range:
        assert isinstance(result, Rejection) and result.reason is RejectReason.OUT_OF_RANGE


@pytest.mark.parametrize("bad", [None, "text", 3.5, [1, 2, 300], object()])
def test_decode_never_raises_on_bad_input_types(codec: Codec, bad: Any) -> None:
    result = codec.decode(0x110, bad)
    assert isinstance(result, Rejection)
    assert result.reason in (RejectReason.DECODE_ERROR, RejectReason.BAD_DLC)
    unhashable = codec.decode([1], b"")  # type: ignore[arg-type]
    assert isinstance(unhashable, Rejection) and unhashable.reason is RejectReason.DECODE_ERROR
