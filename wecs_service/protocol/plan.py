"""How :class:`~wecs_service.protocol.codec.Codec` reads and writes each message of the DBC.

At load time every DBC message becomes a :class:`MessageSpec`: the protocol rules checked
(11-bit IDs, classic frames, the E2E layout of ``Crc``/``Counter`` and its data ID),
its range checks precomputed (:class:`Check`: cantools' strict limits and slack), and, where
its layout allows, a fast :class:`Plan`: per signal the shift, mask, sign, scale and offset
that cantools itself would apply (:class:`DecodeField`, :class:`EncodeField`), so that a
frame is decoded with one ``int.from_bytes`` and encoded with one ``int.to_bytes``
(:func:`encode_plan`). The DBC stays the only place that knows bit positions; the results
are cantools' own (``tests/test_codec_fastpath.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, NamedTuple, cast

from cantools.database.can import Message, Signal
from cantools.database.conversion import (
    BaseConversion,
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
)

from wecs_service.protocol.e2e import (
    COUNTER_MODULUS,
    CRC8_TABLE_TUPLE,
    P01_CRC_XOR_OUT,
    data_id_seed,
)
from wecs_service.protocol.frames import ProtocolConfigError, SignalValue

CRC_SIGNAL: Final = "Crc"
COUNTER_SIGNAL: Final = "Counter"
DATA_ID_ATTRIBUTE: Final = "E2EDataID"
"""Message attribute of the DBC holding each protected message's 16-bit E2E data ID."""

_MAX_STANDARD_ID: Final = 0x7FF
_RANGE_TOLERANCE: Final = 1e-6
"""Range slack in units of the signal's scale, as cantools' strict encoder allows."""


@dataclass(frozen=True, slots=True)
class Check:
    """Precomputed decode-time range check of one signal (physical units)."""

    name: str
    low: float
    high: float
    minimum: float
    maximum: float
    unit: str
    choices: frozenset[int] | None


TO_RAW_IDENTITY: Final = 0
"""Encode ``round(value)``: cantools ``IdentityConversion`` of an integer signal."""
TO_RAW_LINEAR: Final = 1
"""Encode ``round((value - offset) / scale)``: cantools ``LinearConversion``."""
TO_RAW_CALL: Final = 2
"""Encode through the conversion's own ``numeric_scaled_to_raw`` (``LinearIntegerConversion``)."""


class DecodeField(NamedTuple):
    """How :meth:`Codec.decode` reads one application signal from the frame integer.

    The frame integer is ``int.from_bytes(data, "little")``, in which a little-endian (Intel)
    DBC signal of start bit ``start`` and ``length`` bits is bits ``start .. start+length-1``.
    """

    name: str
    shift: int
    """Start bit of the signal (its least significant bit)."""
    mask: int
    """``2**length - 1``."""
    sign: int
    """``2**(length - 1)`` for a signed signal, 0 for an unsigned one:
    ``(raw ^ sign) - sign`` is the two's complement value (and ``raw`` itself if unsigned)."""
    scale: int | float
    offset: int | float
    """Physical value = ``raw * scale + offset``, with cantools' own ``scale``/``offset``
    objects, so the result is an ``int`` or a ``float`` exactly when cantools' is."""
    low: float
    high: float
    choices: frozenset[int] | None
    """The range check of :class:`Check` (DBC [min, max] with slack, value table)."""


class EncodeField(NamedTuple):
    """How :meth:`Codec.encode` writes one application signal into the frame integer."""

    name: str
    shift: int
    mask: int
    raw_min: int
    raw_max: int
    """The raw values the signal's bits can hold (cantools/bitstruct refuse others)."""
    to_raw: int
    """One of ``_TO_RAW_*``: how cantools turns the physical value into the raw one."""
    scale: int | float
    offset: int | float
    convert: Callable[[float], int | float]
    """The conversion's ``numeric_scaled_to_raw`` (used for ``TO_RAW_CALL``)."""
    low: float
    high: float
    """cantools' strict range check (DBC [min, max] with slack)."""


@dataclass(frozen=True, slots=True)
class Plan:
    """Decode/encode plan of one message, built from its cantools signals at load time.

    Used instead of cantools' generic ``Message.decode``/``encode`` (bitstruct, dicts,
    conversion objects) on the hot path; cantools stays the reference, and every case the
    plan does not cover (see :func:`_make_plan`) still goes through cantools.
    """

    decode_fields: tuple[tuple[Any, ...], ...]
    encode_fields: tuple[tuple[Any, ...], ...]
    """The :class:`DecodeField` / :class:`EncodeField` of each signal, in DBC signal
    order, without ``Crc``/``Counter``, each as a plain tuple of the same items: the
    per-frame loops unpack them, and CPython 3.11 unpacks an exact tuple in one
    specialised step but a named tuple through the iterator protocol."""


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """What the codec precomputes per message."""

    message: Message
    name: str
    frame_id: int
    length: int
    protected: bool
    data_id: int | None
    crc_seed: int
    checks: tuple[Check, ...]
    limits: tuple[tuple[str, float, float, frozenset[int] | None], ...]
    """``checks`` as plain tuples (name, low, high, choices), for the decode loop."""
    app_signals: tuple[str, ...]
    app_signal_set: frozenset[str]
    plan: Plan | None
    """The fast decode/encode plan, or None: this message goes through cantools."""


def _attribute(message: Message, name: str) -> int | None:
    """Return the integer DBC attribute ``name`` of ``message``, or None if unset."""
    dbc = message.dbc
    if dbc is None:
        return None
    attribute = dbc.attributes.get(name)
    return None if attribute is None else int(attribute.value)


def make_spec(message: Message, fast: bool = True) -> MessageSpec:
    """Validate ``message`` against the protocol rules and precompute its decode data.

    ``fast=False`` builds no plan: the message goes through cantools (the reference).
    """
    if message.is_extended_frame or message.frame_id > _MAX_STANDARD_ID:
        raise ProtocolConfigError(f"{message.name}: only 11-bit identifiers are allowed")
    if message.is_fd or message.length > 8:
        raise ProtocolConfigError(f"{message.name}: classic CAN frames only (DLC <= 8)")
    names = {s.name for s in message.signals}
    protected = CRC_SIGNAL in names and COUNTER_SIGNAL in names
    data_id: int | None = None
    crc_seed = 0
    if protected:
        for signal_name, start, length in ((CRC_SIGNAL, 0, 8), (COUNTER_SIGNAL, 8, 4)):
            signal = message.get_signal_by_name(signal_name)
            layout = (signal.start, signal.length, signal.byte_order, signal.is_signed)
            if layout != (start, length, "little_endian", False):
                raise ProtocolConfigError(
                    f"{message.name}: {signal_name} must be unsigned little-endian bits "
                    f"{start}..{start + length - 1} (E2E layout), got {layout}"
                )
        data_id = _attribute(message, DATA_ID_ATTRIBUTE)
        if not data_id:
            raise ProtocolConfigError(f"{message.name}: protected but no {DATA_ID_ATTRIBUTE}")
        crc_seed = data_id_seed(data_id)
    elif CRC_SIGNAL in names or COUNTER_SIGNAL in names:
        raise ProtocolConfigError(f"{message.name}: Crc and Counter come together")
    checks: list[Check] = []
    app: list[str] = []
    for signal in message.signals:
        if signal.name in (CRC_SIGNAL, COUNTER_SIGNAL):
            continue
        app.append(signal.name)
        slack = abs(signal.conversion.scale) * _RANGE_TOLERANCE
        minimum = -math.inf if signal.minimum is None else signal.minimum
        maximum = math.inf if signal.maximum is None else signal.maximum
        choices = signal.conversion.choices
        allowed = None if not choices else frozenset(int(k) for k in choices)
        if allowed and not all(minimum <= k <= maximum for k in allowed):
            raise ProtocolConfigError(f"{message.name}.{signal.name}: VAL_ outside [min, max]")
        checks.append(
            Check(
                signal.name,
                minimum - slack,
                maximum + slack,
                minimum,
                maximum,
                signal.unit or "",
                allowed,
            )
        )
    return MessageSpec(
        message=message,
        name=message.name,
        frame_id=message.frame_id,
        length=message.length,
        protected=protected,
        data_id=data_id,
        crc_seed=crc_seed,
        checks=tuple(checks),
        limits=tuple((c.name, c.low, c.high, c.choices) for c in checks),
        app_signals=tuple(app),
        app_signal_set=frozenset(app),
        plan=_make_plan(message, checks) if fast else None,
    )


def _numeric_conversion(signal: Signal) -> BaseConversion:
    """The conversion cantools applies to the signal's numbers (its value table aside).

    A ``NamedSignalConversion`` (signal with a value table) converts numbers through an
    inner conversion that ``BaseConversion.factory`` builds from the same parameters
    without choices; this rebuilds that one.
    """
    conversion = signal.conversion
    if conversion.choices is None:
        return conversion
    return BaseConversion.factory(
        scale=conversion.scale, offset=conversion.offset, choices=None,
        is_float=conversion.is_float,
    )


def _fast_signal(signal: Signal) -> bool:
    """True if the plan can read and write ``signal`` exactly as cantools does."""
    return (
        signal.byte_order == "little_endian"
        and not signal.conversion.is_float
        and signal.multiplexer_ids is None
        and type(_numeric_conversion(signal))
        in (IdentityConversion, LinearConversion, LinearIntegerConversion)
    )


def _make_plan(message: Message, checks: list[Check]) -> Plan | None:
    """Build the fast decode/encode plan of ``message``, or None if it needs cantools.

    The plan covers little-endian (Intel) integer signals of a plain (not multiplexed, not
    container) message with identity, linear or integer-linear scaling and optional value
    tables: everything in ``wecs.dbc``. A DBC message with a big-endian (Motorola) or
    float (``SIG_VALTYPE_``) signal, or a multiplexed one, is still loaded: it is decoded
    and encoded by cantools (slower, same results). ``Crc``/``Counter`` must be identity
    conversions for the plan, as their layout already is (see :func:`make_spec`).
    """
    if message.is_container or message.is_multiplexed():
        return None
    if not all(_fast_signal(signal) for signal in message.signals):
        return None
    for signal in message.signals:
        if signal.name in (CRC_SIGNAL, COUNTER_SIGNAL) and type(
            signal.conversion
        ) is not IdentityConversion:
            return None
    check_of = {check.name: check for check in checks}
    decode_fields: list[DecodeField] = []
    encode_fields: list[EncodeField] = []
    for signal in message.signals:
        check = check_of.get(signal.name)
        if check is None:  # Crc, Counter
            continue
        conversion = _numeric_conversion(signal)
        mask = (1 << signal.length) - 1
        sign = 1 << (signal.length - 1) if signal.is_signed else 0
        decode_fields.append(
            DecodeField(
                signal.name, signal.start, mask, sign, conversion.scale, conversion.offset,
                check.low, check.high, check.choices,
            )
        )
        if type(conversion) is IdentityConversion:
            to_raw = TO_RAW_IDENTITY
        elif type(conversion) is LinearConversion:
            to_raw = TO_RAW_LINEAR
        else:
            to_raw = TO_RAW_CALL
        encode_fields.append(
            EncodeField(
                signal.name, signal.start, mask, -sign, mask - sign if sign else mask, to_raw,
                conversion.scale, conversion.offset, conversion.numeric_scaled_to_raw,
                check.low, check.high,
            )
        )
    return Plan(tuple(tuple(f) for f in decode_fields), tuple(tuple(f) for f in encode_fields))


def encode_plan(
    spec: MessageSpec, plan: Plan, signals: dict[str, SignalValue], counter: int | None
) -> bytes | None:
    """Encode ``signals`` through ``plan`` as cantools would, or return None.

    None means "not the plain case": a signal missing or extra, a value that is not a
    plain ``float``/``int`` within its range (value-table names, bools, numpy scalars,
    NaN, …), a raw value its bits cannot hold, a bad counter. :meth:`Codec.encode` then
    takes the cantools path, which encodes it or raises the :class:`FrameEncodeError`.
    Raw values are rounded like cantools (``round``: half to even).
    """
    fields = plan.encode_fields
    if len(signals) != len(fields):
        return None
    bits = 0
    try:
        for name, shift, mask, raw_min, raw_max, to_raw, scale, offset, convert, low, high in (
            fields
        ):
            value = signals.get(name)
            if type(value) is not float and type(value) is not int:
                return None
            if not low <= value <= high:
                return None
            if to_raw == TO_RAW_LINEAR:
                raw = round((value - offset) / scale)
            elif to_raw == TO_RAW_IDENTITY:
                raw = value if type(value) is int else round(value)  # round(int) is itself
            else:
                raw = cast("int", convert(value))
            if not raw_min <= raw <= raw_max:
                return None
            bits |= (raw & mask) << shift
    except (OverflowError, ValueError):  # round() of an infinity or NaN of an unbounded signal
        return None
    if not spec.protected:
        return bits.to_bytes(spec.length, "little")
    if type(counter) is not int or not 0 <= counter < COUNTER_MODULUS:
        return None
    tail = (bits | counter << 8).to_bytes(spec.length, "little")[1:]
    crc = spec.crc_seed
    table = CRC8_TABLE_TUPLE
    for byte in tail:  # crc8_update(), inlined
        crc = table[crc ^ byte]
    return bytes((crc ^ P01_CRC_XOR_OUT,)) + tail
