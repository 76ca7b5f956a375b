"""What one control cycle of :class:`~wecs_service.daemon.core.ServiceCore` produces and
counts: the valve command (:class:`ValveOutput`, its rate limit :func:`limit_spool`), the
frames the service sends (:class:`ServiceFrames`: ValveCommand with its E2E counter,
ServiceStatus) and the cycle and command counters (:class:`CycleStats`,
:class:`CommandStats`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Final, NamedTuple

from wecs_service.protocol import Codec, ControllerId, Fault, ServiceState, ValveMode
from wecs_service.protocol.e2e import COUNTER_MODULUS
from wecs_service.protocol.enums import fault_signals

if TYPE_CHECKING:
    import can


@dataclass
class CycleStats:
    """Control-cycle counts; ``count`` by the core, the rest by the real-time runtime.

    count: cycles run. late: cycles started more than ``late_threshold_s`` after their slot.
    overruns: cycles that ended after the next slot began. skipped: slots skipped to get
    back on the grid after an overrun. send_errors: ``bus.send`` failures (retried next
    cycle). max_lateness_s: largest start delay, s. max_exec_s: longest cycle, s.
    longest_late_streak: most late cycles in a row (by the core, from
    ``report_cycle_timing``). bus_reopens: bus reopen attempts (runtime).
    """

    count: int = 0
    late: int = 0
    overruns: int = 0
    skipped: int = 0
    send_errors: int = 0
    max_lateness_s: float = 0.0
    max_exec_s: float = 0.0
    longest_late_streak: int = 0
    bus_reopens: int = 0


class ValveOutput(NamedTuple):
    """The valve command of one cycle: mode and spools (fractions of full stroke, −1..1).
    (A NamedTuple rather than a frozen dataclass: one is built every cycle, and a tuple is
    the cheaper of the two to build.)"""

    mode: ValveMode = ValveMode.NEUTRAL
    left: float = 0.0
    right: float = 0.0


NEUTRAL: Final = ValveOutput()


@dataclass
class CommandStats:
    """ServiceControl commands acted on and refused; ``last_rejection`` says why."""

    accepted: int = 0
    rejected: int = 0
    last_rejection: str = ""


def limit_spool(target: float, previous: float, step: float) -> float:
    """``target`` clamped to ±1, moved from ``previous`` by at most ``step`` (fractions).

    ``min(1, max(−1, previous + min(step, max(−step, clamp(target) − previous))))``,
    written with comparisons (cheaper than a builtin call per bound).
    """
    target = 1.0 if target > 1.0 else (-1.0 if target < -1.0 else target)
    move = target - previous
    move = step if move > step else (-step if move < -step else move)
    out = previous + move
    return 1.0 if out > 1.0 else (-1.0 if out < -1.0 else out)


class ServiceFrames:
    """The frames the service sends, encoded: ValveCommand (E2E protected: the rolling
    counter is kept here) and ServiceStatus."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self._counter = 0
        self._valve_id = codec.frame_id("ValveCommand")

    def valve(self, out: ValveOutput, t: float) -> can.Message:
        """The ValveCommand of ``out`` at ``t`` s, with the next counter."""
        signals = {"Mode": int(out.mode), "LeftSpool": out.left, "RightSpool": out.right}
        counter, self._counter = self._counter, (self._counter + 1) % COUNTER_MODULUS
        return self.codec.encode_message("ValveCommand", signals, counter, t)

    def send_failed(self, msg: can.Message) -> None:
        """``msg`` (from :meth:`valve` or :meth:`status`) could not be sent.

        A failed ValveCommand is not resent (it would be stale): if it is the last one
        issued, its E2E counter is handed out again, so the receiver sees no counter gap
        when the next cycle's fresh command goes through.
        """
        if msg.arbitration_id != self._valve_id:
            return
        decoded = self.codec.decode_message(msg)
        if decoded.counter is not None and \
                decoded.counter == (self._counter - 1) % COUNTER_MODULUS:
            self._counter = decoded.counter

    def status(self, state: ServiceState, faults: Fault, controller: ControllerId,
               t: float) -> can.Message:
        """A ServiceStatus frame of ``state``, ``faults`` and ``controller`` at ``t`` s."""
        signals = {"State": int(state), **fault_signals(faults),
                   "Controller": int(controller)}
        return self.codec.encode_message("ServiceStatus", signals, None, t)
