"""``wecs-soak``: the demo in real time for a long while; memory, cycle times, drops, faults.

Usage::

    wecs-soak [--duration S] [--sample-every S] [--warmup S] [--markdown]
              [--zenoh-listen ENDPOINT] [--dashboard [--host H] [--port P]]
              [--strict-watchdogs] [--reset-after-fault S] [--record DIR]

Runs what ``wecs-demo`` runs (:class:`dashboard.demo.DemoSystem`: zenoh router, service at
1 kHz with its telemetry publisher and command server, simulated vehicle with its truth
publisher, on one virtual CAN bus; the scenarios in turn, as the demo's
:class:`~dashboard.demo.Sequencer` does), without the browser dashboard unless
``--dashboard``, for ``--duration`` s (default 600). Every ``--sample-every`` s (default 5)
it samples: this process's resident memory (``VmRSS`` of ``/proc/self/status``, MB), the
p99 and max of the control cycle's execution time over the window (µs, from the runtime's
cycle hook), the loop rate over the window (Hz), and the running totals of late cycles,
overruns, skipped slots, telemetry drops (the publisher's), fault events, plus the service
state and the scenario runs.

Memory growth = RSS at the end − RSS after the warm-up; the warm-up is ``--warmup`` s,
default max(10 % of the run, 30 s) but at most half of it (600 s → 60 s, 60 s → 30 s).
Also reported, to tell a leak from a one-off step: the growth over the second half of the
run and the least-squares slope of RSS after the warm-up, MB/min.
A *fault event* is a change of the service state to FAULT or ESTOP, or a fault-bit change
(telemetry ``events``) during the measured time (not during the stop that follows it); the
demo does not reset a fault by itself, so after one the run goes on in FAULT and the report
says so; with ``--reset-after-fault S`` the soak does what an operator would, S s after the
fault: RESET, a fresh vehicle, the next scenario, START (counted in ``recoveries``), so the
rest of the run still exercises the closed loop.

Prints one JSON object on stdout (``summary`` and ``samples``); ``--markdown`` adds a
Markdown table after it (a blank line between). Progress goes to stderr. Exit status 0
when the run completed (whatever the figures), 1 if a thread of the system failed or the
router could not listen, 2 for a bad argument. A benchmark, not a test: ``tests/test_soak.py``
runs 60 s of it and checks that no fault occurred and memory stayed bounded.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import secrets
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, NoReturn

from wecs_service.daemon.record import RecordError, tee_cycle, tee_event
from wecs_service.logsetup import LogLevelError, add_log_level_arg, log_level, setup_logging
from wecs_service.telemetry.publisher import DropQueue
from wecs_service.telemetry.schema import ServiceEvent
from wecs_service.telemetry.zconfig import ZenohConfigError

if TYPE_CHECKING:
    from wecs_service.daemon.core import ServiceCore

PROG = "wecs-soak"
DEFAULT_DURATION_S: Final = 600.0
DEFAULT_SAMPLE_S: Final = 5.0
MEMORY_TARGET_MB: Final = 10.0
"""The issue's bound on memory growth after the warm-up, MB."""
log = logging.getLogger("wecs-soak")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``wecs-soak`` argument parser."""
    p = _Parser(prog=PROG, description="Soak benchmark: the WECS demo (service + simulated "
                "vehicle + zenoh telemetry) in real time; reports memory growth, cycle-time "
                "p99 over time, overruns, telemetry drops and faults as JSON.")
    p.add_argument("--duration", type=_positive, default=DEFAULT_DURATION_S, metavar="S",
                   help=f"run time, s (default {DEFAULT_DURATION_S:g})")
    p.add_argument("--sample-every", type=_positive, default=DEFAULT_SAMPLE_S, metavar="S",
                   help=f"sampling period, s (default {DEFAULT_SAMPLE_S:g})")
    p.add_argument("--warmup", type=_positive, metavar="S",
                   help="warm-up before the memory reference, s (default max(10 %% of the "
                   "run, 30 s), at most half the run)")
    p.add_argument("--zenoh-listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="the demo's zenoh router endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--dashboard", action="store_true",
                   help="also run the browser dashboard (a child process, as wecs-demo)")
    p.add_argument("--host", default="127.0.0.1",
                   help="with --dashboard: address of the page (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8080,
                   help="with --dashboard: HTTP port (default 8080)")
    p.add_argument("--strict-watchdogs", action="store_true",
                   help="the service's own sensor watchdogs instead of the demo's")
    p.add_argument("--reset-after-fault", type=_positive, metavar="S",
                   help="S s after a FAULT/ESTOP, reset and start the next scenario (as an "
                   "operator would; default: stay in FAULT)")
    p.add_argument("--record", metavar="DIR",
                   help="also record CAN and telemetry into DIR (docs/recording.md)")
    p.add_argument("--markdown", action="store_true", help="a Markdown table after the JSON")
    add_log_level_arg(p, "WARNING")
    return p


def warmup_s(duration_s: float, given: float | None = None) -> float:
    """The warm-up, s: ``given``, else max(10 % of ``duration_s``, 30 s), ≤ half the run."""
    if given is not None:
        return given
    return min(max(0.1 * duration_s, 30.0), duration_s / 2)


def rss_mb() -> float:
    """This process's resident set size (``VmRSS``), MB (10⁶ bytes)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024 / 1e6
    raise RuntimeError("no VmRSS in /proc/self/status")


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


class CycleProbe:
    """The control thread's side: execution times (bounded queue) and fault events.

    :meth:`on_cycle` is a runtime cycle hook and :meth:`on_event` an ``on_event`` sink; both
    only append (never block). The sampler thread drains :attr:`exec_s`.
    """

    def __init__(self, max_samples: int = 1 << 16) -> None:
        """Keep up to ``max_samples`` execution times between two drains."""
        self.exec_s: DropQueue[float] = DropQueue(max_samples)
        self.fault_events: list[dict[str, Any]] = []
        """Changes to FAULT/ESTOP and fault-bit changes: ``{t, kind, from, to, cause}``."""

    def on_cycle(self, core: ServiceCore, t: float, exec_prev_s: float) -> None:
        """Queue the previous cycle's execution time, s."""
        if exec_prev_s == exec_prev_s:
            self.exec_s.push(exec_prev_s)

    def on_event(self, event: ServiceEvent) -> None:
        """Keep the events that are faults (see the module docstring)."""
        if (event.kind == "state" and event.new in ("FAULT", "ESTOP")) or \
                (event.kind == "fault" and event.new not in ("", "NONE")):
            self.fault_events.append({"t": event.t, "kind": event.kind, "from": event.old,
                                      "to": event.new, "cause": event.cause})


@dataclass
class Sample:
    """One sample (see the module docstring); times in s, memory in MB, cycle times in µs."""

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


@dataclass
class SoakResult:
    """A soak's figures (``summary()``) and its samples."""

    duration_s: float
    warmup_s: float
    samples: list[Sample] = field(default_factory=list)
    fault_events: list[dict[str, Any]] = field(default_factory=list)
    error: str | None = None

    def summary(self) -> dict[str, Any]:
        """The figures of the run (see the module docstring)."""
        s = self.samples
        after = [x for x in s if x.t_s >= self.warmup_s]
        ref = after[0] if after else (s[-1] if s else None)
        end = s[-1] if s else None
        p99s = [x.cycle_us_p99 for x in s if x.cycle_us_p99 is not None]
        p99_after = [x.cycle_us_p99 for x in after if x.cycle_us_p99 is not None]
        growth = None if ref is None or end is None else end.rss_mb - ref.rss_mb
        half = [x for x in s if x.t_s >= self.duration_s / 2]
        states = sorted({x.state for x in s})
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
            "loop_hz_mean": (end.cycles / end.t_s) if end and end.t_s > 0 else None,
            "loop_hz_min_window": min((x.loop_hz for x in s if x.loop_hz is not None),
                                      default=None),
            "cycle_us_p99_median": percentile(p99s, 0.5),
            "cycle_us_p99_max": max(p99s, default=None),
            "cycle_us_p99_max_after_warmup": max(p99_after, default=None),
            "cycle_us_max": max((x.cycle_us_max or 0.0 for x in s), default=None),
            "late": end.late if end else 0,
            "overruns": end.overruns if end else 0,
            "skipped": end.skipped if end else 0,
            "telemetry_drops": end.telemetry_drops if end else 0,
            "fault_events": len(self.fault_events),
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
                f"{s['overruns']}, telemetry drops {s['telemetry_drops']}, fault events "
                f"{s['fault_events']}, scenario runs {s['scenario_runs']}, restarts after a "
                f"fault {s['recoveries']}.")
    return "\n".join(rows)


def run(args: argparse.Namespace) -> SoakResult:
    """Run the soak described by ``args`` (from :func:`build_parser`).

    Raises ``ValueError`` (one line) for a bad endpoint or record directory.
    """
    from dashboard.demo import FIRST_SCENARIO, DashboardProcess, DemoSystem, Sequencer

    system = DemoSystem(token=secrets.token_urlsafe(12), zenoh_listen=args.zenoh_listen,
                        strict_watchdogs=args.strict_watchdogs, record_dir=args.record)
    probe = CycleProbe()
    runtime = system.runtime
    runtime.cycle_hook = tee_cycle(runtime.cycle_hook, probe.on_cycle)
    runtime.core.on_event = tee_event(runtime.core.on_event, probe.on_event)
    result = SoakResult(args.duration, warmup_s(args.duration, args.warmup))
    dashboard = None
    try:
        system.start()
    except RuntimeError as exc:
        system.stop()
        result.error = str(exc)
        return result
    try:
        if args.dashboard:
            args.window, args.max_points = 30.0, 600
            dashboard = DashboardProcess(args, args.zenoh_listen)
            log.warning("dashboard %s", dashboard.start())
        sequencer = Sequencer(runtime, system.node, FIRST_SCENARIO, say=log.info)
        _loop(args, system, sequencer, probe, result)
    except RuntimeError as exc:
        result.error = str(exc)
    finally:
        if dashboard is not None:
            dashboard.stop()
        system.stop()
    return result


def _loop(args: argparse.Namespace, system: Any, sequencer: Any, probe: CycleProbe,
          result: SoakResult) -> None:
    """Poll the sequencer (10 Hz) and sample every ``args.sample_every`` s until the end."""
    stats = system.runtime.core.cycle_stats
    t0 = time.monotonic()
    next_sample = t0 + min(args.sample_every, args.duration)
    last_t, last_cycles = t0, stats.count
    probe.exec_s.drain()
    result.samples.append(_sample(0.0, system, sequencer, probe, [], None))
    fault_since: float | None = None
    while True:
        now = time.monotonic()
        if system.error is not None:
            raise RuntimeError(f"system thread failed: {system.error!r}")
        sequencer.poll()
        if args.reset_after_fault is None or \
                system.runtime.core.state.name not in ("FAULT", "ESTOP"):
            fault_since = None
        elif fault_since is None:
            fault_since = now
        elif now - fault_since >= args.reset_after_fault:
            why = sequencer.recover()
            log.warning("restart after the fault: %s", why or f"scenario {sequencer.current}")
            fault_since = now if why else None  # refused: try again S s later
        if now >= next_sample:
            window = probe.exec_s.drain()
            cycles = stats.count
            hz = (cycles - last_cycles) / max(now - last_t, 1e-9)
            last_t, last_cycles = now, cycles
            sample = _sample(now - t0, system, sequencer, probe, window, hz)
            result.samples.append(sample)
            result.fault_events = list(probe.fault_events)  # those of the measured time
            log.warning("%5.0f s: RSS %.1f MB, loop %.1f Hz, p99 %s µs, overruns %d, "
                        "drops %d, faults %d, %s", sample.t_s, sample.rss_mb, hz,
                        "–" if sample.cycle_us_p99 is None else f"{sample.cycle_us_p99:.0f}",
                        sample.overruns, sample.telemetry_drops, sample.fault_events,
                        sample.state)
            if now - t0 >= args.duration - 1e-6:
                return
            next_sample = min(next_sample + args.sample_every, t0 + args.duration)
        time.sleep(max(0.0, min(0.1, next_sample - time.monotonic())))


def _sample(t_s: float, system: Any, sequencer: Any, probe: CycleProbe,
            window: list[float], hz: float | None) -> Sample:
    core = system.runtime.core
    stats = core.cycle_stats
    p99 = percentile(window, 0.99)
    return Sample(
        t_s=t_s, rss_mb=rss_mb(), cycles=stats.count, loop_hz=hz,
        cycle_us_p99=None if p99 is None else p99 * 1e6,
        cycle_us_max=max(window) * 1e6 if window else None,
        late=stats.late, overruns=stats.overruns, skipped=stats.skipped,
        telemetry_drops=system.publisher.drops, fault_events=len(probe.fault_events),
        state=core.state.name, scenario=sequencer.current, runs=sequencer.runs,
        recoveries=sequencer.recoveries)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the soak; print the JSON (and ``--markdown`` table); return the exit status."""
    args = build_parser().parse_args(argv)
    try:  # the level (flag, else $WECS_LOG_LEVEL) goes to the dashboard child too
        args.log_level = log_level(args.log_level, "WARNING")
    except LogLevelError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    setup_logging(args.log_level)
    if args.warmup is not None and args.warmup >= args.duration:
        sys.stderr.write(f"{PROG}: error: --warmup {args.warmup:g} must be shorter than "
                         f"--duration {args.duration:g}\n")
        return 2
    log.warning("soak: %g s, sample every %g s, warm-up %g s", args.duration,
                args.sample_every, warmup_s(args.duration, args.warmup))
    try:
        result = run(args)
    except (ZenohConfigError, RecordError, ValueError) as exc:
        sys.stderr.write(f"{PROG}: error: {' '.join(str(exc).split())}\n")
        return 2
    sys.stdout.write(json.dumps(result.to_json(), indent=1) + "\n")
    if args.markdown:
        sys.stdout.write("\n" + markdown(result) + "\n")
    sys.stdout.flush()
    return 1 if result.error is not None else 0


if __name__ == "__main__":
    sys.exit(main())
