"""The codec's fast path (precomputed per-message plans) against cantools, its reference.

``Codec()`` decodes and encodes through plans built from the DBC's cantools signals;
``Codec(fast=False)`` sends every frame through cantools' generic ``Message.decode`` /
``encode``. For every message of ``wecs.dbc`` and of a test DBC with the layouts the plans
do not cover (big-endian, float, multiplexed: those fall back to cantools), hypothesis
checks that both give the same results: decoded values *and their types*, rejections
(reason, detail, counter), encoded bytes, and the same exceptions with the same messages.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import can
import numpy as np
import pytest
from cantools.database.can import Message, Signal
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from wecs_service.protocol import (
    DBC_PATH,
    Codec,
    ControllerId,
    DecodedFrame,
    FrameEncodeError,
    Rejection,
    default_codec,
    frame_crc,
)

SETTINGS = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])

MIXED_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 32 Plain: 8 A
 SG_ Crc : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Flag : 12|1@1+ (1.0,0.0) [0|1] "" B
 SG_ Level : 13|3@1- (1,0) [-4|3] "" B
 SG_ Gear : 16|4@1+ (2,-10) [-10|20] "" B
 SG_ Temp : 20|10@1- (0.5,-40) [-296|215] "degC" B
 SG_ Bias : 30|9@1+ (1,0.5) [0.5|511.5] "" B
 SG_ Wide : 39|25@1- (0.001,0) [-16777.216|16777.215] "m" B
BO_ 48 Motorola: 6 A
 SG_ Crc : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Value : 23|16@0- (0.5,0) [-100|100] "bar" B
 SG_ Other : 32|8@1+ (1,0) [0|200] "" B
BO_ 64 Float: 6 A
 SG_ Crc : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Value : 16|32@1- (1,0) [-100|100] "m" B
BO_ 80 Mux: 3 A
 SG_ Sel M : 0|8@1+ (1,0) [0|1] "" B
 SG_ A m0 : 8|8@1+ (1,0) [0|100] "" B
 SG_ B m1 : 8|16@1+ (1,0) [0|1000] "" B
BO_ 96 Open: 4 A
 SG_ Any : 0|16@1- (1,0) [0|0] "" B
 SG_ Mode : 16|8@1+ (1,0) [0|0] "" B
BA_DEF_ BO_ "E2EDataID" INT 0 65535;
BA_DEF_DEF_ "E2EDataID" 0;
BA_ "E2EDataID" BO_ 32 4660;
BA_ "E2EDataID" BO_ 48 4661;
BA_ "E2EDataID" BO_ 64 4662;
VAL_ 32 Level -4 "LOW" 0 "ZERO" 3 "HIGH" ;
VAL_ 32 Gear 0 "PARK" 2 "DRIVE" ;
VAL_ 96 Mode 0 "OFF" 7 "ON" ;
SIG_VALTYPE_ 64 Value : 1;
"""
"""Layouts beyond ``wecs.dbc``: identity with a float scale, a 3-bit signed value table,
integer-linear (scale 2, offset -10) and linear scalings with offsets, a 25-bit signal, no
range at all (``[0|0]``), and the cases that fall back to cantools: a big-endian signal, a
float signal, a multiplexed message."""

FALLBACK = {"Motorola", "Float", "Mux"}


def _mixed_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("dbc") / "mixed.dbc"
    path.write_text(MIXED_DBC)
    return path


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Codec, Codec]:
    path = _mixed_path(tmp_path_factory)
    return Codec(path), Codec(path, fast=False)


WECS = (default_codec(), Codec(DBC_PATH, fast=False))


def _typed(result: DecodedFrame | Rejection) -> tuple[Any, ...]:
    """``result`` with the type of every signal value, for exact comparison."""
    if isinstance(result, Rejection):
        return ("rejection", *result)
    items = [(key, type(value), value) for key, value in result.signals.items()]
    return ("frame", result.name, result.arbitration_id, items, result.counter)


def _outcome(call: Callable[[], Any]) -> tuple[Any, ...]:
    """What ``call`` returns or raises (exception type and message)."""
    try:
        value = call()
    except Exception as exc:  # noqa: BLE001 -- compared, not swallowed
        return ("raised", type(exc), str(exc))
    if isinstance(value, can.Message):
        return ("message", value.timestamp, value.arbitration_id, value.is_extended_id,
                value.dlc, bytes(value.data), value.is_rx, value.channel)
    return ("returned", type(value), value)


def _with_crc(codec: Codec, name: str, data: bytes) -> bytes:
    data_id = codec.data_id(name)
    assert data_id is not None
    return bytes((frame_crc(data_id, data),)) + data[1:]


# -- which messages take the fast path ------------------------------------------------------


def test_every_wecs_message_takes_the_fast_path() -> None:
    fast, reference = WECS
    assert all(fast.uses_fast_path(name) for name in fast.names)
    assert not any(reference.uses_fast_path(name) for name in reference.names)


def test_big_endian_float_and_multiplexed_messages_fall_back_to_cantools(
    mixed: tuple[Codec, Codec],
) -> None:
    fast, _ = mixed
    assert {name for name in fast.names if not fast.uses_fast_path(name)} == FALLBACK
    # ... and still work: a big-endian value round-trips, through cantools.
    data = fast.encode("Motorola", {"Value": -12.5, "Other": 7}, 3)
    assert data == _with_crc(
        fast, "Motorola",
        fast.message("Motorola").encode({"Crc": 0, "Counter": 3, "Value": -12.5, "Other": 7}),
    )
    result = fast.decode(48, data)
    assert isinstance(result, DecodedFrame)
    assert result.signals == {"Value": -12.5, "Other": 7} and result.counter == 3


# -- decode ---------------------------------------------------------------------------------


def _frames(codecs: tuple[Codec, Codec]) -> st.SearchStrategy[tuple[int, bytes]]:
    """Frames of every message: right DLC with the right CRC, or anything at all."""
    fast, _ = codecs

    def for_message(name: str) -> st.SearchStrategy[tuple[int, bytes]]:
        length = fast.message(name).length
        payload = st.binary(min_size=length, max_size=length)
        if fast.is_protected(name):
            payload = payload.map(lambda data: _with_crc(fast, name, data)) | payload
        return st.tuples(st.just(fast.frame_id(name)), payload | st.binary(max_size=8))

    return st.sampled_from(fast.names).flatmap(for_message)


@SETTINGS
@given(_frames(WECS))
def test_decode_matches_cantools_on_random_payloads(frame: tuple[int, bytes]) -> None:
    fast, reference = WECS
    arbitration_id, data = frame
    assert _typed(fast.decode(arbitration_id, data)) == _typed(
        reference.decode(arbitration_id, data)
    )
    assert _typed(fast.decode(arbitration_id, bytearray(data))) == _typed(
        reference.decode(arbitration_id, memoryview(data))
    )


@SETTINGS
@given(st.data())
def test_decode_matches_cantools_on_the_mixed_dbc(
    mixed: tuple[Codec, Codec], draw: st.DataObject
) -> None:
    fast, reference = mixed
    arbitration_id, data = draw.draw(_frames(mixed))
    assert _typed(fast.decode(arbitration_id, data)) == _typed(
        reference.decode(arbitration_id, data)
    )


@SETTINGS
@given(st.sampled_from(WECS[0].names), st.data())
def test_accepted_values_are_cantools_values_with_their_types(
    name: str, draw: st.DataObject
) -> None:
    """Directly against ``Message.decode``: ``int`` for enums, ``float`` for scaled ones."""
    fast, _ = WECS
    message = fast.message(name)
    data = draw.draw(st.binary(min_size=message.length, max_size=message.length))
    if fast.is_protected(name):
        data = _with_crc(fast, name, data)
    result = fast.decode(fast.frame_id(name), data)
    assume(isinstance(result, DecodedFrame))
    assert isinstance(result, DecodedFrame)
    expected = dict(cast("dict[str, Any]", message.decode(data, decode_choices=False)))
    counter = expected.pop("Counter", None)
    expected.pop("Crc", None)
    assert [(k, type(v), v) for k, v in result.signals.items()] == [
        (k, type(v), v) for k, v in expected.items()
    ]
    assert result.counter == counter


@SETTINGS
@given(
    st.sampled_from([0x100, 0x110, 0x120, 0x7FF]),
    st.binary(max_size=8),
    st.booleans(),
    st.booleans(),
    st.booleans(),
)
def test_decode_message_matches_cantools(
    arbitration_id: int, data: bytes, extended: bool, remote: bool, fd: bool
) -> None:
    fast, reference = WECS
    msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=extended,
                      is_remote_frame=remote, is_fd=fd)
    assert _typed(fast.decode_message(msg)) == _typed(reference.decode_message(msg))


@pytest.mark.parametrize("bad", [None, "text", 3.5, 6, [1, 2, 300], [1] * 6, object()])
def test_decode_of_bad_input_types_matches_cantools(bad: Any) -> None:
    fast, reference = WECS
    ids: list[Any] = [0x110, 0x210, [1], 272.0]
    for arbitration_id in ids:
        assert _typed(fast.decode(arbitration_id, bad)) == _typed(
            reference.decode(arbitration_id, bad)
        )


# -- encode ---------------------------------------------------------------------------------


def _physical(signal: Signal, raw: int) -> float:
    return raw * signal.conversion.scale + signal.conversion.offset


def _in_range_values(signal: Signal) -> st.SearchStrategy[Any]:
    """Physical values a sender may pass, from raw values: on the grid, half-way between two
    raw values (cantools rounds half to even), a hair off the grid, and any float inside."""
    n = signal.length
    bits_low, bits_high = (0, (1 << n) - 1)
    if signal.is_signed:
        bits_low, bits_high = -(1 << (n - 1)), (1 << (n - 1)) - 1
    if signal.minimum is not None and signal.maximum is not None:
        scale, offset = signal.conversion.scale, signal.conversion.offset
        bits_low = max(bits_low, math.floor((signal.minimum - offset) / scale))
        bits_high = min(bits_high, math.ceil((signal.maximum - offset) / scale))
    def in_range(raw: int) -> bool:
        return signal.minimum is None or signal.maximum is None or (
            signal.minimum <= _physical(signal, raw) <= signal.maximum
        )

    raw_values: st.SearchStrategy[int] = st.integers(bits_low, bits_high).filter(in_range)
    steps = st.sampled_from([0.0, 0.5, -0.5, 0.49999, -0.50001, 1e-7])
    on_grid = st.tuples(raw_values, steps).map(
        lambda pair: (pair[0] + pair[1]) * signal.conversion.scale + signal.conversion.offset
    )
    values: st.SearchStrategy[Any] = on_grid | raw_values.map(lambda raw: _physical(signal, raw))
    if signal.minimum is not None and signal.maximum is not None:
        values |= st.floats(signal.minimum, signal.maximum)
    if signal.choices:
        values |= st.sampled_from([str(name) for name in signal.choices.values()])
    return values


def _odd_values(signal: Signal) -> st.SearchStrategy[Any]:
    """Values the fast path leaves to cantools, or that must fail the same way."""
    low = -1e9 if signal.minimum is None else signal.minimum
    high = 1e9 if signal.maximum is None else signal.maximum
    return st.one_of(
        st.floats(low - 10.0, high + 10.0),
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-(1 << 70), 1 << 70),
        st.sampled_from([True, False, None, "NOPE", b"\x01", [1], ControllerId.SMC]),
        st.floats(low, high).map(np.float64),
        st.integers(0, 3).map(np.int64),
    )


def _encode_cases(
    fast: Codec, odd: bool
) -> st.SearchStrategy[tuple[str, dict[str, Any], Any]]:
    def for_message(name: str) -> st.SearchStrategy[tuple[str, dict[str, Any], Any]]:
        message: Message = fast.message(name)
        strategies = {}
        for signal_name in fast.signal_names(name):
            signal = message.get_signal_by_name(signal_name)
            values = _in_range_values(signal)
            strategies[signal_name] = values | _odd_values(signal) if odd else values
        signals: st.SearchStrategy[dict[str, Any]] = st.fixed_dictionaries(strategies)
        counters: st.SearchStrategy[Any] = st.integers(0, 14)  # the Profile 1 counter
        if odd:
            # a missing or an extra signal, or a bad counter
            signals = signals | signals.map(lambda d: dict(list(d.items())[1:])) | signals.map(
                lambda d: {**d, "Counter": 1}
            )
            counters = counters | st.sampled_from([None, -1, 15, 16, 3.0, True, "1"])
        return st.tuples(st.just(name), signals, counters)

    return st.sampled_from(fast.names).flatmap(for_message)


def _reference_bytes(codec: Codec, name: str, signals: dict[str, Any], counter: int) -> bytes:
    """cantools' own strict encode, with the E2E CRC put in byte 0."""
    message = codec.message(name)
    if not codec.is_protected(name):
        return message.encode(signals, strict=True)
    data = message.encode({**signals, "Crc": 0, "Counter": counter}, strict=True)
    return _with_crc(codec, name, data)


@SETTINGS
@given(_encode_cases(WECS[0], odd=False))
def test_encode_in_range_values_gives_cantools_bytes(
    case: tuple[str, dict[str, Any], int],
) -> None:
    fast, reference = WECS
    name, signals, counter = case
    outcome = _outcome(lambda: fast.encode(name, signals, counter))
    assert outcome == _outcome(lambda: reference.encode(name, signals, counter))
    if outcome[0] == "raised":  # a half step beyond [min, max] and its slack
        assert outcome[1] is FrameEncodeError and "outside" in outcome[2], outcome
        return
    assert outcome == ("returned", bytes, _reference_bytes(fast, name, signals, counter))


@SETTINGS
@given(_encode_cases(WECS[0], odd=True), st.floats(0.0, 1e6))
def test_encode_odd_values_fail_or_pass_like_cantools(
    case: tuple[str, dict[str, Any], Any], timestamp: float
) -> None:
    fast, reference = WECS
    name, signals, counter = case
    assert _outcome(lambda: fast.encode(name, signals, counter)) == _outcome(
        lambda: reference.encode(name, signals, counter)
    )
    assert _outcome(lambda: fast.encode_message(name, signals, counter, timestamp)) == _outcome(
        lambda: reference.encode_message(name, signals, counter, timestamp)
    )


@SETTINGS
@given(st.data(), st.booleans())
def test_encode_matches_cantools_on_the_mixed_dbc(
    mixed: tuple[Codec, Codec], draw: st.DataObject, odd: bool
) -> None:
    fast, reference = mixed
    name, signals, counter = draw.draw(_encode_cases(fast, odd))
    outcome = _outcome(lambda: fast.encode(name, signals, counter))
    assert outcome == _outcome(lambda: reference.encode(name, signals, counter))
    if outcome[0] == "returned":
        decoded = fast.decode(fast.frame_id(name), outcome[2])
        assert _typed(decoded) == _typed(reference.decode(fast.frame_id(name), outcome[2]))


def test_encode_errors_are_the_cantools_path_errors() -> None:
    """A few errors spelled out (the property tests compare all of them)."""
    fast, reference = WECS
    cases: list[tuple[str, dict[str, Any], Any]] = [
        ("ValveCommand", {"Mode": 1, "LeftSpool": 1.5, "RightSpool": 0.0}, 1),
        ("ValveCommand", {"Mode": 1, "LeftSpool": math.nan, "RightSpool": 0.0}, 1),
        ("ValveCommand", {"Mode": 1, "LeftSpool": 0.0}, 1),
        ("ValveCommand", {"Mode": 1, "LeftSpool": 0.0, "RightSpool": 0.0}, 16),
        ("ValveCommand", {"Mode": "BOGUS", "LeftSpool": 0.0, "RightSpool": 0.0}, 1),
        ("ValveCommand", {"Mode": 3, "LeftSpool": 0.0, "RightSpool": 0.0}, 1),
        ("MotorSpeeds", {"LeftSpeed": None, "RightSpeed": 0.0}, 1),
        ("Nope", {}, 1),
    ]
    for name, signals, counter in cases:
        outcome = _outcome(lambda: fast.encode(name, signals, counter))  # noqa: B023
        assert outcome[0] == "raised" and outcome[1] is FrameEncodeError, outcome
        assert outcome == _outcome(lambda: reference.encode(name, signals, counter))  # noqa: B023


def test_unbounded_signal_infinity_fails_like_cantools(mixed: tuple[Codec, Codec]) -> None:
    fast, reference = mixed
    for value in (math.inf, -math.inf, math.nan, 1e300, 40000, -32768, 32767.4):
        signals = {"Any": value, "Mode": 7}
        assert _outcome(lambda: fast.encode("Open", signals)) == _outcome(  # noqa: B023
            lambda: reference.encode("Open", signals)  # noqa: B023
        )
