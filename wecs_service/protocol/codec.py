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
conversion objects) is the slow part of a control cycle, which decodes three frames and
encodes one every 1 ms (``wecs-bench`` measures it, ``docs/performance.md``). So each
message gets at load time, from the same cantools signal objects, a plan
(:mod:`wecs_service.protocol.plan`): decoding is one ``int.from_bytes(data, "little")`` then
a shift, a mask and ``raw * scale + offset`` per signal, encoding the reverse with cantools'
rounding (``round``, half to even). Results are identical to cantools' — values, their
``int``/``float`` types, rejections, bytes and error messages
(``tests/test_codec_fastpath.py`` checks it with hypothesis). Messages the plan does not
cover — big-endian (Motorola) or float signals, multiplexing — are *not* refused: they fall
back to cantools (:meth:`Codec.uses_fast_path` tells which). On encode, anything but the
plain case (a value that is not a plain in-range ``float``/``int``, a wrong signal set, a
bad counter) also takes the cantools path, which encodes it or raises the error.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Final, cast

import cantools
from cantools.database.can import Database, Message

from wecs_service.protocol.e2e import (
    COUNTER_INVALID,
    COUNTER_MODULUS,
    CRC8_TABLE_TUPLE,
    P01_CRC_XOR_OUT,
    crc8_update,
)
from wecs_service.protocol.frames import (
    DecodedFrame,
    FrameEncodeError,
    ProtocolConfigError,
    Rejection,
    RejectReason,
    SignalValue,
)
from wecs_service.protocol.plan import (
    COUNTER_SIGNAL,
    CRC_SIGNAL,
    MessageSpec,
    encode_plan,
    make_spec,
)

if TYPE_CHECKING:
    import can

DBC_PATH: Final = Path(__file__).resolve().parent.parent / "wecs.dbc"
"""The bus contract: ``wecs_service/wecs.dbc``."""

_new_tuple: Final = tuple.__new__
"""``_new_tuple(DecodedFrame, (name, arbitration_id, signals, counter))`` is
``DecodedFrame(name, arbitration_id, signals, counter)`` without the named tuple's Python-level
``__new__``."""

_int_from_bytes: Final = int.from_bytes
"""``int.from_bytes``, looked up once instead of on the ``int`` type for every frame."""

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
        specs = [make_spec(m, fast) for m in self.db.messages]
        data_ids = [s.data_id for s in specs if s.data_id is not None]
        if len(set(data_ids)) != len(data_ids):
            raise ProtocolConfigError("E2E data IDs must be unique per message")
        self._by_id: dict[int, MessageSpec] = {s.frame_id: s for s in specs}
        self._by_name: dict[str, MessageSpec] = {s.name: s for s in specs}

    # -- introspection -------------------------------------------------------------------

    @property
    def names(self) -> tuple[str, ...]:
        """Message names, in DBC order."""
        return tuple(self._by_name)

    def _spec(self, name: str) -> MessageSpec:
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
            payload = encode_plan(spec, plan, signals, counter)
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
        # same DBC limits, same slack.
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
            for byte in data[1:]:  # crc8_update(), inlined (the receive hot path)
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
        spec: MessageSpec, arbitration_id: int, signal_name: str, value: float, counter: int | None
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


@cache
def default_codec() -> Codec:
    """The process-wide :class:`Codec` of :data:`DBC_PATH` (loaded on first use)."""
    return Codec(DBC_PATH)
