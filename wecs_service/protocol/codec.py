"""Encode and decode WECS frames through ``wecs.dbc`` (cantools, strict), with E2E protection.

:class:`Codec` is the only way the service and the vehicle turn signal values into frame bytes
and back. It knows no bit position: layouts, scaling, ranges, cycle times and E2E data IDs all
come from the DBC's cantools objects. What the codec adds on top of cantools:

- ``encode`` fills ``Counter`` (given by the caller) and ``Crc`` (computed), and raises
  :class:`FrameEncodeError` for unknown messages, missing/extra signals and out-of-range or
  non-finite values (the rules of cantools ``strict=True``: DBC [min, max], precomputed);
- ``decode`` never raises: it returns a :class:`DecodedFrame`, or a :class:`Rejection` whose
  :class:`RejectReason` says why (unknown ID, wrong DLC, bad CRC, a value outside its DBC
  range or value table, …). Counter sequence checks are stateful and live in
  :class:`~wecs_service.protocol.validator.FrameValidator`.

Decoded values are physical (scaled) numbers: ``float`` for scaled signals, ``int`` for
enums and bit fields (compare them with the enums of :mod:`wecs_service.protocol.enums`).
``Crc`` and ``Counter`` are not part of the decoded ``signals``; the counter is returned in
:attr:`DecodedFrame.counter`.

Fast path. cantools' generic ``Message.decode``/``encode`` (bitstruct, per-call dicts,
conversion objects) cost ≈ 3 µs per frame, and the service decodes three frames and encodes
one every 1 ms cycle. So :class:`Codec` builds at load time, from the same cantools signal
objects (start bit, length, byte order, signedness, scale, offset, value table), a plan per
message: decoding is one ``int.from_bytes(data, "little")`` then a shift, a mask and
``raw * scale + offset`` per signal, encoding the reverse with cantools' rounding (``round``,
half to even). Results are identical to cantools' — values, their ``int``/``float`` types,
rejections, bytes and error messages (``tests/test_codec_fastpath.py`` checks it with
hypothesis). The DBC stays the only place that knows bit positions. Messages the plan does
not cover — big-endian (Motorola) or float signals, multiplexing — are *not* refused: they
fall back to cantools (:meth:`Codec.uses_fast_path` tells which). On encode, anything but
the plain case (a value that is not a plain in-range ``float``/``int``, a wrong signal set, a
bad counter) also takes the cantools path, which encodes it or raises the error.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, NamedTuple, cast

import cantools
from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import (
    BaseConversion,
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
)

from wecs_service.protocol.e2e import (
    COUNTER_INVALID,
    COUNTER_MODULUS,
    CRC8_TABLE_TUPLE,
    P01_CRC_XOR_OUT,
    crc8_update,
    data_id_seed,
)
from wecs_service.protocol.frames import (
    DecodedFrame,
    FrameEncodeError,
    ProtocolConfigError,
    Rejection,
    RejectReason,
    SignalValue,
)

if TYPE_CHECKING:
    import can

DBC_PATH: Final = Path(__file__).resolve().parent.parent / "wecs.dbc"
"""The bus contract: ``wecs_service/wecs.dbc``."""

CRC_SIGNAL: Final = "Crc"
COUNTER_SIGNAL: Final = "Counter"
DATA_ID_ATTRIBUTE: Final = "E2EDataID"
"""Message attribute of the DBC holding each protected message's 16-bit E2E data ID."""

_new_tuple: Final = tuple.__new__
"""``_new_tuple(DecodedFrame, (name, arbitration_id, signals, counter))`` is
``DecodedFrame(name, arbitration_id, signals, counter)`` without the named tuple's Python-level
``__new__`` (0.1 µs less per frame on CPython 3.11)."""

_int_from_bytes: Final = int.from_bytes
"""``int.from_bytes``, looked up once: the method lookup on the ``int`` type is ≈ 500 CPU
instructions per frame (≈ 3 % of a frame's decode, callgrind, CPython 3.11)."""

_MAX_STANDARD_ID: Final = 0x7FF
_RANGE_TOLERANCE: Final = 1e-6
"""Range slack in units of the signal's scale, as cantools' strict encoder allows."""


@dataclass(frozen=True, slots=True)
class _Check:
    """Precomputed decode-time range check of one signal (physical units)."""

    name: str
    low: float
    high: float
    minimum: float
    maximum: float
    unit: str
    choices: frozenset[int] | None


_TO_RAW_IDENTITY: Final = 0
"""Encode ``round(value)``: cantools ``IdentityConversion`` of an integer signal."""
_TO_RAW_LINEAR: Final = 1
"""Encode ``round((value - offset) / scale)``: cantools ``LinearConversion``."""
_TO_RAW_CALL: Final = 2
"""Encode through the conversion's own ``numeric_scaled_to_raw`` (``LinearIntegerConversion``)."""


class _DecodeField(NamedTuple):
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
    """The range check of :class:`_Check` (DBC [min, max] with slack, value table)."""


class _EncodeField(NamedTuple):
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
    """The conversion's ``numeric_scaled_to_raw`` (used for ``_TO_RAW_CALL``)."""
    low: float
    high: float
    """cantools' strict range check (DBC [min, max] with slack)."""


@dataclass(frozen=True, slots=True)
class _Plan:
    """Decode/encode plan of one message, built from its cantools signals at load time.

    Used instead of cantools' generic ``Message.decode``/``encode`` (bitstruct, dicts,
    conversion objects) on the hot path; cantools stays the reference, and every case the
    plan does not cover (see :func:`_make_plan`) still goes through cantools.
    """

    decode_fields: tuple[tuple[Any, ...], ...]
    encode_fields: tuple[tuple[Any, ...], ...]
    """The :class:`_DecodeField` / :class:`_EncodeField` of each signal, in DBC signal
    order, without ``Crc``/``Counter``, each as a plain tuple of the same items: the
    per-frame loops unpack them, and CPython 3.11 unpacks an exact tuple in one
    specialised step but a named tuple through the iterator protocol."""


@dataclass(frozen=True, slots=True)
class _Spec:
    """What the codec precomputes per message."""

    message: Message
    name: str
    frame_id: int
    length: int
    protected: bool
    data_id: int | None
    crc_seed: int
    checks: tuple[_Check, ...]
    limits: tuple[tuple[str, float, float, frozenset[int] | None], ...]
    """``checks`` as plain tuples (name, low, high, choices), for the decode loop."""
    app_signals: tuple[str, ...]
    app_signal_set: frozenset[str]
    plan: _Plan | None
    """The fast decode/encode plan, or None: this message goes through cantools."""


def _attribute(message: Message, name: str) -> int | None:
    """Return the integer DBC attribute ``name`` of ``message``, or None if unset."""
    dbc = message.dbc
    if dbc is None:
        return None
    attribute = dbc.attributes.get(name)
    return None if attribute is None else int(attribute.value)


def _make_spec(message: Message, fast: bool = True) -> _Spec:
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
    checks: list[_Check] = []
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
            _Check(
                signal.name,
                minimum - slack,
                maximum + slack,
                minimum,
                maximum,
                signal.unit or "",
                allowed,
            )
        )
    return _Spec(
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


def _make_plan(message: Message, checks: list[_Check]) -> _Plan | None:
    """Build the fast decode/encode plan of ``message``, or None if it needs cantools.

    The plan covers little-endian (Intel) integer signals of a plain (not multiplexed, not
    container) message with identity, linear or integer-linear scaling and optional value
    tables: everything in ``wecs.dbc``. A DBC message with a big-endian (Motorola) or
    float (``SIG_VALTYPE_``) signal, or a multiplexed one, is still loaded: it is decoded
    and encoded by cantools (slower, same results). ``Crc``/``Counter`` must be identity
    conversions for the plan, as their layout already is (see :func:`_make_spec`).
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
    decode_fields: list[_DecodeField] = []
    encode_fields: list[_EncodeField] = []
    for signal in message.signals:
        check = check_of.get(signal.name)
        if check is None:  # Crc, Counter
            continue
        conversion = _numeric_conversion(signal)
        mask = (1 << signal.length) - 1
        sign = 1 << (signal.length - 1) if signal.is_signed else 0
        decode_fields.append(
            _DecodeField(
                signal.name, signal.start, mask, sign, conversion.scale, conversion.offset,
                check.low, check.high, check.choices,
            )
        )
        if type(conversion) is IdentityConversion:
            to_raw = _TO_RAW_IDENTITY
        elif type(conversion) is LinearConversion:
            to_raw = _TO_RAW_LINEAR
        else:
            to_raw = _TO_RAW_CALL
        encode_fields.append(
            _EncodeField(
                signal.name, signal.start, mask, -sign, mask - sign if sign else mask, to_raw,
                conversion.scale, conversion.offset, conversion.numeric_scaled_to_raw,
                check.low, check.high,
            )
        )
    return _Plan(tuple(tuple(f) for f in decode_fields), tuple(tuple(f) for f in encode_fields))


class Codec:
    """Strict encoder / never-raising decoder of the frames in one DBC."""

    def __init__(self, dbc_path: Path | str = DBC_PATH, *, fast: bool = True) -> None:
        """Load ``dbc_path`` once (cantools, ``strict=True``) and check the protocol rules.

        With ``fast`` (the default) each message whose layout allows it gets a decode/encode
        plan (see :meth:`uses_fast_path`); ``fast=False`` sends every frame through cantools'
        generic ``Message.decode``/``encode``: same results, slower (the reference of the
        tests and benchmarks).
        """
        db = cantools.database.load_file(str(dbc_path), strict=True)
        if not isinstance(db, Database):
            raise ProtocolConfigError(f"{dbc_path}: not a CAN database")
        self.db: Database = db
        specs = [_make_spec(m, fast) for m in self.db.messages]
        data_ids = [s.data_id for s in specs if s.data_id is not None]
        if len(set(data_ids)) != len(data_ids):
            raise ProtocolConfigError("E2E data IDs must be unique per message")
        self._by_id: dict[int, _Spec] = {s.frame_id: s for s in specs}
        self._by_name: dict[str, _Spec] = {s.name: s for s in specs}

    # -- introspection -------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        """Message names, in DBC order."""
        return tuple(self._by_name)

    def _spec(self, name: str) -> _Spec:
        try:
            return self._by_name[name]
        except KeyError:
            raise FrameEncodeError(
                f"unknown message {name!r}; known: {', '.join(self._by_name)}"
            ) from None

    def message(self, name: str) -> Message:
        """The cantools message ``name``."""
        return self._spec(name).message

    def frame_id(self, name: str) -> int:
        """11-bit CAN identifier of message ``name``."""
        return self._spec(name).frame_id

    def name_of(self, arbitration_id: int) -> str | None:
        """Message name of ``arbitration_id``, or None if unknown."""
        spec = self._by_id.get(arbitration_id)
        return None if spec is None else spec.name

    def data_id(self, name: str) -> int | None:
        """16-bit E2E data ID of message ``name``, or None if it is not protected."""
        return self._spec(name).data_id

    def is_protected(self, name: str) -> bool:
        """True if message ``name`` carries ``Crc`` and ``Counter``."""
        return self._spec(name).protected

    def signal_names(self, name: str) -> tuple[str, ...]:
        """The signals a caller passes to :meth:`encode` (all but ``Crc``/``Counter``)."""
        return self._spec(name).app_signals

    def uses_fast_path(self, name: str) -> bool:
        """True if message ``name`` is decoded and encoded by its precomputed plan.

        False: it goes through cantools, because the codec was built with ``fast=False`` or
        the message has a layout the plan does not cover (big-endian or float signals,
        multiplexing); the results are the same either way.
        """
        return self._spec(name).plan is not None

    def cycle_time_ms(self, name: str) -> int:
        """``GenMsgCycleTime`` of message ``name`` in ms; 0 for an event-driven message."""
        return self._spec(name).message.cycle_time or 0

    # -- encode --------------------------------------------------------------------------

    def encode(
        self, name: str, signals: Mapping[str, SignalValue], counter: int | None = None
    ) -> bytes:
        """Encode message ``name`` from physical ``signals`` and return its payload.

        ``signals`` holds exactly the message's signals other than ``Crc``/``Counter`` (see
        :meth:`signal_names`); values are ``int``/``float`` in DBC units (numpy ``float64`` is
        a float; pass other numpy scalars through ``float()``), enums as numbers or
        value-table names. The range check is cantools' strict one (DBC [min, max], slack of
        1e-6 scale steps), precomputed; NaN and infinities are rejected.
        ``counter`` (0..14, the Profile 1 counter) is required for protected messages and
        ignored otherwise.
        Raises :class:`FrameEncodeError` on any problem.
        """
        spec = self._by_name.get(name)
        if spec is None:
            spec = self._spec(name)  # raises the FrameEncodeError
        plan = spec.plan
        if plan is not None and type(signals) is dict:
            payload = _encode_plan(spec, plan, signals, counter)
            if payload is not None:
                return payload
        # Not the plain case (or no plan): cantools encodes, or says what is wrong.
        data: dict[str, SignalValue] = dict(signals)
        if data.keys() != spec.app_signal_set:
            missing = sorted(spec.app_signal_set - data.keys())
            extra = sorted(data.keys() - spec.app_signal_set)
            raise FrameEncodeError(
                f"{name}: missing signals {missing}, unexpected {extra}"
                + (" (the counter is an argument; Crc is computed)" if spec.protected else "")
            )
        # The strict range check of cantools (``Message.encode(strict=True)``), precomputed:
        # same DBC limits, same slack; about twice as fast as cantools' generic check.
        for check in spec.checks:
            value = data[check.name]
            if isinstance(value, (int, float)) and not check.low <= value <= check.high:
                raise FrameEncodeError(
                    f"{name}: {check.name} = {value!r} outside "
                    f"[{check.minimum:g}, {check.maximum:g}] {check.unit}".rstrip()
                )
        if spec.protected:
            if type(counter) is not int or not 0 <= counter < COUNTER_MODULUS:
                raise FrameEncodeError(
                    f"{name}: counter must be an int 0..{COUNTER_MODULUS - 1}, got {counter!r}")
            data[COUNTER_SIGNAL] = counter
            data[CRC_SIGNAL] = 0
        try:
            # Value-table names, NamedSignalValue and bit widths are still checked by cantools.
            payload = spec.message.encode(data, strict=False)
        except Exception as exc:  # any cantools/bitstruct failure is an encode error here
            raise FrameEncodeError(f"cannot encode {name}: {exc!r}") from exc
        if not spec.protected:
            return payload
        tail = payload[1:]
        return bytes((crc8_update(spec.crc_seed, tail) ^ P01_CRC_XOR_OUT,)) + tail

    def encode_message(
        self,
        name: str,
        signals: Mapping[str, SignalValue],
        counter: int | None = None,
        timestamp: float = 0.0,
    ) -> can.Message:
        """Like :meth:`encode`, wrapped in a classic 11-bit ``can.Message`` (``timestamp`` s)."""
        import can

        data = self.encode(name, signals, counter)
        return can.Message(
            timestamp=timestamp,
            arbitration_id=self._by_name[name].frame_id,
            is_extended_id=False,
            data=data,
        )

    # -- decode --------------------------------------------------------------------------

    def decode(
        self, arbitration_id: int, data: bytes | bytearray | memoryview
    ) -> DecodedFrame | Rejection:
        """Decode and check one classic frame; never raises.

        Checks, in order: known identifier, DLC, CRC and counter value (protected messages:
        15 is not a Profile 1 counter), finite values, DBC ranges and value tables. The
        counter sequence is *not* checked here.
        """
        try:
            return self._decode(arbitration_id, data)
        except Exception as exc:  # noqa: BLE001 -- the receive path must never raise
            spec = self._by_id.get(arbitration_id) if isinstance(arbitration_id, int) else None
            return Rejection(
                RejectReason.DECODE_ERROR,
                arbitration_id,
                None if spec is None else spec.name,
                f"{type(exc).__name__}: {exc}",
            )

    def decode_message(self, msg: can.Message) -> DecodedFrame | Rejection:
        """Decode a ``can.Message``; rejects extended, remote, error and CAN FD frames."""
        try:
            if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd:
                return Rejection(
                    RejectReason.BAD_FRAME,
                    msg.arbitration_id,
                    None,
                    "not a classic 11-bit data frame",
                )
            return self._decode(msg.arbitration_id, msg.data)
        except Exception as exc:  # noqa: BLE001 -- the receive path must never raise
            return Rejection(
                RejectReason.DECODE_ERROR,
                getattr(msg, "arbitration_id", -1),
                None,
                f"{type(exc).__name__}: {exc}",
            )

    def _decode(
        self, arbitration_id: int, data: bytes | bytearray | memoryview
    ) -> DecodedFrame | Rejection:
        spec = self._by_id.get(arbitration_id)
        if spec is None:
            return Rejection(
                RejectReason.UNKNOWN_ID, arbitration_id, None, f"unknown ID {arbitration_id!r}"
            )
        plan = spec.plan
        if type(data) is not bytes and (plan is None or type(data) is not bytearray):
            data = bytes(data)  # the plan reads a bytearray (can.Message.data) as it is
        if len(data) != spec.length:
            return Rejection(
                RejectReason.BAD_DLC,
                arbitration_id,
                spec.name,
                f"DLC {len(data)}, expected {spec.length}",
            )
        counter: int | None = None
        if spec.protected:
            crc = spec.crc_seed
            table = CRC8_TABLE_TUPLE
            for byte in data[1:]:  # crc8_update(), inlined: this runs ~1,200 times a second
                crc = table[crc ^ byte]
            crc ^= P01_CRC_XOR_OUT
            if crc != data[0]:
                return Rejection(
                    RejectReason.BAD_CRC,
                    arbitration_id,
                    spec.name,
                    f"CRC 0x{data[0]:02X}, expected 0x{crc:02X}",
                )
            if data[1] & 0x0F == COUNTER_INVALID:
                return Rejection(
                    RejectReason.BAD_COUNTER, arbitration_id, spec.name,
                    "counter 15 (E2E Profile 1 counts 0..14)",
                )
        if plan is not None:
            # cantools' decode of little-endian integer signals, without bitstruct: one int,
            # then per signal a shift, a mask, two's complement and ``raw * scale + offset``.
            bits = _int_from_bytes(data, "little")
            if spec.protected:
                counter = (bits >> 8) & 0xF
            decoded: dict[str, int | float] = {}
            for signal_name, shift, mask, sign, scale, offset, low, high, choices in (
                plan.decode_fields
            ):
                value = ((((bits >> shift) & mask) ^ sign) - sign) * scale + offset
                if not low <= value <= high or (choices is not None and value not in choices):
                    return self._range_rejection(spec, arbitration_id, signal_name, value, counter)
                decoded[signal_name] = value
            return _new_tuple(DecodedFrame, (spec.name, arbitration_id, decoded, counter))
        # Non-container message, scaled, no choices: a dict of int | float (``data`` is bytes).
        signals = cast(
            "dict[str, int | float]",
            spec.message.decode(cast("bytes", data), decode_choices=False),
        )
        if spec.protected:
            counter = int(signals.pop(COUNTER_SIGNAL))
            del signals[CRC_SIGNAL]
        for signal_name, low, high, choices in spec.limits:
            value = signals[signal_name]
            if not low <= value <= high or (choices is not None and value not in choices):
                return self._range_rejection(spec, arbitration_id, signal_name, value, counter)
        return DecodedFrame(spec.name, arbitration_id, signals, counter)

    @staticmethod
    def _range_rejection(
        spec: _Spec, arbitration_id: int, signal_name: str, value: float, counter: int | None
    ) -> Rejection:
        check = next(c for c in spec.checks if c.name == signal_name)
        if not math.isfinite(value):
            reason, why = RejectReason.NOT_FINITE, "not finite"
        elif check.low <= value <= check.high:
            reason, why = RejectReason.OUT_OF_RANGE, "not in its value table"
        else:
            reason = RejectReason.OUT_OF_RANGE
            why = f"outside [{check.minimum:g}, {check.maximum:g}] {check.unit}".rstrip()
        return Rejection(
            reason, arbitration_id, spec.name, f"{signal_name} = {value!r} {why}", counter
        )


def _encode_plan(
    spec: _Spec, plan: _Plan, signals: dict[str, SignalValue], counter: int | None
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
            if to_raw == _TO_RAW_LINEAR:
                raw = round((value - offset) / scale)
            elif to_raw == _TO_RAW_IDENTITY:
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


@cache
def default_codec() -> Codec:
    """The process-wide :class:`Codec` of :data:`DBC_PATH` (loaded on first use)."""
    return Codec(DBC_PATH)
