"""The figures of a ``wecs-soak`` run (:mod:`wecs_experiments.soak`, ``docs/soak.md``): the
samples, the summary statistics (memory growth after the warm-up, its slope, cycle-time
percentiles, loop rate, overruns, drops, fault events) and the Markdown table. Pure: no
I/O; the soak itself samples the running system and prints what this module computes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Final

MEMORY_TARGET_MB: Final = 10.0
"""The issue's bound on memory growth after the warm-up, MB."""


def percentile(values: Sequence[float], q: float) -> float | None:
    """The ``q`` quantile (0..1, nearest rank) of ``values``; None if empty."""
    if not values:
        return None
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


def slope_per_min(points: Sequence[tuple[float, float]]) -> float | None:
    """Least-squares slope of ``(t_s, value)`` points, per minute; None if < 2 times."""
    if len({t for t, _ in points}) < 2:
        return None
    n = len(points)
    mt = sum(t for t, _ in points) / n
    mv = sum(v for _, v in points) / n
    num = sum((t - mt) * (v - mv) for t, v in points)
    den = sum((t - mt) ** 2 for t, _ in points)
    return 60.0 * num / den


@dataclass
class Sample:
    """One sample (:mod:`wecs_experiments.soak`); times in s, memory in MB, cycle times in µs."""

    t_s: float
    rss_mb: float
    cycles: int
    loop_hz: float | None
    cycle_us_p99: float | None
    cycle_us_max: float | None
    late: int
    overruns: int
    skipped: int
    telemetry_drops: int
    fault_events: int
    state: str
    scenario: str
    runs: int
    recoveries: int = 0
    service_t_s: float | None = None
    """The service's run time at the sample (process demo; from its status), s."""
    rss_by_process_mb: dict[str, float] | None = None
    """Resident memory of each process of the demo (process demo), MB."""


STREAM_STALL_SPREAD_S = 0.011
"""Sensor ages within this of each other at a watchdog fault: the vehicle's streams went
silent together, s (the longest sensor frame period, 10 ms for LoadPressures, + 1 ms)."""


def host_stall(event: dict[str, Any]) -> bool:
    """True if a fault event's data show a stall of the host, not of one sensor.

    Either the service itself was late (``service_late``), or every sensor stream went
    silent at the same instant (ages within :data:`STREAM_STALL_SPREAD_S`): the vehicle
    process or the CAN server was not scheduled. A dead or broken sensor group leaves the
    others fresh, and a dead vehicle process ends the run with an error.
    """
    data = event.get("data")
    if not isinstance(data, dict):
        return False
    if data.get("service_late") is True:
        return True
    ages = data.get("age_s")
    if not isinstance(ages, dict) or len(ages) < 2 or \
            not all(isinstance(a, int | float) for a in ages.values()):
        return False
    return max(ages.values()) - min(ages.values()) <= STREAM_STALL_SPREAD_S


@dataclass
class SoakResult:
    """A soak's figures (``summary()``) and its samples."""

    duration_s: float
    warmup_s: float
    samples: list[Sample] = field(default_factory=list)
    fault_events: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None

    def summary(self) -> dict[str, Any]:
        """The figures of the run (see :mod:`wecs_experiments.soak`)."""
        s = self.samples
        after = [x for x in s if x.t_s >= self.warmup_s]
        ref = after[0] if after else (s[-1] if s else None)
        end = s[-1] if s else None
        p99s = [x.cycle_us_p99 for x in s if x.cycle_us_p99 is not None]
        p99_after = [x.cycle_us_p99 for x in after if x.cycle_us_p99 is not None]
        growth = None if ref is None or end is None else end.rss_mb - ref.rss_mb
        half = [x for x in s if x.t_s >= self.duration_s / 2]
        states = sorted({x.state for x in s})
        first = s[0] if s else None
        if end is not None and first is not None and end.service_t_s is not None \
                and first.service_t_s is not None and end.service_t_s > first.service_t_s:
            hz_mean: float | None = (end.cycles - first.cycles) / (end.service_t_s
                                                                    - first.service_t_s)
        else:
            hz_mean = (end.cycles / end.t_s) if end and end.t_s > 0 else None
        minutes = (end.t_s - first.t_s) / 60.0 if end and first and end.t_s > first.t_s \
            else None
        return {
            "duration_s": self.duration_s,
            "measured_s": end.t_s if end else 0.0,
            "warmup_s": self.warmup_s,
            "samples": len(s),
            "rss_start_mb": s[0].rss_mb if s else None,
            "rss_after_warmup_mb": ref.rss_mb if ref else None,
            "rss_end_mb": end.rss_mb if end else None,
            "rss_max_mb": max((x.rss_mb for x in s), default=None),
            "memory_growth_mb": growth,
            "memory_target_mb": MEMORY_TARGET_MB,
            "memory_ok": growth is not None and growth < MEMORY_TARGET_MB,
            "memory_growth_second_half_mb": (end.rss_mb - half[0].rss_mb)
            if end and half else None,
            "rss_slope_mb_per_min_after_warmup": slope_per_min(
                [(x.t_s, x.rss_mb) for x in after]),
            "cycles": end.cycles if end else 0,
            "loop_hz_mean": hz_mean,
            "loop_hz_min_window": min((x.loop_hz for x in s if x.loop_hz is not None),
                                      default=None),
            "cycle_us_p99_median": percentile(p99s, 0.5),
            "cycle_us_p99_max": max(p99s, default=None),
            "cycle_us_p99_max_after_warmup": max(p99_after, default=None),
            "cycle_us_max": max((x.cycle_us_max or 0.0 for x in s), default=None),
            "late": end.late if end else 0,
            "overruns": end.overruns if end else 0,
            "overruns_per_min": (end.overruns - first.overruns) / minutes
            if end and first and minutes else None,
            "skipped": end.skipped if end else 0,
            "telemetry_drops": end.telemetry_drops if end else 0,
            "fault_events": len(self.fault_events),
            "host_stall_faults": sum(1 for e in self.fault_events
                                     if e.get("kind") == "fault" and host_stall(e)),
            "other_faults": sum(1 for e in self.fault_events
                                if e.get("kind") == "fault" and not host_stall(e)),
            "rss_by_process_end_mb": end.rss_by_process_mb if end else None,
            "faults": self.fault_events[:20],
            "states_seen": states,
            "scenario_runs": end.runs if end else 0,
            "recoveries": end.recoveries if end else 0,
            "error": self.error,
        }

    def to_json(self) -> dict[str, Any]:
        """``{"summary": ..., "samples": [...]}``."""
        return {"summary": self.summary(), "samples": [asdict(x) for x in self.samples]}


def markdown(result: SoakResult) -> str:
    """A Markdown table of the samples, then the summary lines."""
    head = ("| t (s) | RSS (MB) | loop (Hz) | cycle p99 (µs) | cycle max (µs) | late | "
            "overruns | telemetry drops | fault events | state | scenario |")
    rows = [head, "|" + "---|" * 11]

    def num(v: float | None, fmt: str = ".0f") -> str:
        return "–" if v is None else format(v, fmt)

    for x in result.samples:
        rows.append(f"| {x.t_s:.0f} | {x.rss_mb:.1f} | {num(x.loop_hz, '.1f')} | "
                    f"{num(x.cycle_us_p99)} | {num(x.cycle_us_max)} | {x.late} | "
                    f"{x.overruns} | {x.telemetry_drops} | {x.fault_events} | {x.state} | "
                    f"{x.scenario} |")
    s = result.summary()
    rows.append("")
    rows.append(f"Memory growth after the {s['warmup_s']:g} s warm-up: "
                f"{num(s['memory_growth_mb'], '.2f')} MB (target < {MEMORY_TARGET_MB:g} MB; "
                f"RSS {num(s['rss_after_warmup_mb'], '.1f')} → {num(s['rss_end_mb'], '.1f')} "
                f"MB; second half {num(s['memory_growth_second_half_mb'], '.2f')} MB, slope "
                f"{num(s['rss_slope_mb_per_min_after_warmup'], '.3f')} MB/min). "
                f"Cycle p99: median {num(s['cycle_us_p99_median'])} µs, worst window "
                f"{num(s['cycle_us_p99_max'])} µs. Late {s['late']}, overruns "
                f"{s['overruns']} ({num(s['overruns_per_min'], '.1f')}/min), telemetry drops "
                f"{s['telemetry_drops']}, fault events {s['fault_events']} (faults with a host "
                f"stall {s['host_stall_faults']}, others {s['other_faults']}), loop "
                f"{num(s['loop_hz_mean'], '.1f')} Hz mean, worst window "
                f"{num(s['loop_hz_min_window'], '.1f')} Hz, scenario runs "
                f"{s['scenario_runs']}, restarts after a fault {s['recoveries']}.")
    return "\n".join(rows)
