"""The files of the flight recorder (``docs/recording.md``): crash-safe line files, size
rotation, the cap on what is kept, run directories named by start time, and the readers.

Pure file handling (no service, no zenoh): :mod:`wecs_service.daemon.record` writes with
these; tools that only read records (replay, export) need nothing else. A run directory
``YYYYMMDDTHHMMSSZ`` (UTC start time; ``…Z-001``, … for further starts in the same second)
holds the parts ``can-0000.log``, … (python-can ``candump -L``) and ``telemetry-0000.jsonl``,
… (one JSON object per line). :class:`LineFile` writes whole lines only, one ``os.write``
per flush, so a SIGKILL leaves complete lines; the readers ignore a cut last line.
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import threading
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Final

import can

from wecs_service.errors import WecsError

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


class RecordError(WecsError, ValueError):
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
