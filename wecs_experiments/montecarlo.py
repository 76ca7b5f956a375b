"""Monte Carlo robustness study: many robots with sampled plants, every controller.

:func:`sample` draws N robots from a scenario — each of the five ``[plant]`` scales
uniformly from its range (the scenario's ``[montecarlo]`` table, default the ``[plant]``
value × (1 ± 30 %)) and a roadway/sensor seed per robot — deterministically from the
scenario's seed. :func:`run_montecarlo` runs every controller on the *same* robots with
the batch simulator (:mod:`wecs_experiments.batch`), split over worker processes, and
:func:`summarize` reduces the per-robot metrics to p50 / p95 / max per controller and
the share of stable runs. :func:`write_outputs` writes ``montecarlo.json``,
``report.md`` and a box plot per metric (PNG).

Statistics are taken over all N runs: a metric that is NaN for a run (a speed that never
settles, an error that is not finite) counts as +∞ there, and a statistic that comes out
+∞ is written as ``null`` (JSON) / "never" (report).
"""

from __future__ import annotations

import io
import json
import math
import pathlib
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, fields
from multiprocessing import get_context

import numpy as np
from numpy.typing import NDArray

from wecs_experiments.batch import simulate
from wecs_experiments.report import atomic_write_bytes, atomic_write_text
from wecs_service.control.laws import PIDGains
from wecs_service.scenario import PlantScales, Scenario

Array = NDArray[np.float64]

#: The metrics summarised per controller (definitions: ``wecs_experiments.metrics``).
SUMMARY_METRICS = ("mae_x_mm", "mae_y_mm", "mae_heading_rad", "mae_lateral_mm",
                   "max_lateral_mm", "settling_time_s", "rmse_speed_radps")
#: The statistics of each summarised metric.
STATISTICS = ("p50", "p95", "max")
#: The plant scales that are sampled (the fields of ``PlantScales``).
SCALE_KEYS = tuple(f.name for f in fields(PlantScales))
#: Largest batch (robots × controllers) one worker simulates at a time: numpy's per-call
#: cost is spread over the batch, and ~4000 columns still stay in the L2 cache.
MAX_COLUMNS = 4000
OUTPUT_JSON = "montecarlo.json"
OUTPUT_REPORT = "report.md"
OUTPUT_ROBOTS = "robots.csv"


@dataclass(frozen=True)
class Samples:
    """The sampled robots: one plant scale set and one seed each."""

    scales: list[PlantScales]
    seeds: list[int]
    ranges: dict[str, tuple[float, float]]


@dataclass
class MonteCarloResult:
    """Per-robot metrics of every controller on the same samples, and the cost."""

    scenario: Scenario
    samples: Samples
    controllers: tuple[str, ...]
    metrics: dict[str, dict[str, Array]]
    wall_time_s: float
    workers: int
    #: CPU time of the simulating processes, summed, s (immune to other load)
    cpu_time_s: float = math.nan

    @property
    def robot_seconds(self) -> float:
        """Simulated robot-seconds, all controllers."""
        return self.scenario.duration_s * len(self.samples.seeds) * len(self.controllers)

    @property
    def robot_seconds_per_s(self) -> float:
        """Simulated robot-seconds (all controllers) per wall-clock second."""
        return self.robot_seconds / self.wall_time_s if self.wall_time_s > 0.0 else math.nan

    @property
    def robot_seconds_per_cpu_s(self) -> float:
        """Simulated robot-seconds per CPU second of the simulating processes."""
        cpu = self.cpu_time_s
        return self.robot_seconds / cpu if cpu > 0.0 else math.nan


def scale_ranges(scenario: Scenario) -> dict[str, tuple[float, float]]:
    """The sampling range of each plant scale (see the module docstring)."""
    mc = scenario.montecarlo
    out = {}
    for key in SCALE_KEYS:
        given = getattr(mc, key)
        if given is not None:
            out[key] = (float(given[0]), float(given[1]))
        else:
            base = float(getattr(scenario.plant, key))
            out[key] = (base * (1.0 - mc.spread), base * (1.0 + mc.spread))
    return out


def sample(scenario: Scenario, n: int) -> Samples:
    """n robots drawn deterministically from ``scenario.seed``: uniform scales, and
    distinct seeds in [0, 2³¹)."""
    if n <= 0:
        raise ValueError(f"need at least one robot, got {n}")
    ranges = scale_ranges(scenario)
    rng = np.random.default_rng(scenario.seed)
    cols = {key: rng.uniform(lo, hi, n) for key, (lo, hi) in ranges.items()}
    seeds: list[int] = []
    seen: set[int] = set()
    while len(seeds) < n:
        for s in rng.integers(0, 2**31, n - len(seeds)).tolist():
            if s not in seen:
                seen.add(s)
                seeds.append(int(s))
    scales = [PlantScales(**{key: float(cols[key][i]) for key in SCALE_KEYS})
              for i in range(n)]
    return Samples(scales, seeds, ranges)


def _chunks(n: int, controllers: int, workers: int) -> list[range]:
    """Robot index ranges: at least one per worker, each ≤ MAX_COLUMNS columns."""
    per = max(1, MAX_COLUMNS // max(1, controllers))
    count = max(workers, math.ceil(n / per))
    count = min(count, n)
    bounds = np.linspace(0, n, count + 1).round().astype(int)
    return [range(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)
            if b > a]


def _run_chunk(scenario: Scenario, controllers: tuple[str, ...], scales: list[PlantScales],
               seeds: list[int], tuned: dict[str, PIDGains] | None, threads: int | None = 1,
               ) -> tuple[dict[str, dict[str, Array]], float]:
    """One worker's share: every controller on these robots, in one batch (threads: see
    ``batch.simulate``; 1 in worker processes, which already use every CPU); also the
    CPU time it took, s."""
    cpu = time.process_time()
    res = simulate(scenario, controllers, len(seeds), scales=scales, seeds=seeds, tuned=tuned,
                   threads=threads)
    return res.metrics, time.process_time() - cpu


def run_montecarlo(scenario: Scenario, n: int, controllers: Sequence[str], *,
                   workers: int = 1, tuned: dict[str, PIDGains] | None = None,
                   progress: Callable[[int], None] | None = None) -> MonteCarloResult:
    """Sample n robots and run every controller on all of them.

    workers: processes (1 = in this process). progress is called with the number of
    robots whose batch finished.
    """
    samples = sample(scenario, n)
    ctrls = tuple(controllers)
    chunks = _chunks(n, len(ctrls), workers)
    start = time.perf_counter()
    parts: list[tuple[dict[str, dict[str, Array]], float]] = []
    args = [(scenario, ctrls, [samples.scales[i] for i in c], [samples.seeds[i] for i in c],
             tuned) for c in chunks]
    if workers <= 1:
        for a, c in zip(args, chunks, strict=True):
            parts.append(_run_chunk(*a, threads=None))
            if progress is not None:
                progress(len(c))
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as ex:
            futures = [ex.submit(_run_chunk, *a) for a in args]
            for fut, c in zip(futures, chunks, strict=True):
                parts.append(fut.result())
                if progress is not None:
                    progress(len(c))
    wall = time.perf_counter() - start
    metrics = {name: {key: np.concatenate([p[0][name][key] for p in parts])
                      for key in parts[0][0][name]} for name in ctrls}
    cpu = float(sum(p[1] for p in parts))
    return MonteCarloResult(scenario, samples, ctrls, metrics, wall, workers, cpu)


def percentile(values: Array, q: float) -> float:
    """The q-th percentile (linear interpolation between order statistics) with NaN
    counted as +∞; +∞ if it touches an infinite value."""
    v = np.sort(np.where(np.isnan(values), np.inf, values))
    pos = q / 100.0 * (v.size - 1)
    lo, hi = math.floor(pos), math.ceil(pos)
    if math.isinf(v[lo]) or math.isinf(v[hi]):
        return math.inf
    return float(v[lo] + (pos - lo) * (v[hi] - v[lo]))


def summarize(result: MonteCarloResult) -> dict[str, object]:
    """The JSON document of ``montecarlo.json`` (infinite statistics as ``None``)."""
    sc = result.scenario

    def num(x: float) -> float | None:
        return None if not math.isfinite(x) else x

    per: dict[str, object] = {}
    for name in result.controllers:
        m = result.metrics[name]
        entry: dict[str, object] = {
            "runs": int(m["stable"].size),
            "stable_share": float(np.mean(m["stable"] > 0.5)),
            "settled_share": float(np.mean(np.isfinite(m["settling_time_s"]))),
        }
        for key in SUMMARY_METRICS:
            v = m[key]
            entry[key] = {"p50": num(percentile(v, 50.0)), "p95": num(percentile(v, 95.0)),
                          "max": num(percentile(v, 100.0))}
        per[name] = entry
    return {
        "scenario": sc.name,
        "n": len(result.samples.seeds),
        "duration_s": sc.duration_s,
        "seed": sc.seed,
        "controllers": per,
        "metrics": list(SUMMARY_METRICS),
        "statistics": list(STATISTICS),
        "scale_ranges": {k: list(v) for k, v in result.samples.ranges.items()},
        "workers": result.workers,
        "wall_time_s": result.wall_time_s,
        "robot_seconds_per_s": result.robot_seconds_per_s,
        "cpu_time_s": num(result.cpu_time_s),
        "robot_seconds_per_cpu_s": num(result.robot_seconds_per_cpu_s),
    }


def _fmt(x: object) -> str:
    if x is None:
        return "never"
    assert isinstance(x, float)
    return f"{x:.3g}"


def render_report(summary: dict[str, object], command: str, figures: Sequence[str]) -> str:
    """``report.md``: one table, metrics × controllers, cells p50 / p95 / max."""
    per = summary["controllers"]
    assert isinstance(per, dict)
    names = list(per)
    lines = [
        f"# Monte Carlo: {summary['scenario']}, {summary['n']} robots",
        "",
        f"`{command}`",
        "",
        f"{summary['n']} robots × {len(names)} controllers, {summary['duration_s']:g} s "
        f"simulated each, seed {summary['seed']}; plant scales drawn uniformly from:",
        "",
        "| scale | low | high |",
        "|:---|---:|---:|",
    ]
    ranges = summary["scale_ranges"]
    assert isinstance(ranges, dict)
    lines += [f"| {k} | {lo:.3g} | {hi:.3g} |" for k, (lo, hi) in ranges.items()]
    lines += ["", "Each cell: p50 / p95 / max over all runs (\"never\": the statistic "
              "includes a run whose speed never settled or whose error is not finite).", "",
              "| metric | " + " | ".join(f"`{n}`" for n in names) + " |",
              "|:---|" + "---:|" * len(names)]
    lines.append("| stable runs | " + " | ".join(
        f"{100.0 * per[n]['stable_share']:.1f} %" for n in names) + " |")
    lines.append("| settled runs | " + " | ".join(
        f"{100.0 * per[n]['settled_share']:.1f} %" for n in names) + " |")
    for key in SUMMARY_METRICS:
        cells = [" / ".join(_fmt(per[n][key][s]) for s in STATISTICS) for n in names]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    cpu = summary["cpu_time_s"]
    cpu_text = "" if not isinstance(cpu, float) else (
        f" (CPU time of the workers {cpu:.1f} s: "
        f"{summary['robot_seconds_per_cpu_s']:.0f} robot-seconds per CPU second)")
    lines += ["", f"Wall time {summary['wall_time_s']:.1f} s on {summary['workers']} "
              f"worker(s): {summary['robot_seconds_per_s']:.0f} simulated robot-seconds "
              f"per second{cpu_text}.", ""]
    lines += [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


def plot_boxes(result: MonteCarloResult, out_dir: pathlib.Path) -> list[pathlib.Path]:
    """One box plot per summarised metric (finite values only), ``box_<metric>.png``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    paths = []
    names = list(result.controllers)
    for key in SUMMARY_METRICS:
        data = [result.metrics[n][key][np.isfinite(result.metrics[n][key])] for n in names]
        fig = Figure(figsize=(6.0, 4.0), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        labels = [f"{n}\n({d.size}/{result.metrics[n][key].size})" for n, d in
                  zip(names, data, strict=True)]
        ax.boxplot([d if d.size else np.array([np.nan]) for d in data], whis=(5.0, 95.0))
        ax.set_xticks(range(1, len(names) + 1), labels)
        positive = [d for d in data if d.size]
        if positive and all(float(d.min()) > 0.0 for d in positive):
            ax.set_yscale("log")
        ax.set_ylabel(key)
        ax.set_title(f"{result.scenario.name}: {key} over {len(result.samples.seeds)} robots "
                     "(whiskers p5–p95)", fontsize=9)
        ax.grid(True, axis="y", alpha=0.3)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png")
        paths.append(atomic_write_bytes(out_dir / f"box_{key}.png", buf.getvalue()))
    return paths


def robots_csv(result: MonteCarloResult) -> str:
    """Every run: controller, robot index, seed, the five scales and every metric."""
    keys = list(next(iter(result.metrics.values())))
    lines = [",".join(["controller", "robot", "seed", *SCALE_KEYS, *keys])]
    for name in result.controllers:
        m = result.metrics[name]
        for i, (sc, seed) in enumerate(zip(result.samples.scales, result.samples.seeds,
                                           strict=True)):
            row = [name, str(i), str(seed), *(repr(getattr(sc, k)) for k in SCALE_KEYS)]
            row += [repr(float(m[k][i])) for k in keys]
            lines.append(",".join(row))
    return "\n".join(lines) + "\n"


def write_outputs(result: MonteCarloResult, out_dir: pathlib.Path, *, command: str,
                  figures: bool = True) -> list[pathlib.Path]:
    """Write montecarlo.json, robots.csv, the box plots and report.md into out_dir; return
    the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(result)
    written = [atomic_write_text(out_dir / OUTPUT_JSON,
                                 json.dumps(summary, indent=2, allow_nan=False) + "\n"),
               atomic_write_text(out_dir / OUTPUT_ROBOTS, robots_csv(result))]
    pngs = plot_boxes(result, out_dir) if figures else []
    written.append(atomic_write_text(out_dir / OUTPUT_REPORT,
                                     render_report(summary, command, [p.name for p in pngs])))
    return written + pngs

