"""``wecs-bench``: how fast the WECS control loop and simulator run on this machine.

Usage::

    wecs-bench [--quick] [--reps N] [--markdown] [--out FILE.json] [--only KEY,...]
               [--cycles N] [--latency-s S] [--lockstep-s S] [--ivp-s S]
               [--batch-robots N] [--batch-s S] [--phase-us US] [--switch-interval-s S]
               [--cycle-trigger clock|frame] [--step-offset-us US] [--rt-priority P]
               [--cpu N]

Prints one JSON object on stdout: every figure (the median of ``--reps`` repetitions in
this run, see :mod:`wecs_experiments.bench_cases`), its target and whether it was met,
the configuration, the machine (platform, Python, CPU counts, load average before and
after) and per-figure details. ``--markdown`` prints a Markdown table after the JSON
(separated by a blank line); ``--out`` also writes the JSON to a file. Progress goes to
stderr (``--quiet`` silences it). ``--only`` measures only the listed keys (the others are
``null``). Exit status 0 whether or not the targets are met; 2 on bad arguments.
Timing is noisy on shared machines: compare figures of the same run, and look at the
``*_cpu`` details and the load average before trusting a wall-clock figure.

The real-time run is by default the deployed configuration (``deploy/``): the service
triggered by each MotorSpeeds frame, both threads under ``SCHED_FIFO`` 50 and pinned to
the last CPU; without the privilege for ``SCHED_FIFO`` it runs under normal scheduling
(a warning, and ``details.realtime.thread_policies`` says which it got).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from wecs_experiments import bench_cases as cases
from wecs_experiments import bench_realtime
from wecs_service.cliargs import OneLineParser
from wecs_service.daemon.config import CYCLE_TRIGGERS
from wecs_service.logsetup import LogLevelError, add_log_level_arg, log_level, setup_logging

PROG = "wecs-bench"

#: key → (comparison, target, unit, description).
TARGETS: dict[str, tuple[str, float | None, str, str]] = {
    "control_cycle_us_p50": ("", None, "µs", "decode 3 frames + SMC-SO both loops + encode"),
    "control_cycle_us_p99": ("<=", 100.0, "µs", "decode 3 frames + SMC-SO both loops + encode"),
    "loop_latency_us_p50": ("", None, "µs", "MotorSpeeds sent → ValveCommand on the bus"),
    "loop_latency_us_p99": ("<=", 300.0, "µs", "MotorSpeeds sent → ValveCommand on the bus"),
    "deadline_miss_ratio": ("<", 0.001, "", "service cycles starting > 0.5 ms late"),
    "timer_wakeup_us_p99": ("", None, "µs", "a thread that only sleeps to 1 ms slots: "
                            "lateness (the machine's floor)"),
    "timer_late_ratio": ("", None, "", "its wake-ups > 0.5 ms late"),
    "lockstep_rtf_direct": (">=", 20.0, "sim s / wall s", "run_direct, step, SMC-SO"),
    "lockstep_rtf_can": (">=", 10.0, "sim s / wall s", "run_via_can, step, SMC-SO"),
    "batch_robot_seconds_per_s": (">=", 2000.0, "robot s / wall s",
                                  "wecs_experiments.batch, step, SMC-SO, lockstep loop"),
    "solve_ivp_speedup": (">=", 10.0, "×", "RK45 wall / our RK4 wall, equal accuracy"),
    "bus_load_pct_1mbit": ("<=", 35.0, "%", "worst case, wecs.dbc, 1 Mbit/s"),
}
KEYS = tuple(TARGETS)
LAST_CPU = max(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else -1
"""The CPU the real-time run is pinned to by default (deploy/wecs-service.service pins the
service to CPU 1 of the 2)."""


@dataclass(frozen=True)
class BenchConfig:
    """How much of each measurement to do (sizes in simulated or real seconds)."""

    reps: int = 5
    cycles: int = 3000
    latency_s: float = 30.0
    lockstep_s: float | None = None  # None: the scenario's full duration (20 s)
    ivp_s: float = 1.0
    batch_robots: int = 1000
    batch_s: float = 2.0
    phase_us: float = 100.0
    switch_interval_s: float | None = None
    spin_us: float = 0.0
    # the real-time run as deployed (deploy/: SCHED_FIFO 50, one CPU, frame trigger), the
    # simulated vehicle stepping its plant after the service's cycle (it shares the GIL)
    step_offset_us: float = 400.0
    rt_priority: int = 50  # 0: normal scheduling
    cycle_trigger: str = "frame"
    cpu: int = LAST_CPU  # -1: not pinned


QUICK = BenchConfig(reps=3, cycles=1000, latency_s=5.0, lockstep_s=2.0, ivp_s=0.2,
                    batch_robots=100, batch_s=1.0)


def _positive(kind: type[int] | type[float]) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not value > 0 or (isinstance(value, float) and not math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
        return value
    return parse


def _in_range(kind: type[int] | type[float], low: float, high: float,
              high_open: bool = False) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (low <= value < high if high_open else low <= value <= high):
            raise argparse.ArgumentTypeError(
                f"must be in [{low:g}, {high:g}{')' if high_open else ']'}, got {text!r}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface of ``wecs-bench``."""
    p = OneLineParser(prog=PROG, description=__doc__.split("\n\n")[0],
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="short runs (real-time loop 5 s, lockstep 2 s, 3 repetitions)")
    p.add_argument("--reps", type=_positive(int), help="repetitions per figure")
    p.add_argument("--cycles", type=_positive(int), help="control cycles per repetition")
    p.add_argument("--latency-s", type=_positive(float),
                   help="length of the real-time run, s (default 30)")
    p.add_argument("--lockstep-s", type=_positive(float),
                   help="simulated s per lockstep run (default: the scenario, 20 s)")
    p.add_argument("--ivp-s", type=_positive(float), help="simulated s of the RK4/RK45 run")
    p.add_argument("--batch-robots", type=_positive(int),
                   help="robots in the batch run (default 1000)")
    p.add_argument("--batch-s", type=_positive(float),
                   help="simulated s of the batch run (default 2, at least 1)")
    p.add_argument("--phase-us", type=float,
                   help="service slots start this long after a node tick, µs (default 100)")
    p.add_argument("--spin-us", type=float,
                   help="busy-wait tail of the service's and the node's sleeps, µs (default 0: "
                        "two spinning threads in one process fight over the GIL)")
    p.add_argument("--step-offset-us", type=_in_range(float, 0.0, 1000.0, high_open=True),
                   help="the vehicle node steps its plant this long into each period, µs "
                        "(default 400; 0: at the tick, see NodeRuntime)")
    p.add_argument("--rt-priority", type=_in_range(int, 0, 99), metavar="0..99",
                   help="SCHED_FIFO priority of the service's and the node's threads "
                        "(default 50, as deploy/service.toml; 0: normal scheduling)")
    p.add_argument("--cpu", type=_in_range(int, -1, (os.cpu_count() or 1) - 1),
                   help=f"pin the real-time run's threads to this CPU (default {LAST_CPU}, "
                        "the last; -1: not pinned)")
    p.add_argument("--cycle-trigger", choices=CYCLE_TRIGGERS,
                   help="the service's cycle trigger (default frame, as deploy/service.toml; "
                        "see wecs-service)")
    p.add_argument("--switch-interval-s", type=_positive(float),
                   help="sys.setswitchinterval during the real-time run (default: Python's)")
    p.add_argument("--only", help=f"comma-separated keys to measure (of: {', '.join(KEYS)})")
    p.add_argument("--markdown", action="store_true", help="also print a Markdown table")
    p.add_argument("--out", help="also write the JSON object to this file")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress on stderr")
    add_log_level_arg(p, "WARNING")
    return p


def config_from_args(args: argparse.Namespace) -> BenchConfig:
    """The configuration: ``--quick`` (or the defaults), then the explicit flags."""
    base = QUICK if args.quick else BenchConfig()
    over = {name: getattr(args, name) for name in
            ("reps", "cycles", "latency_s", "lockstep_s", "ivp_s", "batch_robots", "batch_s",
             "phase_us", "switch_interval_s", "spin_us", "step_offset_us", "rt_priority",
             "cycle_trigger", "cpu") if getattr(args, name) is not None}
    return BenchConfig(**{**asdict(base), **over})


def _judge(key: str, value: float | None) -> dict[str, Any]:
    op, target, unit, what = TARGETS[key]
    met: bool | None = None
    if target is not None and value is not None and math.isfinite(value):
        met = {"<=": value <= target, "<": value < target, ">=": value >= target}[op]
    return {"target": None if target is None else f"{op} {target:g}", "met": met,
            "unit": unit, "what": what}


def run(config: BenchConfig, only: Sequence[str] = KEYS,
        progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Measure ``only`` (every key by default); return the JSON object's content."""
    say = progress or (lambda _msg: None)
    values: dict[str, float | None] = dict.fromkeys(KEYS)
    details: dict[str, Any] = {}
    notes: list[str] = []
    machine = cases.machine_info()
    t_start = time.perf_counter()
    want = set(only)

    if want & {"control_cycle_us_p50", "control_cycle_us_p99"}:
        say(f"control cycle: {config.reps} × {config.cycles} cycles")
        p50, p99 = cases.control_cycle(config.reps, config.cycles)
        values["control_cycle_us_p50"], values["control_cycle_us_p99"] = p50.value, p99.value
        details["control_cycle"] = p50.details
    cpu = None if config.cpu < 0 else config.cpu
    if want & {"timer_wakeup_us_p99", "timer_late_ratio"}:
        say(f"timer wake-ups, no work: {config.latency_s:g} s")
        p99, late = bench_realtime.timer_wakeup(config.latency_s, config.rt_priority or None, cpu)
        values["timer_wakeup_us_p99"], values["timer_late_ratio"] = p99.value, late.value
        details["timer_wakeup"] = p99.details
    if want & {"loop_latency_us_p50", "loop_latency_us_p99", "deadline_miss_ratio"}:
        say(f"real-time loop on a virtual bus: {config.latency_s:g} s")
        rt = bench_realtime.realtime_loop(config.latency_s, config.reps, config.phase_us,
                                 config.switch_interval_s, config.spin_us,
                                 config.step_offset_us, config.rt_priority or None,
                                 config.cycle_trigger, cpu)
        values["loop_latency_us_p50"] = cases.median(rt.p50_us)
        values["loop_latency_us_p99"] = cases.median(rt.p99_us)
        values["deadline_miss_ratio"] = cases.median(rt.miss_ratio)
        details["realtime"] = {"windows_p50_us": rt.p50_us, "windows_p99_us": rt.p99_us,
                               "windows_miss_ratio": rt.miss_ratio, **rt.details}
    for key, via_can in (("lockstep_rtf_direct", False), ("lockstep_rtf_can", True)):
        if key in want:
            say(f"{key}: {config.reps} runs")
            fig = cases.lockstep_rtf(via_can, config.reps, config.lockstep_s)
            values[key], details[key] = fig.value, fig.details
    if "batch_robot_seconds_per_s" in want:
        reps = min(config.reps, 3)
        say(f"batch: {reps} × {config.batch_robots} robots × {config.batch_s:g} s")
        fig = cases.batch_rate(reps, config.batch_robots, config.batch_s)
        values["batch_robot_seconds_per_s"], details["batch"] = fig.value, fig.details
        if "note" in fig.details:
            notes.append(f"batch_robot_seconds_per_s: {fig.details['note']}")
    if "solve_ivp_speedup" in want:
        say(f"RK4 vs solve_ivp: {config.ivp_s:g} s simulated")
        fig = cases.solve_ivp_comparison(min(config.reps, 3), config.ivp_s)
        values["solve_ivp_speedup"], details["solve_ivp"] = fig.value, fig.details
    if "bus_load_pct_1mbit" in want:
        fig = cases.bus_load_figure()
        values["bus_load_pct_1mbit"], details["bus_load"] = fig.value, fig.details
    skipped = [k for k in KEYS if k not in want]
    if skipped:
        notes.append(f"not measured (--only): {', '.join(skipped)}")
    machine["load_average_after"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    return {
        **values,
        "targets": {key: _judge(key, values[key]) for key in KEYS},
        "machine": machine,
        "config": asdict(config),
        "bench_wall_s": time.perf_counter() - t_start,
        "details": details,
        "notes": notes,
    }


def _fmt(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"


def markdown_table(result: dict[str, Any]) -> str:
    """The figures, their targets and verdicts as a Markdown table."""
    lines = ["| figure | value | unit | target | met |", "|---|---:|---|---|---|"]
    for key in KEYS:
        judge = result["targets"][key]
        met = {True: "yes", False: "**no**", None: ""}[judge["met"]]
        lines.append(f"| `{key}` | {_fmt(result[key])} | {judge['unit']} "
                     f"| {judge['target'] or ''} | {met} |")
    m = result["machine"]
    load = ", ".join(f"{x:.2f}" for x in m["load_average"] or [])
    lines += ["", f"{m['python']} on {m['platform']} ({m['processor']}), "
              f"{m['cpu_count']} usable CPUs (os.cpu_count() = {m['os_cpu_count']}), "
              f"load average {load} before the run."]
    return "\n".join(lines)


def _json_default(obj: object) -> Any:
    return repr(obj)


def _clean(obj: Any) -> Any:
    """NaN/inf → None, so the output is strict JSON."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``wecs-bench``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        setup_logging(log_level(args.log_level, "WARNING"))
    except LogLevelError as exc:
        parser.error(str(exc))
    only: Sequence[str] = KEYS
    if args.only:
        only = [k.strip() for k in args.only.split(",") if k.strip()]
        unknown = [k for k in only if k not in KEYS]
        if unknown:
            parser.error(f"--only: unknown key(s) {', '.join(unknown)}")
    config = config_from_args(args)

    def progress(msg: str) -> None:
        if not args.quiet:
            sys.stderr.write(f"{PROG}: {msg}\n")
            sys.stderr.flush()

    result = _clean(run(config, only, progress))
    text = json.dumps(result, indent=2, default=_json_default, allow_nan=False)
    sys.stdout.write(text + "\n")
    if args.markdown:
        sys.stdout.write("\n" + markdown_table(result) + "\n")
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
