"""``--record DIR``: a recording of the CAN traffic and the telemetry that survives a crash.

Two files in ``DIR`` (``docs/recording.md``):

- ``can.log`` — every frame the service receives (``R``) and sends (``T``), python-can's
  ``candump -L`` text format (:class:`can.CanutilsLogWriter`), absolute wall-clock
  timestamps, s. Written by the runtime's :class:`~wecs_service.daemon.runtime.FrameRecorder`
  thread, which flushes every 0.5 s;
- ``telemetry.jsonl`` — one JSON object per line, ``{"key": KEY, "recorded_at": WALL_S,
  "payload": PAYLOAD}``: the same payloads the zenoh publisher puts on ``KEY`` (state
  batches, status, events; ``docs/telemetry.md``), written by a thread of
  :class:`TelemetryRecorder` (its own bounded queues, drops counted) and flushed at least
  every :data:`FLUSH_PERIOD_S`. It does not need zenoh (``--no-telemetry`` still records).

Both files go through a :class:`LineFile`: text is held in memory and written to the file
only as whole lines, one ``os.write`` per flush, so a process killed (SIGKILL) at any point
leaves files of complete lines, up to the last flush (≤ 1 s before the kill). The readers
(:func:`read_can`, :func:`read_telemetry`) also ignore a last line without its newline.
Nothing here runs on the control thread except :meth:`TelemetryRecorder.on_cycle` and
``push_event`` (a ``deque.append`` each).
"""

from __future__ import annotations

import io
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, TextIO, cast

import can
import zenoh

from wecs_service.telemetry.publisher import TelemetryPublisher
from wecs_service.telemetry.schema import ServiceEvent
from wecs_service.telemetry.zconfig import make_config

if TYPE_CHECKING:
    from wecs_service.daemon.core import ServiceCore
    from wecs_service.daemon.runtime import ServiceRuntime

log = logging.getLogger(__name__)

CAN_FILE: Final = "can.log"
"""The CAN record's file name in the record directory."""
TELEMETRY_FILE: Final = "telemetry.jsonl"
"""The telemetry record's file name in the record directory."""
BATCH_PERIOD_S: Final = 0.1
"""Telemetry record batch period, s (10 state lines per second, same layout as zenoh's)."""
FLUSH_PERIOD_S: Final = 0.5
"""Telemetry record flush period, s (the issue asks ≥ once a second)."""


class RecordError(ValueError):
    """The record directory cannot be used (one line naming the directory)."""


class LineFile(io.TextIOBase):
    """A write-only text file that reaches the disk only in whole lines, at :meth:`flush`.

    ``write`` appends to memory; ``flush`` writes every complete line held (one
    ``os.write`` call on an unbuffered descriptor, so a SIGKILL leaves no partial line);
    ``close`` writes the rest. One writer thread (not thread-safe).
    """

    def __init__(self, path: Path) -> None:
        """Create (truncate) ``path``; raises ``OSError``."""
        super().__init__()
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._parts: list[str] = []
        self._size = 0

    def writable(self) -> bool:
        """True (write-only)."""
        return True

    def write(self, text: str) -> int:
        """Hold ``text`` until the next flush; return its length."""
        if self.closed:
            raise ValueError("write to a closed LineFile")
        self._parts.append(text)
        return len(text)

    def tell(self) -> int:
        """Bytes written to the file so far."""
        return self._size

    def flush(self) -> None:
        """Write every complete line held; keep a trailing partial line in memory."""
        if self.closed or not self._parts:
            return
        text = "".join(self._parts)
        cut = text.rfind("\n") + 1
        self._parts = [text[cut:]] if cut < len(text) else []
        self._write(text[:cut])

    def _write(self, text: str) -> None:
        data = memoryview(text.encode())
        while data:
            n = os.write(self._fd, data)
            data = data[n:]
            self._size += n

    def close(self) -> None:
        """Write everything held (a partial line too) and close the file."""
        if self.closed:
            return
        try:
            self._write("".join(self._parts))
            self._parts = []
        finally:
            os.close(self._fd)
            super().close()


def can_writer(path: Path, channel: str | None = None) -> can.Listener:
    """A python-can ``candump -L`` writer of ``path`` through a :class:`LineFile`.

    ``channel``: the name written for frames that carry none (the frames the service
    sends), e.g. the bus channel; ``vcan0`` if None or not one word.
    """
    name = channel if channel and len(channel.split()) == 1 else "vcan0"
    return can.CanutilsLogWriter(cast(TextIO, LineFile(path)), channel=name)


class TelemetryRecorder(TelemetryPublisher):
    """The telemetry publisher's payloads, as lines of a file instead of zenoh puts.

    Same producer side (``on_cycle``, ``push_event``; bounded drop-oldest queues, counted in
    :attr:`drops`) and same payloads as :class:`TelemetryPublisher`; its own thread batches
    every ``batch_period_s``, writes one line per payload (see module docstring) and flushes
    every ``flush_period_s``. No zenoh session is ever opened.
    """

    def __init__(self, robot_id: str, path: Path, *, batch_period_s: float = BATCH_PERIOD_S,
                 flush_period_s: float = FLUSH_PERIOD_S, max_samples: int = 8192,
                 max_events: int = 1024, remote_control: bool = False,
                 wall_ns: Callable[[], int] = time.time_ns) -> None:
        """Record for ``robot_id`` into ``path`` (created now; raises ``OSError``).
        ``wall_ns``: the clock of the samples' acquisition times, Unix ns."""
        super().__init__(robot_id, make_config(), max_samples=max_samples,
                         max_events=max_events, batch_period_s=batch_period_s,
                         remote_control=remote_control, wall_ns=wall_ns)
        self.path = path
        self.flush_period_s = flush_period_s
        self.lines = 0
        """Lines written."""
        self.write_errors = 0
        """Payloads that could not be encoded or written (counted in ``unsent`` too)."""
        self._file = LineFile(path)
        self._sink = cast(zenoh.Session, object())  # work() needs a "session"; put ignores it
        self._halt = threading.Event()
        self._done = False
        self._rec_thread = threading.Thread(target=self._record_loop,
                                            name=f"wecs-record-{robot_id}", daemon=True)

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
    """The two files of a record directory; see the module docstring.

    Use: ``rec = Recording.create(dir, robot_id)`` (before the runtime, which takes
    ``rec.can_writer`` among its ``log_writers``), ``rec.attach(runtime)`` after any
    telemetry wiring, ``rec.start()``; after ``runtime.stop()`` (which closes the CAN
    writer), ``rec.stop()``.
    """

    def __init__(self, directory: Path, can_writer: can.Listener,
                 telemetry: TelemetryRecorder) -> None:
        """Use :meth:`create`."""
        self.directory = directory
        self.can_writer = can_writer
        self.telemetry = telemetry

    @classmethod
    def create(cls, directory: str | os.PathLike[str], robot_id: str,
               channel: str | None = None) -> Recording:
        """Make ``directory`` (parents too) and its two files (``channel``: see
        :func:`can_writer`).

        Raises :class:`RecordError` (one line) if it cannot be made or written, or already
        holds a recording (a previous run's files are never overwritten).
        """
        path = Path(directory)
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordError(f"--record {directory}: cannot create the directory: "
                              f"{exc.strerror or exc}") from None
        for name in (CAN_FILE, TELEMETRY_FILE):
            if (path / name).exists():
                raise RecordError(f"--record {directory}: already holds a recording "
                                  f"({name}); give a new directory")
        made: list[Path] = []
        try:
            writer = can_writer(path / CAN_FILE, channel)
            made.append(path / CAN_FILE)
            telemetry = TelemetryRecorder(robot_id, path / TELEMETRY_FILE)
        except OSError as exc:
            for file in made:
                file.unlink(missing_ok=True)
            raise RecordError(f"--record {directory}: cannot write there: "
                              f"{exc.strerror or exc}") from None
        return cls(path, writer, telemetry)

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
        """Finish the telemetry file (the runtime's stop closes the CAN file)."""
        self.telemetry.stop()

    def discard(self) -> None:
        """Close and delete both files, e.g. when the run never started."""
        self.telemetry.stop()
        self.can_writer.stop()
        for name in (CAN_FILE, TELEMETRY_FILE):
            (self.directory / name).unlink(missing_ok=True)


def _complete_lines(path: str | os.PathLike[str]) -> list[str]:
    """The lines of ``path`` that end with a newline (a cut last line is left out)."""
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    lines = text.split("\n")
    return lines[:-1]  # the part after the last "\n" ("" if complete) is dropped


def read_can(path: str | os.PathLike[str]) -> list[can.Message]:
    """The frames of a ``can.log`` record (python-can's reader; a cut last line ignored)."""
    lines = [line for line in _complete_lines(path) if line.strip()]
    return list(can.CanutilsLogReader(io.StringIO("\n".join(lines) + "\n")))


def read_telemetry(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The ``{"key", "recorded_at", "payload"}`` objects of a ``telemetry.jsonl`` record.

    A last line without its newline (the process was killed while writing) is ignored;
    any other line that is not a JSON object raises ``ValueError`` naming its number.
    """
    out: list[dict[str, Any]] = []
    for number, line in enumerate(_complete_lines(path), 1):
        if not line.strip():
            continue
        try:
            item = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}:{number}: not JSON: {exc}") from None
        if not isinstance(item, dict) or "key" not in item or "payload" not in item:
            raise ValueError(f"{path}:{number}: not a record line (key, payload)")
        out.append(item)
    return out


def keys_of(records: Iterable[dict[str, Any]]) -> set[str]:
    """The keys found in telemetry records (e.g. to check all three topics are there)."""
    return {str(r["key"]) for r in records}
