"""Playing a record's telemetry back onto zenoh: :func:`replay_plan`, :class:`Replayer`.

The record's ``telemetry.jsonl`` lines are put again on their keys, with their payloads
unchanged (``docs/telemetry.md``), at the pace of their data: line *i* goes out
``(T_i − T_0) / speed`` s after the start, ``T_i`` its payload's acquisition time
(:func:`pace_times`: ``time_ns``, the last sample's for a batch; ``recorded_at``, when
the line was written, for version-1 records). Two changes only:

- ``--as ID``: the key's robot id and the payload's ``robot_id`` become ``ID``;
- every ``status`` payload gets ``"replay": {"source": DIR, "speed": X}`` (an added field,
  allowed within a schema version): consumers know the robot is a replay — the dashboard
  tags it "replay".

``--from S`` starts at the first line recorded ``S`` s or more after the record's first
line; ``--loop`` starts again at the end (the run time ``t`` then goes back, which the
dashboard reads as a restart). The plan is pure; the :class:`Replayer` takes the put
function, the clock and the wait (the command line gives zenoh's put, ``time.monotonic``,
``Event.wait``; tests give their own).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

from wecs_service.telemetry import schema


class PlanItem(NamedTuple):
    """One put: ``offset_s`` after the start (record time, before ``speed``)."""

    offset_s: float
    key: str
    payload: bytes


def _rename(key: str, robot_id: str | None) -> str:
    if robot_id is None:
        return key
    parts = key.split("/", 2)
    if len(parts) == 3 and parts[0] == schema.KEY_PREFIX:
        return f"{parts[0]}/{robot_id}/{parts[2]}"
    return key


def _acquired_s(item: Mapping[str, Any]) -> float | None:
    """The acquisition time of a record line's payload, Unix s (its last sample's), or None
    (a version-1 payload)."""
    payload = item.get("payload")
    if not isinstance(payload, Mapping):
        return None
    samples = payload.get("samples")
    if isinstance(samples, Mapping):
        stamps = samples.get(schema.TIME_COLUMN)
        if isinstance(stamps, list) and stamps and isinstance(stamps[-1], int):
            return stamps[-1] * 1e-9
        return None
    when = payload.get(schema.TIME_COLUMN)
    return when * 1e-9 if isinstance(when, int) else None


def pace_times(telemetry: Sequence[Mapping[str, Any]]) -> list[float]:
    """When each line is due, Unix s, non-decreasing: the acquisition time of its payload
    (``time_ns``; the last sample's for a batch), else when it was written
    (``recorded_at``, version 1). The data's own clock sets the pace, also for a record
    written slower or faster than real time (e.g. a lockstep run)."""
    acquired = [_acquired_s(item) for item in telemetry]
    timed = sum(a is not None for a in acquired) > len(acquired) // 2
    out: list[float] = []
    last = -float("inf")
    for item, when in zip(telemetry, acquired, strict=True):
        if not timed or when is None:
            recorded = item.get("recorded_at")
            when = float(recorded) if isinstance(recorded, (int, float)) else last
        last = max(last, when)
        out.append(last)
    if out and out[0] == -float("inf"):
        out = [0.0 if v == -float("inf") else v for v in out]
    return out


def replay_plan(telemetry: Sequence[Mapping[str, Any]], *, robot_id: str | None = None,
                from_s: float = 0.0, source: str = "", speed: float = 1.0,
                ) -> list[PlanItem]:
    """The puts of a replay of ``telemetry`` (record lines, in order); see the module.

    Offsets are relative to the first line played (the first at or after ``from_s``).
    """
    if robot_id is not None and not schema.valid_robot_id(robot_id):
        raise ValueError(f"robot id {robot_id!r} is not a valid key chunk "
                         "(1..64 of letters, digits, '_', '.', '-')")
    times = pace_times(telemetry)
    if not times:
        return []
    start = times[0] + from_s
    plan: list[PlanItem] = []
    base: float | None = None
    for when, item in zip(times, telemetry, strict=True):
        if when < start:
            continue
        if base is None:
            base = when
        key = str(item["key"])
        payload = dict(item["payload"])
        if robot_id is not None and "robot_id" in payload:
            payload["robot_id"] = robot_id
        if key.endswith("/status"):
            payload["replay"] = {"source": source, "speed": speed}
        data = json.dumps(payload, separators=(",", ":"), allow_nan=False).encode()
        plan.append(PlanItem(max(0.0, when - base), _rename(key, robot_id), data))
    return plan


@dataclass
class ReplayStats:
    """What a replay did."""

    puts: int = 0
    loops: int = 0
    """Passes completed."""


class Replayer:
    """Puts a plan at its pace (``speed`` × real time), once or in a loop."""

    def __init__(self, plan: Sequence[PlanItem], put: Callable[[str, bytes], None], *,
                 speed: float = 1.0, loop: bool = False, clock: Callable[[], float],
                 wait: Callable[[float], bool]) -> None:
        """``put(key, payload)``; ``clock()`` s; ``wait(s)`` sleeps up to ``s`` s and returns
        True if the replay is to stop (e.g. ``threading.Event.wait``)."""
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.plan, self.put, self.speed, self.loop = plan, put, speed, loop
        self.clock, self.wait = clock, wait
        self.stats = ReplayStats()

    def run(self) -> ReplayStats:
        """Play until the end (or forever with ``loop``) or until ``wait`` says stop."""
        if not self.plan:
            return self.stats
        period = self.plan[-1].offset_s + 0.1  # a pause of one batch period between loops
        while True:
            t0 = self.clock()
            for item in self.plan:
                delay = t0 + item.offset_s / self.speed - self.clock()
                if delay > 0 and self.wait(delay):
                    return self.stats
                self.put(item.key, item.payload)
                self.stats.puts += 1
            self.stats.loops += 1
            if not self.loop:
                return self.stats
            rest = t0 + period / self.speed - self.clock()
            if self.wait(max(0.0, rest)):
                return self.stats
