"""Clocks that drive the service: real time (:class:`MonotonicClock`) or :class:`ManualClock`.

The service never reads the wall clock itself: the runtime and the lockstep drivers read
time from a :class:`Clock` and hand it to :class:`~wecs_service.daemon.core.ServiceCore`
as a plain ``float`` in seconds. Any clock's origin is arbitrary; only differences matter.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """A source of monotonic time in seconds, able to wait until a given instant."""

    def now(self) -> float:
        """Current time, s (monotonic, arbitrary origin)."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return once :meth:`now` ≥ ``t`` (s); return at once if ``t`` is already past."""
        ...


class MonotonicClock:
    """Real time from :func:`time.perf_counter`, with sub-millisecond waits.

    :meth:`sleep_until` sleeps with :func:`time.sleep` until ``spin_s`` before the target,
    then busy-waits the rest: ``time.sleep`` on Linux overshoots by ~50–100 µs, which is a
    tenth of a 1 ms control cycle; the busy tail brings the wake-up error to a few µs at the
    price of ``spin_s`` of CPU per wait.
    """

    def __init__(self, spin_s: float = 1e-4) -> None:
        """``spin_s``: length of the busy-wait tail, s (≥ 0)."""
        if spin_s < 0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s!r}")
        self.spin_s = spin_s

    def now(self) -> float:
        """:func:`time.perf_counter`, s."""
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        """Sleep, then spin, until ``perf_counter() >= t`` (s)."""
        remaining = t - time.perf_counter()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < t:
            pass


class ManualClock:
    """A clock that moves only when told: for tests and lockstep (simulated-time) runs.

    :meth:`sleep_until` jumps the time forward to the target instead of waiting, so a loop
    driven by this clock runs as fast as the CPU allows.
    """

    def __init__(self, start: float = 0.0) -> None:
        """Start at ``start`` s."""
        self._t = float(start)

    def now(self) -> float:
        """Current manual time, s."""
        return self._t

    def sleep_until(self, t: float) -> None:
        """Jump to ``t`` (s) if it lies ahead; never moves backwards."""
        if t > self._t:
            self._t = float(t)

    def advance(self, dt: float) -> float:
        """Move forward by ``dt`` s (≥ 0) and return the new time, s."""
        if dt < 0:
            raise ValueError(f"a clock cannot go back: dt = {dt!r}")
        self._t += dt
        return self._t

    def set(self, t: float) -> None:
        """Set the time to ``t`` s (not before the current time)."""
        if t < self._t:
            raise ValueError(f"a clock cannot go back: {t!r} < {self._t!r}")
        self._t = float(t)


def bus_arrival(timestamp: float, now: float, max_age_s: float = 1.0) -> float:
    """When a received frame reached the bus, on the clock that reads ``now`` (s).

    ``timestamp`` is the frame's reception time as the interface set it (python-can:
    wall-clock seconds, ``time.time()``); it becomes an age before ``now``. If that age is
    not plausible — negative or above ``max_age_s`` (an interface without timestamps, or
    the wall clock stepped) — the frame counts as arriving ``now``.
    """
    age = time.time() - timestamp
    return now - age if 0.0 <= age <= max_age_s else now
