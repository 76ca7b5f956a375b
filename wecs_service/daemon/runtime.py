"""Real-time adapter: one 1 kHz control thread that reads the bus, runs the core, writes.

:class:`ServiceRuntime` wires a :class:`~wecs_service.daemon.core.ServiceCore` to a
``can.BusABC`` (taken as an argument; the CLI builds it from the config):

- the control thread wakes on a fixed grid of ``cycle_period_s`` slots, reads every frame
  waiting in the bus's receive buffer (``bus.recv(timeout=0)``, at most
  :data:`MAX_RX_PER_CYCLE`) into the core, stamped with the cycle's start time, runs
  ``core.cycle(t)`` and sends the returned frames with ``bus.send``. With
  ``cycle_trigger = "frame"`` it instead blocks in ``bus.recv``, hands each frame to the
  core as it arrives, and starts a cycle on each MotorSpeeds frame (no sooner than half a
  period after the last; without one, ``late_threshold_s`` after the expected slot): the
  command then answers the sensor frame within the cycle's execution time instead of up
  to a period later, and the loop follows the sensor's clock instead of drifting
  against it (:meth:`ServiceRuntime._frame_loop`). Times handed to the
  core are ``clock.now() − t0`` s. There is no receive thread: with one, a busy machine could
  leave that thread unscheduled (or waiting for the GIL) for longer than the 20 ms speed
  watchdog while the frames sat in the socket buffer, and the service faulted on a vehicle
  that was alive. Read in the control thread, a frame that has arrived is always seen by the
  next cycle; a receive error (``can.CanError``) is counted in :attr:`ServiceRuntime.rx_errors`
  and logged, and the cycle goes on (the watchdogs catch a bus that stays silent);
  A cycle starting more than ``late_threshold_s`` after its slot is *late*; one ending after
  the next slot began is an *overrun*. After an overrun the slot in progress runs at once
  (late, by less than a period), and only the slots wholly past are skipped (never run in
  a burst): a host stall of 1.2 ms costs one late cycle, not a cycle. Each cycle's
  lateness goes to ``core.report_cycle_timing`` (a run of
  ``late_cycles_fault`` late cycles is CYCLE_OVERRUN). A ``can.CanError`` on send is
  counted and sets BUS_ERROR; the frame is retried next cycle (a ValveCommand by a fresh
  one with the same E2E counter); ``send_fail_cycles_fault`` failed cycles in a row latch
  BUS_ERROR (FAULT, in the core). From then on, if a ``reopen`` factory was given, the bus
  is shut down and reopened with exponential back-off (``bus_reopen_first_s`` doubling to
  ``bus_reopen_max_s``) until a cycle's frames go out again;
- operator commands from outside the bus (:meth:`ServiceRuntime.submit_command`, e.g.
  zenoh queryables) wait in a thread-safe queue that the control thread drains at the start
  of each cycle, after the received frames and before ``core.cycle`` (so an E-stop acts in
  that same cycle); the caller gets a ``Future`` of the refusal reason ("" = accepted);
- ``cycle_hook(core, t, exec_prev_s)``, if given, is called by the control thread after
  each cycle's frames are sent and must not block (the telemetry publisher appends one
  sample to a bounded queue); ``exec_prev_s`` is the previous cycle's execution time, s;
- with ``log_writers`` (python-can writers, e.g. ``can.Logger("run.blf")``) every frame
  received and sent is recorded by a :class:`FrameRecorder` thread, so file I/O never
  delays a cycle;
- :meth:`ServiceRuntime.stop` ends the control thread, sends NEUTRAL ValveCommands and a
  last ServiceStatus, then flushes and closes the writers.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from typing import Any, Final

import can

from wecs_service.daemon.clock import Clock, MonotonicClock, bus_arrival
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.monitors import Backoff
from wecs_service.daemon.realtime import set_realtime

log = logging.getLogger(__name__)

NEUTRAL_FRAMES_ON_STOP: Final = 3
"""NEUTRAL ValveCommands sent on stop (one per cycle period), so the vehicle sees one."""
MAX_RETRY: Final = 8
"""Unsent unprotected frames kept for the next cycle; older ones are dropped."""
MAX_RX_PER_CYCLE: Final = 256
"""Frames read from the bus per cycle at most (a 1 Mbit/s CAN bus carries ≤ 9 per ms); the
rest wait for the next cycle, so a flood cannot stretch a cycle without bound."""


class FrameRecorder:
    """Record frames to python-can writers (``can.Listener``) from a thread of its own."""

    def __init__(self, writers: Iterable[can.Listener], max_queue: int = 100_000,
                 flush_period_s: float = 0.5) -> None:
        """``writers`` are stopped (flushed, closed) by :meth:`stop`; queue bounded."""
        self.writers = list(writers)
        self.dropped = 0
        """Frames not recorded because the queue was full."""
        self._queue: queue.Queue[can.Message | None] = queue.Queue(max_queue)
        self._flush_period_s = flush_period_s
        self._thread = threading.Thread(target=self._run, name="wecs-can-log", daemon=True)

    def start(self) -> None:
        """Start the writer thread."""
        self._thread.start()

    def record(self, msg: can.Message) -> None:
        """Queue ``msg`` for writing; never blocks (a full queue drops and counts)."""
        try:
            self._queue.put_nowait(msg)
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        next_flush = time.monotonic() + self._flush_period_s
        while True:
            try:
                msg = self._queue.get(timeout=self._flush_period_s)
            except queue.Empty:
                msg = None
            else:
                if msg is None:
                    return
                msg = _loggable(msg)
                for writer in self.writers:
                    try:
                        writer.on_message_received(msg)
                    except Exception:  # noqa: BLE001 - a log failure must not stop control
                        log.exception("CAN log writer %r failed", writer)
            if time.monotonic() >= next_flush:
                next_flush = time.monotonic() + self._flush_period_s
                self._flush()

    def _flush(self) -> None:
        for writer in self.writers:
            file = getattr(writer, "file", None)
            if file is not None and hasattr(file, "flush"):
                try:
                    file.flush()
                except (OSError, ValueError):
                    pass

    def stop(self) -> None:
        """Write what is queued, then stop (flush and close) every writer."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
        for writer in self.writers:
            writer.stop()


def _loggable(msg: can.Message) -> can.Message:
    """``msg``, or a copy without channel if its channel cannot be a log channel number.

    Writers map the channel to a small number (``can.util.channel2int``: ``"can0"`` → 0);
    a name such as a virtual channel ending in a long digit string would overflow the BLF
    field, so such frames are logged without channel (the writer's default, channel 1).
    """
    number = can.util.channel2int(msg.channel)
    if msg.channel is None or (number is not None and 0 <= number < 255):
        return msg
    return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                       is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                       is_error_frame=msg.is_error_frame, dlc=msg.dlc, data=msg.data,
                       is_fd=msg.is_fd, is_rx=msg.is_rx, bitrate_switch=msg.bitrate_switch,
                       error_state_indicator=msg.error_state_indicator)


class ServiceRuntime:
    """Run a :class:`ServiceCore` in real time on a python-can bus (see module docstring)."""

    def __init__(
        self,
        bus: can.BusABC,
        core: ServiceCore,
        clock: Clock | None = None,
        log_writers: Iterable[can.Listener] = (),
        *,
        send_timeout_s: float = 2e-4,
        rt_priority: int | None = None,
        telemetry: Callable[[dict[str, Any]], None] | None = None,
        telemetry_every: int = 10,
        cycle_hook: Callable[[ServiceCore, float, float], None] | None = None,
        reopen: Callable[[], can.BusABC] | None = None,
    ) -> None:
        """Prepare (nothing starts before :meth:`start`).

        ``clock`` defaults to :class:`MonotonicClock`. ``log_writers`` record every frame
        received and sent. ``send_timeout_s`` is passed to ``bus.send``. ``rt_priority``
        (1..99) runs the control thread under ``SCHED_FIFO`` at that priority (Linux; needs
        root or CAP_SYS_NICE; a refusal is logged and the thread runs normally).
        ``telemetry``, if given, is called from the control thread with ``core.snapshot()``
        every ``telemetry_every`` cycles and must not block (e.g. ``queue.put_nowait``); if
        it raises, it is logged and disabled. ``cycle_hook`` (see the module docstring) is
        disabled the same way. ``reopen``, if given, builds a new bus to replace a failing
        one (see the module docstring); a bus it built is shut down by :meth:`stop`.
        """
        self.bus = bus
        self.core = core
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.send_timeout_s = send_timeout_s
        self.rt_priority = rt_priority
        self.telemetry = telemetry
        self.telemetry_every = max(1, telemetry_every)
        self.cycle_hook = cycle_hook
        self.reopen = reopen
        self.reopen_errors = 0
        """Reopen attempts that raised (each logged)."""
        config = core.config
        self._backoff = Backoff(config.bus_reopen_first_s, config.bus_reopen_max_s)
        self._own_bus = False
        self._commands: queue.SimpleQueue[tuple[str, str | None, Future[str]]] = \
            queue.SimpleQueue()
        writers = list(log_writers)
        self.recorder = FrameRecorder(writers) if writers else None
        self.rx_errors = 0
        """Errors raised by ``bus.recv`` (each logged; the first, 10th, 100th and every
        1000th with a warning)."""
        self.error: BaseException | None = None
        """The exception that ended the control thread, if any."""
        self._stop = threading.Event()
        self._stop_requested = threading.Event()
        self._stop_asked = False
        """Set by :meth:`request_stop` (a plain attribute: see there)."""
        self._retry: list[can.Message] = []
        self._t0 = 0.0
        self._thread: threading.Thread | None = None
        self._stopped = False
        self._valve_id = core.codec.frame_id("ValveCommand")
        self._trigger_id = core.codec.frame_id("MotorSpeeds")
        self._exec_prev = float("nan")
        self._rx_failed = False

    # -- lifecycle ---------------------------------------------------------------------

    def start(self) -> None:
        """Start recording and the control thread."""
        if self._thread is not None:
            raise RuntimeError("runtime already started")
        self._t0 = self.clock.now()
        if self.recorder is not None:
            self.recorder.start()
        self._thread = threading.Thread(target=self._control_loop, name="wecs-control",
                                        daemon=True)
        self._thread.start()
        log.info("service running on %s (controller %s, scenario %s)",
                 self.bus.channel_info, self.core.controller_name, self.core.scenario.name)

    def now(self) -> float:
        """Service run time, s (the ``t`` the core sees)."""
        return self.clock.now() - self._t0

    def submit_command(self, name: str, value: str | None = None) -> Future[str]:
        """Queue an operator command for the control thread (any thread; never blocks).

        See :meth:`ServiceCore.operator_command` for ``name``/``value``. The future's result
        is the refusal reason, "" if accepted ("service not running" once stopped).
        """
        future: Future[str] = Future()
        if self._stopped or self._thread is None:
            future.set_result("service not running")
        else:
            self._commands.put((name, value, future))
        return future

    def _drain_commands(self, t: float) -> None:
        while True:
            try:
                name, value, future = self._commands.get_nowait()
            except queue.Empty:
                return
            reason = "service not running" if t < 0 else \
                self.core.operator_command(name, value, t)
            future.set_result(reason)

    def request_stop(self) -> None:
        """Ask :meth:`run` to stop; it does within its 0.1 s wait. Safe from a signal
        handler or another thread: it only sets an attribute. ``Event.set`` would take the
        event's lock, which the main thread, interrupted by the signal, may hold (inside
        ``Event.wait``, or inside the ``set`` of a first signal when a second comes): the
        service then hung in its stop for good (a demo SIGKILLed: its parent-death SIGTERM
        came while the service stopped, and it never exited)."""
        self._stop_asked = True

    @property
    def stop_requested(self) -> bool:
        """True once :meth:`request_stop` was called or the control thread failed."""
        return self._stop_asked or self._stop_requested.is_set()

    def run(self, duration_s: float | None = None) -> None:
        """Start, wait for :meth:`request_stop` (or ``duration_s`` of real time), stop."""
        self.start()
        deadline = None if duration_s is None else time.monotonic() + duration_s
        try:
            while not self.stop_requested:
                wait = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
                if wait <= 0:
                    break
                self._stop_requested.wait(wait)
        finally:
            self.stop()

    def stop(self) -> None:
        """Stop the control thread, send NEUTRAL, close the logs."""
        if self._stopped or self._thread is None:
            return
        self._stopped = True
        self._stop.set()
        self._thread.join()
        self._drain_commands(-1.0)
        period = self.core.config.cycle_period_s
        now = self.clock.now() - self._t0
        frames = self.core.shutdown(now)
        frames[1:1] = [self.core.neutral_command(now) for _ in range(NEUTRAL_FRAMES_ON_STOP - 1)]
        for msg in frames:
            self._send_one(msg)
            if msg.arbitration_id == self._valve_id:
                time.sleep(period)
        if self.recorder is not None:
            self.recorder.stop()
        if self._own_bus:
            self._shutdown_bus()
        stats = self.core.cycle_stats
        log.info("service stopped: %d cycles, %d late (at most %d in a row), %d overruns, "
                 "%d send errors", stats.count, stats.late, stats.longest_late_streak,
                 stats.overruns, stats.send_errors)

    def __enter__(self) -> ServiceRuntime:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- threads -----------------------------------------------------------------------

    def _read_bus(self, t: float) -> None:
        """Control thread: hand every waiting frame (stamped ``t``) to the core; record it."""
        for _ in range(MAX_RX_PER_CYCLE):
            if self._recv_one(0.0, t) is None:
                return

    def _recv_one(self, timeout: float, t: float | None = None) -> can.Message | None:
        """Control thread: receive one frame (waiting up to ``timeout`` s), hand it to the
        core stamped ``t`` (None: its arrival, now) and record it; None if there was none
        or the bus failed (counted and logged; a failing bus is not waited on)."""
        self._rx_failed = False
        try:
            msg = self.bus.recv(timeout=max(0.0, timeout))
        except can.CanError as exc:
            self._rx_failed = True
            self.rx_errors += 1
            if self.rx_errors in (1, 10, 100) or self.rx_errors % 1000 == 0:
                log.warning("CAN receive failed (%d so far): %s", self.rx_errors, exc)
            return None
        if msg is None:
            return None
        self.core.on_message(msg, self.clock.now() - self._t0 if t is None else t)
        if self.recorder is not None:
            self.recorder.record(msg)
        return msg

    def _control_loop(self) -> None:
        if self.rt_priority is not None:
            set_realtime(self.rt_priority)
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 - reported, then the runtime stops
            log.exception("control thread failed")
            self.error = exc
            self._stop_requested.set()

    def _loop(self) -> None:
        if self.core.config.cycle_trigger == "frame":
            self._frame_loop()
        else:
            self._clock_loop()

    def _clock_loop(self) -> None:
        """Cycles on the fixed grid of slots ``t0 + k·period``."""
        clock, stats = self.clock, self.core.cycle_stats
        period = self.core.config.cycle_period_s
        k = 0
        while not self._stop.is_set():
            slot = self._t0 + k * period
            clock.sleep_until(slot)
            start = clock.now()
            self._read_bus(start - self._t0)
            end = self._cycle(start, slot)
            k += 1
            if end > self._t0 + k * period:
                stats.overruns += 1
                # the slot whose period holds ``end`` runs now; the ones before it are gone
                k_next = max(k, int((end - self._t0) / period))
                stats.skipped += k_next - k
                k = k_next

    def _frame_loop(self) -> None:
        """Cycles started by the arrival of each MotorSpeeds frame (``cycle_trigger="frame"``).

        The thread blocks in ``bus.recv`` and hands each frame to the core as it arrives
        (stamped with its arrival). A MotorSpeeds frame starts the next cycle at once — its
        arrival is the cycle's slot — but never sooner than half a period after the last
        cycle began (a flood of frames cannot run the loop faster than 2 kHz). Without
        one, a cycle starts ``late_threshold_s`` after the expected slot, one period after
        the last (the watchdogs see the silence).
        """
        clock, stats, config = self.clock, self.core.cycle_stats, self.core.config
        period, grace = config.cycle_period_s, config.late_threshold_s
        begin = clock.now()
        last = begin - period
        while not self._stop.is_set():
            arrival = self._await_trigger(last + 0.5 * period, last + period + grace)
            start = clock.now()
            slot = last + period + grace if arrival is None else arrival
            slot = max(slot, begin)  # frames queued before the loop began are not late
            end = self._cycle(start, slot)
            if end > start + period:
                stats.overruns += 1
            last = start

    def _await_trigger(self, earliest: float, latest: float) -> float | None:
        """Read frames into the core until a MotorSpeeds frame has arrived and ``earliest``
        has passed (return its arrival on :attr:`clock`), or until ``latest`` (None); then
        read what is already waiting, so it is in the cycle that starts now."""
        clock, trigger = self.clock, self._trigger_id
        arrival: float | None = None
        while True:
            now = clock.now()
            if (arrival is not None and now >= earliest) or now >= latest:
                # the frames already waiting (e.g. the Attitude sent with the trigger)
                # go into this cycle, not the next
                for _ in range(MAX_RX_PER_CYCLE):
                    if self._recv_one(0.0) is None:
                        break
                return arrival
            until = earliest if arrival is not None else latest
            msg = self._recv_one(until - now)
            if msg is None:
                if self._rx_failed:  # don't spin on a failing bus: wait out the slot
                    clock.sleep_until(until)
                continue
            if arrival is None and msg.arbitration_id == trigger:
                arrival = self._arrival(msg)

    def _arrival(self, msg: can.Message) -> float:
        """When ``msg`` reached the bus, on :attr:`clock` (:func:`bus_arrival`)."""
        return bus_arrival(msg.timestamp, self.clock.now())

    def _cycle(self, start: float, slot: float) -> float:
        """Control thread: one cycle that began at ``start`` for ``slot`` (both on
        :attr:`clock`), its frames already read; return the end time."""
        core, clock, stats = self.core, self.clock, self.core.cycle_stats
        lateness = start - slot
        stats.max_lateness_s = max(stats.max_lateness_s, lateness)
        late = lateness > core.config.late_threshold_s
        if late:
            stats.late += 1
        t = start - self._t0
        core.report_cycle_timing(late, t, lateness)
        self._drain_commands(t)
        retry, self._retry = self._retry, []
        ok = all([self._send_one(m) for m in retry + core.cycle(t)])
        core.report_send_cycle(ok, t)
        if ok:
            self._backoff.reset()
        elif (self.reopen is not None
              and core.failed_sends.streak >= core.config.send_fail_cycles_fault
              and self._backoff.due(t)):
            self._reopen_bus(t)
        if self.telemetry is not None and stats.count % self.telemetry_every == 0:
            try:
                self.telemetry(core.snapshot(t))
            except Exception:  # noqa: BLE001 - telemetry never stops control
                log.exception("telemetry hook failed; disabled")
                self.telemetry = None
        if self.cycle_hook is not None:
            try:
                self.cycle_hook(core, t, self._exec_prev)
            except Exception:  # noqa: BLE001 - telemetry never stops control
                log.exception("cycle hook failed; disabled")
                self.cycle_hook = None
        end = clock.now()
        self._exec_prev = end - start
        stats.max_exec_s = max(stats.max_exec_s, self._exec_prev)
        return end

    def _shutdown_bus(self) -> None:
        try:
            self.bus.shutdown()
        except Exception as exc:  # noqa: BLE001 - a broken bus may fail to close too
            log.warning("closing the CAN bus failed: %s", exc)

    def _reopen_bus(self, t: float) -> None:
        """Control thread: replace the failing bus by a new one from ``reopen``."""
        assert self.reopen is not None
        self._backoff.attempted(t)
        self.core.cycle_stats.bus_reopens += 1
        self._shutdown_bus()
        try:
            self.bus = self.reopen()
        except Exception as exc:  # noqa: BLE001 - any backend failure: try again later
            self.reopen_errors += 1
            log.warning("reopening the CAN bus failed (next try in %.1f s): %s",
                        self._backoff.delay_s, exc)
            return
        self._own_bus = True
        log.warning("CAN bus reopened at t=%.3f s", t)

    def _send_one(self, msg: can.Message) -> bool:
        """Send ``msg``; on failure count it and arrange the retry. True if sent."""
        try:
            self.bus.send(msg, timeout=self.send_timeout_s)
        except can.CanError as exc:
            stats = self.core.cycle_stats
            stats.send_errors += 1
            if stats.send_errors in (1, 10, 100) or stats.send_errors % 1000 == 0:
                log.warning("CAN send failed (%d so far): %s", stats.send_errors, exc)
            if msg.arbitration_id == self._valve_id:
                self.core.send_failed(msg)  # superseded by next cycle's, same counter
            else:
                self._retry = (self._retry + [msg])[-MAX_RETRY:]
            return False
        if self.recorder is not None:
            sent = can.Message(
                timestamp=time.time(), arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id, data=msg.data, is_rx=False,
                channel=msg.channel,
            )
            self.recorder.record(sent)
        return True
