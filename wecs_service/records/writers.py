"""Writing an :class:`~wecs_service.records.messages.Export` as MCAP or CSV files.

- :func:`write_mcap`: one MCAP file (the ``mcap`` library's writer, zstd chunks, with
  message indexes and statistics): per channel a ``jsonschema`` schema and ``json``
  messages, each at its ``log_time`` = acquisition time, Unix ns (``publish_time``: when it
  was written to the record). Foxglove, PlotJuggler and Rerun open it.
- :func:`write_csv`: one CSV file per channel, ``<topic>.csv`` (``wecs-1.telemetry.state.csv``,
  ``wecs-1.can.MotorSpeeds.csv``...): a header row, then ``log_time_ns`` and the message's
  fields (nested objects as dotted columns, ``frames.MotorSpeeds.received``).

Nothing half-written: each file is written under a temporary name in its directory and
renamed when complete (``os.replace``); an error removes the temporary file.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, Final

from mcap.writer import CompressionType, Writer

from wecs_service.records.messages import Export, flatten, topic_file_name

PROFILE: Final = ""
"""MCAP profile: none (JSON messages with JSON Schemas need no ROS profile)."""
LIBRARY: Final = "wecs-export"


@contextlib.contextmanager
def atomic_file(path: Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """A file object writing ``path`` under a temporary name, renamed at the end
    (``mode`` ``wb`` or ``w``: text without newline translation, as :mod:`csv` wants)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        stream: IO[Any] = os.fdopen(fd, mode) if "b" in mode else os.fdopen(
            fd, mode, newline="", encoding="utf-8")
        with stream:
            yield stream
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; an export is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _dumps(data: object) -> bytes:
    return json.dumps(data, separators=(",", ":"), allow_nan=False).encode()


def write_mcap(export: Export, path: Path, *, metadata: dict[str, str] | None = None) -> int:
    """Write ``export`` to ``path`` (see the module docstring); return the message count."""
    with atomic_file(path, "wb") as stream:
        writer = Writer(stream, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=LIBRARY)
        ids: dict[str, int] = {}
        for topic, spec in export.channels.items():
            schema_id = writer.register_schema(spec.schema_name, "jsonschema",
                                               _dumps(spec.json_schema()))
            ids[topic] = writer.register_channel(topic, "json", schema_id)
        if metadata:
            writer.add_metadata("wecs", metadata)
        sequence: dict[str, int] = dict.fromkeys(ids, 0)
        for m in export.messages:
            sequence[m.topic] += 1
            writer.add_message(ids[m.topic], m.log_time_ns, _dumps(m.data), m.publish_time_ns,
                               sequence[m.topic])
        writer.finish()
    return len(export.messages)


def write_csv(export: Export, directory: Path) -> list[Path]:
    """One CSV file per channel in ``directory`` (created); return the files written."""
    directory.mkdir(parents=True, exist_ok=True)
    by_topic: dict[str, list[dict[str, object]]] = {t: [] for t in export.channels}
    for m in export.messages:
        by_topic[m.topic].append({"log_time_ns": m.log_time_ns, **flatten(m.data)})
    written = []
    for topic, rows in by_topic.items():
        header: dict[str, None] = {}
        for row in rows:
            header.update(dict.fromkeys(row))
        path = directory / f"{topic_file_name(topic)}.csv"
        with atomic_file(path, "w") as stream:
            out = csv.DictWriter(stream, fieldnames=list(header), restval="",
                                 lineterminator="\n")
            out.writeheader()
            out.writerows(rows)
        written.append(path)
    return written
