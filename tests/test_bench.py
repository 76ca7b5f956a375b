"""``wecs-bench`` runs a tiny configuration and prints valid JSON with every key.

No timing assertions: the figures depend on the machine (see docs/performance.md); these
tests check the command's contract only.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from wecs_experiments import bench, bench_cases

TINY = ["--quick", "--reps", "1", "--cycles", "40", "--latency-s", "0.6", "--lockstep-s",
        "0.05", "--ivp-s", "0.02", "--batch-robots", "2", "--batch-s", "0.05", "--quiet"]


def _run(capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str]:
    code = bench.main([*TINY, *extra])
    return code, capsys.readouterr().out


def _is_number_or_none(value: Any) -> bool:
    return value is None or (isinstance(value, (int, float)) and not isinstance(value, bool)
                             and math.isfinite(value))


def test_tiny_run_prints_one_json_object_with_every_key(capsys: pytest.CaptureFixture[str],
                                                        tmp_path: Path) -> None:
    out_file = tmp_path / "bench.json"
    code, out = _run(capsys, "--out", str(out_file))
    assert code == 0
    result = json.loads(out)  # the whole of stdout is one JSON object
    for key in bench.KEYS:
        assert key in result, key
        assert _is_number_or_none(result[key]), (key, result[key])
    # every figure this run can produce on any machine was produced
    for key in ("control_cycle_us_p50", "control_cycle_us_p99", "lockstep_rtf_direct",
                "lockstep_rtf_can", "batch_robot_seconds_per_s", "solve_ivp_speedup",
                "bus_load_pct_1mbit"):
        assert result[key] is not None and result[key] > 0, key
    assert result["bus_load_pct_1mbit"] == pytest.approx(26.9, abs=0.05)  # docs/protocol.md
    assert set(result["targets"]) == set(bench.KEYS)
    for key, judge in result["targets"].items():
        assert judge["met"] in (True, False, None), key
        assert {"target", "unit", "what"} <= judge.keys()
    assert result["targets"]["control_cycle_us_p99"]["target"] == "<= 100"
    machine = result["machine"]
    for field in ("platform", "python", "cpu_count", "os_cpu_count", "load_average",
                  "load_average_after"):
        assert field in machine, field
    assert machine["os_cpu_count"] >= 1
    assert result["config"]["reps"] == 1 and result["config"]["cycles"] == 40
    assert {"control_cycle", "realtime", "timer_wakeup", "solve_ivp",
            "bus_load"} <= result["details"].keys()
    probe = result["details"]["timer_wakeup"]
    assert probe["wakeups"] == 600  # --latency-s 0.6 at 1 ms
    assert 0.0 <= probe["p50_us"] <= probe["p99_us"] == result["timer_wakeup_us_p99"]
    assert probe["p99_us"] <= probe["p999_us"] <= probe["max_us"]
    assert 0.0 <= result["timer_late_ratio"] <= 1.0
    assert result["details"]["solve_ivp"]["rk45_rtol"] > 0
    assert result["targets"]["batch_robot_seconds_per_s"]["target"] == ">= 2000"
    batch = result["details"]["batch"]
    assert batch["robots"] == 2 and batch["simulated_s"] == 1.0  # --batch-s 0.05 raised
    assert 0.0 < batch["setup_s"] and 0.0 < batch["end_to_end_robot_seconds_per_s"]
    assert batch["end_to_end_robot_seconds_per_s"] < result["batch_robot_seconds_per_s"]
    assert any("--batch-s raised to 1 s" in note for note in result["notes"])
    assert json.loads(out_file.read_text()) == result


def test_markdown_table_follows_the_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(capsys, "--markdown", "--only", "bus_load_pct_1mbit")
    assert code == 0
    result, end = json.JSONDecoder().raw_decode(out)
    table = out[end:].strip().splitlines()
    assert table[0].startswith("| figure | value |")
    rows = {line.split("|")[1].strip(" `"): line for line in table[2:2 + len(bench.KEYS)]}
    assert set(rows) == set(bench.KEYS)
    assert "yes" in rows["bus_load_pct_1mbit"]
    # --only: the rest is null and said so
    assert result["control_cycle_us_p99"] is None
    assert any("--only" in note for note in result["notes"])


def test_rk4_comparison_runs_the_plant_on_python_floats() -> None:
    """The RK4-vs-RK45 commands are Python floats, and so is the plant's state even when
    a caller passes numpy scalars (they made the plant ~2.5x slower), with equal values."""
    commands = bench_cases.command_sequence(0.3)
    assert len(commands) == 300
    assert all(type(u) is float and -8.0 <= u <= 8.0 for pair in commands for u in pair)
    assert commands[0] == pytest.approx((4.0 + 0.0 + _first_step(0), 4.0 + _first_step(1)))
    runs = []
    for convert in (float, np.float64):
        plant = bench_cases._plant()
        for ul, ur in commands[:50]:
            plant.step(convert(ul), convert(ur), 1e-3)
        assert all(type(v) is float for v in plant.state)
        runs.append(plant.state)
    assert runs[0] == runs[1]


def _first_step(side: int) -> float:
    """The seeded step of the first 0.25 s of ``command_sequence`` (seed 11)."""
    return float(np.random.default_rng(11).uniform(-2.0, 2.0, size=(2, 2))[0, side])


def test_bad_arguments_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (["--only", "no_such_key"], ["--reps", "0"], ["--latency-s", "nan"]):
        with pytest.raises(SystemExit) as exc:
            bench.main(argv)
        assert exc.value.code == 2
        assert "error" in capsys.readouterr().err


def test_parser_defaults_match_the_documented_configuration() -> None:
    args = bench.build_parser().parse_args([])
    config = bench.config_from_args(args)
    assert config.latency_s >= 30.0  # the loop-latency run lasts at least 30 s
    assert config.reps >= 3
    assert config.batch_robots >= 1000  # issue 6: the batch figure is for N >= 1,000
    # the real-time run as deployed (deploy/service.toml, deploy/wecs-service.service)
    assert (config.cycle_trigger, config.rt_priority, config.step_offset_us) == \
        ("frame", 50, 400.0)
    quick = bench.config_from_args(bench.build_parser().parse_args(["--quick", "--reps", "2"]))
    assert quick.latency_s < config.latency_s and quick.reps == 2


def test_realtime_options_reach_the_run(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(capsys, "--only", "loop_latency_us_p50,deadline_miss_ratio",
                     "--cycle-trigger", "frame", "--step-offset-us", "400", "--cpu", "0")
    assert code == 0
    result = json.loads(out)
    realtime = result["details"]["realtime"]
    assert realtime["cycle_trigger"] == "frame"
    assert realtime["step_offset_us"] == pytest.approx(400.0) and realtime["cpu"] == 0
    assert realtime["cycles"] > 0 and realtime["motor_speeds_accepted"] > 0
    assert result["lockstep_rtf_direct"] is None  # not asked for
    for argv in (["--cycle-trigger", "sometimes"], ["--step-offset-us", "1000"],
                 ["--step-offset-us", "-1"], ["--rt-priority", "100"], ["--cpu", "-2"]):
        with pytest.raises(SystemExit) as exc:
            bench.main([*TINY, *argv])
        assert exc.value.code == 2
        assert "error" in capsys.readouterr().err
