"""Monte Carlo robustness study: many robots with sampled plants, every controller.

:func:`sample` draws N robots from a scenario — each of the five ``[plant]`` scales
uniformly from its range (the scenario's ``[montecarlo]`` table, default the ``[plant]``
value × (1 ± 30 %)) and a roadway/sensor seed per robot — deterministically from the
scenario's seed, up front and by robot index. :func:`run_studies` runs every controller
on the *same* robots with the batch simulator (:mod:`wecs_experiments.batch`): chunks of
robots are tasks on a ``dask.distributed`` cluster (:mod:`wecs_experiments.mc_cluster`)
or, without a client, batches in this process; results are reduced as they arrive, into
per-robot arrays by robot index. :func:`summarize` reduces the per-robot metrics to
p50 / p95 / max per controller and the share of stable runs, in robot order, so the
statistics do not depend on the cluster, the chunking or the order the tasks finish in.
:func:`write_outputs` writes ``montecarlo.json`` (those statistics only), ``run.json``
(what the run cost), ``robots.csv``, ``report.md`` and a box plot per metric (PNG); a
suite writes one such directory per scenario plus ``suite.json`` and one table
(docs/montecarlo.md).

Statistics are taken over all N runs: a metric that is NaN for a run (a speed that never
settles, an error that is not finite) counts as +∞ there, and a statistic that comes out
+∞ is written as ``null`` (JSON) / "never" (report).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import pathlib
import resource
import secrets
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from wecs_experiments.batch import simulate
from wecs_experiments.report import atomic_write_bytes, atomic_write_text
from wecs_experiments.runner import CONTROL_PERIOD_S
from wecs_service.control.laws import PIDGains
from wecs_service.scenario import PlantScales, Scenario

if TYPE_CHECKING:
    from distributed import Client

Array = NDArray[np.float64]

#: The metrics summarised per controller (definitions: ``wecs_experiments.metrics``).
SUMMARY_METRICS = ("mae_x_mm", "mae_y_mm", "mae_heading_rad", "mae_lateral_mm",
                   "max_lateral_mm", "settling_time_s", "rmse_speed_radps")
#: The statistics of each summarised metric.
STATISTICS = ("p50", "p95", "max")
#: The plant scales that are sampled (the fields of ``PlantScales``).
SCALE_KEYS = tuple(f.name for f in fields(PlantScales))
#: Largest batch (robots × controllers) one task simulates: the per-call cost of the
#: loop is spread over the batch, and ~4000 columns still stay in the L2 cache.
MAX_COLUMNS = 4000
#: Default tasks per worker thread: enough for the last tasks to even out the workers'
#: finishing times and for the progress bar to move, few enough that a task's fixed cost
#: (a few ms) stays small against its robots (≈ 0.1 s per robot of 25 s, 4 controllers).
TASKS_PER_SLOT = 4
#: Default chunks are no smaller than this many robots (unless there are fewer robots
#: than worker threads × this): below it the per-block Python cost of the loop shows.
MIN_CHUNK = 25
OUTPUT_JSON = "montecarlo.json"
OUTPUT_RUN = "run.json"
OUTPUT_REPORT = "report.md"
OUTPUT_ROBOTS = "robots.csv"
OUTPUT_SUITE = "suite.json"


@dataclass(frozen=True)
class Samples:
    """The sampled robots: one plant scale set and one seed each."""

    scales: list[PlantScales]
    seeds: list[int]
    ranges: dict[str, tuple[float, float]]


@dataclass
class MonteCarloResult:
    """Per-robot metrics of every controller on the same samples (robot order)."""

    scenario: Scenario
    samples: Samples
    controllers: tuple[str, ...]
    metrics: dict[str, dict[str, Array]]
    #: CPU time of the tasks of this study, summed, s (immune to other load)
    cpu_time_s: float = math.nan

    @property
    def n(self) -> int:
        """Robots."""
        return len(self.samples.seeds)

    @property
    def periods(self) -> int:
        """Control periods of one run."""
        return round(self.scenario.duration_s / CONTROL_PERIOD_S)

    @property
    def robot_seconds(self) -> float:
        """Simulated robot-seconds, all controllers."""
        return self.scenario.duration_s * self.n * len(self.controllers)

    @property
    def robot_periods(self) -> int:
        """Simulated robot-periods (1 ms control periods), all controllers."""
        return self.periods * self.n * len(self.controllers)


@dataclass
class StudyRun:
    """One run of one or more studies (a suite) and what it cost."""

    results: list[MonteCarloResult]
    #: where it ran: ``"in-process"``, ``"LocalCluster ..."`` or the scheduler address
    cluster: str
    #: worker threads (slots) the tasks ran on
    workers: int
    #: robots per task
    chunk: int
    tasks: int
    #: first task submitted → last result reduced, s
    wall_time_s: float
    #: opening the cluster (processes started, workers registered), s
    startup_s: float = math.nan
    #: peak resident set sizes, MiB: ``client``, ``scheduler``, ``workers`` {address: MiB}
    peak_rss_mib: dict[str, Any] = field(default_factory=dict)

    @property
    def cpu_time_s(self) -> float:
        """CPU time of all tasks, s."""
        return float(sum(r.cpu_time_s for r in self.results))

    @property
    def robot_seconds(self) -> float:
        """Simulated robot-seconds, all studies and controllers."""
        return float(sum(r.robot_seconds for r in self.results))

    @property
    def robot_periods(self) -> int:
        """Simulated robot-periods, all studies and controllers."""
        return sum(r.robot_periods for r in self.results)

    @property
    def robot_seconds_per_s(self) -> float:
        """Simulated robot-seconds per wall-clock second."""
        return self.robot_seconds / self.wall_time_s if self.wall_time_s > 0.0 else math.nan

    @property
    def robot_periods_per_cpu_s(self) -> float:
        """The cost model: simulated robot-periods per core-second of the tasks."""
        cpu = self.cpu_time_s
        return self.robot_periods / cpu if cpu > 0.0 else math.nan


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


def default_chunk(n: int, controllers: int, slots: int) -> int:
    """Robots per task by default: about :data:`TASKS_PER_SLOT` tasks per worker thread,
    at least :data:`MIN_CHUNK` robots (or an even share of the threads if that is fewer),
    at most :data:`MAX_COLUMNS` robot×controller columns."""
    slots = max(1, slots)
    most = max(1, MAX_COLUMNS // max(1, controllers))
    least = min(MIN_CHUNK, math.ceil(n / slots))
    return max(1, min(most, max(least, math.ceil(n / (TASKS_PER_SLOT * slots)))))


def chunk_ranges(n: int, chunk: int) -> list[range]:
    """Robot index ranges of ``chunk`` robots each (the last may be shorter)."""
    if chunk <= 0:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    return [range(a, min(n, a + chunk)) for a in range(0, n, chunk)]


def run_chunk(scenario: Scenario, controllers: tuple[str, ...], scales: list[PlantScales],
              seeds: list[int], tuned: dict[str, PIDGains] | None, threads: int | None = 1,
              ) -> tuple[dict[str, dict[str, Array]], float]:
    """One task: every controller on these robots, in one batch (threads: see
    ``batch.simulate``; 1 in a task, whose worker thread is one core); also the CPU time
    it took, s (of this thread when threads = 1, else of the process)."""
    clock = time.thread_time if threads == 1 else time.process_time
    cpu = clock()
    res = simulate(scenario, controllers, len(seeds), scales=scales, seeds=seeds, tuned=tuned,
                   threads=threads)
    return res.metrics, clock() - cpu


class _Reduction:
    """The per-robot metrics of one study, filled chunk by chunk at the robots' indices."""

    def __init__(self, scenario: Scenario, samples: Samples, controllers: tuple[str, ...]):
        self.scenario, self.samples, self.controllers = scenario, samples, controllers
        self.metrics: dict[str, dict[str, Array]] = {}
        self.filled = np.zeros(len(samples.seeds), dtype=bool)
        self.cpu_time_s = 0.0

    def add(self, span: range, metrics: dict[str, dict[str, Array]], cpu_s: float) -> None:
        n = self.filled.size
        for name in self.controllers:
            into = self.metrics.setdefault(name, {})
            for key, values in metrics[name].items():
                if key not in into:
                    into[key] = np.full(n, np.nan)
                into[key][span.start:span.stop] = values
        self.filled[span.start:span.stop] = True
        self.cpu_time_s += cpu_s

    def result(self) -> MonteCarloResult:
        if not self.filled.all():
            raise RuntimeError(f"robots {np.flatnonzero(~self.filled)[:5].tolist()}... "
                               "have no result")
        return MonteCarloResult(self.scenario, self.samples, self.controllers, self.metrics,
                                self.cpu_time_s)


def _peak_rss_mib() -> float:
    """This process's peak resident set size, MiB (Linux: ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _rss_probe() -> Callable[[], float]:
    """:func:`_peak_rss_mib` as a closure, which dask pickles by value: a scheduler
    without this package installed can run it too."""

    def probe() -> float:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    return probe


def _cluster_rss(client: Client) -> dict[str, Any]:
    """Peak RSS of the scheduler and of each worker, MiB (None where it cannot be had)."""
    out: dict[str, Any] = {}
    try:
        out["scheduler"] = client.run_on_scheduler(_rss_probe())
    except Exception:  # a figure of the report, not of the study: never fail it
        out["scheduler"] = None
    try:
        out["workers"] = dict(sorted(client.run(_rss_probe()).items()))
    except Exception:
        out["workers"] = None
    return out


def run_studies(scenarios: Sequence[Scenario], n: int, controllers: Sequence[str], *,
                client: Client | None = None, chunk: int | None = None,
                tuned: dict[str, PIDGains] | None = None, cluster: str = "",
                progress: Callable[[int], None] | None = None) -> StudyRun:
    """Sample n robots of each scenario and run every controller on all of them.

    client: a ``dask.distributed`` client; every chunk of ``chunk`` robots (default
    :func:`default_chunk`) of every scenario is one task, and results are reduced as they
    arrive (into per-robot arrays; nothing else of a task is kept). Without a client the
    chunks (default: all robots of a scenario at once) run one after the other in this
    process. progress is called with the number of robots whose chunk finished. Ctrl-C
    (KeyboardInterrupt) or a failed task cancels the remaining tasks and propagates.
    """
    if not scenarios:
        raise ValueError("no scenario")
    ctrls = tuple(controllers)
    reductions = [_Reduction(sc, sample(sc, n), ctrls) for sc in scenarios]
    slots = 1 if client is None else max(1, sum(client.nthreads().values()))
    if chunk is None:
        chunk = n if client is None else default_chunk(n, len(ctrls), slots)
    spans = chunk_ranges(n, chunk)
    start = time.perf_counter()
    if client is None:
        for red in reductions:
            s = red.samples
            for span in spans:
                metrics, cpu = run_chunk(red.scenario, ctrls, s.scales[span.start:span.stop],
                                         s.seeds[span.start:span.stop], tuned, threads=None)
                red.add(span, metrics, cpu)
                if progress is not None:
                    progress(len(span))
    else:
        _run_on_cluster(client, reductions, spans, tuned, progress)
    wall = time.perf_counter() - start
    rss: dict[str, Any] = {"client": _peak_rss_mib()}
    if client is not None:
        rss.update(_cluster_rss(client))
    return StudyRun([r.result() for r in reductions], cluster or "in-process", slots, chunk,
                    len(spans) * len(reductions), wall, peak_rss_mib=rss)


def _run_on_cluster(client: Client, reductions: list[_Reduction], spans: list[range],
                    tuned: dict[str, PIDGains] | None,
                    progress: Callable[[int], None] | None) -> None:
    """Submit every (study, span) as a task; reduce each result as it completes."""
    from distributed import as_completed

    pending: dict[Any, tuple[_Reduction, range]] = {}
    try:
        for red in reductions:
            s = red.samples
            for span in spans:
                fut = client.submit(run_chunk, red.scenario, red.controllers,
                                    s.scales[span.start:span.stop],
                                    s.seeds[span.start:span.stop], tuned, 1, pure=False)
                pending[fut] = (red, span)
        for fut in as_completed(list(pending), loop=client.loop):
            red, span = pending.pop(fut)
            metrics, cpu = fut.result()
            red.add(span, metrics, cpu)
            del fut
            if progress is not None:
                progress(len(span))
    except BaseException:
        if pending:
            client.cancel(list(pending), force=True)
        raise


def run_montecarlo(scenario: Scenario, n: int, controllers: Sequence[str], *,
                   client: Client | None = None, chunk: int | None = None,
                   tuned: dict[str, PIDGains] | None = None,
                   progress: Callable[[int], None] | None = None) -> MonteCarloResult:
    """One study (:func:`run_studies` of one scenario); its per-robot metrics."""
    return run_studies([scenario], n, controllers, client=client, chunk=chunk, tuned=tuned,
                       progress=progress).results[0]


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
    """The JSON document of ``montecarlo.json`` (infinite statistics as ``None``): only
    what the samples determine — the same bytes on any cluster and with any chunking."""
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
    }


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None


def run_info(run: StudyRun) -> dict[str, object]:
    """The JSON document of ``run.json``: where the run ran and what it cost."""
    return {
        "scenarios": [r.scenario.name for r in run.results],
        "n": run.results[0].n,
        "controllers": list(run.results[0].controllers),
        "cluster": run.cluster,
        "workers": run.workers,
        "chunk": run.chunk,
        "tasks": run.tasks,
        "startup_s": _num(run.startup_s),
        "wall_time_s": run.wall_time_s,
        "cpu_time_s": run.cpu_time_s,
        "robot_seconds": run.robot_seconds,
        "robot_periods": run.robot_periods,
        "robot_seconds_per_s": _num(run.robot_seconds_per_s),
        "robot_periods_per_cpu_s": _num(run.robot_periods_per_cpu_s),
        "peak_rss_mib": run.peak_rss_mib,
    }


def cost_text(run: StudyRun) -> str:
    """One sentence: wall time, workers, throughput, the cost model's figure."""
    return (f"Wall time {run.wall_time_s:.1f} s on {run.workers} worker(s) ({run.cluster}, "
            f"{run.tasks} tasks of ≤ {run.chunk} robots): {run.robot_seconds_per_s:.0f} "
            f"simulated robot-seconds per second; CPU time of the tasks "
            f"{run.cpu_time_s:.1f} s, {run.robot_periods_per_cpu_s:.3g} robot-periods per "
            f"core-second.")


def _fmt(x: object) -> str:
    if x is None:
        return "never"
    assert isinstance(x, float)
    return f"{x:.3g}"


def render_report(summary: dict[str, object], command: str, figures: Sequence[str],
                  cost: str = "") -> str:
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
    lines += ["", cost, ""] if cost else [""]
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


def robot_rows(result: MonteCarloResult) -> Iterator[str]:
    """The lines of ``robots.csv`` (header first): every run — controller, robot index,
    seed, the five scales and every metric."""
    keys = list(next(iter(result.metrics.values())))
    yield ",".join(["controller", "robot", "seed", *SCALE_KEYS, *keys])
    for name in result.controllers:
        m = result.metrics[name]
        for i, (sc, seed) in enumerate(zip(result.samples.scales, result.samples.seeds,
                                           strict=True)):
            row = [name, str(i), str(seed), *(repr(getattr(sc, k)) for k in SCALE_KEYS)]
            row += [repr(float(m[k][i])) for k in keys]
            yield ",".join(row)


def robots_csv(result: MonteCarloResult) -> str:
    """``robots.csv`` as one string (:func:`robot_rows`)."""
    return "\n".join(robot_rows(result)) + "\n"


def _json_text(doc: object) -> str:
    return json.dumps(doc, indent=2, allow_nan=False) + "\n"


def _write_study(result: MonteCarloResult, run: StudyRun, out_dir: pathlib.Path, *,
                 command: str, figures: bool, with_run: bool) -> list[pathlib.Path]:
    """montecarlo.json, robots.csv, the box plots, report.md (and run.json) of one study."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(result)
    written = [atomic_write_text(out_dir / OUTPUT_JSON, _json_text(summary))]
    if with_run:
        written.append(atomic_write_text(out_dir / OUTPUT_RUN, _json_text(run_info(run))))
    with open(out_dir / OUTPUT_ROBOTS, "w", encoding="utf-8") as f:  # staged: not visible
        for line in robot_rows(result):
            f.write(line + "\n")
    written.append(out_dir / OUTPUT_ROBOTS)
    pngs = plot_boxes(result, out_dir) if figures else []
    cost = cost_text(run) if with_run else ""
    written.append(atomic_write_text(out_dir / OUTPUT_REPORT, render_report(
        summary, command, [p.name for p in pngs], cost)))
    return written + pngs


def render_suite_report(run: StudyRun, dirnames: Sequence[str], command: str) -> str:
    """The suite's ``report.md``: one table, a row per scenario and controller, cells
    p50 / p95, each scenario linked to its own report."""
    names = list(run.results[0].controllers)
    r0 = run.results[0]
    lines = [f"# Monte Carlo suite: {len(run.results)} scenarios × {r0.n} robots", "",
             f"`{command}`", "",
             f"{r0.n} robots per scenario (plant scales and seeds sampled from each "
             f"scenario's own seed) × {len(names)} controllers. Each metric cell: "
             "p50 / p95 over all runs (\"never\": includes a run whose speed never "
             "settled or whose error is not finite).", "",
             "| scenario | controller | stable | settled | "
             + " | ".join(SUMMARY_METRICS) + " |",
             "|:---|:---|" + "---:|" * (2 + len(SUMMARY_METRICS))]
    for res, d in zip(run.results, dirnames, strict=True):
        per = summarize(res)["controllers"]
        assert isinstance(per, dict)
        for name in names:
            e = per[name]
            cells = [" / ".join(_fmt(e[key][st]) for st in ("p50", "p95"))
                     for key in SUMMARY_METRICS]
            lines.append(f"| [{res.scenario.name}]({d}/{OUTPUT_REPORT}) | `{name}` | "
                         f"{100.0 * e['stable_share']:.1f} % | "
                         f"{100.0 * e['settled_share']:.1f} % | " + " | ".join(cells) + " |")
    lines += ["", cost_text(run), ""]
    return "\n".join(lines) + "\n"


@contextlib.contextmanager
def staged(out_dir: pathlib.Path) -> Iterator[pathlib.Path]:
    """A staging directory beside ``out_dir`` whose files are moved into ``out_dir`` only
    when the block finishes: an interrupted or failed write leaves ``out_dir`` as it was
    (the staging directory is removed). A new ``out_dir`` is the staging directory renamed
    (one atomic step); into an existing one each file is ``os.replace``d (renames only)."""
    out_dir = out_dir.absolute()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stage = out_dir.parent / f".{out_dir.name}.staging-{os.getpid()}-{secrets.token_hex(4)}"
    stage.mkdir()
    try:
        yield stage
        if not out_dir.exists():
            os.rename(stage, out_dir)
            return
        for src in sorted(q for q in stage.rglob("*") if not q.is_dir()):
            dst = out_dir / src.relative_to(stage)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def write_outputs(run: StudyRun, out_dir: pathlib.Path, *, command: str, figures: bool = True,
                  dirnames: Sequence[str] | None = None) -> list[pathlib.Path]:
    """Write the outputs of ``run`` into out_dir (all of them or, on any failure or
    interrupt, none: :func:`staged`); return the final paths.

    dirnames None (one study): montecarlo.json, run.json, robots.csv, the box plots and
    report.md straight into out_dir. Otherwise (a suite) one directory per study with
    those files (run.json once, at the top), plus out_dir/suite.json (every study's
    statistics, in suite order) and out_dir/report.md (one table).
    """
    out_dir = pathlib.Path(out_dir)
    with staged(out_dir) as stage:
        if dirnames is None:
            if len(run.results) != 1:
                raise ValueError("several studies need dirnames")
            written = _write_study(run.results[0], run, stage, command=command,
                                   figures=figures, with_run=True)
        else:
            if len(dirnames) != len(run.results) or len(set(dirnames)) != len(dirnames):
                raise ValueError("need one distinct directory name per study")
            written = []
            for res, d in zip(run.results, dirnames, strict=True):
                written += _write_study(res, run, stage / d, command=command,
                                        figures=figures, with_run=False)
            doc = {"n": run.results[0].n, "controllers": list(run.results[0].controllers),
                   "scenarios": {d: summarize(r) for r, d in
                                 zip(run.results, dirnames, strict=True)}}
            written += [atomic_write_text(stage / OUTPUT_SUITE, _json_text(doc)),
                        atomic_write_text(stage / OUTPUT_RUN, _json_text(run_info(run))),
                        atomic_write_text(stage / OUTPUT_REPORT,
                                          render_suite_report(run, dirnames, command))]
    return [out_dir / q.relative_to(stage) for q in written]
