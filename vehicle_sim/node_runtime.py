"""Run a :class:`~vehicle_sim.node.VehicleNode` in real time on a python-can bus.

One tick thread runs the node at 1 kHz from its own clock (``time.perf_counter``): it sleeps
until shortly before each tick and busy-waits the last :data:`SPIN_S`. It also reads the bus
itself (``bus.recv(timeout=0)`` until the receive buffer is empty, at most
:data:`MAX_RX_PER_TICK` frames), so the node is only ever touched by one thread and no
receive thread can fall behind the ticks on a busy machine.

Each tick k at node time ``t = k·dt``, in the same order as the lockstep runner:

1. read the waiting frames into ``node.on_message(msg, t)``;
2. send the sensor frames the previous step produced (they are the samples of ``t``; at
   tick 0 the node's :meth:`~vehicle_sim.node.VehicleNode.power_on` frames) — after the
   reading, so that a controller woken by them finds the node idle (the same instant
   ``t`` either way: what the node reads cannot answer what it has not sent yet);
3. wait until ``step_offset_s`` into the period, then ``node.step(t)`` — advance the vehicle
   over ``[t, t + dt]``, keep its frames for tick k+1;
4. ``on_step(node, t + dt)`` if given (e.g. the truth publisher's queue append: it must not
   block; an exception disables it).

``step_offset_s`` changes no result — what the step uses was read at ``t``, frames that
arrive later wait for tick k+1 — only *when* in the period the CPU does the work. A real
vehicle computes nothing on the controller's CPU; a simulated one that shares the
controller's interpreter (the GIL: ``wecs-demo``, ``wecs-bench``) would otherwise step its
plant just when the controller wants to answer the frames it has sent, and delay that
answer by the length of the step. With an offset past the controller's cycle, the two
take turns. ``rt_priority`` runs the tick thread under ``SCHED_FIFO`` (as
``wecs-service --rt-priority``).

If a tick comes late, the following ones run back to back until the schedule is met again.
More than :data:`MAX_LAG_S` behind (the process was not scheduled, e.g. on a loaded
machine), the ticks it missed are still run back to back — the vehicle keeps moving under
the valve commands it holds, as a real one would — but their sensor frames are neither
built nor sent (:attr:`RuntimeStats.unsent_ticks`; ``node.step(t, emit=False)``: the E2E
counters do not move, so to the service this is a short gap in the stream, not a counter
jump), and no burst of stale frames reaches the bus. The frames that arrived during the
stall are handed to the node at the catch-up tick of their arrival (their bus timestamp),
not all at the first: the vehicle follows the valve commands as they came, and its valve
watchdog does not see a command stream that died for the length of the stall (it
neutralised the valves over every stall longer than its 50 ms before). Node time thus
stays equal to wall time, and a controller's reference, which runs on wall time, is not
left ahead of the vehicle by every stall. Only beyond :data:`MAX_CATCH_UP_S` behind is the
schedule re-based instead (wall time skipped, counted in :attr:`RuntimeStats.resyncs`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

import can

from vehicle_sim.node import VehicleNode
from wecs_service.daemon.clock import bus_arrival
from wecs_service.daemon.realtime import set_realtime

log = logging.getLogger(__name__)

SPIN_S: Final = 1e-4
"""Busy-wait tail before each tick, s (sleep covers the rest)."""
MAX_LAG_S: Final = 0.05
"""How far behind schedule late ticks still send their frames, s (see the module docstring)."""
MAX_CATCH_UP_S: Final = 1.0
"""How far behind schedule missed ticks are still run (unsent); beyond, the schedule is
re-based, s."""
MAX_RX_PER_TICK: Final = 256
"""Frames read from the bus per tick at most; the rest wait for the next tick."""
LATE_TICK_S: Final = 1e-3
"""A tick that starts more than this after its due time counts as late, s."""


@dataclass
class RuntimeStats:
    """Real-time statistics of one run."""

    ticks: int = 0
    """Node steps done."""
    late_ticks: int = 0
    """Ticks that started more than :data:`LATE_TICK_S` after their due time."""
    max_lateness_s: float = 0.0
    """Largest start delay of a tick against its due time, s."""
    unsent_ticks: int = 0
    """Ticks run more than :data:`MAX_LAG_S` behind schedule, their frames neither built nor
    sent."""
    resyncs: int = 0
    """Ticks of wall time skipped because the loop fell more than :data:`MAX_CATCH_UP_S`
    behind."""
    received: int = 0
    """Frames read from the bus."""
    rx_errors: int = 0
    """Errors raised by ``bus.recv`` (``can.CanError``)."""
    send_errors: int = 0
    """Frames the bus refused (``can.CanError``)."""


class NodeRuntime:
    """Tick ``node`` at its period on ``bus`` in real time (see module docstring)."""

    def __init__(
        self,
        node: VehicleNode,
        bus: can.BusABC,
        *,
        duration_s: float | None = None,
        clock: Callable[[], float] = time.perf_counter,
        spin_s: float = SPIN_S,
        on_step: Callable[[VehicleNode, float], None] | None = None,
        step_offset_s: float = 0.0,
        rt_priority: int | None = None,
    ) -> None:
        """Run ``node`` on ``bus`` (not owned: the caller shuts it down) for ``duration_s``
        node seconds (None: until :meth:`stop`); ``clock`` returns seconds; ``on_step``
        is called after each step with the node time at its end, s. ``step_offset_s``
        (0 ≤ offset < period) and ``rt_priority`` (1..99): see the module docstring."""
        if not 0.0 <= step_offset_s < node.period_s:
            raise ValueError(f"step_offset_s must be in [0, {node.period_s}), "
                             f"got {step_offset_s!r}")
        self.on_step = on_step
        self.step_offset_s = step_offset_s
        self.rt_priority = rt_priority
        self.node = node
        self.bus = bus
        self.duration_s = duration_s
        self.clock = clock
        self.spin_s = spin_s
        self.stats = RuntimeStats()
        self.error: BaseException | None = None
        """The exception that ended the tick thread, if any."""
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._inbox: deque[tuple[float, can.Message]] = deque()
        """Frames read but not yet handed to the node, with their arrival on ``clock``."""

    # -- thread control ---------------------------------------------------------------------

    def start(self) -> None:
        """Start the tick thread (returns at once)."""
        if self._thread is not None:
            raise RuntimeError("NodeRuntime already started")
        self._thread = threading.Thread(target=self._thread_main, name="wecs-sim-tick",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Ask the tick thread to stop after the current tick (safe from any thread)."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until the run ends (duration reached, :meth:`stop`, or an error); True if it
        ended."""
        return self._done.wait(timeout)

    def join(self, timeout: float | None = None) -> None:
        """Stop and wait for the tick thread."""
        self.stop()
        if self._thread is not None:
            self._thread.join(timeout)

    def _thread_main(self) -> None:
        if self.rt_priority is not None:
            set_realtime(self.rt_priority, "tick thread")
        try:
            self.run()
        except BaseException as exc:  # noqa: BLE001 -- reported through .error
            self.error = exc
            log.exception("tick thread failed")
        finally:
            self._done.set()

    # -- the loop ---------------------------------------------------------------------------

    def _wait_until(self, deadline: float) -> None:
        """Sleep, then busy-wait, until ``clock() >= deadline``."""
        clock = self.clock
        remaining = deadline - clock()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while clock() < deadline:
            pass

    def run(self) -> RuntimeStats:
        """Run the loop in the calling thread until the duration or :meth:`stop`."""
        node, stats = self.node, self.stats
        dt = node.period_s
        pending = node.power_on(0.0)  # the sensors report as soon as the node is up
        n_max = None if self.duration_s is None else round(self.duration_s / dt)
        max_catch_up = round(MAX_CATCH_UP_S / dt)
        offset = self.step_offset_s
        t0 = self.clock()
        k = 0
        while not self._stop.is_set() and (n_max is None or k < n_max):
            due = t0 + k * dt
            self._wait_until(due)
            lateness = self.clock() - due
            if lateness > LATE_TICK_S:
                stats.late_ticks += 1
            stats.max_lateness_s = max(stats.max_lateness_s, lateness)
            silent = lateness > MAX_LAG_S
            if silent and lateness > MAX_CATCH_UP_S:
                skipped = int(lateness / dt) - max_catch_up
                t0 += skipped * dt
                stats.resyncs += skipped
            t = k * dt
            # catching up (silent): only what had arrived by this tick's due time
            self._read_bus(t, due if silent else None)
            for msg in pending:  # built by the previous tick (none after an unsent one)
                self._send(msg)
            if silent:
                stats.unsent_ticks += 1
            elif offset:
                self._wait_until(due + offset)
            pending = node.step(t, emit=not silent)
            if self.on_step is not None:
                try:
                    self.on_step(node, t + dt)
                except Exception:  # noqa: BLE001 - telemetry never stops the vehicle
                    log.exception("on_step hook failed; disabled")
                    self.on_step = None
            stats.ticks += 1
            k += 1
        return stats

    def _read_bus(self, t: float, until: float | None) -> None:
        """Hand the frames waiting on the bus to the node at node time ``t``: all of them
        (``until`` None), or those that arrived by ``until`` (on :attr:`clock`; the rest
        wait for a later tick)."""
        stats, inbox = self.stats, self._inbox
        for _ in range(MAX_RX_PER_TICK):
            try:
                rx = self.bus.recv(timeout=0.0)
            except can.CanError as exc:
                stats.rx_errors += 1
                if stats.rx_errors in (1, 10, 100) or stats.rx_errors % 1000 == 0:
                    log.warning("receive failed (%d so far): %s", stats.rx_errors, exc)
                break
            if rx is None:
                break
            stats.received += 1
            inbox.append((bus_arrival(rx.timestamp, self.clock(), MAX_CATCH_UP_S), rx))
        while inbox and (until is None or inbox[0][0] <= until):
            self.node.on_message(inbox.popleft()[1], t)

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            self.stats.send_errors += 1
            if self.stats.send_errors in (1, 10, 100) or self.stats.send_errors % 1000 == 0:
                log.warning("send failed (%d so far): %s", self.stats.send_errors, exc)
