"""A record as timed messages on typed channels: :func:`record_messages` (pure).

What ``wecs-export`` writes (MCAP or CSV) and what ``wecs-foxglove`` serves are the same
channels (``docs/recording.md``, "After the run"):

- ``/wecs/<id>/telemetry/state``: one message per 1 kHz control sample, its columns
  (``t``, ``time_ns``, ``omega_left``, ...);
- ``/wecs/<id>/sim/truth``: one per simulator step (when recorded), the truth columns;
- ``/wecs/<id>/status``, ``/wecs/<id>/events``: one per payload, the payload (``frames``
  nested);
- ``/wecs/<id>/can/<Message>``: one per CAN frame of that DBC message, its signals decoded
  by the DBC with cantools (scaled, no choice names) and ``direction`` (``rx``/``tx``, as
  seen by the service);
- ``/wecs/<id>/can/unknown``: frames the DBC does not decode: ``id``, ``data`` (hex),
  ``direction``, ``error``.

Every message is at its **acquisition time**, Unix ns: ``time_ns`` of the sample, event
or status (schema version 2, ``docs/telemetry.md``), the frame's time stamp for CAN.
Version-1 records carry no ``time_ns``: their times are estimated as ``t`` plus the
smallest ``wall_time − t`` of the record's state batches (an upper bound by the
publication latency, ms), the estimate the dashboard used. Each channel has a JSON Schema
(draft 2020-12) with the units in the descriptions, built from the fields present.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Any, Final, NamedTuple

import can
import cantools
from cantools.database.can import Database

from wecs_service.protocol import DBC_PATH
from wecs_service.telemetry import schema

UNITS: Final = {
    "t": "s", "time_ns": "ns", "omega_left": "rad/s", "omega_right": "rad/s",
    "omega_ref_left": "rad/s", "omega_ref_right": "rad/s", "heading": "rad",
    "heading_ref": "rad", "u_left": "1", "u_right": "1", "s_left": "rad/s",
    "s_right": "rad/s", "s_heading": "rad", "f_hat_left": "rad/s^2",
    "f_hat_right": "rad/s^2", "f_hat_heading": "heading-loop units",
    "neurons_left": "count", "neurons_right": "count", "neurons_heading": "count",
    "x_ref": "m", "y_ref": "m", "speed_ref": "m/s", "x": "m", "y": "m", "speed": "m/s",
    "track_speed_left": "m/s", "track_speed_right": "m/s",
    "disturbance_left": "rad/s^2", "disturbance_right": "rad/s^2",
}
"""Units of the telemetry columns (``docs/telemetry.md``); other columns have none."""
MEANINGS: Final = {
    "t": "run time of the publishing process", "time_ns": "acquisition time, Unix ns",
}
NS_PER_S: Final = 1_000_000_000


class TimedMessage(NamedTuple):
    """One message of a channel: ``log_time_ns`` its acquisition time, ``publish_time_ns``
    when it was written (the record line's ``recorded_at``; the frame time for CAN)."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: dict[str, Any]


@dataclass
class ChannelSpec:
    """A channel: its topic, schema name and JSON Schema (filled by :func:`record_messages`)."""

    topic: str
    schema_name: str
    title: str
    fields: dict[str, set[str]] = field(default_factory=dict)
    """JSON types seen per field, in order of first appearance."""
    units: dict[str, str] = field(default_factory=dict)
    count: int = 0

    def observe(self, data: Mapping[str, Any]) -> None:
        """Note the fields and JSON types of one message."""
        self.count += 1
        for name, value in data.items():
            self.fields.setdefault(name, set()).add(_json_type(value))

    def json_schema(self) -> dict[str, Any]:
        """The JSON Schema of the channel's messages."""
        props: dict[str, Any] = {}
        for name, types in self.fields.items():
            kinds = sorted(types - {"null"}) or ["null"]
            if "integer" in kinds and "number" in kinds:
                kinds.remove("integer")
            if "null" in types and kinds != ["null"]:
                kinds.append("null")
            prop: dict[str, Any] = {"type": kinds[0] if len(kinds) == 1 else kinds}
            unit = self.units.get(name)
            meaning = MEANINGS.get(name)
            if unit or meaning:
                prop["description"] = ", ".join(x for x in (meaning, unit) if x)
            props[name] = prop
        return {"$schema": "https://json-schema.org/draft/2020-12/schema",
                "title": self.title, "type": "object", "properties": props}


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, Mapping):
        return "object"
    return "array"


@cache
def dbc() -> Database:
    """The WECS DBC (``wecs_service/wecs.dbc``) loaded by cantools."""
    db = cantools.database.load_file(str(DBC_PATH))
    assert isinstance(db, Database)
    return db


def decode_frame(frame: can.Message) -> tuple[str, dict[str, Any]]:
    """(DBC message name or ``unknown``, data) of a frame, decoded by cantools.

    Signals scaled, no choice names (numbers), no range checks (a recorded out-of-range
    value is shown as it was). ``direction``: ``rx``/``tx`` as seen by the service.
    """
    direction = "rx" if frame.is_rx else "tx"
    data = bytes(frame.data)
    try:
        message = dbc().get_message_by_frame_id(frame.arbitration_id)
        signals = message.decode(data, decode_choices=False, scaling=True,
                                 allow_truncated=False)
    except (KeyError, ValueError, cantools.database.DecodeError) as exc:
        return "unknown", {"id": frame.arbitration_id, "data": data.hex(),
                           "direction": direction, "error": str(exc) or type(exc).__name__}
    assert isinstance(signals, dict)
    out: dict[str, Any] = {name: (float(v) if isinstance(v, float) else v)
                           for name, v in signals.items()}
    out["direction"] = direction
    return message.name, out


def _can_units(name: str) -> dict[str, str]:
    try:
        message = dbc().get_message_by_name(name)
    except KeyError:
        return {}
    return {s.name: s.unit for s in message.signals if s.unit}


def to_ns(seconds: float) -> int:
    """Unix seconds (float) → integer ns."""
    return round(seconds * NS_PER_S)


def v1_offset_s(telemetry: Iterable[Mapping[str, Any]]) -> float | None:
    """Smallest ``wall_time − t_last`` of the state batches, s (version-1 time estimate)."""
    best: float | None = None
    for item in telemetry:
        payload = item["payload"]
        if not str(item["key"]).endswith("/telemetry/state"):
            continue
        wall, ts = payload.get("wall_time"), payload.get("samples", {}).get("t")
        if isinstance(wall, (int, float)) and isinstance(ts, list) and ts:
            value = float(wall) - float(ts[-1])
            best = value if best is None else min(best, value)
    return best


def _sample_times(samples: Mapping[str, Any], offset: float | None, fallback: float,
                  ) -> list[int]:
    stamps = samples.get(schema.TIME_COLUMN)
    ts = samples.get("t") or []
    if isinstance(stamps, list) and len(stamps) == len(ts):
        return [int(v) for v in stamps]
    base = fallback if offset is None else offset
    return [to_ns(float(v) + base) for v in ts]


def _rows(samples: Mapping[str, Any], names: Sequence[str]) -> Iterable[dict[str, Any]]:
    cols = [samples[n] for n in names]
    for values in zip(*cols, strict=True):
        yield dict(zip(names, values, strict=True))


def _sample_names(samples: Mapping[str, Any], known: Sequence[str]) -> list[str]:
    n = len(samples.get("t") or [])
    names = ["t", schema.TIME_COLUMN] if schema.TIME_COLUMN in samples else ["t"]
    names += [c for c in known if c in samples and c not in names]
    names += sorted(c for c in samples if c not in names and isinstance(samples[c], list)
                    and len(samples[c]) == n)
    return names


def telemetry_messages(telemetry: Sequence[Mapping[str, Any]],
                       ) -> list[TimedMessage]:
    """The telemetry record lines as one message per sample, status and event."""
    offset = v1_offset_s(telemetry)
    out: list[TimedMessage] = []
    for item in telemetry:
        key = str(item["key"])
        payload = item["payload"]
        recorded = item.get("recorded_at")
        publish = to_ns(float(recorded)) if isinstance(recorded, (int, float)) else 0
        topic = "/" + key
        if key.endswith("/telemetry/state") or key.endswith("/sim/truth"):
            samples = payload.get("samples")
            if not isinstance(samples, Mapping) or not samples.get("t"):
                continue
            known = schema.STATE_COLUMNS if key.endswith("state") else schema.TRUTH_COLUMNS
            names = _sample_names(samples, known)
            wall = payload.get("wall_time")
            fallback = (float(wall) - float(samples["t"][-1])
                        if isinstance(wall, (int, float)) else publish / NS_PER_S)
            times = _sample_times(samples, offset if key.endswith("state") else None,
                                  fallback)
            for when, row in zip(times, _rows(samples, names), strict=True):
                out.append(TimedMessage(topic, when, publish, row))
            continue
        when_ns = payload.get(schema.TIME_COLUMN)
        if not isinstance(when_ns, int):
            t = payload.get("t")
            if isinstance(t, (int, float)) and offset is not None:
                when_ns = to_ns(float(t) + offset)
            else:
                when_ns = publish
        data = {k: v for k, v in payload.items() if k not in ("schema", "robot_id")}
        out.append(TimedMessage(topic, int(when_ns), publish, data))
    return out


def can_messages(frames: Sequence[can.Message], prefix: str) -> list[TimedMessage]:
    """One message per frame on ``<prefix>/can/<Message>``, decoded by the DBC."""
    out = []
    for frame in frames:
        name, data = decode_frame(frame)
        when = to_ns(frame.timestamp)
        out.append(TimedMessage(f"{prefix}/can/{name}", when, when, data))
    return out


def can_prefix(robot_ids: Sequence[str]) -> str:
    """``/wecs/<id>`` for a record of one robot, else ``/wecs``."""
    return f"/wecs/{robot_ids[0]}" if len(robot_ids) == 1 else "/wecs"


def channels_of(messages: Iterable[TimedMessage]) -> dict[str, ChannelSpec]:
    """The channel of every topic in ``messages``, with schema and counts."""
    specs: dict[str, ChannelSpec] = {}
    for m in messages:
        spec = specs.get(m.topic)
        if spec is None:
            spec = specs[m.topic] = _spec_for(m.topic)
        spec.observe(m.data)
    return specs


def _spec_for(topic: str) -> ChannelSpec:
    parts = topic.strip("/").split("/")
    if "can" in parts[:-1] and parts[-2] == "can":
        name = parts[-1]
        return ChannelSpec(topic, f"wecs.can.{name}",
                           f"CAN frame {name}, decoded by wecs_service/wecs.dbc",
                           units={**_can_units(name)})
    kind = "/".join(parts[2:]) if len(parts) > 2 else topic
    names = {"telemetry/state": ("wecs.telemetry.state.sample", "one 1 kHz control sample"),
             "sim/truth": ("wecs.sim.truth.sample", "one simulator truth sample"),
             "status": ("wecs.status", "service status"),
             "events": ("wecs.event", "state, fault or command event")}
    schema_name, title = names.get(kind, (f"wecs.{kind.replace('/', '.')}", kind))
    return ChannelSpec(topic, schema_name, f"WECS {title} (docs/telemetry.md)",
                       units=dict(UNITS) if kind in ("telemetry/state", "sim/truth") else {})


@dataclass
class Export:
    """A record as channels and messages sorted by acquisition time."""

    channels: dict[str, ChannelSpec]
    messages: list[TimedMessage]


def record_messages(telemetry: Sequence[Mapping[str, Any]], frames: Sequence[can.Message],
                    robot_ids: Sequence[str]) -> Export:
    """Every message of a record (see the module docstring), sorted by ``log_time_ns``
    (stable: messages of equal time keep their record order)."""
    messages = telemetry_messages(telemetry) + can_messages(frames, can_prefix(robot_ids))
    messages.sort(key=lambda m: m.log_time_ns)
    return Export(channels_of(messages), messages)


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested objects as dotted keys (``frames.MotorSpeeds.received``); lists as text."""
    out: dict[str, Any] = {}
    for name, value in data.items():
        key = f"{prefix}{name}"
        if isinstance(value, Mapping):
            out.update(flatten(value, key + "."))
        elif isinstance(value, list):
            out[key] = "|".join(str(v) for v in value)
        elif isinstance(value, float) and not math.isfinite(value):
            out[key] = None
        else:
            out[key] = value
    return out


def topic_file_name(topic: str) -> str:
    """A file name for a topic: ``/wecs/wecs-1/can/MotorSpeeds`` → ``wecs-1.can.MotorSpeeds``."""
    parts = topic.strip("/").split("/")
    if parts and parts[0] == "wecs":
        parts = parts[1:]
    return ".".join(parts) or "messages"


__all__ = ["Export", "ChannelSpec", "TimedMessage", "decode_frame", "record_messages",
           "flatten", "topic_file_name"]
