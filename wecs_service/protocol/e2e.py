"""End-to-end (E2E) protection of WECS frames: CRC-8 SAE J1850 and the rolling counter.

The scheme follows the AUTOSAR E2E profiles 1/2 layout (see ``wecs.dbc`` and
``docs/protocol.md``):

- byte 0 of a protected frame is the CRC, bits 0..3 of byte 1 the 4-bit rolling counter;
- the CRC is CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF, no
  reflection; check value of ``b"123456789"`` is 0x4B, as AUTOSAR ``Crc_CalculateCRC8``)
  computed over the message's 16-bit data ID (low byte first, then high byte; the data ID
  never travels on the bus, like AUTOSAR's DataID) followed by payload bytes 1..DLC-1.

A frame that reaches the wrong decoder (wrong ID, wrong data ID) therefore fails its CRC, as
does any frame corrupted between the sender's encoder and the receiver's decoder.

This module is pure: no I/O, no clock.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from typing import Final

CRC8_POLY: Final = 0x1D
"""CRC-8 SAE J1850 generator polynomial x^8 + x^4 + x^3 + x^2 + 1 (normal form)."""
CRC8_INIT: Final = 0xFF
"""CRC-8 SAE J1850 initial register value."""
CRC8_XOR_OUT: Final = 0xFF
"""CRC-8 SAE J1850 final XOR value."""
CRC8_CHECK: Final = 0x4B
"""CRC-8 SAE J1850 of ``b"123456789"`` (the catalogue check value)."""

COUNTER_MODULUS: Final = 16
"""The rolling counter is 4 bits wide: it counts 0..15 and wraps to 0."""


def _make_table(poly: int) -> bytes:
    """Return the 256-entry lookup table of a non-reflected CRC-8 with generator ``poly``."""
    table = bytearray(256)
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table[byte] = crc
    return bytes(table)


CRC8_TABLE: Final = _make_table(CRC8_POLY)
"""Lookup table: ``CRC8_TABLE[crc ^ byte]`` is the register after feeding ``byte``."""
CRC8_TABLE_TUPLE: Final = tuple(CRC8_TABLE)
""":data:`CRC8_TABLE` as a tuple of ints, for the per-frame loops: CPython 3.11 specialises
indexing a tuple by an int (``BINARY_SUBSCR_TUPLE_INT``) but not indexing ``bytes``."""


def crc8_update(crc: int, data: Iterable[int]) -> int:
    """Feed ``data`` into a CRC-8 SAE J1850 register ``crc`` (no final XOR) and return it."""
    table = CRC8_TABLE_TUPLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def crc8_sae_j1850(data: bytes | bytearray | memoryview) -> int:
    """Return the CRC-8 SAE J1850 of ``data`` (init 0xFF, xor-out 0xFF, no reflection)."""
    return crc8_update(CRC8_INIT, data) ^ CRC8_XOR_OUT


def data_id_seed(data_id: int) -> int:
    """Return the CRC register after the 16-bit ``data_id`` (low byte, then high byte).

    Precompute this once per message: the frame CRC then only has to run over the payload.
    """
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"data ID must be 0..0xFFFF, got {data_id!r}")
    return crc8_update(CRC8_INIT, (data_id & 0xFF, data_id >> 8))


def frame_crc(data_id: int, data: bytes | bytearray | memoryview) -> int:
    """Return the E2E CRC of a protected frame: over ``data_id`` and ``data[1:]``.

    ``data`` is the whole frame payload; its byte 0 (the CRC itself) is skipped.
    """
    return crc8_update(data_id_seed(data_id), memoryview(data)[1:]) ^ CRC8_XOR_OUT


class CounterStatus(enum.Enum):
    """Outcome of one counter check (AUTOSAR E2E-style receive states, simplified)."""

    INITIAL = "initial"
    """First frame after start or resync: accepted, the sequence starts here."""
    OK = "ok"
    """Counter advanced by 1..max_delta: accepted (deltas above 1 count lost frames)."""
    REPEATED = "repeated"
    """Counter did not advance (delta 0): the frame is a repetition, rejected."""
    JUMP = "jump"
    """Counter advanced by more than max_delta: rejected, and the monitor resyncs on it."""

    @property
    def accepted(self) -> bool:
        """True if a frame with this status may be used."""
        return self is _INITIAL or self is _OK


# Module-level aliases: an ``Enum`` class attribute costs ~0.1 µs per access on CPython
# 3.11, and :meth:`CounterMonitor.check` runs for every received frame.
_INITIAL: Final = CounterStatus.INITIAL
_OK: Final = CounterStatus.OK
_REPEATED: Final = CounterStatus.REPEATED
_JUMP: Final = CounterStatus.JUMP


class CounterMonitor:
    """Receive-side check of one sender's 4-bit rolling counter.

    Rules, with ``delta = (counter - last) mod 16``:

    - the first frame after construction or :meth:`resync` is accepted (``INITIAL``);
    - ``delta == 0`` → ``REPEATED``: rejected, state unchanged;
    - ``1 <= delta <= max_delta`` → ``OK``: accepted; ``delta - 1`` frames are counted lost;
    - ``delta > max_delta`` → ``JUMP``: rejected, and the monitor resyncs on this counter so that
      the next consecutive frame (``delta == 1``) is accepted again.

    With the default ``max_delta = 1`` any lost frame makes the next one a jump. A loss of
    exactly 16k frames is invisible to a 4-bit counter (it looks like ``REPEATED`` or ``OK``):
    reception timeouts must catch that, not this monitor.
    """

    __slots__ = ("_last", "lost", "max_delta")

    def __init__(self, max_delta: int = 1) -> None:
        """Create a monitor accepting counter steps of 1..``max_delta`` (1..15)."""
        if not 1 <= max_delta < COUNTER_MODULUS:
            raise ValueError(f"max_delta must be 1..{COUNTER_MODULUS - 1}, got {max_delta!r}")
        self.max_delta: int = max_delta
        self.lost: int = 0
        """Frames inferred lost from accepted steps larger than 1."""
        self._last: int | None = None

    @property
    def last(self) -> int | None:
        """Counter of the last frame the sequence was synchronised on, or None before any."""
        return self._last

    def resync(self) -> None:
        """Forget the sequence: the next frame is accepted as ``INITIAL``."""
        self._last = None

    def check(self, counter: int) -> CounterStatus:
        """Check ``counter`` (0..15) of a frame whose CRC is valid and update the state."""
        if not 0 <= counter < COUNTER_MODULUS:
            raise ValueError(f"counter must be 0..{COUNTER_MODULUS - 1}, got {counter!r}")
        last = self._last
        if last is None:
            self._last = counter
            return _INITIAL
        delta = (counter - last) % COUNTER_MODULUS
        if delta == 0:
            return _REPEATED
        self._last = counter
        if delta <= self.max_delta:
            self.lost += delta - 1
            return _OK
        return _JUMP


class TxCounter:
    """Send-side 4-bit rolling counter: :meth:`next` returns 0, 1, …, 15, 0, …"""

    __slots__ = ("_value",)

    def __init__(self, start: int = 0) -> None:
        """Create a counter whose first :meth:`next` returns ``start`` (0..15)."""
        if not 0 <= start < COUNTER_MODULUS:
            raise ValueError(f"start must be 0..{COUNTER_MODULUS - 1}, got {start!r}")
        self._value = start

    def next(self) -> int:
        """Return the counter for the next transmitted frame and advance."""
        value = self._value
        self._value = (value + 1) % COUNTER_MODULUS
        return value
