"""End-to-end (E2E) protection of WECS frames: AUTOSAR E2E Profile 1 (``docs/protocol.md``).

The layout, the CRC and the counter are AUTOSAR E2E Profile 1's ("E2E_P01"), data ID mode
``E2E_P01_DATAID_BOTH``, CRC at bit offset 0, counter at bit offset 8 (see ``wecs.dbc``); a
test (``tests/test_e2e_profile1.py``) checks every message of the DBC byte for byte against
the ``autosar-e2e`` package's ``e2e_p01_protect``/``e2e_p01_check`` (the oracle):

- byte 0 of a protected frame is the CRC, bits 0..3 of byte 1 the 4-bit counter, which
  counts 0..14 and wraps to 0 (15 is not a valid Profile 1 counter);
- the CRC is the CRC-8 SAE J1850 polynomial 0x1D (not reflected) over the message's 16-bit
  data ID (low byte, then high byte; the data ID never travels on the bus) followed by
  payload bytes 1..DLC-1, with the *profile's* start and final XOR values: Profile 1 calls
  ``Crc_CalculateCRC8`` (whose own start and final XOR are 0xFF, check value 0x4B) with
  start value 0xFF and XORs its result with 0xFF again, so the register starts at 0x00 and
  nothing is XORed at the end (:data:`P01_CRC_START`, :data:`P01_CRC_XOR_OUT`).

A frame that reaches the wrong decoder (wrong ID, wrong data ID) therefore fails its CRC, as
does any frame corrupted between the sender's encoder and the receiver's decoder.

The receive side (:class:`CounterMonitor`) is this project's, not Profile 1's ``E2E_P01Check``
state machine (no SYNC phase, no per-cycle "no new data" calls: it runs once per received
frame); its outcomes are named after the AUTOSAR check states (OK, OK_SOME_LOST, REPEATED,
WRONG_SEQUENCE; a CRC/length/counter-value error is ERROR, :class:`E2EState`).

This module is pure: no I/O, no clock.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from typing import Final

CRC8_POLY: Final = 0x1D
"""CRC-8 SAE J1850 generator polynomial x^8 + x^4 + x^3 + x^2 + 1 (normal form)."""
CRC8_INIT: Final = 0xFF
"""Initial register of the catalogue CRC-8 SAE J1850 (AUTOSAR ``Crc_CalculateCRC8``)."""
CRC8_XOR_OUT: Final = 0xFF
"""Final XOR of the catalogue CRC-8 SAE J1850 (AUTOSAR ``Crc_CalculateCRC8``)."""
CRC8_CHECK: Final = 0x4B
"""CRC-8 SAE J1850 of ``b"123456789"`` (the catalogue check value)."""
P01_CRC_START: Final = 0x00
"""The frame CRC's initial register, E2E Profile 1 (``Crc_CalculateCRC8`` started with
0xFF, which it XORs with its own 0xFF: see the module docstring)."""
P01_CRC_XOR_OUT: Final = 0x00
"""The frame CRC's final XOR, E2E Profile 1 (``Crc_CalculateCRC8``'s 0xFF, undone by the
profile's own XOR with 0xFF)."""

COUNTER_MODULUS: Final = 15
"""The Profile 1 counter (4 bits) counts 0..14 and wraps to 0; 15 is invalid."""
COUNTER_INVALID: Final = 15
"""The one 4-bit counter value Profile 1 never sends (a received one is an ERROR)."""
DEFAULT_MAX_DELTA_COUNTER: Final = 2
"""Largest accepted counter step by default: one lost frame is tolerated (OK_SOME_LOST)."""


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
    """Return the catalogue CRC-8 SAE J1850 of ``data`` (init 0xFF, xor-out 0xFF, no
    reflection; AUTOSAR ``Crc_CalculateCRC8`` with its default start value)."""
    return crc8_update(CRC8_INIT, data) ^ CRC8_XOR_OUT


def data_id_seed(data_id: int) -> int:
    """Return the Profile 1 CRC register after the 16-bit ``data_id`` (low, then high byte).

    Precompute this once per message: the frame CRC then only has to run over the payload.
    """
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"data ID must be 0..0xFFFF, got {data_id!r}")
    return crc8_update(P01_CRC_START, (data_id & 0xFF, data_id >> 8))


def frame_crc(data_id: int, data: bytes | bytearray | memoryview) -> int:
    """Return the Profile 1 CRC of a protected frame: over ``data_id`` and ``data[1:]``.

    ``data`` is the whole frame payload; its byte 0 (the CRC itself) is skipped.
    """
    return crc8_update(data_id_seed(data_id), memoryview(data)[1:]) ^ P01_CRC_XOR_OUT


class E2EState(enum.Enum):
    """What the E2E check made of one received frame of a protected message, as counted
    per message in telemetry (named after the AUTOSAR E2E check states)."""

    OK = "ok"
    """CRC valid, counter +1 (or the first frame of a sequence): accepted."""
    OK_SOME_LOST = "ok_some_lost"
    """CRC valid, counter +2..+max_delta_counter: accepted, the frames between were lost."""
    REPEATED = "repeated"
    """CRC valid, counter unchanged: a repetition, rejected."""
    WRONG_SEQUENCE = "wrong_sequence"
    """CRC valid, counter step above max_delta_counter: rejected (the sequence resyncs)."""
    ERROR = "error"
    """Nothing to check the sequence with: wrong length, CRC mismatch or counter 15."""


class CounterStatus(enum.Enum):
    """Outcome of one :meth:`CounterMonitor.check` (its :attr:`state` is what is counted)."""

    INITIAL = "initial"
    """First frame after start or resync: accepted, the sequence starts here."""
    OK = "ok"
    """Counter advanced by 1: accepted."""
    OK_SOME_LOST = "ok_some_lost"
    """Counter advanced by 2..max_delta: accepted; ``delta - 1`` frames counted lost."""
    REPEATED = "repeated"
    """Counter did not advance (delta 0): the frame is a repetition, rejected."""
    WRONG_SEQUENCE = "wrong_sequence"
    """Counter advanced by more than max_delta: rejected, and the monitor resyncs on it."""

    @property
    def accepted(self) -> bool:
        """True if a frame with this status may be used."""
        return self is _INITIAL or self is _OK or self is _OK_SOME_LOST

    @property
    def state(self) -> E2EState:
        """The counted :class:`E2EState` (INITIAL counts as OK)."""
        return _STATE_OF[self]


# Module-level aliases: an ``Enum`` class attribute costs ~0.1 µs per access on CPython
# 3.11, and :meth:`CounterMonitor.check` runs for every received frame.
_INITIAL: Final = CounterStatus.INITIAL
_OK: Final = CounterStatus.OK
_OK_SOME_LOST: Final = CounterStatus.OK_SOME_LOST
_REPEATED: Final = CounterStatus.REPEATED
_WRONG_SEQUENCE: Final = CounterStatus.WRONG_SEQUENCE
_STATE_OF: Final = {_INITIAL: E2EState.OK, _OK: E2EState.OK,
                    _OK_SOME_LOST: E2EState.OK_SOME_LOST, _REPEATED: E2EState.REPEATED,
                    _WRONG_SEQUENCE: E2EState.WRONG_SEQUENCE}


class CounterMonitor:
    """Receive-side check of one sender's Profile 1 counter (0..14).

    Rules, with ``delta = (counter - last) mod 15``:

    - the first frame after construction or :meth:`resync` is accepted (``INITIAL``);
    - ``delta == 0`` → ``REPEATED``: rejected, state unchanged;
    - ``delta == 1`` → ``OK``: accepted;
    - ``2 <= delta <= max_delta`` → ``OK_SOME_LOST``: accepted; ``delta - 1`` frames are
      counted lost (with the default ``max_delta = 2`` one lost frame does not cost the next);
    - ``delta > max_delta`` → ``WRONG_SEQUENCE``: rejected, and the monitor resyncs on this
      counter so that the next consecutive frame (``delta == 1``) is accepted again.

    A loss of exactly 15k frames is invisible to the counter (it looks like ``REPEATED`` or
    ``OK``): reception timeouts must catch that, not this monitor.
    """

    __slots__ = ("_last", "lost", "max_delta")

    def __init__(self, max_delta: int = DEFAULT_MAX_DELTA_COUNTER) -> None:
        """Create a monitor accepting counter steps of 1..``max_delta`` (1..14)."""
        if (isinstance(max_delta, bool) or not isinstance(max_delta, int)
                or not 1 <= max_delta < COUNTER_MODULUS):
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
        """Check ``counter`` (0..14) of a frame whose CRC is valid and update the state."""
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
        if delta == 1:
            return _OK
        if delta <= self.max_delta:
            self.lost += delta - 1
            return _OK_SOME_LOST
        return _WRONG_SEQUENCE


class TxCounter:
    """Send-side Profile 1 counter: :meth:`next` returns 0, 1, …, 14, 0, …"""

    __slots__ = ("_value",)

    def __init__(self, start: int = 0) -> None:
        """Create a counter whose first :meth:`next` returns ``start`` (0..14)."""
        if not 0 <= start < COUNTER_MODULUS:
            raise ValueError(f"start must be 0..{COUNTER_MODULUS - 1}, got {start!r}")
        self._value = start

    def next(self) -> int:
        """Return the counter for the next transmitted frame and advance."""
        value = self._value
        self._value = (value + 1) % COUNTER_MODULUS
        return value
