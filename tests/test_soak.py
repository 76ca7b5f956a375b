"""``wecs-soak``: the pure pieces, and the CI version of the soak (60 s, issue 5).

The 60-second run starts ``wecs-soak`` as a subprocess (the process demo, as ``wecs-demo``
runs it: zenoh on a free loopback port, no dashboard, the watchdogs of
``tests/vm_watchdogs.toml``, restarting 2 s after a fault) and checks only what the issues
ask of CI: the run completed, no fault occurred but ones whose event shows a host stall
(the service itself late, or every sensor stream silent at once:
``soak_report.host_stall``; without one: no change to FAULT/ESTOP, no fault bit, the
service RUNNING or READY at every sample), the scenario loop moved on, and the memory
growth (all the demo's processes) after the warm-up stayed < 10 MB. No cycle-time figure
is asserted (a benchmark reports them; docs/soak.md).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dashboard.launcher import free_port
from wecs_experiments.soak import CycleProbe, build_parser, warmup_s
from wecs_experiments.soak_report import (
    Sample,
    SoakResult,
    host_stall,
    markdown,
    percentile,
    slope_per_min,
)
from wecs_service.telemetry.schema import ServiceEvent

CI_DURATION_S = 60


def _sample(t: float, rss: float, p99: float | None = 50.0, state: str = "RUNNING",
            faults: int = 0) -> Sample:
    return Sample(t_s=t, rss_mb=rss, cycles=int(t * 1000), loop_hz=1000.0,
                  cycle_us_p99=p99, cycle_us_max=None if p99 is None else 2 * p99, late=1,
                  overruns=2, skipped=3, telemetry_drops=4, fault_events=faults, state=state,
                  scenario="curve", runs=1)


def test_warmup_is_the_longer_of_10_percent_and_30s_at_most_half() -> None:
    """600 s → 60 s, 60 s → 30 s, 40 s → 20 s; a given warm-up wins."""
    assert warmup_s(600.0) == 60.0
    assert warmup_s(60.0) == 30.0
    assert warmup_s(40.0) == 20.0
    assert warmup_s(600.0, 12.0) == 12.0


def test_slope_per_min() -> None:
    """1 MB every 30 s is 2 MB/min; flat is 0; one time only: None."""
    assert slope_per_min([(0, 10.0), (30, 11.0), (60, 12.0)]) == pytest.approx(2.0)
    assert slope_per_min([(0, 5.0), (10, 5.0)]) == 0.0
    assert slope_per_min([(3, 1.0), (3, 2.0)]) is None


def test_percentile_nearest_rank() -> None:
    """p99 of 1..100 is 99, p50 is 50, of nothing None."""
    values = [float(v) for v in range(100, 0, -1)]
    assert percentile(values, 0.99) == 99.0
    assert percentile(values, 0.5) == 50.0
    assert percentile(values, 1.0) == 100.0
    assert percentile([], 0.99) is None


def test_summary_growth_is_end_minus_first_sample_after_warmup() -> None:
    """RSS 100 → 120 (warm-up) → 123.5 at the end: growth 3.5 MB, figures from samples."""
    result = SoakResult(60.0, 30.0, [_sample(0, 100.0, None), _sample(20, 120.0, 80.0),
                                     _sample(30, 121.0, 40.0), _sample(60, 123.5, 60.0)])
    s = result.summary()
    assert s["rss_after_warmup_mb"] == 121.0 and s["rss_end_mb"] == 123.5
    assert s["memory_growth_mb"] == pytest.approx(2.5) and s["memory_ok"] is True
    assert s["memory_growth_second_half_mb"] == pytest.approx(2.5)  # 121 (30 s) → 123.5
    assert s["rss_slope_mb_per_min_after_warmup"] == pytest.approx(5.0)  # 2.5 MB in 30 s
    assert s["rss_max_mb"] == 123.5 and s["rss_start_mb"] == 100.0
    assert s["cycle_us_p99_max"] == 80.0 and s["cycle_us_p99_max_after_warmup"] == 60.0
    assert s["cycle_us_p99_median"] == 60.0
    assert (s["late"], s["overruns"], s["skipped"], s["telemetry_drops"]) == (1, 2, 3, 4)
    assert s["states_seen"] == ["RUNNING"] and s["fault_events"] == 0
    assert s["loop_hz_mean"] == pytest.approx(1000.0)
    grown = SoakResult(60.0, 30.0, [_sample(30, 100.0), _sample(60, 110.0)]).summary()
    assert grown["memory_growth_mb"] == pytest.approx(10.0) and grown["memory_ok"] is False
    table = markdown(result).splitlines()
    assert table[0].startswith("| t (s) | RSS (MB)") and len(table) == 2 + 4 + 2
    assert table[2].startswith("| 0 | 100.0 | 1000.0 | – |")
    assert "Memory growth after the 30 s warm-up: 2.50 MB" in table[-1]
    assert "restarts after a fault 0." in table[-1] and s["recoveries"] == 0


def test_host_stall_is_a_late_service_or_every_stream_silent_at_once() -> None:
    """A fault event is a host stall when the service was late, or when all the sensor
    ages are equal within one LoadPressures period (+1 ms); one stale group is not."""
    def fault(**data: object) -> dict[str, object]:
        return {"kind": "fault", "to": "SPEED_TIMEOUT", "data": data}

    assert host_stall(fault(service_late=True, age_s={"MotorSpeeds": 0.3}))
    together = {"MotorSpeeds": 0.2517, "Attitude": 0.2551, "LoadPressures": 0.2601}
    assert host_stall(fault(service_late=False, age_s=together))
    one_dead = {"MotorSpeeds": 0.2517, "Attitude": 0.0031, "LoadPressures": 0.0042}
    assert not host_stall(fault(service_late=False, age_s=one_dead))
    assert not host_stall(fault(service_late=False, age_s={"MotorSpeeds": 0.26}))
    assert not host_stall({"kind": "fault", "to": "TRACKING_LIMIT"})


def test_probe_keeps_fault_events_only() -> None:
    """State changes to FAULT/ESTOP and set fault bits count; others do not."""
    probe = CycleProbe()
    for event in (ServiceEvent(1.0, "state", "INIT", "READY", "sensors fresh"),
                  ServiceEvent(2.0, "state", "RUNNING", "FAULT", "watchdog"),
                  ServiceEvent(2.0, "fault", "", "SPEED_TIMEOUT", "watchdog"),
                  ServiceEvent(3.0, "fault", "SPEED_TIMEOUT", "", "reset"),
                  ServiceEvent(4.0, "state", "RUNNING", "ESTOP", "operator"),
                  ServiceEvent(5.0, "command", "remote", "start", "")):
        probe.on_event(event)
    assert [(e["t"], e["to"]) for e in probe.fault_events] == [
        (2.0, "FAULT"), (2.0, "SPEED_TIMEOUT"), (4.0, "ESTOP")]
    probe.on_cycle(None, 0.0, float("nan"))  # type: ignore[arg-type]
    probe.on_cycle(None, 0.0, 1e-4)  # type: ignore[arg-type]
    assert probe.exec_s.drain() == [1e-4]


def test_parser_defaults_and_bad_values() -> None:
    """Defaults: 600 s, every 5 s, loopback endpoint, no dashboard; ≤ 0 refused (exit 2)."""
    args = build_parser().parse_args([])
    assert (args.duration, args.sample_every, args.warmup) == (600.0, 5.0, None)
    assert args.zenoh_listen == "tcp/127.0.0.1:7447" and args.host == "127.0.0.1"
    assert args.dashboard is False and args.markdown is False
    assert args.reset_after_fault is None  # a fault is left standing, as in the demo
    for bad in (["--duration", "0"], ["--sample-every", "-1"], ["--duration", "x"]):
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args(bad)
        assert exc.value.code == 2


#: The watchdogs the demo needs on the CI's virtual machines (the file says why).
VM_WATCHDOGS = Path(__file__).with_name("vm_watchdogs.toml")


@pytest.mark.usefixtures("compiled_kernels")
def test_soak_60s_no_fault_and_bounded_memory() -> None:
    """The CI soak: 60 s of the process demo in real time (see the module docstring)."""
    port = free_port()
    proc = subprocess.run(
        [sys.executable, "-m", "wecs_experiments.soak", "--duration", str(CI_DURATION_S),
         "--sample-every", "5", "--zenoh-listen", f"tcp/127.0.0.1:{port}",
         "--reset-after-fault", "2", "--service-config", str(VM_WATCHDOGS)],
        capture_output=True, text=True, timeout=CI_DURATION_S + 180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout)
    s = report["summary"]
    assert s["error"] is None
    assert s["samples"] == CI_DURATION_S // 5 + 1 and s["warmup_s"] == 30.0
    # a fault is allowed only where its event shows a host stall (docs/soak.md), and then
    # it restarts
    assert s["other_faults"] == 0, (
        f"the service faulted with no host stall: {s['faults']} (late {s['late']}, "
        f"overruns {s['overruns']})")
    if s["host_stall_faults"] == 0:
        assert s["fault_events"] == 0, s["faults"]
        assert set(s["states_seen"]) <= {"RUNNING", "READY"}, s["states_seen"]
    assert s["scenario_runs"] >= 2  # curve (25 s), then step: the loop moved on
    assert s["memory_growth_mb"] < 10.0, s
    assert s["cycles"] > 0 and s["rss_end_mb"] > 0


def test_sequencer_recover_restarts_after_an_estop() -> None:
    """What ``--reset-after-fault`` does: after an E-stop, RESET + the next scenario +
    START puts the demo's service back in RUNNING on a fresh vehicle (``step``, second in
    the loop)."""
    import time

    from dashboard.demo import FIRST_SCENARIO
    from dashboard.inprocess_demo import DemoSystem, Sequencer
    from wecs_service.protocol import ServiceState

    system = DemoSystem(token="t0k", zenoh_listen=f"tcp/127.0.0.1:{free_port()}")
    system.start()
    try:
        core = system.runtime.core
        sequencer = Sequencer(system.runtime, system.node, FIRST_SCENARIO, say=lambda _: None)
        deadline = time.monotonic() + 10
        while core.state is not ServiceState.RUNNING and time.monotonic() < deadline:
            time.sleep(0.02)
        assert core.state is ServiceState.RUNNING
        assert system.runtime.submit_command("estop").result(timeout=2) == ""
        while core.state is not ServiceState.ESTOP and time.monotonic() < deadline:
            time.sleep(0.01)
        assert core.state is ServiceState.ESTOP
        assert sequencer.recover().startswith("reset refused: EStop still active")
        time.sleep(core.config.estop_release_s + 0.05)  # an operator E-stop then releases
        assert sequencer.recover() == ""
        assert (sequencer.recoveries, sequencer.current) == (1, "step")
        assert core.state is ServiceState.RUNNING and core.scenario.name == "step"
    finally:
        system.stop()
