"""Stateful receive checks: codec + per-sender counter monitors + per-message statistics.

:class:`FrameValidator` is what a node's receive path calls for every frame: it decodes through
the :class:`~wecs_service.protocol.codec.Codec`, checks the E2E counter sequence with a
:class:`~wecs_service.protocol.e2e.CounterMonitor` per sender, and counts everything in a
:class:`MessageStats` per message, with the E2E check state of each frame of a protected
message (:class:`~wecs_service.protocol.e2e.E2EState`: OK, OK_SOME_LOST, REPEATED,
WRONG_SEQUENCE, ERROR; ``docs/protocol.md``). It never raises and does no I/O or timing
(reception timeouts belong to the node's watchdog, which may call
:meth:`FrameValidator.resync`).

``EStop`` may be sent by every node, each with its own counter: its sequence is followed per
value of its ``Source`` signal (``counter_key_signals``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Final

from wecs_service.protocol.codec import Codec
from wecs_service.protocol.e2e import (
    _INITIAL,
    _OK,
    _OK_SOME_LOST,
    _REPEATED,
    _STATE_OF,
    DEFAULT_MAX_DELTA_COUNTER,
    CounterMonitor,
    E2EState,
)
from wecs_service.protocol.frames import DecodedFrame, Rejection, RejectReason

if TYPE_CHECKING:
    import can

DEFAULT_COUNTER_KEYS: Final[Mapping[str, str]] = {"EStop": "Source"}
"""Messages with several senders → the signal telling the senders apart."""
E2E_ERROR_REASONS: Final = frozenset({RejectReason.BAD_DLC, RejectReason.BAD_CRC,
                                      RejectReason.BAD_COUNTER, RejectReason.DECODE_ERROR})
"""Rejections of a protected message's frame counted as :attr:`E2EState.ERROR` (its
sequence cannot be checked)."""
_ERROR: Final = E2EState.ERROR


@dataclass(slots=True)
class MessageStats:
    """Receive statistics of one message (frame counts since start or :meth:`reset`)."""

    received: int = 0
    """Frames seen with this message's identifier."""
    accepted: int = 0
    """Frames that passed every check."""
    lost: int = 0
    """Frames inferred lost from accepted counter steps larger than 1."""
    rejected: dict[RejectReason, int] = field(default_factory=dict)
    """Rejected frames by reason."""
    e2e: dict[E2EState, int] = field(default_factory=dict)
    """Frames by E2E check state (protected messages only; a CRC-valid frame of a
    multi-sender message rejected for its values is not sequence-checked, not counted)."""

    @property
    def rejected_total(self) -> int:
        """All rejected frames."""
        return sum(self.rejected.values())

    def reject(self, reason: RejectReason) -> None:
        """Count one frame rejected for ``reason``."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def count_e2e(self, state: E2EState) -> None:
        """Count one frame in E2E check state ``state``."""
        self.e2e[state] = self.e2e.get(state, 0) + 1

    def e2e_counts(self) -> dict[str, int]:
        """``{"ok", "ok_some_lost", "repeated", "wrong_sequence", "error"}`` counts."""
        return {state.value: self.e2e.get(state, 0) for state in E2EState}

    def reset(self) -> None:
        """Zero every count."""
        self.received = self.accepted = self.lost = 0
        self.rejected.clear()
        self.e2e.clear()

    def as_dict(self) -> dict[str, int]:
        """Flat ``{"received", "accepted", "lost", "rejected_<reason>"...}`` for telemetry."""
        out = {"received": self.received, "accepted": self.accepted, "lost": self.lost}
        for reason in RejectReason:
            out[f"rejected_{reason.value}"] = self.rejected.get(reason, 0)
        for state in E2EState:
            out[f"e2e_{state.value}"] = self.e2e.get(state, 0)
        return out


class FrameValidator:
    """Decode, sequence-check and count received frames; never raises."""

    def __init__(
        self,
        codec: Codec,
        max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER,
        counter_key_signals: Mapping[str, str] = DEFAULT_COUNTER_KEYS,
    ) -> None:
        """Check frames of ``codec``'s DBC.

        ``max_delta_counter`` (1..14) is the largest accepted counter step (see
        :class:`CounterMonitor`); ``counter_key_signals`` names, per multi-sender message, the
        signal whose value identifies the sender.
        """
        CounterMonitor(max_delta_counter)  # validate early
        self.codec = codec
        self.max_delta_counter = max_delta_counter
        self._keys = dict(counter_key_signals)
        self._monitors: dict[tuple[str, int | float | None], CounterMonitor] = {}
        self._single: dict[str, CounterMonitor] = {}
        """The monitors of the single-sender messages (not in ``counter_key_signals``) by
        name: ``_monitors[(name, None)]`` without building the key tuple per frame."""
        self.stats: dict[str, MessageStats] = {name: MessageStats() for name in codec.names}
        """Statistics per message name."""
        self.protected: frozenset[str] = frozenset(
            name for name in codec.names if codec.data_id(name) is not None)
        """The E2E-protected messages (their :attr:`MessageStats.e2e` is counted)."""
        self.unknown = MessageStats()
        """Statistics of frames with unknown identifiers or of the wrong frame type."""

    def monitor(self, name: str, key: int | float | None = None) -> CounterMonitor:
        """The counter monitor of message ``name`` (and sender ``key``), created on demand."""
        monitor = self._monitors.get((name, key))
        if monitor is None:
            monitor = self._monitors[(name, key)] = CounterMonitor(self.max_delta_counter)
            if key is None and name not in self._keys:
                self._single[name] = monitor
        return monitor

    def resync(self, name: str | None = None) -> None:
        """Restart the counter sequence of message ``name`` (all senders), or of all messages."""
        for (monitor_name, _), monitor in self._monitors.items():
            if name is None or monitor_name == name:
                monitor.resync()

    def reset_stats(self) -> None:
        """Zero all statistics."""
        for stats in self.stats.values():
            stats.reset()
        self.unknown.reset()

    def validate_message(self, msg: can.Message) -> DecodedFrame | Rejection:
        """:meth:`validate` for a ``can.Message`` (rejects extended/remote/error/FD frames)."""
        return self._account(self.codec.decode_message(msg))

    def validate(
        self, arbitration_id: int, data: bytes | bytearray | memoryview
    ) -> DecodedFrame | Rejection:
        """Decode one frame, check its counter sequence and count the outcome."""
        return self._account(self.codec.decode(arbitration_id, data))

    def _account(self, result: DecodedFrame | Rejection) -> DecodedFrame | Rejection:
        if isinstance(result, Rejection):
            name = result.name
            stats = self.unknown if name is None else self.stats[name]
            stats.received += 1
            counter = result.counter
            if name is not None and name in self.protected:
                if result.reason in E2E_ERROR_REASONS:
                    stats.count_e2e(_ERROR)
                elif counter is not None and name not in self._keys:
                    # A CRC-valid frame with a bad value is still part of its sender's
                    # sequence: follow it, so that the next good frame is not also lost.
                    stats.count_e2e(_STATE_OF[self.monitor(name).check(counter)])
            stats.reject(result.reason)
            return result
        name, _, signals, counter = result  # a DecodedFrame: name is a str
        stats = self.stats[name]
        stats.received += 1
        if counter is not None:
            monitor = self._single.get(name)
            if monitor is None:  # a multi-sender message, or the first frame of this one
                key_signal = self._keys.get(name)
                key = None if key_signal is None else signals.get(key_signal)
                monitor = self.monitor(name, key)
            lost_before = monitor.lost
            status = monitor.check(counter)
            stats.count_e2e(_STATE_OF[status])
            # not status.accepted, with e2e's module-level aliases (an Enum class attribute
            # costs ~0.1 µs per access; this runs for every received frame)
            if status is not _OK and status is not _INITIAL and status is not _OK_SOME_LOST:
                reason = (
                    RejectReason.REPEATED_COUNTER
                    if status is _REPEATED
                    else RejectReason.COUNTER_JUMP
                )
                stats.reject(reason)
                return Rejection(
                    reason,
                    result.arbitration_id,
                    name,
                    f"counter {counter}: {status.value}",
                    counter,
                )
            stats.lost += monitor.lost - lost_before
        stats.accepted += 1
        return result
