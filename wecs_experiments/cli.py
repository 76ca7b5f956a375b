"""``wecs-experiment``: the paper's controller comparison in simulated time.

Usage::

    wecs-experiment [--scenario step|curve|PATH.toml ... | --suite [DIR|LIST]]
                    [--controllers pid,smc,smc-so] [--out DIR] [--seed N] [--duration S]
                    [--no-figures] [--quiet]
    wecs-experiment --tune pid [--scenario ...] [--duration S] [--out DIR]
    wecs-experiment --monte-carlo N (--scenario step|curve|PATH.toml | --suite [DIR|LIST])
                    [--workers K | --scheduler tcp://HOST:PORT] [--chunk R]
                    [--dask-dashboard [PORT]] [--controllers ...] [--seed N]
                    [--duration S] [--out DIR]

Every controller runs on every scenario, sequentially in this process (lockstep, no CAN;
deterministic for a given seed). With one scenario the outputs go straight into ``DIR``
(``results.json``, ``report.md``, ``*.png``); with several, into ``DIR/<scenario>/`` and
``DIR/report.md`` is a summary linking them. ``--tune pid`` runs
``wecs_experiments.tune.tune_pid`` on the scenarios instead and writes the gains to
``DIR/pid_tuned.json``, or, without ``--out``, to the shipped
``wecs_service/tuned/pid_tuned.json`` that ``pid-tuned`` loads. ``--monte-carlo N`` runs
the robustness study of ``wecs_experiments.montecarlo`` instead (N robots with sampled
plant scales and seeds, every controller on the same robots, the batch simulator in
chunks of ``--chunk`` robots as tasks on a dask cluster: a local one of ``--workers``
processes on 127.0.0.1, or the one at ``--scheduler``) and writes ``DIR/montecarlo.json``,
``DIR/run.json``, ``DIR/report.md`` and box plots; with ``--suite`` one such study per
scenario of the suite, into ``DIR/<scenario>/``, and one table (docs/montecarlo.md);
with ``--seeds-only`` the robots differ only in their seeds (the spread of the draws:
docs/results.md, "How much of the table is the draw").

Bad input (unknown scenario or file, invalid TOML or key, bad ``--duration``/``--seed``,
unknown controller, ``--out`` an existing file, ...) is reported as one line
``wecs-experiment: error: <message>`` on stderr with exit status 2, and nothing is
written: everything is validated before the first run, the output directory is created
only after the runs, and every file is written atomically. Exit status 1: a failure while
running or writing; 130: interrupted (SIGINT, Ctrl-C), 143: terminated (SIGTERM) — either
stops at once (a Monte Carlo study cancels its tasks) and writes nothing. Both signals are
taken whatever the caller set (a shell's background job ignores SIGINT), as every tool of
WECS does.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
import json
import math
import os
import pathlib
import re
import shlex
import signal
import sys
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

from tqdm import tqdm

from wecs_experiments.figures import plot_comparison
from wecs_experiments.metrics import compute_metrics
from wecs_experiments.report import (
    IndexEntry,
    Metrics,
    atomic_write_text,
    render_index,
    render_report,
    render_suite,
    suite_dict,
    suite_table,
    text_table,
    write_results,
)
from wecs_experiments.runner import CONTROL_PERIOD_S, run_direct
from wecs_experiments.trace import Trace
from wecs_service.cliargs import EXIT_USAGE, OneLineParser, handled_signals, one_line
from wecs_service.control import walking
from wecs_service.control.envelope import scenario_warnings
from wecs_service.control.laws import PIDGains
from wecs_service.errors import WecsError
from wecs_service.logsetup import LogLevelError, add_log_level_arg, log_level, setup_logging
from wecs_service.machine import MachineParams
from wecs_service.reference import Reference
from wecs_service.scenario import (
    ControlSpec,
    MonteCarloSpec,
    Scenario,
    ScenarioError,
    builtin_scenarios,
    load_scenario,
    suite_scenarios,
)

PROG = "wecs-experiment"
EXIT_FAILURE = 1
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
#: Output file of ``--tune pid`` inside ``--out``.
TUNED_FILE = "pid_tuned.json"
#: Where the shipped ``pid-tuned`` gains live (copy a tuning result there to ship it).
SHIPPED_TUNED = "wecs_service/tuned/pid_tuned.json"
#: Output directory when ``--out`` is not given.
DEFAULT_OUT = pathlib.Path("out")
#: The scenario suite ``--suite`` defaults to (``suite_scenarios``).
SUITE_DIR_TEXT = "wecs_service/scenarios/suite"
#: ``--dask-dashboard`` without a port.
DEFAULT_DASHBOARD_PORT = 8787
#: Options that only ``--monte-carlo`` takes (argparse dest → flag).
_MC_ONLY = {"workers": "--workers", "scheduler": "--scheduler", "chunk": "--chunk",
            "dask_dashboard": "--dask-dashboard", "seeds_only": "--seeds-only"}


class UsageError(WecsError):
    """Bad input: reported as one line, exit status 2."""


def parse_controllers(text: str) -> tuple[str, ...]:
    """``"pid,smc"`` → ``("pid", "smc")``: comma-separated names of
    :data:`wecs_service.control.walking.CONTROLLERS`, blanks ignored, duplicates dropped.
    Raises ``argparse.ArgumentTypeError`` naming an unknown name and the valid ones."""
    names = [n.strip() for n in text.split(",")]
    if not any(names):
        raise argparse.ArgumentTypeError(
            f"no controller given; valid: {', '.join(walking.CONTROLLERS)}")
    out: list[str] = []
    for name in names:
        if not name:
            continue
        if name not in walking.CONTROLLERS:
            raise argparse.ArgumentTypeError(
                f"unknown controller {name!r}; valid: {', '.join(walking.CONTROLLERS)}")
        if name not in out:
            out.append(name)
    return tuple(out)


def _positive_duration(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number of seconds, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds > 0, got {text!r}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a port number, got {text!r}") from None
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port 1..65535, got {value}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``wecs-experiment`` (errors: one line, exit status 2)."""
    p = OneLineParser(
        prog=PROG,
        description="Compare the walking controllers (PID, tuned PID, SMC, SMC-SO) on "
                    "scenarios in simulated time; write results.json, report.md and figures.",
        epilog="Exit status: 0 ok, 1 failure while running or writing, 2 bad input.",
    )
    p.add_argument("--scenario", action="append", metavar="NAME|PATH.toml",
                   help="a built-in scenario (" + ", ".join(builtin_scenarios()) + ") or a "
                        "scenario TOML file; repeat for several (default: all built-ins)")
    p.add_argument("--controllers", type=parse_controllers, metavar="LIST",
                   help="comma-separated controllers to compare (default: all of "
                        + ",".join(walking.CONTROLLERS) + ")")
    p.add_argument("--out", type=pathlib.Path, metavar="DIR",
                   help=f"output directory (default: {DEFAULT_OUT}/; --tune without --out "
                        f"writes the shipped {SHIPPED_TUNED})")
    p.add_argument("--seed", type=_seed, metavar="N",
                   help="override the scenarios' random seed (>= 0)")
    p.add_argument("--duration", type=_positive_duration, metavar="S",
                   help="override the scenarios' duration, simulated s (> 0)")
    p.add_argument("--via-can", action="store_true",
                   help="run the real service core and vehicle node over a python-can "
                        "'virtual' bus in lockstep instead of calling them directly")
    p.add_argument("--paper-structure", action="store_true",
                   help="the paper's structure: heading loop only, the reference sampled in "
                        "time, no supervisor (the scenarios' [control] path_following off)")
    p.add_argument("--suite", nargs="?", const="", metavar="DIR|LIST",
                   help="run every scenario of the roadway suite (wecs_service/scenarios/"
                        "suite/; or of a directory of *.toml files, or of a comma-separated "
                        "list of names/files) with every controller; writes DIR/suite.md "
                        "and suite.json; with --monte-carlo N: N sampled robots of each")
    p.add_argument("--no-figures", action="store_true", help="do not write the PNG figures")
    p.add_argument("--trace", choices=("mcap", "csv"),
                   help="also write each controller's run (the trace at the control rate) as "
                        "DIR/trace.<controller>.mcap or .csv (wecs_experiments/trace_files.py)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--tune", choices=("pid",),
                   help="instead of comparing: tune the pid-tuned gains on the scenarios and "
                        f"write them to DIR/{TUNED_FILE} (without --out: to {SHIPPED_TUNED})")
    p.add_argument("--monte-carlo", type=_positive_int, metavar="N", dest="monte_carlo",
                   help="instead of comparing: a Monte Carlo robustness study of N robots "
                        "(sampled plant scales and seeds) on one --scenario or on every "
                        "scenario of --suite; writes DIR/montecarlo.json, DIR/run.json, "
                        "DIR/report.md and box plots")
    p.add_argument("--seeds-only", action="store_true", default=None, dest="seeds_only",
                   help="--monte-carlo: vary only each robot's roadway and sensor-noise seed; "
                        "every robot keeps the scenario's plant (how much of one run's "
                        "figures is the draw, e.g. of the paper table's)")
    p.add_argument("--workers", type=_positive_int, metavar="K",
                   help="--monte-carlo on a local dask cluster of K single-threaded worker "
                        "processes on 127.0.0.1 (default: the cores of this machine)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="--monte-carlo on the existing dask cluster of this scheduler (its "
                        "workers need this package installed)")
    p.add_argument("--chunk", type=_positive_int, metavar="R",
                   help="--monte-carlo: robots per task (default: about 4 tasks per worker, "
                        "25 to 4000/controllers robots)")
    p.add_argument("--dask-dashboard", nargs="?", type=_port, const=DEFAULT_DASHBOARD_PORT,
                   metavar="PORT", dest="dask_dashboard",
                   help="--monte-carlo: serve the local cluster's dask dashboard on "
                        f"127.0.0.1:PORT (default {DEFAULT_DASHBOARD_PORT}; needs bokeh)")
    add_log_level_arg(p, "WARNING")
    return p


# ---------------------------------------------------------------------------------------
# Validation (everything before the first run)
# ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Plan:
    """What a validated command line will do."""

    scenarios: tuple[Scenario, ...]
    controllers: tuple[str, ...]
    tuned: dict[str, PIDGains] | None
    out: pathlib.Path
    #: output directory per scenario (``out`` itself when there is one scenario)
    dirs: tuple[pathlib.Path, ...]
    warnings: tuple[str, ...] = ()


def slug(name: str) -> str:
    """A scenario name made safe as a file/directory name."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")
    return s or "scenario"


def _load_scenarios(args: argparse.Namespace) -> tuple[Scenario, ...]:
    if getattr(args, "suite", None) is not None:
        if args.scenario:
            raise UsageError("--suite runs the suite's scenarios; leave out --scenario")
        sources: list[str] = suite_sources(args.suite)
    else:
        sources = args.scenario or builtin_scenarios()
    scenarios = []
    for source in sources:
        try:
            s = load_scenario(source)
        except ScenarioError as exc:
            raise UsageError(str(exc)) from exc
        if getattr(args, "paper_structure", False):
            s = dataclasses.replace(s, control=ControlSpec(path_following=False))
        if getattr(args, "seeds_only", None):  # every sampled scale is the [plant] value
            s = dataclasses.replace(s, montecarlo=MonteCarloSpec(spread=0.0))
        if args.seed is not None:
            s = dataclasses.replace(s, seed=args.seed)
        if args.duration is not None:
            s = dataclasses.replace(s, duration_s=args.duration)
        periods = round(s.duration_s / CONTROL_PERIOD_S)
        if (periods - 1) * CONTROL_PERIOD_S < s.reference.start_time_s:
            raise UsageError(
                f"scenario {s.name!r}: duration {s.duration_s:g} s ends before the speed step "
                f"at reference.start_time_s = {s.reference.start_time_s:g} s; nothing to measure")
        scenarios.append(s)
    seen: dict[str, str] = {}
    for s in scenarios:
        key = slug(s.name)
        if key in seen:
            raise UsageError(f"two scenarios named {s.name!r} (output directory {key!r}); "
                             f"give each scenario a distinct name")
        seen[key] = s.name
    return tuple(scenarios)


def _check_out_path(path: pathlib.Path) -> None:
    """``path`` must be a directory or creatable as one, and writable."""
    if path.exists():
        if not path.is_dir():
            raise UsageError(f"--out {str(path)!r} is an existing file, not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError(f"--out {str(path)!r} is not writable")
        return
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"--out {str(path)!r}: {str(parent)!r} is a file, not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"--out {str(path)!r}: cannot create it in {str(parent)!r}")


def _load_tuned() -> dict[str, PIDGains]:
    try:
        return walking.load_tuned_pid()
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UsageError(
            f"pid-tuned: cannot load the shipped gains {SHIPPED_TUNED} ({one_line(str(exc))}); "
            f"run `{PROG} --tune pid` and install the result, or leave pid-tuned out of "
            f"--controllers") from exc


def plan(args: argparse.Namespace) -> Plan:
    """Validate a parsed command line (loads every scenario, checks the controllers and the
    output path); raises :class:`UsageError`. Writes nothing."""
    scenarios = _load_scenarios(args)
    # paths faster than the valves allow (docs/model.md "Speed–curvature envelope")
    warnings = [w for s in scenarios for w in scenario_warnings(MachineParams(), s)]
    controllers: tuple[str, ...] = args.controllers or walking.CONTROLLERS
    if args.tune is not None:
        controllers = ()  # tuning runs its own controllers
    tuned = None
    if "pid-tuned" in controllers:
        try:
            tuned = _load_tuned()
        except UsageError as exc:
            if args.controllers:  # asked for explicitly: an error
                raise
            controllers = tuple(c for c in controllers if c != "pid-tuned")
            cause = exc.__cause__ if exc.__cause__ is not None else exc
            warnings.append(f"skipping pid-tuned: no shipped gains at {SHIPPED_TUNED} "
                            f"({one_line(str(cause))}); `{PROG} --tune pid` makes them")
    out: pathlib.Path = DEFAULT_OUT if args.out is None else args.out
    if args.tune is None or args.out is not None:
        _check_out_path(out)
    if len(scenarios) == 1:
        dirs: tuple[pathlib.Path, ...] = (out,)
    else:
        dirs = tuple(out / slug(s.name) for s in scenarios)
        for d in dirs:
            if d.exists() and not d.is_dir():
                raise UsageError(f"{str(d)!r} is an existing file, not a directory")
    return Plan(scenarios, controllers, tuned, out, dirs, tuple(warnings))


# ---------------------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------------------


def _progress_bar(desc: str, total_s: float, quiet: bool) -> tqdm[Any]:
    """A tqdm bar on stderr counting simulated seconds (refreshed at most once a second
    when stderr is not a terminal)."""
    return tqdm(total=total_s, desc=desc, unit="sim-s", disable=quiet, file=sys.stderr,
                mininterval=0.2 if sys.stderr.isatty() else 1.0,
                bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} sim-s "
                           "[{elapsed}<{remaining}, {rate_fmt}{postfix}]")


def _period_counter(bar: tqdm[Any]) -> Callable[[int], None]:
    """A ``run_direct`` progress callback: control periods → simulated seconds on ``bar``."""

    def update(periods: int) -> None:
        bar.update(periods * CONTROL_PERIOD_S)

    return update


def run_scenario(scenario: Scenario, controllers: Sequence[str],
                 tuned: dict[str, PIDGains] | None, *,
                 quiet: bool, via_can: bool = False) -> tuple[dict[str, Trace], dict[str, Metrics]]:
    """Run each controller on ``scenario`` (sequentially); return traces and metrics.

    ``via_can``: through the service core, the DBC and the vehicle node on a virtual bus
    (:func:`wecs_experiments.can_runner.run_via_can`), else direct (:func:`run_direct`).
    """
    runner = run_direct
    if via_can:
        from wecs_experiments.can_runner import run_via_can

        runner = run_via_can
    periods = round(scenario.duration_s / CONTROL_PERIOD_S)
    traces: dict[str, Trace] = {}
    metrics: dict[str, Metrics] = {}
    with _progress_bar(scenario.name, len(controllers) * periods * CONTROL_PERIOD_S,
                       quiet) as bar:
        for name in controllers:
            bar.set_postfix_str(name, refresh=False)
            trace = runner(scenario, name, tuned=tuned, progress=_period_counter(bar))
            traces[name] = trace
            metrics[name] = compute_metrics(trace, scenario.reference.start_time_s,
                                            Reference.from_spec(scenario.reference))
    return traces, metrics


def _write_scenario(scenario: Scenario, out_dir: pathlib.Path, traces: dict[str, Trace],
                    metrics: dict[str, Metrics], *, figures: bool,
                    command: str, trace: str | None = None,
                    ) -> tuple[list[pathlib.Path], str | None]:
    """Write results.json, the figures and report.md of one scenario; return the paths and
    the comparison figure's file name (or None)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [write_results(out_dir / "results.json", scenario, scenario.duration_s,
                             scenario.seed, metrics)]
    pngs = plot_comparison(traces, slug(scenario.name), out_dir) if figures else []
    names = [p.name for p in pngs]
    report = render_report(scenario, scenario.duration_s, scenario.seed, metrics,
                           command=command, figures=names)
    written.append(atomic_write_text(out_dir / "report.md", report))
    written += pngs
    if trace is not None:
        from wecs_experiments.trace_files import write_trace

        written += [write_trace(tr, name, scenario.name, out_dir, trace)
                    for name, tr in traces.items()]
    combined = next((n for n in names if n.endswith("_comparison.png")), None)
    return written, combined


def _compare(p: Plan, args: argparse.Namespace, command: str) -> int:
    for w in p.warnings:
        print(f"{PROG}: warning: {w}", file=sys.stderr)
    written: list[pathlib.Path] = []
    entries: list[IndexEntry] = []
    for scenario, out_dir in zip(p.scenarios, p.dirs, strict=True):
        traces, metrics = run_scenario(scenario, p.controllers, p.tuned, quiet=args.quiet,
                                       via_can=args.via_can)
        paths, combined = _write_scenario(scenario, out_dir, traces, metrics,
                                          figures=not args.no_figures, command=command,
                                          trace=args.trace)
        written += paths
        entries.append(IndexEntry(scenario.name, out_dir.name, scenario.duration_s,
                                  scenario.seed, metrics, combined))
        print(f"\n{scenario.name} ({scenario.duration_s:g} s simulated, seed {scenario.seed})")
        print(text_table(metrics))
    if len(p.scenarios) > 1:
        written.append(atomic_write_text(p.out / "report.md",
                                         render_index(entries, command=command)))
    if args.suite is not None:
        results = {e.name: e.metrics_by_controller for e in entries}
        written.append(atomic_write_text(p.out / "suite.md",
                                         render_suite(results, command=command)))
        written.append(atomic_write_text(
            p.out / "suite.json", json.dumps(suite_dict(results), indent=2) + "\n"))
        print("\n" + "\n".join(suite_table(results)))
    print("\nwritten:")
    for path in written:
        print(f"  {path}")
    return 0


def _tune(p: Plan, args: argparse.Namespace) -> int:
    """``--tune pid``: call ``wecs_experiments.tune`` (imported here, so the rest of the
    CLI works without it) and write ``DIR/pid_tuned.json``."""
    try:
        tune = importlib.import_module("wecs_experiments.tune")
        tune_pid = tune.tune_pid
        write_tuned = tune.write_tuned
    except (ImportError, AttributeError) as exc:
        print(f"{PROG}: error: --tune pid is not available: {one_line(str(exc))}",
              file=sys.stderr)
        return EXIT_FAILURE
    kwargs: dict[str, Any] = {}
    if args.duration is not None and "duration_s" in inspect.signature(tune_pid).parameters:
        kwargs["duration_s"] = args.duration
    # tune_pid reports progress in objective evaluations (each runs every scenario).
    total = getattr(tune, "MAX_EVALUATIONS", None)
    with tqdm(total=total, desc="tune pid", unit="eval", disable=args.quiet, file=sys.stderr,
              mininterval=0.2 if sys.stderr.isatty() else 1.0) as bar:
        result = tune_pid(list(p.scenarios), progress=bar.update, **kwargs)
    if args.out is None:
        path = pathlib.Path(getattr(tune, "SHIPPED_PATH", SHIPPED_TUNED))
        write_tuned(result, path)
    else:
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / TUNED_FILE
        write_tuned(result, path)
    gains = result.get("gains", result) if isinstance(result, dict) else result
    print(json.dumps(gains, indent=2, sort_keys=True, default=str))
    print(f"\nwritten:\n  {path}")
    if args.out is not None:
        print(f"(to ship these gains as pid-tuned, copy the file to {SHIPPED_TUNED})")
    return 0


def suite_sources(text: str) -> list[str]:
    """``--suite``'s value → scenario sources: "" the roadway suite
    (:func:`~wecs_service.scenario.suite_scenarios`), a directory its ``*.toml`` files
    (sorted by name), else a comma-separated list of built-in names or files. Raises
    :class:`UsageError`."""
    if text == "":
        try:
            files = suite_scenarios()
        except OSError as exc:
            raise UsageError(f"--suite: no suite directory {SUITE_DIR_TEXT}/ here "
                             f"({one_line(str(exc))}); give --suite DIR or "
                             "--suite NAME,FILE,...") from exc
        if not files:
            raise UsageError(f"--suite: no *.toml scenario files in {SUITE_DIR_TEXT}/")
        return files
    path = pathlib.Path(text)
    if path.is_dir():
        files = sorted(str(f) for f in path.glob("*.toml"))
        if not files:
            raise UsageError(f"--suite {text!r}: no *.toml scenario files in the directory")
        return files
    sources = [t.strip() for t in text.split(",") if t.strip()]
    if not sources:
        raise UsageError("--suite: no scenario given")
    return sources


def _check_monte_carlo_args(args: argparse.Namespace) -> None:
    """--monte-carlo: exactly one scenario or a suite, not with --tune or --via-can; the
    cluster options consistent (``--suite`` is resolved by :func:`plan`)."""
    from wecs_experiments import mc_cluster

    if args.tune is not None or args.via_can:
        raise UsageError("--monte-carlo does not combine with --tune or --via-can")
    if args.suite is None and (not args.scenario or len(args.scenario) != 1):
        raise UsageError("--monte-carlo needs exactly one --scenario (a built-in or a file) "
                         "or --suite")
    if args.scheduler is not None:
        if args.workers is not None or args.dask_dashboard is not None:
            raise UsageError("--workers and --dask-dashboard size and watch the local cluster; "
                             "they do not combine with --scheduler")
        try:
            mc_cluster.check_scheduler_address(args.scheduler)
        except mc_cluster.ClusterError as exc:
            raise UsageError(str(exc)) from exc
    if args.dask_dashboard is not None:
        try:
            mc_cluster.check_dashboard_available()
        except mc_cluster.ClusterError as exc:
            raise UsageError(str(exc)) from exc


class _StopRequest:
    """The stop signals (SIGINT, SIGTERM) a run has been given. :meth:`handler` records the
    signal and raises KeyboardInterrupt wherever the main thread is; if that is inside a
    finalizer (an object's ``__del__``, e.g. a dask Future released by the garbage
    collector), Python prints the exception and drops it, and the run would go on to the
    end and write its outputs. So the run also calls :meth:`check` at its safe points —
    each finished task, before writing — which raises there."""

    def __init__(self) -> None:
        self.signals: list[int] = []

    def handler(self, signum: int, _frame: FrameType | None) -> None:
        self.signals.append(signum)
        raise KeyboardInterrupt

    def check(self) -> None:
        if self.signals:
            raise KeyboardInterrupt


def _monte_carlo(p: Plan, args: argparse.Namespace, command: str,
                 stop: _StopRequest) -> int:
    """``--monte-carlo N``: run ``wecs_experiments.montecarlo`` on a dask cluster and write
    its outputs (all at the end, or none: ``stop`` is checked after every task and before
    the writing)."""
    from wecs_experiments import mc_cluster, montecarlo

    for w in p.warnings:
        print(f"{PROG}: warning: {w}", file=sys.stderr)
    n = args.monte_carlo
    suite = args.suite is not None
    label = f"suite of {len(p.scenarios)}" if suite else p.scenarios[0].name
    with mc_cluster.open_client(scheduler=args.scheduler, workers=args.workers,
                                dashboard_port=args.dask_dashboard) as cluster:
        if cluster.dashboard is not None:
            print(f"{PROG}: dask dashboard at {cluster.dashboard}", file=sys.stderr)
        with tqdm(total=n * len(p.scenarios), desc=f"monte carlo {label}", unit="robot",
                  disable=args.quiet, file=sys.stderr,
                  mininterval=0.2 if sys.stderr.isatty() else 1.0) as bar:

            def advance(robots: int) -> None:
                stop.check()
                bar.update(robots)

            run = montecarlo.run_studies(p.scenarios, n, p.controllers, client=cluster.client,
                                         chunk=args.chunk, tuned=p.tuned,
                                         cluster=cluster.description, progress=advance)
        run.startup_s = cluster.startup_s
    stop.check()
    dirnames = [slug(s.name) for s in p.scenarios] if suite else None
    written = montecarlo.write_outputs(run, p.out, command=command,
                                       figures=not args.no_figures, dirnames=dirnames)
    for res in run.results:
        per = montecarlo.summarize(res)["controllers"]
        assert isinstance(per, dict)
        print(f"\n{res.scenario.name}: {n} robots × {len(p.controllers)} controllers, "
              f"{res.scenario.duration_s:g} s each")
        for name, entry in per.items():
            print(f"  {name:10s} stable {100.0 * entry['stable_share']:5.1f} %  "
                  f"mae_x p50 {montecarlo._fmt(entry['mae_x_mm']['p50'])} mm  "
                  f"p95 {montecarlo._fmt(entry['mae_x_mm']['p95'])} mm")
    print("\n" + montecarlo.cost_text(run))
    print("\nwritten:")
    for path in written:
        print(f"  {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``wecs-experiment``; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error already reported
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    command = " ".join([PROG, *map(shlex.quote, argv)])
    stop = _StopRequest()
    try:
        with handled_signals(stop.handler):
            try:
                setup_logging(log_level(args.log_level, "WARNING"))
            except LogLevelError as exc:
                raise UsageError(str(exc)) from None
            if args.tune is not None and args.controllers is not None:
                raise UsageError("--controllers does not apply to --tune")
            if args.monte_carlo is not None:
                _check_monte_carlo_args(args)
            else:
                for dest, flag in _MC_ONLY.items():
                    if getattr(args, dest) is not None:
                        raise UsageError(f"{flag} applies only to --monte-carlo")
            p = plan(args)
            if args.tune is not None:
                return _tune(p, args)
            if args.monte_carlo is not None:
                return _monte_carlo(p, args, command, stop)
            return _compare(p, args, command)
    except UsageError as exc:
        print(f"{PROG}: error: {one_line(str(exc))}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"{PROG}: error: {one_line(str(exc))}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        if stop.signals and stop.signals[0] == signal.SIGTERM:
            print(f"\n{PROG}: terminated", file=sys.stderr)
            return EXIT_TERMINATED
        print(f"\n{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
