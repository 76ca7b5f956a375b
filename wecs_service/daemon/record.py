"""The service's flight recorder (``record_dir`` / ``--record DIR``): CAN traffic and
telemetry in files that survive a crash and a restart (``docs/recording.md``). The file
layer — line files, rotation, the cap, run names, the readers — is
:mod:`wecs_service.daemon.record_files`; its names are re-exported here.

Each start of the service makes a **new run directory** under the record directory, named
by its start time in UTC (``20261221T120305Z``; a second start within the same second gets
``20261221T120305Z-001``, …): names sort in start order, a restart never fails because an
earlier record exists and never overwrites one (the directory is made with ``mkdir``, each
file opened with ``O_EXCL``). A run directory holds two series of **parts**:

- ``can-0000.log``, ``can-0001.log``, … — every frame the service receives (``R``) and
  sends (``T``), python-can's ``candump -L`` text format (:class:`can.CanutilsLogWriter`),
  absolute wall-clock timestamps, s. Written by the runtime's
  :class:`~wecs_service.daemon.runtime.FrameRecorder` thread, which flushes every 0.5 s;
- ``telemetry-0000.jsonl``, … — one JSON object per line, ``{"key": KEY, "recorded_at":
  WALL_S, "payload": PAYLOAD}``: the same payloads the zenoh publisher puts on ``KEY``
  (state batches, status, events; ``docs/telemetry.md``), written by a thread of
  :class:`TelemetryRecorder` (its own bounded queues, drops counted) and flushed at least
  every :data:`FLUSH_PERIOD_S`. It does not need zenoh (``--no-telemetry`` still records).

**Rotation and cap.** A part is closed and the next one opened at the first flush after it
reached ``record_file_mb`` (:class:`RotatingLineFile`, the line-file equivalent of
python-can's ``SizedRotatingLogger``); after each rotation and at each start, whole parts
are deleted, oldest first (by run, then part number), while all parts under the record
directory together exceed ``record_total_mb`` (:class:`RecordBudget`; the parts being
written are never deleted). Nothing but run directories and parts of this naming is
touched.

Every part goes through a :class:`LineFile`: text is held in memory and written to the
file only as whole lines, one ``os.write`` per flush, so a process killed (SIGKILL) at any
point leaves parts of complete lines, up to the last flush (≤ 1 s before the kill). The
readers (:func:`read_can`, :func:`read_telemetry`: a part or a whole run directory;
:func:`list_runs`) also ignore a last line without its newline. Nothing here runs on the
control thread except :meth:`TelemetryRecorder.on_cycle` and ``push_event`` (a
``deque.append`` each).
"""

from __future__ import annotations

import io
import json
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TextIO, cast

import can
import zenoh

from wecs_service.daemon.record_files import (
    CAN_FILE,
    CAN_PART,
    FILE_MB_DEFAULT,
    MAX_SAME_SECOND,
    RUN_TIME_FORMAT,
    TELEMETRY_FILE,
    TELEMETRY_PART,
    TOTAL_MB_DEFAULT,
    LineFile,
    RecordBudget,
    RecordError,
    RotatingLineFile,
    keys_of,
    list_runs,
    new_run_dir,
    parts,
    read_can,
    read_telemetry,
    run_name,
)
from wecs_service.telemetry.publisher import TelemetryPublisher
from wecs_service.telemetry.schema import ServiceEvent
from wecs_service.telemetry.zconfig import make_config

if TYPE_CHECKING:
    from wecs_service.daemon.core import ServiceCore
    from wecs_service.daemon.runtime import ServiceRuntime

log = logging.getLogger(__name__)

__all__ = [
    "BATCH_PERIOD_S",
    "CAN_FILE",
    "CAN_PART",
    "FILE_MB_DEFAULT",
    "FLUSH_PERIOD_S",
    "MAX_SAME_SECOND",
    "RUN_TIME_FORMAT",
    "TELEMETRY_FILE",
    "TELEMETRY_PART",
    "TOTAL_MB_DEFAULT",
    "LineFile",
    "RecordBudget",
    "RecordError",
    "Recording",
    "RotatingLineFile",
    "TelemetryRecorder",
    "can_writer",
    "keys_of",
    "list_runs",
    "new_run_dir",
    "parts",
    "read_can",
    "read_telemetry",
    "run_name",
    "tee_cycle",
    "tee_event",
]
"""The writers here, and the file layer of :mod:`wecs_service.daemon.record_files` (its
readers included), so ``from wecs_service.daemon.record import read_can`` keeps working."""

BATCH_PERIOD_S: Final = 0.1
"""Telemetry record batch period, s (10 state lines per second, same layout as zenoh's)."""
FLUSH_PERIOD_S: Final = 0.5
"""Telemetry record flush period, s (the issue asks ≥ once a second)."""



def can_writer(out: Path | io.TextIOBase, channel: str | None = None) -> can.Listener:
    """A python-can ``candump -L`` writer of ``out``: a new file (through a
    :class:`LineFile`) or an open line file such as a :class:`RotatingLineFile`.

    ``channel``: the name written for frames that carry none (the frames the service
    sends), e.g. the bus channel; ``vcan0`` if None or not one word.
    """
    name = channel if channel and len(channel.split()) == 1 else "vcan0"
    file = LineFile(out) if isinstance(out, Path) else out
    return can.CanutilsLogWriter(cast(TextIO, file), channel=name)


class TelemetryRecorder(TelemetryPublisher):
    """The telemetry publisher's payloads, as lines of a file instead of zenoh puts.

    Same producer side (``on_cycle``, ``push_event``; bounded drop-oldest queues, counted in
    :attr:`drops`) and same payloads as :class:`TelemetryPublisher`; its own thread batches
    every ``batch_period_s``, writes one line per payload (see module docstring) and flushes
    every ``flush_period_s``. No zenoh session is ever opened.
    """

    def __init__(self, robot_id: str, out: Path | LineFile | RotatingLineFile, *,
                 batch_period_s: float = BATCH_PERIOD_S,
                 flush_period_s: float = FLUSH_PERIOD_S, max_samples: int = 8192,
                 max_events: int = 1024, remote_control: bool = False) -> None:
        """Record for ``robot_id`` into ``out``: a new file (created now, raises
        ``OSError``) or an open line file (e.g. a :class:`RotatingLineFile`)."""
        super().__init__(robot_id, make_config(), max_samples=max_samples,
                         max_events=max_events, batch_period_s=batch_period_s,
                         remote_control=remote_control)
        self._file = LineFile(out) if isinstance(out, Path) else out
        self.flush_period_s = flush_period_s
        self.lines = 0
        """Lines written."""
        self.write_errors = 0
        """Payloads that could not be encoded or written (counted in ``unsent`` too)."""
        self._sink = cast(zenoh.Session, object())  # work() needs a "session"; put ignores it
        self._halt = threading.Event()
        self._done = False
        self._rec_thread = threading.Thread(target=self._record_loop,
                                            name=f"wecs-record-{robot_id}", daemon=True)

    @property
    def path(self) -> Path:
        """The file (part) being written."""
        return self._file.path

    def start(self) -> None:
        """Start the writer thread."""
        self._rec_thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Write what is queued and a last status, flush, close the file."""
        self._halt.set()
        if self._rec_thread.is_alive():
            self._rec_thread.join(timeout)
        if not self._file.closed:
            if not self._done and not self._rec_thread.is_alive():  # never started
                self._last_work()
            self._file.close()

    def _record_loop(self) -> None:
        due = next_flush = time.monotonic()
        while not self._halt.is_set():
            try:
                self.work(self._sink)
            except Exception:  # noqa: BLE001 - a bad sample must not end the record
                log.exception("telemetry record: batch failed")
            now = time.monotonic()
            if now >= next_flush:
                next_flush = now + self.flush_period_s
                self._flush()
            due += self.period_s
            if due < now - self.period_s:
                due = now
            self._halt.wait(max(0.0, due - now))
        self._last_work()
        self._done = True

    def _last_work(self) -> None:
        self._next_status = 0.0  # a last status, whatever its period
        try:
            self.work(self._sink)
        except Exception:  # noqa: BLE001
            log.exception("telemetry record: last batch failed")
        self._flush()

    def _flush(self) -> None:
        try:
            self._file.flush()
        except OSError as exc:
            self.write_errors += 1
            log.warning("telemetry record %s: flush failed: %s", self.path, exc)

    def put(self, session: zenoh.Session, key: str, payload: dict[str, Any]) -> bool:
        """Write ``payload`` as one line under ``key``; False (counted) if it cannot."""
        try:
            line = json.dumps({"key": key, "recorded_at": time.time(), "payload": payload},
                              separators=(",", ":"), allow_nan=False)
            self._file.write(line + "\n")
        except (ValueError, TypeError) as exc:
            self.write_errors += 1
            if self.write_errors in (1, 10) or self.write_errors % 1000 == 0:
                log.warning("telemetry record: %s not written (%d so far): %s", key,
                            self.write_errors, exc)
            return False
        self.lines += 1
        return True


def tee_cycle(*hooks: Callable[[ServiceCore, float, float], None] | None,
              ) -> Callable[[ServiceCore, float, float], None]:
    """One runtime ``cycle_hook`` calling every given hook (None ones left out); a hook
    that raises is logged and left out from then on, the others go on."""
    live = [h for h in hooks if h is not None]

    def hook(core: ServiceCore, t: float, exec_s: float) -> None:
        for h in list(live):
            try:
                h(core, t, exec_s)
            except Exception:  # noqa: BLE001 - one observer must not stop the others
                log.exception("cycle hook %r failed; disabled", h)
                live.remove(h)

    return hook


def tee_event(*sinks: Callable[[ServiceEvent], None] | None,
              ) -> Callable[[ServiceEvent], None]:
    """One ``on_event`` callback calling every given one (as :func:`tee_cycle`)."""
    live = [s for s in sinks if s is not None]

    def sink(event: ServiceEvent) -> None:
        for s in list(live):
            try:
                s(event)
            except Exception:  # noqa: BLE001
                log.exception("event sink %r failed; disabled", s)
                live.remove(s)

    return sink


class Recording:
    """One run's record: a new run directory with its CAN and telemetry parts; see the
    module docstring.

    Use: ``rec = Recording.create(record_dir, robot_id)`` (before the runtime, which takes
    ``rec.can_writer`` among its ``log_writers``), ``rec.attach(runtime)`` after any
    telemetry wiring, ``rec.start()``; after ``runtime.stop()`` (which closes the CAN
    writer), ``rec.stop()``. ``rec.directory`` is the run directory.
    """

    def __init__(self, directory: Path, can_writer: can.Listener,
                 telemetry: TelemetryRecorder, budget: RecordBudget | None = None) -> None:
        """Use :meth:`create`."""
        self.directory = directory
        self.can_writer = can_writer
        self.telemetry = telemetry
        self.budget = budget

    @classmethod
    def create(cls, record_dir: str | os.PathLike[str], robot_id: str,
               channel: str | None = None, *, file_mb: float = FILE_MB_DEFAULT,
               total_mb: float = TOTAL_MB_DEFAULT, now: datetime | None = None,
               ) -> Recording:
        """Make ``record_dir`` (parents too) if needed, a new run directory in it named by
        ``now`` (default: the current time, UTC) and the first part of each record
        (``channel``: see :func:`can_writer`); parts rotate at ``file_mb`` MB, all parts
        under ``record_dir`` are capped at ``total_mb`` MB (oldest deleted, now and at
        each rotation).

        Raises :class:`RecordError` (one line naming the directory) if it cannot be made
        or written, or if ``total_mb`` cannot hold two parts of each record being written.
        """
        root = Path(record_dir)
        if not (file_mb > 0 and total_mb >= 2 * file_mb):
            raise RecordError(f"record_dir {record_dir}: record_total_mb ({total_mb:g}) must "
                              f"be at least 2 × record_file_mb ({file_mb:g})")
        try:
            root.mkdir(parents=True, exist_ok=True)
            run = new_run_dir(root, now)
        except OSError as exc:
            raise RecordError(f"record_dir {record_dir}: cannot create a run directory: "
                              f"{exc.strerror or exc}") from None
        budget = RecordBudget(root, total_mb * 1e6)
        made: list[RotatingLineFile] = []
        try:
            made.append(RotatingLineFile(run, CAN_PART, file_mb * 1e6, budget))
            made.append(RotatingLineFile(run, TELEMETRY_PART, file_mb * 1e6, budget))
        except OSError as exc:
            for file in made:
                file.close()
            shutil.rmtree(run, ignore_errors=True)
            raise RecordError(f"record_dir {record_dir}: cannot write there: "
                              f"{exc.strerror or exc}") from None
        budget.enforce()  # room for this run, from the oldest ones
        writer = can_writer(made[0], channel)
        telemetry = TelemetryRecorder(robot_id, made[1])
        return cls(run, writer, telemetry, budget)

    def attach(self, runtime: ServiceRuntime, *more_event_sources: Any) -> None:
        """Add the telemetry record to ``runtime.cycle_hook`` and ``runtime.core.on_event``
        (kept, not replaced), and to the ``on_event`` of each extra source (e.g. the
        command server, for ``command`` events)."""
        runtime.cycle_hook = tee_cycle(runtime.cycle_hook, self.telemetry.on_cycle)
        core = runtime.core
        core.on_event = tee_event(core.on_event, self.telemetry.push_event)
        for source in more_event_sources:
            source.on_event = tee_event(source.on_event, self.telemetry.push_event)

    def start(self) -> None:
        """Start the telemetry writer (the CAN writer runs in the runtime's recorder)."""
        self.telemetry.start()

    def stop(self) -> None:
        """Finish the telemetry record (the runtime's stop closes the CAN record)."""
        self.telemetry.stop()

    def discard(self) -> None:
        """Close the files and delete the run directory, e.g. when the run never started."""
        self.telemetry.stop()
        self.can_writer.stop()
        shutil.rmtree(self.directory, ignore_errors=True)
