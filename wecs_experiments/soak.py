"""``wecs-soak``: the demo in real time for a long while; memory, cycle times, drops, faults.

Usage::

    wecs-soak [--duration S] [--sample-every S] [--warmup S] [--markdown]
              [--zenoh-listen ENDPOINT] [--dashboard [--host H] [--port P]]
              [--can auto|socketcan|remote] [--rt-priority N] [--service-config FILE]
              [--reset-after-fault S] [--record DIR] [--in-process [--strict-watchdogs]]

Runs what ``wecs-demo`` runs — the same processes, started by the same launcher
(:class:`dashboard.launcher.DemoProcesses`: the CAN bus, ``wecs-service`` with its default
configuration, ``wecs-sim``, this process as the zenoh router; the scenarios in turn, as
the demo's :class:`~dashboard.demo.ProcessSequencer` does) — without the browser
dashboard unless ``--dashboard``, for ``--duration`` s (default 600). Every
``--sample-every`` s (default 5) it samples: the resident memory (``VmRSS`` of
``/proc/PID/status``, MB) of every process of the demo (this one included) and their sum,
the service's status (``docs/telemetry.md``: its cycle counter and run time, so the loop
rate over the window is Δcycles/Δt of the service's own clock; late cycles, overruns,
telemetry drops, cycle-time p99 over its last 1000 cycles, state), the fault events seen
on its ``events`` topic, and the scenario runs. Counts are taken from the first sample on.

``--in-process`` runs the earlier demo instead (:class:`dashboard.inprocess_demo.DemoSystem`:
service and vehicle as two threads of this process on one virtual bus, the demo's relaxed
watchdogs unless ``--strict-watchdogs``), sampled from the runtime itself (cycle p99 and
max from its cycle hook, RSS of this process): the baseline the process demo is compared
with (``docs/soak.md``).

Memory growth = RSS at the end − RSS after the warm-up; the warm-up is ``--warmup`` s,
default max(10 % of the run, 30 s) but at most half of it (600 s → 60 s, 60 s → 30 s).
Also reported, to tell a leak from a one-off step: the growth over the second half of the
run and the least-squares slope of RSS after the warm-up, MB/min.
A *fault event* is a change of the service state to FAULT or ESTOP, or a fault-bit change
(telemetry ``events``) during the measured time (not during the stop that follows it);
those whose data show a host stall — the service itself late (``service_late``), or every
sensor stream silent at the same instant (the vehicle or the CAN server not scheduled),
not one dead sensor — are counted apart (``host_stall_faults``,
:func:`~wecs_experiments.soak_report.host_stall`). The demo does not reset a fault by
itself, so after one the run goes on in FAULT and the report says so; with
``--reset-after-fault S`` the soak does what an operator would, S s after the fault:
RESET, a fresh vehicle, the next scenario, START (counted in ``recoveries``), so the rest
of the run still exercises the closed loop.

Prints one JSON object on stdout (``summary`` and ``samples``); ``--markdown`` adds a
Markdown table after it (a blank line between). Progress goes to stderr. Exit status 0
when the run completed (whatever the figures), 1 if a process or thread of the system
failed or the router could not listen, 2 for a bad argument. A benchmark, not a test:
``tests/test_soak.py`` runs 60 s of it and checks that no fault occurred and memory stayed
bounded.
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
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from wecs_experiments.soak_report import Sample, SoakResult, markdown, percentile
from wecs_service.cliargs import OneLineParser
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
log = logging.getLogger("wecs-soak")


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
    p = OneLineParser(
        prog=PROG, description="Soak benchmark: the WECS demo (service + simulated "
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
    p.add_argument("--can", choices=("auto", "socketcan", "remote"), default="auto",
                   help="the CAN bus, as wecs-demo --can (default auto)")
    p.add_argument("--rt-priority", type=int, metavar="0..99",
                   help="as wecs-demo --rt-priority (default 50 when allowed; 0: none)")
    p.add_argument("--service-config", metavar="FILE.toml",
                   help="as wecs-demo --service-config (default: the service's defaults)")
    p.add_argument("--in-process", action="store_true",
                   help="the earlier demo: service and vehicle as threads of this process")
    p.add_argument("--strict-watchdogs", action="store_true",
                   help="with --in-process: the service's own sensor watchdogs instead of the "
                   "in-process demo's relaxed ones")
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
        self.on_payload({"t": event.t, "kind": event.kind, "from": event.old,
                         "to": event.new, "cause": event.cause, "data": event.data})

    def on_payload(self, event: dict[str, Any]) -> None:
        """As :meth:`on_event`, for an ``events`` payload from zenoh (a dict)."""
        kind, new = event.get("kind"), event.get("to")
        if (kind == "state" and new in ("FAULT", "ESTOP")) or \
                (kind == "fault" and new not in ("", "NONE")):
            record = {"t": event.get("t"), "kind": kind, "from": event.get("from"),
                      "to": new, "cause": event.get("cause")}
            if event.get("data") is not None:
                record["data"] = event["data"]
            self.fault_events.append(record)


def run(args: argparse.Namespace) -> SoakResult:
    """Run the soak described by ``args`` (from :func:`build_parser`): the process demo,
    or with ``--in-process`` the earlier one.

    Raises ``ValueError`` (one line) for a bad endpoint or record directory.
    """
    return run_in_process(args) if args.in_process else run_processes(args)


def rss_of(pid: int) -> float | None:
    """Resident memory of process ``pid`` (``VmRSS``), MB; None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024 / 1e6
    return None


def run_processes(args: argparse.Namespace) -> SoakResult:
    """The soak of the process demo (see the module docstring)."""
    import os

    from dashboard.demo import (
        FIRST_SCENARIO,
        RT_PRIORITY,
        ProcessSequencer,
        _first_round,
        dashboard_args,
    )
    from dashboard.launcher import DemoProcesses, LaunchError, exit_text, realtime_allowed

    if args.rt_priority is not None:
        rt = args.rt_priority or None
    else:
        rt = RT_PRIORITY if realtime_allowed() else None
    web = None
    if args.dashboard:
        args.window, args.max_points = 30.0, 600
        web = dashboard_args(args)
    system = DemoProcesses(token=secrets.token_urlsafe(12), zenoh_listen=args.zenoh_listen,
                           scenarios=_first_round(), can=args.can,
                           service_config=args.service_config, record_dir=args.record,
                           log_level="WARNING", rt_priority=rt, dashboard_args=web,
                           say=log.info)
    probe = CycleProbe()
    result = SoakResult(args.duration, warmup_s(args.duration, args.warmup))
    log.warning("soak of the process demo: CAN %s, SCHED_FIFO %s",
                system.transport.describe(), rt or "off")
    try:
        system.start()
        assert system.link is not None
        system.link.on_event = probe.on_payload
        sequencer = ProcessSequencer(system, FIRST_SCENARIO, say=log.info)
        link = system.link
        deadline = time.monotonic() + 10.0  # the first sample once its status says RUNNING
        while (link.status or {}).get("state") != "RUNNING" and time.monotonic() < deadline:
            time.sleep(0.05)

        def sample(t_s: float) -> Sample:
            status = dict(link.status or {})
            rss = {"wecs-soak": rss_of(os.getpid()) or 0.0}
            for name, child in system.children.items():
                value = None if child.pid is None else rss_of(child.pid)
                if value is not None:
                    rss[name] = value
            p99 = status.get("cycle_time_us_p99")
            return Sample(
                t_s=t_s, rss_mb=sum(rss.values()), cycles=int(status.get("cycles", 0)),
                loop_hz=None, cycle_us_p99=p99, cycle_us_max=None,
                late=int(status.get("late_cycles", 0)), overruns=int(status.get("overruns", 0)),
                skipped=0, telemetry_drops=int(status.get("telemetry_drops", 0)),
                fault_events=len(probe.fault_events), state=str(status.get("state")),
                scenario=sequencer.current, runs=sequencer.runs,
                recoveries=sequencer.recoveries, service_t_s=status.get("t"),
                rss_by_process_mb={k: round(v, 2) for k, v in rss.items()})

        def failed() -> str | None:
            gone = system.exited()
            return None if not gone else "; ".join(
                f"{name} exited with status {exit_text(code)}" for name, code in gone)

        _sampled_loop(args, sequencer, link, probe, result, sample, failed)
    except LaunchError as exc:
        result.error = str(exc)
    except RuntimeError as exc:
        result.error = str(exc)
    finally:
        system.stop()
    return result


class FaultRestart:
    """``--reset-after-fault S``: once the service has been in FAULT or ESTOP for S s, the
    sequencer recovers it (reset, a fresh vehicle, the next scenario — as an operator
    would); a refused recovery is tried again S s later. ``after_s`` None: never."""

    def __init__(self, after_s: float | None) -> None:
        self.after_s = after_s
        self._since: float | None = None

    def poll(self, now: float, state: str, sequencer: Any) -> None:
        """At monotonic time ``now`` (s), with the service in ``state``."""
        if self.after_s is None or state not in ("FAULT", "ESTOP"):
            self._since = None
        elif self._since is None:
            self._since = now
        elif now - self._since >= self.after_s:
            why = sequencer.recover()
            log.warning("restart after the fault: %s", why or f"scenario {sequencer.current}")
            self._since = now if why else None  # refused: try again S s later

def _sampled_loop(args: argparse.Namespace, sequencer: Any, link: Any, probe: CycleProbe,
                  result: SoakResult, sample: Any, failed: Any) -> None:
    """Poll the sequencer (10 Hz), sample every ``args.sample_every`` s; counts relative to
    the first sample; the loop rate of a window from the service's clock."""
    t0 = time.monotonic()
    base = sample(0.0)
    probe.fault_events.clear()
    offsets = (base.cycles, base.late, base.overruns, base.telemetry_drops)

    def rel(x: Sample, prev: Sample | None) -> Sample:
        x.cycles -= offsets[0]
        x.late -= offsets[1]
        x.overruns -= offsets[2]
        x.telemetry_drops -= offsets[3]
        if prev is not None and x.service_t_s is not None and prev.service_t_s is not None \
                and x.service_t_s > prev.service_t_s:
            x.loop_hz = (x.cycles - prev.cycles) / (x.service_t_s - prev.service_t_s)
        return x

    result.samples.append(rel(base, None))
    next_sample = t0 + min(args.sample_every, args.duration)
    restart = FaultRestart(args.reset_after_fault)
    while True:
        now = time.monotonic()
        why = failed()
        if why is not None:
            raise RuntimeError(why)
        sequencer.poll()
        restart.poll(now, link.state, sequencer)
        if now >= next_sample:
            x = rel(sample(now - t0), result.samples[-1])
            result.samples.append(x)
            result.fault_events = list(probe.fault_events)
            log.warning("%5.0f s: RSS %.1f MB, loop %s Hz, p99 %s µs, overruns %d, "
                        "drops %d, faults %d, %s", x.t_s, x.rss_mb,
                        "–" if x.loop_hz is None else f"{x.loop_hz:.1f}",
                        "–" if x.cycle_us_p99 is None else f"{x.cycle_us_p99:.0f}",
                        x.overruns, x.telemetry_drops, x.fault_events, x.state)
            if now - t0 >= args.duration - 1e-6:
                return
            next_sample = min(next_sample + args.sample_every, t0 + args.duration)
        time.sleep(max(0.0, min(0.1, next_sample - time.monotonic())))


def run_in_process(args: argparse.Namespace) -> SoakResult:
    """The soak of the earlier, in-process demo (``--in-process``)."""
    from dashboard.demo import FIRST_SCENARIO
    from dashboard.inprocess_demo import DashboardProcess, DemoSystem, Sequencer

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
    restart = FaultRestart(args.reset_after_fault)
    while True:
        now = time.monotonic()
        if system.error is not None:
            raise RuntimeError(f"system thread failed: {system.error!r}")
        sequencer.poll()
        restart.poll(now, system.runtime.core.state.name, sequencer)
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
