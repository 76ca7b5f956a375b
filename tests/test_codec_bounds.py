"""The codec's fast path at the edges of every signal's bit width, against cantools.

The hypothesis tests of ``test_codec_fastpath.py`` draw values at random; a raw value one
step outside what a signal's bits can hold is rarely drawn there. Only a DBC whose
``[min|max]`` is wider than the bits (or absent, ``[0|0]``) lets such a value pass the
range check, and then cantools (bitstruct) must refuse it — so must the fast path. This
file walks, for each signal of such a DBC, every raw value from three steps below the
lowest to three steps above the highest the bits hold (and the half steps between, which
``round`` sends either way), and checks that ``Codec()`` encodes and fails exactly as
``Codec(fast=False)`` (cantools) does, and decodes what it encoded the same way.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from cantools.database.can import Signal

from wecs_service.protocol import Codec, DecodedFrame, Rejection

WIDE_DBC = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 96 Open: 8 A
 SG_ Any : 0|16@1- (1,0) [0|0] "" B
 SG_ Mode : 16|8@1+ (1,0) [0|0] "" B
 SG_ Bit : 24|1@1- (1,0) [0|0] "" B
 SG_ Tiny : 25|3@1+ (1,0) [0|0] "" B
 SG_ Step : 28|4@1- (2,-3) [0|0] "" B
 SG_ Lin : 32|12@1- (0.25,1.5) [0|0] "" B
 SG_ Top : 44|20@1+ (0.001,-100) [0|0] "" B
BO_ 112 Protected: 6 A
 SG_ Crc : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|15] "" B
 SG_ Sel : 12|4@1+ (1,0) [0|20] "" B
 SG_ Speed : 16|16@1- (0.01,0) [-400|400] "m/s" B
 SG_ Small : 32|8@1+ (0.5,0) [-10|200] "" B
BA_DEF_ BO_ "E2EDataID" INT 0 65535;
BA_DEF_DEF_ "E2EDataID" 0;
BA_ "E2EDataID" BO_ 112 4711;
VAL_ 96 Mode 0 "OFF" 255 "ON" ;
VAL_ 112 Sel 0 "A" 15 "B" ;
"""
"""Ranges wider than the bits: none at all (``[0|0]``) in ``Open``, and in ``Protected``
[min, max] beyond what 4, 16 and 8 bits hold (``Sel`` 0..20 in 4 bits, ``Speed`` ±400 m/s
in 16 signed bits of 0.01, ``Small`` -10..200 in 8 unsigned bits of 0.5)."""


@pytest.fixture(scope="module")
def codecs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Codec, Codec]:
    path: Path = tmp_path_factory.mktemp("dbc") / "wide.dbc"
    path.write_text(WIDE_DBC)
    fast, reference = Codec(path), Codec(path, fast=False)
    assert all(fast.uses_fast_path(name) for name in fast.names)
    return fast, reference


def _outcome(call: Callable[[], Any]) -> tuple[Any, ...]:
    """What ``call`` returns or raises (exception type and message)."""
    try:
        return ("returned", call())
    except Exception as exc:  # noqa: BLE001 -- compared, not swallowed
        return ("raised", type(exc), str(exc))


def _edge_values(signal: Signal) -> list[int | float]:
    """Physical values of the raw values around both ends of the signal's bit range."""
    if signal.is_signed:
        low, high = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
    else:
        low, high = 0, (1 << signal.length) - 1
    scale, offset = signal.conversion.scale, signal.conversion.offset
    raws = [*range(low - 3, low + 4), *range(high - 3, high + 4)]
    values: list[int | float] = []
    for raw in raws:
        values.append(raw * scale + offset)
        values.append((raw + 0.5) * scale + offset)
        if scale == 1 and offset == 0:
            values.append(raw)  # an int, as callers pass enums
    return values


def _base(codec: Codec, name: str) -> dict[str, int | float]:
    """Signals of ``name`` at a value every codec encodes (raw 0, or the lowest allowed)."""
    message = codec.message(name)
    values: dict[str, int | float] = {}
    for signal_name in codec.signal_names(name):
        signal = message.get_signal_by_name(signal_name)
        value = signal.conversion.offset
        if signal.minimum is not None and signal.maximum is not None:
            value = min(max(value, signal.minimum), signal.maximum)
        values[signal_name] = value
    return values


@pytest.mark.parametrize("name", ["Open", "Protected"])
def test_raw_values_beyond_the_bits_fail_like_cantools(
    codecs: tuple[Codec, Codec], name: str
) -> None:
    fast, reference = codecs
    counter = 5 if fast.is_protected(name) else None
    encoded = refused = 0
    for signal_name in fast.signal_names(name):
        signal = fast.message(name).get_signal_by_name(signal_name)
        for value in _edge_values(signal):
            signals = {**_base(fast, name), signal_name: value}
            outcome = _outcome(lambda: fast.encode(name, signals, counter))  # noqa: B023
            assert outcome == _outcome(
                lambda: reference.encode(name, signals, counter)  # noqa: B023
            ), (signal_name, value)
            if outcome[0] == "raised":
                refused += 1
                continue
            encoded += 1
            data = outcome[1]
            frame_id = fast.frame_id(name)
            got, expected = fast.decode(frame_id, data), reference.decode(frame_id, data)
            assert got == expected, (signal_name, value)
            if isinstance(got, DecodedFrame):
                assert isinstance(expected, DecodedFrame)
                assert [type(v) for v in got.signals.values()] == [
                    type(v) for v in expected.signals.values()
                ]
            else:
                assert isinstance(got, Rejection)
    assert encoded and refused  # both sides of every edge were reached
