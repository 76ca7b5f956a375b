"""Reading a record directory back, whole lines only: :func:`load_record`.

A record directory (``docs/recording.md``) holds ``telemetry.jsonl`` (one JSON object per
line: ``key``, ``recorded_at``, ``payload``) and ``can.log`` (``candump -L`` lines). Either
may be missing (a record of the CAN traffic alone, or of the telemetry alone), and either
may be split into rotated parts: every file named ``telemetry*.jsonl*`` /
``can*.log*`` in the directory (``telemetry.jsonl.1``, python-can's rotating names such
as ``can_2026-12-21T11.00.00_#001.log``) is one part; parts are read in the order of their
first time stamp. Sub-directories are not read: a directory whose sub-directories are
records (one per start) is not itself a record, and the error names them.

A process killed while writing leaves a last line without its newline (and, on a file
system that lost the tail, possibly a torn line): each file is read up to its last whole,
well-formed line, and where it stopped is reported in :attr:`Record.stopped` (one entry
per file that was cut), never raised. Pure but for reading the files.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import can

TELEMETRY_PATTERN: Final = re.compile(r"^telemetry.*\.jsonl(\.\d+)?$")
"""File names of telemetry parts (``telemetry.jsonl``, ``telemetry.jsonl.3``, ...)."""
CAN_PATTERN: Final = re.compile(r"^can.*\.log(\.\d+)?$")
"""File names of CAN log parts (``can.log``, ``can.log.1``, ``can_..._#001.log``)."""


class NotARecord(ValueError):
    """The directory is not a WECS record (one line naming it)."""


@dataclass
class Record:
    """What a record directory holds, in time order, whole lines only."""

    directory: Path
    telemetry: list[dict[str, Any]] = field(default_factory=list)
    """``{"key", "recorded_at", "payload"}`` objects, in file order."""
    frames: list[can.Message] = field(default_factory=list)
    """The CAN frames (``timestamp`` Unix s, ``is_rx``), in file order."""
    stopped: list[str] = field(default_factory=list)
    """Where a cut or bad file stopped being read, one phrase per file (empty: all whole)."""
    files: list[Path] = field(default_factory=list)
    """The files read."""

    def robot_ids(self) -> list[str]:
        """Robot ids of the telemetry keys (``wecs/<id>/...``), sorted."""
        ids = {str(item["key"]).split("/")[1] for item in self.telemetry
               if str(item["key"]).count("/") >= 2}
        return sorted(ids)

    def warning(self) -> str | None:
        """One line saying where the record stopped being read, or None if it is whole."""
        if not self.stopped:
            return None
        return "record cut short, read up to its last whole line: " + "; ".join(self.stopped)


def record_parts(directory: Path) -> tuple[list[Path], list[Path]]:
    """The telemetry parts and CAN parts in ``directory`` (unordered)."""
    names = sorted(p for p in directory.iterdir() if p.is_file())
    return ([p for p in names if TELEMETRY_PATTERN.match(p.name)],
            [p for p in names if CAN_PATTERN.match(p.name)])


def check_record_dir(directory: str | Path) -> Path:
    """``directory`` as a Path if it holds a record; raises :class:`NotARecord` (one line)."""
    path = Path(directory)
    if not path.exists():
        raise NotARecord(f"{directory}: no such directory")
    if not path.is_dir():
        raise NotARecord(f"{directory}: not a directory")
    try:
        telemetry, frames = record_parts(path)
    except OSError as exc:
        raise NotARecord(f"{directory}: cannot be read: {exc.strerror or exc}") from None
    if telemetry or frames:
        return path
    subs = sorted(p.name for p in path.iterdir() if p.is_dir() and any(record_parts(p)))
    if subs:
        shown = ", ".join(subs[:3]) + (", ..." if len(subs) > 3 else "")
        raise NotARecord(f"{directory}: not a record itself but holds {len(subs)} in "
                         f"sub-directories ({shown}); give one of them")
    raise NotARecord(f"{directory}: not a WECS record (no telemetry.jsonl or can.log)")


def _whole_lines(path: Path) -> tuple[list[str], bool]:
    """The lines of ``path`` that end with a newline; True if a cut last line was left out."""
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.split("\n")
    return lines[:-1], lines[-1] != ""


def read_telemetry_part(path: Path) -> tuple[list[dict[str, Any]], str | None]:
    """The record objects of one telemetry part, up to its first cut or bad line.

    Returns the objects and None, or the objects before the problem and where it stopped.
    """
    lines, cut = _whole_lines(path)
    out: list[dict[str, Any]] = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            item = json.loads(line)
        except json.JSONDecodeError:
            item = None
        if not isinstance(item, dict) or "key" not in item or not isinstance(
                item.get("payload"), dict):
            return out, f"{path.name} line {number} is not a record line"
        out.append(item)
    if cut:
        return out, f"{path.name} after line {len(lines)} (its last line is cut)"
    return out, None


def _frames_of(lines: Iterable[str]) -> list[can.Message]:
    return list(can.CanutilsLogReader(io.StringIO("\n".join(lines) + "\n")))


def read_can_part(path: Path) -> tuple[list[can.Message], str | None]:
    """The frames of one CAN log part, up to its first cut or bad line (as above)."""
    lines, cut = _whole_lines(path)
    lines = [line for line in lines if line.strip()]
    try:
        frames = _frames_of(lines)
    except (ValueError, IndexError):  # a bad line: find it, keep what comes before
        frames = []
        for number, line in enumerate(lines, 1):
            try:
                frames += _frames_of([line])
            except (ValueError, IndexError):
                return frames, f"{path.name} line {number} is not a candump -L line"
    if cut:
        return frames, f"{path.name} after line {len(lines)} (its last line is cut)"
    return frames, None


def load_record(directory: str | Path) -> Record:
    """Read a record directory (see the module docstring); raises :class:`NotARecord`."""
    path = check_record_dir(directory)
    telemetry_parts, can_parts = record_parts(path)
    record = Record(path)
    parts: list[tuple[float, list[dict[str, Any]]]] = []
    for part in telemetry_parts:
        items, stop = read_telemetry_part(part)
        record.files.append(part)
        if stop:
            record.stopped.append(stop)
        if items:
            first = items[0].get("recorded_at")
            parts.append((float(first) if isinstance(first, (int, float)) else 0.0, items))
    for _, items in sorted(parts, key=lambda p: p[0]):
        record.telemetry += items
    frame_parts: list[tuple[float, list[can.Message]]] = []
    for part in can_parts:
        frames, stop = read_can_part(part)
        record.files.append(part)
        if stop:
            record.stopped.append(stop)
        if frames:
            frame_parts.append((frames[0].timestamp, frames))
    for _, frames in sorted(frame_parts, key=lambda p: p[0]):
        record.frames += frames
    if not record.telemetry and not record.frames and not record.stopped:
        raise NotARecord(f"{directory}: its record files are empty")
    return record
