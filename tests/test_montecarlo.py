"""Monte Carlo study (wecs_experiments.montecarlo, ``wecs-experiment --monte-carlo``)."""

from __future__ import annotations

import json
import math
import pathlib
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from wecs_experiments import cli, montecarlo
from wecs_experiments.batch import simulate
from wecs_experiments.montecarlo import (
    SCALE_KEYS,
    STATISTICS,
    SUMMARY_METRICS,
    percentile,
    sample,
    scale_ranges,
)
from wecs_service.control.walking import CONTROLLERS
from wecs_service.scenario import (
    MonteCarloSpec,
    PlantScales,
    Scenario,
    ScenarioError,
    load_scenario,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _strict_json(path: pathlib.Path) -> Any:
    def reject(token: str) -> None:
        raise ValueError(f"invalid JSON constant {token}")

    return json.loads(path.read_text(), parse_constant=reject)


def test_sampling_is_deterministic_and_in_range() -> None:
    sc = load_scenario("curve")
    a, b = sample(sc, 200), sample(sc, 200)
    assert a == b
    assert len(set(a.seeds)) == 200 and all(0 <= s < 2**31 for s in a.seeds)
    for key in SCALE_KEYS:
        values = np.array([getattr(s, key) for s in a.scales])
        assert values.min() >= 0.7 and values.max() <= 1.3
        assert values.max() - values.min() > 0.4  # spread over the range
    assert sample(replace(sc, seed=sc.seed + 1), 200) != a


def test_ranges_from_plant_and_montecarlo_table() -> None:
    sc = load_scenario("step")
    sc = replace(sc, plant=PlantScales(mass_scale=2.0),
                 montecarlo=MonteCarloSpec(spread=0.1, slip_scale=(0.5, 0.6)))
    r = scale_ranges(sc)
    assert r["mass_scale"] == pytest.approx((1.8, 2.2))
    assert r["slip_scale"] == (0.5, 0.6)
    assert r["leakage_scale"] == pytest.approx((0.9, 1.1))
    slips = [s.slip_scale for s in sample(sc, 50).scales]
    assert min(slips) >= 0.5 and max(slips) <= 0.6


def test_montecarlo_table_in_files(tmp_path: pathlib.Path) -> None:
    path = tmp_path / "mc.toml"
    path.write_text('[montecarlo]\nspread = 0.2\nmass_scale = [0.5, 1.5]\n')
    s = load_scenario(path)
    assert s.montecarlo == MonteCarloSpec(spread=0.2, mass_scale=(0.5, 1.5))
    for bad, fragment in (("mass_scale = [1.5, 0.5]", "montecarlo.mass_scale"),
                          ("mass_scale = [0.5]", "array of 2"),
                          ("spread = 1.0", "montecarlo.spread"),
                          ("mass = 1", "unknown key 'montecarlo.mass'")):
        path.write_text(f"[montecarlo]\n{bad}\n")
        with pytest.raises(ScenarioError, match=fragment):
            load_scenario(path)


def test_percentile_counts_nan_as_infinite() -> None:
    v = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    assert percentile(v, 50.0) == 3.0
    assert percentile(v, 95.0) == pytest.approx(np.percentile(v, 95.0))
    assert percentile(v, 100.0) == 5.0
    w = np.array([1.0, 2.0, math.nan, 4.0])
    assert percentile(w, 50.0) == pytest.approx(3.0)
    assert math.isinf(percentile(w, 95.0)) and math.isinf(percentile(w, 100.0))


def test_chunks_cover_every_robot_once() -> None:
    for n, ctrls, workers in ((1, 4, 2), (8, 4, 2), (1000, 4, 2), (2500, 1, 3),
                              (100_000, 4, 64), (7, 4, 64)):
        chunk = montecarlo.default_chunk(n, ctrls, workers)
        chunks = montecarlo.chunk_ranges(n, chunk)
        assert [i for c in chunks for i in c] == list(range(n))
        assert all(len(c) * ctrls <= montecarlo.MAX_COLUMNS for c in chunks)
        assert len(chunks) >= min(n, workers)
    assert montecarlo.default_chunk(1000, 4, 2) == 125  # 4 tasks per worker
    assert montecarlo.default_chunk(1000, 4, 64) == 16  # one task per worker
    assert montecarlo.default_chunk(100_000, 4, 64) == 391
    assert montecarlo.default_chunk(100_000, 1, 2) == montecarlo.MAX_COLUMNS
    assert [len(c) for c in montecarlo.chunk_ranges(10, 4)] == [4, 4, 2]


def test_per_robot_metrics_are_the_batch_runs() -> None:
    """A worker's robots get exactly the metrics of a batch of those robots."""
    sc = replace(load_scenario("step"), duration_s=1.0)
    res = montecarlo.run_montecarlo(sc, 3, ("smc",))
    direct = simulate(sc, ("smc",), 3, scales=res.samples.scales, seeds=res.samples.seeds)
    for key, value in direct.metrics["smc"].items():
        np.testing.assert_array_equal(res.metrics["smc"][key], value)


def test_seeds_only_keeps_the_scenarios_plant() -> None:
    """``--seeds-only``: every sampled robot has the scenario's plant scales exactly and
    only the seeds differ (the spread of the draws, docs/results.md); without it the
    scales are sampled."""
    def planned(*extra: str) -> Scenario:
        args = cli.build_parser().parse_args(
            ["--monte-carlo", "16", "--scenario", "step", "--paper-structure", *extra])
        (sc,) = cli.plan(args).scenarios
        assert not sc.control.path_following
        return sc

    sc = planned("--seeds-only")
    drawn = montecarlo.sample(sc, 16)
    sampled = montecarlo.sample(planned(), 16)
    assert all(scales == sc.plant for scales in drawn.scales)
    assert len(set(drawn.seeds)) == 16
    assert drawn.seeds == sampled.seeds
    assert all(scales != sc.plant for scales in sampled.scales)


def test_cli_end_to_end(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mc"
    rc = cli.main(["--monte-carlo", "8", "--scenario", "curve", "--duration", "2",
                   "--workers", "2", "--out", str(out), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    doc = _strict_json(out / "montecarlo.json")
    assert set(doc) == {"scenario", "n", "duration_s", "seed", "controllers", "metrics",
                        "statistics", "scale_ranges"}
    assert (doc["scenario"], doc["n"], doc["duration_s"]) == ("curve", 8, 2.0)
    run = _strict_json(out / "run.json")
    assert (run["scenarios"], run["n"], run["workers"], run["chunk"], run["tasks"]) == (
        ["curve"], 8, 2, 4, 2)
    assert run["cluster"] == "LocalCluster(2 processes × 1 thread, 127.0.0.1)"
    assert run["robot_periods"] == 8 * len(CONTROLLERS) * 2000
    assert run["wall_time_s"] > 0.0 and run["cpu_time_s"] > 0.0
    assert run["robot_periods_per_cpu_s"] == pytest.approx(
        run["robot_periods"] / run["cpu_time_s"])
    rss = run["peak_rss_mib"]
    assert len(rss["workers"]) == 2 and all(
        a.startswith("tcp://127.0.0.1:") and m > 0.0 for a, m in rss["workers"].items())
    assert rss["scheduler"] > 0.0 and rss["client"] > 0.0
    assert list(doc["controllers"]) == list(CONTROLLERS)
    for entry in doc["controllers"].values():
        assert entry["runs"] == 8 and 0.0 <= entry["stable_share"] <= 1.0
        for key in SUMMARY_METRICS:
            assert set(entry[key]) == set(STATISTICS)
    smc_so = doc["controllers"]["smc-so"]
    assert smc_so["stable_share"] == 1.0
    assert 0.0 < smc_so["mae_x_mm"]["p50"] <= smc_so["mae_x_mm"]["p95"] \
        <= smc_so["mae_x_mm"]["max"]
    report = (out / "report.md").read_text()
    assert "| metric | `pid` | `pid-tuned` | `smc` | `smc-so` |" in report
    for key in SUMMARY_METRICS:
        assert f"| {key} |" in report
        png = out / f"box_{key}.png"
        assert png.read_bytes()[:8] == PNG_MAGIC
        assert f"]({png.name})" in report
    rows = (out / "robots.csv").read_text().splitlines()
    assert len(rows) == 1 + 8 * len(CONTROLLERS)
    header = rows[0].split(",")
    assert header[:3] == ["controller", "robot", "seed"] and "settling_time_s" in header
    assert "written:" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "fragment"), [
    (["--monte-carlo", "0", "--scenario", "step"], "--monte-carlo: must be >= 1, got 0"),
    (["--monte-carlo", "-5", "--scenario", "step"], "must be >= 1"),
    (["--monte-carlo", "x", "--scenario", "step"], "must be an integer"),
    (["--monte-carlo", "4", "--scenario", "step", "--workers", "0"], "--workers"),
    (["--monte-carlo", "4"], "exactly one --scenario"),
    (["--monte-carlo", "4", "--scenario", "step", "--scenario", "curve"], "exactly one"),
    (["--monte-carlo", "4", "--scenario", "step", "--via-can"], "does not combine"),
    (["--workers", "2", "--scenario", "step"], "--workers applies only"),
    (["--chunk", "2", "--scenario", "step"], "--chunk applies only"),
    (["--seeds-only", "--scenario", "step"], "--seeds-only applies only"),
    (["--scheduler", "tcp://127.0.0.1:8786", "--scenario", "step"], "--scheduler applies"),
    (["--suite", "--scenario", "step"], "leave out --scenario"),
    (["--monte-carlo", "4", "--scenario", "step", "--chunk", "0"], "--chunk: must be >= 1"),
    (["--monte-carlo", "4", "--scenario", "step", "--scheduler", "127.0.0.1:8786"],
     "--scheduler must be tcp://HOST:PORT"),
    (["--monte-carlo", "4", "--scenario", "step", "--scheduler", "tcp://127.0.0.1:0"],
     "PORT 1..65535"),
    (["--monte-carlo", "4", "--scenario", "step", "--scheduler", "tcp://127.0.0.1:8786",
      "--workers", "2"], "do not combine with --scheduler"),
    (["--monte-carlo", "4", "--scenario", "step", "--dask-dashboard", "0"], "port 1..65535"),
    (["--monte-carlo", "4", "--scenario", "step", "--suite", "step,curve"],
     "leave out --scenario"),
    (["--monte-carlo", "4", "--suite", "step,nope.toml"], "nope.toml"),
    (["--monte-carlo", "4", "--suite", ","], "no scenario given"),
    (["--monte-carlo", "4", "--scenario", "nope.toml"], "nope.toml"),
])
def test_bad_input_one_line_exit_2(argv: list[str], fragment: str, tmp_path: pathlib.Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "never"
    rc = cli.main([*argv, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("wecs-experiment: error: "), err
    assert fragment in lines[0]
    assert not out.exists()
