"""Fault injection of the simulated vehicle: what a real machine's I/O may do wrong.

Five kinds, each active from a given simulated time ``at_s`` (s) to the end of the run:

======  ===========================  ==================================================
kind    CLI spec                     effect
======  ===========================  ==================================================
stop    ``stop:MSG@T``               MSG is no longer sent (a dead sensor or node)
crc     ``crc:MSG@T[=N]``            the first frame of MSG at/after T and every N-th
                                     after it carry a wrong E2E CRC (default N = 1: all)
freeze  ``freeze:MSG@T``             MSG repeats the values it had at T; counter and CRC
                                     stay valid (a stuck sensor the E2E cannot see)
delay   ``delay:MSG@T=D[ms|s]``      each frame of MSG due at/after T is sent D late
                                     (unit ms if omitted), in order, counters unchanged
stick   ``stick:SIDE@T=POS``         the SIDE (``left``/``right``) valve spool sticks at
                                     POS (fraction of full stroke, -1..1)
======  ===========================  ==================================================

MSG is a sensor message of ``wecs.dbc``: ``MotorSpeeds``, ``Attitude`` or ``LoadPressures``.
T is in seconds (``2``, ``2.5``, ``2.5s``). Examples: ``stop:MotorSpeeds@2.0``,
``crc:Attitude@1.0=4``, ``freeze:MotorSpeeds@2``, ``delay:LoadPressures@0=20ms``,
``stick:left@3.0=0.4``.

A scenario's ``[faults]`` table (:class:`wecs_service.scenario.FaultSpec`) holds at most one
fault per kind; :func:`faults_from_spec` turns it into the same objects the CLI parses.
:class:`FaultInjector` answers the vehicle node's questions each period; it is pure (no I/O,
no clock of its own).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Final, Literal, get_args

from wecs_service.errors import WecsError
from wecs_service.scenario import FaultSpec, SensorMessage, ValveSide

SENSOR_MESSAGES: Final[tuple[str, ...]] = get_args(SensorMessage)
"""Messages a fault may target: the frames the vehicle sends."""
SIDES: Final[tuple[str, ...]] = get_args(ValveSide)
MAX_DELAY_S: Final = 1.0
"""Longest frame delay accepted, s."""


class FaultSpecError(WecsError, ValueError):
    """A fault spec cannot be parsed; the message is one line."""


@dataclass(frozen=True)
class StopFault:
    """Stop sending ``message`` from ``at_s`` (s) on."""

    message: str
    at_s: float


@dataclass(frozen=True)
class CrcFault:
    """From ``at_s`` (s), the first frame of ``message`` and every ``every``-th after it
    are sent with a wrong CRC."""

    message: str
    at_s: float
    every: int = 1


@dataclass(frozen=True)
class FreezeFault:
    """From ``at_s`` (s), ``message`` keeps sending the values it had then."""

    message: str
    at_s: float


@dataclass(frozen=True)
class DelayFault:
    """From ``at_s`` (s), every frame of ``message`` leaves ``delay_s`` (s) late."""

    message: str
    at_s: float
    delay_s: float


@dataclass(frozen=True)
class StickFault:
    """From ``at_s`` (s), the ``side`` valve spool sticks at ``position`` (-1..1)."""

    side: Literal["left", "right"]
    at_s: float
    position: float


InjectedFault = StopFault | CrcFault | FreezeFault | DelayFault | StickFault
"""Any one injected fault."""

KINDS: Final[tuple[str, ...]] = ("stop", "crc", "freeze", "delay", "stick")

_SPEC = re.compile(r"^(?P<kind>[a-z]+):(?P<target>[A-Za-z]+)@(?P<time>[^=]+?)(?:=(?P<value>.*))?$")
GRAMMAR: Final = (
    "stop:MSG@T | crc:MSG@T[=N] | freeze:MSG@T | delay:MSG@T=D[ms|s] | stick:SIDE@T=POS "
    f"(MSG: {'|'.join(SENSOR_MESSAGES)}; SIDE: {'|'.join(SIDES)}; T in s)"
)


def _number(text: str, what: str, spec: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise FaultSpecError(f"{spec!r}: {what} must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise FaultSpecError(f"{spec!r}: {what} must be finite, got {text!r}")
    return value


def _seconds(text: str, what: str, spec: str, default_unit: str) -> float:
    """Parse ``12``, ``12ms``, ``0.5s`` into seconds (``default_unit`` if none given)."""
    text = text.strip()
    unit = default_unit
    for suffix in ("ms", "s"):
        if text.endswith(suffix):
            text, unit = text[: -len(suffix)], suffix
            break
    value = _number(text, what, spec)
    return value * 1e-3 if unit == "ms" else value


def parse_fault(spec: str) -> InjectedFault:
    """Parse one fault spec of the grammar in the module docstring.

    Raises :class:`FaultSpecError` (a one-line message naming the spec and the problem).
    """
    text = spec.strip()
    m = _SPEC.match(text)
    if m is None:
        raise FaultSpecError(f"{spec!r}: expected {GRAMMAR}")
    kind, target, value = m["kind"], m["target"], m["value"]
    if kind not in KINDS:
        raise FaultSpecError(f"{spec!r}: unknown fault kind {kind!r} (one of {'|'.join(KINDS)})")
    at_s = _seconds(m["time"], "time", spec, "s")
    if at_s < 0.0:
        raise FaultSpecError(f"{spec!r}: time must be >= 0 s, got {at_s:g}")
    if kind == "stick":
        if target not in SIDES:
            raise FaultSpecError(f"{spec!r}: side must be one of {'|'.join(SIDES)}, got {target!r}")
        if value is None:
            raise FaultSpecError(f"{spec!r}: stick needs a position: stick:SIDE@T=POS")
        position = _number(value, "position", spec)
        if not -1.0 <= position <= 1.0:
            raise FaultSpecError(f"{spec!r}: position must be in [-1, 1], got {position:g}")
        return StickFault("left" if target == "left" else "right", at_s, position)
    if target not in SENSOR_MESSAGES:
        raise FaultSpecError(
            f"{spec!r}: message must be one of {'|'.join(SENSOR_MESSAGES)}, got {target!r}"
        )
    if kind == "crc":
        every = 1.0 if value is None else _number(value, "N", spec)
        if every < 1 or every != int(every):
            raise FaultSpecError(f"{spec!r}: N must be an integer >= 1, got {value!r}")
        return CrcFault(target, at_s, int(every))
    if kind == "delay":
        if value is None:
            raise FaultSpecError(f"{spec!r}: delay needs a duration: delay:MSG@T=Dms")
        delay_s = _seconds(value, "delay", spec, "ms")
        if not 0.0 <= delay_s <= MAX_DELAY_S:
            raise FaultSpecError(f"{spec!r}: delay must be in [0, {MAX_DELAY_S * 1e3:g}] ms")
        return DelayFault(target, at_s, delay_s)
    if value is not None:
        raise FaultSpecError(f"{spec!r}: {kind} takes no value (drop '={value}')")
    return StopFault(target, at_s) if kind == "stop" else FreezeFault(target, at_s)


def format_fault(fault: InjectedFault) -> str:
    """The spec string of ``fault`` (``parse_fault(format_fault(f)) == f``)."""
    if isinstance(fault, StickFault):
        return f"stick:{fault.side}@{fault.at_s!r}={fault.position!r}"
    if isinstance(fault, CrcFault):
        return f"crc:{fault.message}@{fault.at_s!r}={fault.every}"
    if isinstance(fault, DelayFault):
        return f"delay:{fault.message}@{fault.at_s!r}={fault.delay_s!r}s"
    kind = "stop" if isinstance(fault, StopFault) else "freeze"
    return f"{kind}:{fault.message}@{fault.at_s!r}"


def faults_from_spec(spec: FaultSpec) -> list[InjectedFault]:
    """The faults of a scenario's ``[faults]`` table, in the order of :data:`KINDS`."""
    out: list[InjectedFault] = []
    if spec.stop_message is not None:
        out.append(StopFault(spec.stop_message, spec.stop_time_s))
    if spec.crc_message is not None:
        out.append(CrcFault(spec.crc_message, spec.crc_time_s, spec.crc_every))
    if spec.freeze_message is not None:
        out.append(FreezeFault(spec.freeze_message, spec.freeze_time_s))
    if spec.delay_message is not None:
        out.append(DelayFault(spec.delay_message, spec.delay_time_s, spec.delay_ms * 1e-3))
    if spec.stick_side is not None:
        out.append(StickFault(spec.stick_side, spec.stick_time_s, spec.stick_position))
    return out


class FaultInjector:
    """The active faults, queried by the vehicle node with the sample time ``t`` (s)."""

    def __init__(self, faults: Iterable[InjectedFault] = ()) -> None:
        """Hold ``faults`` (any number, any mix of kinds)."""
        self.faults: tuple[InjectedFault, ...] = tuple(faults)
        self._crc_seen: dict[int, int] = {}  # index into faults -> frames seen since at_s
        self._frozen: dict[str, dict[str, float]] = {}

    def __bool__(self) -> bool:
        return bool(self.faults)

    def _active(self, cls: type, message: str, t: float) -> Sequence[tuple[int, InjectedFault]]:
        return [
            (i, f) for i, f in enumerate(self.faults)
            if isinstance(f, cls) and getattr(f, "message", None) == message and t >= f.at_s
        ]

    def stuck_spools(self, t: float) -> tuple[float | None, float | None]:
        """Spool position (-1..1) each valve (left, right) is stuck at at ``t``, or None."""
        stuck: list[float | None] = [None, None]
        for f in self.faults:
            if isinstance(f, StickFault) and t >= f.at_s:
                stuck[SIDES.index(f.side)] = f.position
        return stuck[0], stuck[1]

    def stopped(self, message: str, t: float) -> bool:
        """True if ``message`` must not be sent at ``t``."""
        return bool(self._active(StopFault, message, t))

    def freeze(self, message: str, values: dict[str, float], t: float) -> dict[str, float]:
        """``values`` of ``message`` at ``t``, or the values frozen at the fault's time."""
        if not self._active(FreezeFault, message, t):
            return values
        return self._frozen.setdefault(message, dict(values))

    def corrupt(self, message: str, t: float) -> bool:
        """True if the frame of ``message`` sent at ``t`` gets a wrong CRC (call once per
        frame: it counts the frames for ``every``)."""
        hit = False
        for i, f in self._active(CrcFault, message, t):
            assert isinstance(f, CrcFault)
            seen = self._crc_seen.get(i, 0)
            self._crc_seen[i] = seen + 1
            hit = hit or seen % f.every == 0
        return hit

    def delay_s(self, message: str, t: float) -> float:
        """How late (s) a frame of ``message`` due at ``t`` leaves (the longest delay)."""
        delays = [f.delay_s for _, f in self._active(DelayFault, message, t)
                  if isinstance(f, DelayFault)]
        return max(delays, default=0.0)
