"""The E2E protection is AUTOSAR E2E Profile 1, byte for byte (docs/protocol.md, E2E).

Oracle: the ``autosar-e2e`` package (``e2e.p01``, a C implementation of the AUTOSAR E2E
library's ``E2E_P01Protect``/``E2E_P01Check`` CRC part; a test dependency), data ID mode
``E2E_P01_DATAID_BOTH``, CRC at byte 0, counter in the low nibble of byte 1 — the layout of
every protected message of ``wecs.dbc``. For each such message, 10,000 seeded random cases:

- the codec's frame for random signal values and a random counter 0..14 is exactly what
  ``e2e_p01_protect`` makes of the same bytes (CRC recomputed), and ``e2e_p01_check``
  accepts it;
- random payload bytes protected by the oracle decode without a CRC rejection, and with one
  random bit flipped both the oracle and the codec reject them;
- the counter sequence: ``e2e_p01_protect(increment_counter=True)`` steps the counter as
  :class:`TxCounter` does (0..14, 14 → 0).
"""

from __future__ import annotations

import random

import e2e.p01 as e2e_p01
import pytest
from e2e.crc import calculate_crc8

from wecs_service.protocol import (
    COUNTER_MODULUS,
    CRC8_CHECK,
    Codec,
    DecodedFrame,
    Rejection,
    RejectReason,
    TxCounter,
    crc8_sae_j1850,
    default_codec,
    frame_crc,
)

CASES = 10_000
"""Random cases per message."""
PROTECTED = [name for name in default_codec().names if default_codec().data_id(name)]


def _random_signals(codec: Codec, name: str, rng: random.Random) -> dict[str, float]:
    """Random physical values within the DBC ranges (value-table keys for enums)."""
    values: dict[str, float] = {}
    message = codec.message(name)
    for signal_name in codec.signal_names(name):
        signal = message.get_signal_by_name(signal_name)
        if signal.choices:
            values[signal_name] = rng.choice([int(k) for k in signal.choices])
        else:
            low, high = float(signal.minimum), float(signal.maximum)
            steps = int((high - low) / signal.scale)
            values[signal_name] = low + rng.randint(0, steps) * signal.scale
    return values


def _oracle(frame: bytes, data_id: int, *, increment: bool = False) -> bytes:
    buf = bytearray(frame)
    e2e_p01.e2e_p01_protect(buf, data_id, data_id_mode=e2e_p01.E2E_P01_DATAID_BOTH,
                            increment_counter=increment)
    return bytes(buf)


def test_the_crc_is_crc8_sae_j1850_and_the_dbc_is_all_profile1() -> None:
    """Same polynomial as AUTOSAR Crc_CalculateCRC8 (check value 0x4B); every message but
    the informational ServiceStatus is protected."""
    assert crc8_sae_j1850(b"123456789") == calculate_crc8(b"123456789") == CRC8_CHECK == 0x4B
    assert sorted(PROTECTED) == sorted(set(default_codec().names) - {"ServiceStatus"})
    assert COUNTER_MODULUS == 15


@pytest.mark.parametrize("name", PROTECTED)
def test_codec_frames_are_profile1_frames(name: str) -> None:
    """Encoded frames equal the oracle's protection of the same bytes, for every message."""
    codec = default_codec()
    data_id = codec.data_id(name)
    assert data_id is not None
    rng = random.Random(f"p01-encode-{name}")
    for _ in range(CASES):
        counter = rng.randrange(COUNTER_MODULUS)
        frame = codec.encode(name, _random_signals(codec, name, rng), counter)
        assert frame[1] & 0x0F == counter
        unprotected = bytes((rng.randrange(256),)) + frame[1:]  # any byte 0: it is recomputed
        assert _oracle(unprotected, data_id) == frame, (name, frame.hex())
        assert e2e_p01.e2e_p01_check(bytearray(frame), data_id,
                                     data_id_mode=e2e_p01.E2E_P01_DATAID_BOTH)
        assert frame[0] == frame_crc(data_id, frame)


@pytest.mark.parametrize("name", PROTECTED)
def test_oracle_frames_decode_and_corrupted_ones_are_rejected_by_both(name: str) -> None:
    """Random bytes protected by the oracle pass the codec's CRC check; one flipped bit
    fails both the oracle's check and the codec's."""
    codec = default_codec()
    data_id = codec.data_id(name)
    assert data_id is not None
    frame_id, length = codec.frame_id(name), codec.message(name).length
    rng = random.Random(f"p01-decode-{name}")
    for _ in range(CASES):
        raw = bytearray(rng.randbytes(length))
        raw[1] = (raw[1] & 0xF0) | rng.randrange(COUNTER_MODULUS)
        frame = _oracle(bytes(raw), data_id)
        result = codec.decode(frame_id, frame)
        assert not (isinstance(result, Rejection) and result.reason is RejectReason.BAD_CRC)
        if isinstance(result, DecodedFrame):
            assert result.counter == frame[1] & 0x0F
        bad = bytearray(frame)
        bit = rng.randrange(8 * length)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert not e2e_p01.e2e_p01_check(bytearray(bad), data_id,
                                         data_id_mode=e2e_p01.E2E_P01_DATAID_BOTH)
        rejected = codec.decode(frame_id, bytes(bad))
        assert isinstance(rejected, Rejection) and rejected.reason is RejectReason.BAD_CRC


def test_counter_wraps_as_profile1() -> None:
    """The oracle's counter increment and TxCounter step alike: 0, 1, …, 14, 0, …"""
    codec = default_codec()
    data_id = codec.data_id("MotorSpeeds")
    assert data_id is not None
    tx = TxCounter()
    frame = codec.encode("MotorSpeeds", {"LeftSpeed": 0.0, "RightSpeed": 0.0}, tx.next())
    for _ in range(3 * COUNTER_MODULUS):
        frame = _oracle(frame, data_id, increment=True)
        expected = tx.next()
        assert frame[1] & 0x0F == expected
        assert frame == codec.encode("MotorSpeeds", {"LeftSpeed": 0.0, "RightSpeed": 0.0},
                                     expected)
