"""The service's flight recorder (``record_dir`` / ``--record DIR``): CAN traffic and
telemetry in files that survive a crash and a restart (``docs/recording.md``).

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
import re
import shutil
import threading
import time
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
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

CAN_PART: Final = "can-{:04d}.log"
"""The CAN record's part file names in a run directory (part 0, 1, …)."""
TELEMETRY_PART: Final = "telemetry-{:04d}.jsonl"
"""The telemetry record's part file names in a run directory."""
CAN_FILE: Final = CAN_PART.format(0)
"""The first CAN part of a run (the whole CAN record of a run shorter than one part)."""
TELEMETRY_FILE: Final = TELEMETRY_PART.format(0)
"""The first telemetry part of a run."""
RUN_TIME_FORMAT: Final = "%Y%m%dT%H%M%SZ"
"""``strftime`` format of a run directory's name: its start time, UTC (sorts by time)."""
MAX_SAME_SECOND: Final = 999
"""Run directories one second can hold (``…Z``, ``…Z-001`` … ``…Z-999``)."""
FILE_MB_DEFAULT: Final = 64.0
"""Default part size (``record_file_mb``), MB (10⁶ bytes): ~8 min of CAN at 8 MB/min."""
TOTAL_MB_DEFAULT: Final = 4096.0
"""Default cap on all parts under the record directory (``record_total_mb``), MB:
≈ 2.7 h of running at the ≈ 1.5 GB/h the two records take (docs/recording.md)."""
_RUN_NAME: Final = re.compile(r"^\d{8}T\d{6}Z(-\d{3})?$")
_PART_NAME: Final = re.compile(r"^(can|telemetry)-(\d{4,})\.(log|jsonl)$")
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
        """Create ``path``, which must not exist (never overwritten); raises ``OSError``
        (``FileExistsError`` if it exists)."""
        super().__init__()
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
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


def run_name(now: datetime) -> str:
    """The run directory name of a start at ``now`` (aware or UTC), e.g. ``20261221T120305Z``."""
    if now.tzinfo is not None:
        now = now.astimezone(UTC)
    return now.strftime(RUN_TIME_FORMAT)


def new_run_dir(record_dir: Path, now: datetime | None = None) -> Path:
    """Make and return a new run directory in ``record_dir`` named by ``now`` (default: the
    current UTC time); ``…Z-001``, ``…Z-002``, … if that second is taken. Raises ``OSError``
    (and :class:`RecordError` when a second holds :data:`MAX_SAME_SECOND` runs already)."""
    base = run_name(datetime.now(UTC) if now is None else now)
    for k in range(MAX_SAME_SECOND + 1):
        path = record_dir / (base if k == 0 else f"{base}-{k:03d}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise RecordError(f"record_dir {record_dir}: {MAX_SAME_SECOND + 1} runs started in "
                      f"the second {base}")


def list_runs(record_dir: str | os.PathLike[str]) -> list[Path]:
    """The run directories in ``record_dir``, oldest first (their names sort by start)."""
    root = Path(record_dir)
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and _RUN_NAME.match(p.name))


def _part_key(path: Path) -> tuple[int, str]:
    match = _PART_NAME.match(path.name)
    return (int(match.group(2)) if match else -1, path.name)


def parts(run_dir: str | os.PathLike[str], kind: str) -> list[Path]:
    """The ``kind`` (``"can"`` or ``"telemetry"``) part files of a run directory, in order."""
    found = [p for p in Path(run_dir).iterdir()
             if (m := _PART_NAME.match(p.name)) is not None and m.group(1) == kind]
    return sorted(found, key=_part_key)


class RecordBudget:
    """The cap on the bytes of all parts under one record directory (thread-safe).

    :meth:`enforce` deletes whole parts, oldest first (run directories by name, then part
    number), while the total exceeds ``total_bytes``; parts registered as open (being
    written) are kept, as is every file that is not a part of a run directory. A run
    directory left empty is removed, unless it is one being written.
    """

    def __init__(self, record_dir: Path, total_bytes: float) -> None:
        """Cap the parts under ``record_dir`` at ``total_bytes`` (> 0)."""
        self.record_dir = record_dir
        self.total_bytes = total_bytes
        self.deleted: list[Path] = []
        """Every part deleted so far (for logs and tests)."""
        self._open: set[Path] = set()
        self._live_dirs: set[Path] = set()
        self._lock = threading.Lock()

    def opened(self, path: Path) -> None:
        """``path`` is being written: never delete it (nor its directory)."""
        with self._lock:
            self._open.add(path)
            self._live_dirs.add(path.parent)

    def closed(self, path: Path) -> None:
        """``path`` is complete: it may be deleted when the cap needs it."""
        with self._lock:
            self._open.discard(path)

    def enforce(self) -> list[Path]:
        """Delete the oldest parts until the total fits the cap; return those deleted."""
        with self._lock:
            runs = list_runs(self.record_dir)
            files: list[tuple[Path, int]] = []
            for run in runs:
                for path in sorted((p for p in run.iterdir() if _PART_NAME.match(p.name)),
                                   key=_part_key):
                    try:
                        files.append((path, path.stat().st_size))
                    except OSError:
                        continue
            total = sum(size for _, size in files)
            gone: list[Path] = []
            for path, size in files:
                if total <= self.total_bytes:
                    break
                if path in self._open:
                    continue
                try:
                    path.unlink()
                except OSError as exc:
                    log.warning("record: cannot delete %s: %s", path, exc)
                    continue
                total -= size
                gone.append(path)
            for run in {p.parent for p in gone} - self._live_dirs:
                try:
                    run.rmdir()  # only if empty
                except OSError:
                    pass
            self.deleted += gone
        if gone:
            log.info("record: %d old part(s) deleted to stay within %.0f MB (oldest %s)",
                     len(gone), self.total_bytes / 1e6, gone[0])
        return gone


class RotatingLineFile(io.TextIOBase):
    """A :class:`LineFile` that moves on to the next part (``pattern.format(n)``) at the
    first :meth:`flush` after the current part reached ``max_bytes``; each finished part
    is handed to the ``budget`` (which may delete old ones). One writer thread."""

    def __init__(self, directory: Path, pattern: str, max_bytes: float,
                 budget: RecordBudget | None = None) -> None:
        """Open part 0 of ``directory/pattern`` (must not exist); raises ``OSError``."""
        super().__init__()
        self.directory = directory
        self.pattern = pattern
        self.max_bytes = max_bytes
        self.budget = budget
        self.part = 0
        """Number of the part being written."""
        self.written = 0
        """Bytes written to the earlier parts of this series."""
        self._file = LineFile(directory / pattern.format(0))
        if budget is not None:
            budget.opened(self._file.path)

    @property
    def path(self) -> Path:
        """The part being written."""
        return self._file.path

    def writable(self) -> bool:
        """True (write-only)."""
        return True

    def write(self, text: str) -> int:
        """Hold ``text`` for the current part until the next flush."""
        if self.closed:
            raise ValueError("write to a closed RotatingLineFile")
        return self._file.write(text)

    def tell(self) -> int:
        """Bytes written to the current part."""
        return self._file.tell()

    def flush(self) -> None:
        """Write the complete lines held; rotate if the part reached ``max_bytes``."""
        if self.closed:
            return
        self._file.flush()
        if self._file.tell() >= self.max_bytes:
            self._rotate()

    def _rotate(self) -> None:
        try:
            nxt = LineFile(self.directory / self.pattern.format(self.part + 1))
        except OSError as exc:  # keep writing the full part; try again at the next flush
            log.warning("record: cannot start part %d of %s: %s", self.part + 1,
                        self.directory / self.pattern, exc)
            return
        old, self._file = self._file, nxt
        self.part += 1
        self.written += old.tell()
        old.close()  # holds no partial line: flushed just before
        if self.budget is not None:
            self.budget.opened(nxt.path)
            self.budget.closed(old.path)
            self.budget.enforce()

    def close(self) -> None:
        """Write everything held and close the current part."""
        if self.closed:
            return
        try:
            self._file.close()
        finally:
            if self.budget is not None:
                self.budget.closed(self._file.path)
            super().close()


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


def _complete_lines(path: str | os.PathLike[str]) -> list[str]:
    """The lines of ``path`` that end with a newline (a cut last line is left out)."""
    text = Path(path).read_text(encoding="utf-8", errors="replace")
    lines = text.split("\n")
    return lines[:-1]  # the part after the last "\n" ("" if complete) is dropped


def _files(path: str | os.PathLike[str], kind: str) -> list[Path]:
    """``path`` itself if it is a file, else the ``kind`` parts of the run directory."""
    p = Path(path)
    return parts(p, kind) if p.is_dir() else [p]


def read_can(path: str | os.PathLike[str]) -> list[can.Message]:
    """The frames of a CAN record: one part file, or every part of a run directory in
    order (python-can's reader; a cut last line of a part ignored)."""
    frames: list[can.Message] = []
    for file in _files(path, "can"):
        lines = [line for line in _complete_lines(file) if line.strip()]
        frames += can.CanutilsLogReader(io.StringIO("\n".join(lines) + "\n"))
    return frames


def read_telemetry(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The ``{"key", "recorded_at", "payload"}`` objects of a telemetry record: one part
    file, or every part of a run directory in order.

    A last line without its newline (the process was killed while writing) is ignored;
    any other line that is not a JSON object raises ``ValueError`` naming file and line.
    """
    out: list[dict[str, Any]] = []
    for file in _files(path, "telemetry"):
        for number, line in enumerate(_complete_lines(file), 1):
            if not line.strip():
                continue
            try:
                item = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{file}:{number}: not JSON: {exc}") from None
            if not isinstance(item, dict) or "key" not in item or "payload" not in item:
                raise ValueError(f"{file}:{number}: not a record line (key, payload)")
            out.append(item)
    return out


def keys_of(records: Iterable[dict[str, Any]]) -> set[str]:
    """The keys found in telemetry records (e.g. to check all three topics are there)."""
    return {str(r["key"]) for r in records}
