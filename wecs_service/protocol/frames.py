"""The results of decoding a frame, and the protocol's exceptions.

:class:`DecodedFrame` and :class:`Rejection` are named tuples: immutable, cheap to create (the
service makes ~1,200 a second) and easy to serialise for telemetry. Tell them apart with
``isinstance(result, Rejection)``.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

from wecs_service.errors import WecsError

SignalValue = int | float | str
"""A value accepted by :meth:`Codec.encode`: a number, or a value-table name for enums."""


class RejectReason(enum.Enum):
    """Why a received frame was not accepted."""

    UNKNOWN_ID = "unknown_id"
    """Identifier not in the DBC."""
    BAD_FRAME = "bad_frame"
    """Not a classic data frame with an 11-bit ID (extended, remote, error or CAN FD frame)."""
    BAD_DLC = "bad_dlc"
    """Payload length differs from the message's DLC in the DBC."""
    BAD_CRC = "bad_crc"
    """E2E CRC mismatch (corruption, or a frame built for another data ID)."""
    OUT_OF_RANGE = "out_of_range"
    """A value lies outside its DBC [min, max] or is not in its value table."""
    NOT_FINITE = "not_finite"
    """A value is NaN or infinite (only possible for float signals)."""
    BAD_COUNTER = "bad_counter"
    """CRC valid but counter 15, which E2E Profile 1 never sends (it counts 0..14)."""
    REPEATED_COUNTER = "repeated_counter"
    """The counter did not advance (stale or duplicated frame)."""
    COUNTER_JUMP = "counter_jump"
    """The counter advanced by more than ``max_delta_counter`` (WRONG_SEQUENCE); the
    monitor resynced."""
    DECODE_ERROR = "decode_error"
    """The payload could not be decoded at all (unexpected input type or cantools error)."""


class DecodedFrame(NamedTuple):
    """An accepted frame: physical signal values (without ``Crc``/``Counter``).

    A named tuple: immutable and cheap to create (the receive path makes ~1,200 per second).
    """

    name: str
    """Message name in the DBC."""
    arbitration_id: int
    """11-bit CAN identifier."""
    signals: dict[str, int | float]
    """Signal name → physical value in the DBC unit (rad/s, rad, MPa, …)."""
    counter: int | None
    """The E2E rolling counter, or None for an unprotected message."""


class Rejection(NamedTuple):
    """A frame that was not accepted, and why (a named tuple, like :class:`DecodedFrame`)."""

    reason: RejectReason
    arbitration_id: int
    """Identifier as received (whatever it was)."""
    name: str | None
    """Message name, or None if the identifier is unknown."""
    detail: str
    """Human-readable explanation for logs."""
    counter: int | None = None
    """Counter of a frame whose CRC was valid (so a monitor may follow the sequence)."""


class FrameEncodeError(WecsError, ValueError):
    """A frame cannot be encoded: unknown message, wrong signal set, value out of range."""


class ProtocolConfigError(WecsError, ValueError):
    """The DBC violates a rule this protocol relies on (E2E layout, data IDs, classic CAN)."""
