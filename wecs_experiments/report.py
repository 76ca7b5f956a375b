"""Results file and Markdown report of one experiment (the paper's comparison table).

* :func:`write_results` writes ``results.json``: ``{"scenario", "duration_s", "seed",
  "controllers": {NAME: {metric: value}}}`` with the metrics of
  :func:`wecs_experiments.metrics.compute_metrics`. **NaN (and ±inf) are written as JSON
  ``null``**, since NaN is not valid JSON: a ``settling_time_s`` of ``null`` means the speed
  never settled within the run; a readback treats ``null`` as "not available".
* :func:`render_report` renders ``report.md``: our table, the paper's own figures beside
  ours (:data:`PAPER_FIGURES`) and the improvement of SMC-SO over each baseline in %.
* :func:`render_index` renders the summary ``report.md`` of a multi-scenario run.
* :func:`atomic_write_text` / :func:`atomic_write_bytes`: every output is written to a
  temporary file in the target directory and moved into place with ``os.replace``, so no
  half-written file ever exists under the final name.

This module only builds strings and writes files; the terminal output is the CLI's.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from wecs_service.control.walking import CONTROLLERS
from wecs_service.scenario import Scenario

MetricValue = float | bool
Metrics = Mapping[str, MetricValue]

#: Keys every controller entry of ``results.json`` carries first, in this order (the other
#: metric keys follow in the order ``compute_metrics`` returns them).
RESULT_KEYS = (
    "settling_time_s",
    "mae_x_mm",
    "mae_y_mm",
    "mae_heading_rad",
    "mae_longitudinal_mm",
    "mae_lateral_mm",
    "max_lateral_mm",
    "rmse_speed_radps",
    "control_tv_per_s",
    "stable",
)

#: The four metrics the paper reports (mean absolute errors and the settling time).
PAPER_METRICS = ("settling_time_s", "mae_x_mm", "mae_y_mm", "mae_heading_rad")
#: Short names of :data:`PAPER_METRICS` for table headers and the "within" line.
PAPER_METRIC_LABELS = {
    "settling_time_s": "settling",
    "mae_x_mm": "X",
    "mae_y_mm": "Y",
    "mae_heading_rad": "heading",
}
#: The controller with the observer, and the baselines it is compared against.
SMC_SO = "smc-so"
BASELINES = ("pid", "pid-tuned", "smc")
#: The paper's names of the controllers it reports.
PAPER_NAMES = {"pid": "PID", "smc": "SMC", "smc-so": "SMC-SO"}

#: Columns of the main table: (metric key, header, unit).
TABLE_COLUMNS = (
    ("settling_time_s", "settling", "s"),
    ("mae_x_mm", "MAE X", "mm"),
    ("mae_y_mm", "MAE Y", "mm"),
    ("mae_heading_rad", "MAE heading", "rad"),
    ("mae_longitudinal_mm", "MAE along-track", "mm"),
    ("mae_lateral_mm", "MAE cross-track", "mm"),
    ("max_lateral_mm", "max cross-track", "mm"),
    ("rmse_speed_radps", "RMSE motor speed", "rad/s"),
    ("control_tv_per_s", "control TV", "V/s"),
    ("mae_path_distance_mm", "MAE path distance", "mm"),
    ("max_path_distance_mm", "max path distance", "mm"),
    ("path_completed", "path completed", ""),
    ("completion_lag_s", "completion lag", "s"),
    ("speed_limited_share", "speed limited", "share"),
    ("stable", "stable", ""),
)

#: Columns of the suite table (``wecs-experiment --suite``): (metric key, header, unit).
SUITE_COLUMNS = (
    ("mae_path_distance_mm", "MAE path", "mm"),
    ("max_path_distance_mm", "max path", "mm"),
    ("path_completed", "completed", ""),
    ("completion_lag_s", "lag", "s"),
    ("speed_limited_share", "limited", "share"),
    ("mae_heading_rad", "MAE heading", "rad"),
    ("control_tv_per_s", "TV", "V/s"),
    ("stable", "stable", ""),
)


@dataclass(frozen=True)
class PaperFigure:
    """One of the paper's tests: the figure, what it is, and its numbers per controller
    (keys of :data:`PAPER_METRICS`: settling time s, mean absolute X mm, Y mm, heading rad)."""

    figure: str
    test: str
    rows: Mapping[str, Mapping[str, float]]


def _paper_rows(**rows: tuple[float, float, float, float]) -> dict[str, dict[str, float]]:
    """``pid=(settling, X, Y, heading), ...`` -> {controller: {metric: value}}."""
    names = {"pid": "pid", "smc": "smc", "smc_so": "smc-so"}
    return {names[c]: dict(zip(PAPER_METRICS, v, strict=True)) for c, v in rows.items()}


#: The paper's own figures (DESIGN.md §6), keyed by our scenario name, then by ``"sim"``
#: (the simulation, Fig. 6/7) or ``"exp"`` (the field experiment, Fig. 9/10).
PAPER_FIGURES: dict[str, dict[str, PaperFigure]] = {
    "step": {
        "sim": PaperFigure("Fig. 6", "simulation, straight walking with a speed step", _paper_rows(
            pid=(2.07, 12.66, 42.83, 0.26),
            smc=(0.87, 8.84, 26.39, 0.17),
            smc_so=(0.58, 7.86, 17.88, 0.11),
        )),
        "exp": PaperFigure("Fig. 9", "experiment, straight walking", _paper_rows(
            pid=(2.11, 16.37, 26.91, 0.29),
            smc=(1.07, 12.14, 15.95, 0.18),
            smc_so=(0.93, 10.23, 11.59, 0.14),
        )),
    },
    "curve": {
        "sim": PaperFigure("Fig. 7", "simulation, curved walking", _paper_rows(
            pid=(0.58, 18.36, 45.94, 0.24),
            smc=(0.41, 11.65, 26.66, 0.17),
            smc_so=(0.32, 10.08, 19.16, 0.13),
        )),
        "exp": PaperFigure("Fig. 10", "experiment, curved walking", _paper_rows(
            pid=(0.77, 27.31, 46.42, 0.36),
            smc=(0.54, 16.27, 28.97, 0.21),
            smc_so=(0.48, 14.59, 22.34, 0.19),
        )),
    },
}


# ---------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> pathlib.Path:
    """Write ``data`` to ``path`` atomically: a temporary file in the same directory, then
    ``os.replace``. The directory must exist. Returns the path."""
    target = pathlib.Path(path)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # mode honours umask
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return target


def atomic_write_text(path: str | os.PathLike[str], text: str) -> pathlib.Path:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _json_value(value: object) -> object:
    """A metric value as JSON: bools stay bools, numbers become floats/ints, NaN/inf None."""
    if isinstance(value, bool):
        return value
    if hasattr(value, "item"):  # numpy scalar
        value = value.item()
    if isinstance(value, bool | int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    raise TypeError(f"metric value of unsupported type {type(value).__name__}")


def _ordered_controllers(names: Sequence[str] | Mapping[str, object]) -> list[str]:
    """Controllers in the paper's order (pid, pid-tuned, smc, smc-so), unknown ones last."""
    known = [c for c in CONTROLLERS if c in names]
    return known + [c for c in names if c not in CONTROLLERS]


def results_dict(scenario: Scenario | str, duration_s: float, seed: int,
                 metrics_by_controller: Mapping[str, Metrics]) -> dict[str, object]:
    """The content of ``results.json`` (see :func:`write_results`) as a JSON-able dict."""
    controllers: dict[str, dict[str, object]] = {}
    for name in _ordered_controllers(metrics_by_controller):
        metrics = metrics_by_controller[name]
        missing = [k for k in RESULT_KEYS if k not in metrics]
        if missing:
            raise KeyError(f"metrics of {name!r} lack {', '.join(missing)}")
        keys = list(RESULT_KEYS) + [k for k in metrics if k not in RESULT_KEYS]
        entry = {k: _json_value(metrics[k]) for k in keys}
        entry["stable"] = bool(metrics["stable"])
        controllers[name] = entry
    return {
        "scenario": scenario.name if isinstance(scenario, Scenario) else str(scenario),
        "duration_s": float(duration_s),
        "seed": int(seed),
        "controllers": controllers,
    }


def write_results(path: str | os.PathLike[str], scenario: Scenario | str, duration_s: float,
                  seed: int, metrics_by_controller: Mapping[str, Metrics]) -> pathlib.Path:
    """Write ``results.json`` atomically and return its path.

    Layout: ``{"scenario": str, "duration_s": float, "seed": int, "controllers": {NAME:
    {"settling_time_s", "mae_x_mm", "mae_y_mm", "mae_heading_rad", "mae_longitudinal_mm",
    "mae_lateral_mm", "max_lateral_mm", "rmse_speed_radps", "control_tv_per_s", "stable":
    bool, ...the other metric keys}}}``, controllers in the order pid, pid-tuned, smc,
    smc-so. NaN and ±inf are written as ``null`` (strict JSON). ``scenario`` is a
    :class:`Scenario` or its name; ``duration_s`` and ``seed`` are the values of the run.
    """
    data = results_dict(scenario, duration_s, seed, metrics_by_controller)
    text = json.dumps(data, indent=2, allow_nan=False) + "\n"
    return atomic_write_text(path, text)


# ---------------------------------------------------------------------------------------
# Numbers and tables
# ---------------------------------------------------------------------------------------


def _finite(value: object) -> float | None:
    """``value`` as a finite float, or None (NaN, inf, None, bool, non-number)."""
    if value is None or isinstance(value, bool):
        return None
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def format_number(value: object) -> str:
    """A metric for a table: ``n/a`` if not finite; 1 decimal from 100, 2 from 1, else 3
    significant digits (heading errors are often ~1e-4 rad)."""
    if isinstance(value, bool):
        return "yes" if value else "no"
    v = _finite(value)
    if v is None:
        return "n/a"
    if abs(v) >= 100.0:
        return f"{v:.1f}"
    if abs(v) >= 1.0 or v == 0.0:
        return f"{v:.2f}"
    return f"{v:.3g}"


def improvement_pct(baseline: object, ours: object) -> float | None:
    """``100·(baseline − ours)/baseline``, % (positive = ours better); None when either value
    is missing/not finite or the baseline is 0."""
    b, o = _finite(baseline), _finite(ours)
    if b is None or o is None or b == 0.0:
        return None
    return 100.0 * (b - o) / b


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{value:+.1f} %"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """Markdown table lines (first column left-aligned, the others right-aligned)."""
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def metrics_table(metrics_by_controller: Mapping[str, Metrics]) -> list[str]:
    """The main table (rows = controllers in the paper's order) as Markdown lines."""
    header = ["controller"] + [f"{h} {u}".strip() for _, h, u in TABLE_COLUMNS]
    rows = [[f"`{name}`"] + [format_number(metrics_by_controller[name].get(k))
                             for k, _, _ in TABLE_COLUMNS]
            for name in _ordered_controllers(metrics_by_controller)]
    return _table(header, rows)


def text_table(metrics_by_controller: Mapping[str, Metrics]) -> str:
    """A plain-text table of the key metrics for the terminal (no trailing newline)."""
    cols = [("settling_time_s", "settling s"), ("mae_x_mm", "|X| mm"), ("mae_y_mm", "|Y| mm"),
            ("mae_heading_rad", "|heading| rad"), ("mae_path_distance_mm", "|path| mm"),
            ("max_path_distance_mm", "max path mm"), ("speed_limited_share", "limited"),
            ("control_tv_per_s", "TV V/s"), ("stable", "stable")]
    rows = [["controller"] + [h for _, h in cols]]
    rows += [[name] + [format_number(metrics_by_controller[name].get(k)) for k, _ in cols]
             for name in _ordered_controllers(metrics_by_controller)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join(
        "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                  for i, (c, w) in enumerate(zip(r, widths, strict=True)))
        for r in rows
    )


def _within_line(ours: Metrics | None, paper: PaperFigure) -> str:
    """``SMC-SO within the paper's simulation figures: settling yes, X no, ...`` — "yes" when
    our SMC-SO value is at or below the paper's SMC-SO value."""
    prefix = f"SMC-SO within the paper's simulation figures ({paper.figure}): "
    if ours is None:
        return prefix + "n/a (smc-so was not run)"
    parts = []
    for key in PAPER_METRICS:
        v = _finite(ours.get(key))
        ok = v is not None and v <= paper.rows[SMC_SO][key]
        parts.append(f"{PAPER_METRIC_LABELS[key]} {'yes' if ok else 'no'}")
    return prefix + ", ".join(parts)


def _paper_side_by_side(metrics_by_controller: Mapping[str, Metrics],
                        paper: PaperFigure) -> list[str]:
    """Our four paper metrics with the paper's value beside each."""
    header = ["controller"]
    for key in PAPER_METRICS:
        unit = key.rsplit("_", 1)[-1]
        header += [f"{PAPER_METRIC_LABELS[key]} {unit} (ours)", "(paper)"]
    names = _ordered_controllers(list(metrics_by_controller) + [
        c for c in paper.rows if c not in metrics_by_controller])
    rows = []
    for name in names:
        ours = metrics_by_controller.get(name)
        theirs = paper.rows.get(name)
        row = [f"`{name}`"]
        for key in PAPER_METRICS:
            row.append("—" if ours is None else format_number(ours.get(key)))
            row.append("—" if theirs is None else format_number(theirs[key]))
        rows.append(row)
    return _table(header, rows)


def _paper_table(paper: PaperFigure) -> list[str]:
    header = ["controller (paper)"] + [
        f"{PAPER_METRIC_LABELS[k]} {k.rsplit('_', 1)[-1]}" for k in PAPER_METRICS]
    rows = [[PAPER_NAMES[c]] + [format_number(paper.rows[c][k]) for k in PAPER_METRICS]
            for c in _ordered_controllers(paper.rows)]
    return _table(header, rows)


def _improvements(metrics_by_controller: Mapping[str, Metrics],
                  paper: PaperFigure | None) -> list[str]:
    """Improvement of SMC-SO over each baseline (ours, then the paper's), %."""
    ours = metrics_by_controller.get(SMC_SO)
    header = ["SMC-SO vs"] + [PAPER_METRIC_LABELS[k] for k in PAPER_METRICS]
    rows = []
    for base in BASELINES:
        if base not in metrics_by_controller:
            continue
        b = metrics_by_controller[base]
        rows.append([f"`{base}` (ours)"] + [
            _pct(None if ours is None else improvement_pct(b.get(k), ours.get(k)))
            for k in PAPER_METRICS])
    if paper is not None:
        so = paper.rows[SMC_SO]
        for base in ("pid", "smc"):
            rows.append([f"{PAPER_NAMES[base]} (paper, {paper.figure})"] + [
                _pct(improvement_pct(paper.rows[base][k], so[k])) for k in PAPER_METRICS])
    return _table(header, rows)


METRIC_DEFINITIONS = (
    "Metric definitions (in code: `wecs_experiments/metrics.py`). All errors are taken "
    "against the time-parameterised reference from the speed step to the end of the run.",
    "",
    "- **settling**: time from the speed step until the walking speed, averaged over a "
    "trailing 100 ms window, stays within ±5 % of its reference for the rest of the run, s "
    "(the paper does not define it; `n/a`: never settled within the run).",
    "- **MAE X / Y**: mean absolute error of the inertial X / Y position, mm (the paper's "
    "figures); **MAE heading**: of the heading, rad.",
    "- **along-track / cross-track**: the position error resolved along and across the "
    "reference heading, mm (cross-track + = left of the path); **max** = largest magnitude.",
    "- **RMSE motor speed**: RMS of ω − ω_ref over both motors, rad/s.",
    "- **control TV**: chattering, total variation Σ|Δu| of the valve commands per second "
    "and per valve, V/s.",
    "- **stable**: every signal finite, cross-track error < 0.5 m, heading error < 0.3 rad "
    "and motor speeds < 20 rad/s throughout.",
    "- **improvement**: 100·(baseline − SMC-SO)/baseline, % (positive = SMC-SO better; "
    "`n/a` when the baseline is 0 or not available).",
    "- In `results.json`, a value that is not a finite number (NaN) is written as `null`.",
)


def render_report(scenario: Scenario | str, duration_s: float, seed: int,
                  metrics_by_controller: Mapping[str, Metrics], *, command: str,
                  figures: Sequence[str] = ()) -> str:
    """The Markdown report of one scenario (``report.md``).

    ``scenario`` is the :class:`Scenario` run (or its name), ``duration_s``/``seed`` the
    values used, ``command`` the command line that produced the run, ``figures`` the file
    names of the PNGs beside the report (the first ``*_comparison.png`` is embedded). The
    paper's simulation figures are shown beside ours when the scenario is named ``step``
    or ``curve`` (:data:`PAPER_FIGURES`), with its experiment rows for reference.
    """
    name = scenario.name if isinstance(scenario, Scenario) else str(scenario)
    paper = PAPER_FIGURES.get(name)
    sim = paper["sim"] if paper else None
    lines = [f"# WECS walking experiment — scenario `{name}`", ""]
    lines += [f"Produced by: `{command}`", ""]
    desc = f"Simulated {duration_s:g} s, seed {seed}"
    if isinstance(scenario, Scenario):
        ref = scenario.reference
        desc += (f"; reference `{ref.kind}` at {ref.speed_mps:g} m/s, speed step at "
                 f"{ref.start_time_s:g} s")
    lines += [desc + "; controllers: "
              + ", ".join(f"`{c}`" for c in _ordered_controllers(metrics_by_controller)) + ".",
              ""]
    lines += ["## Results", ""] + metrics_table(metrics_by_controller) + [""]
    unstable = [c for c in _ordered_controllers(metrics_by_controller)
                if not metrics_by_controller[c].get("stable", False)]
    if unstable:
        lines += ["Not stable (see the definition below): "
                  + ", ".join(f"`{c}`" for c in unstable) + ".", ""]
    if sim is not None and paper is not None:
        lines += [f"## Beside the paper ({sim.figure}, {sim.test})", ""]
        lines += _paper_side_by_side(metrics_by_controller, sim) + [""]
        lines += [_within_line(metrics_by_controller.get(SMC_SO), sim), ""]
        exp = paper["exp"]
        lines += [f"The paper's field experiment ({exp.figure}, {exp.test}), for reference:",
                  ""] + _paper_table(exp) + [""]
    lines += ["## Improvement of SMC-SO over the baselines", ""]
    lines += _improvements(metrics_by_controller, sim) + [""]
    if figures:
        lines += ["## Figures", ""]
        combined = [f for f in figures if f.endswith("_comparison.png")]
        if combined:
            lines += [f"![{name}: comparison of the controllers]({combined[0]})", ""]
        lines += [f"- [{f}]({f})" for f in figures if f not in combined[:1]] + [""]
    lines += ["## Definitions", ""] + list(METRIC_DEFINITIONS) + [""]
    return "\n".join(lines)


@dataclass(frozen=True)
class IndexEntry:
    """One scenario of a multi-scenario run, for :func:`render_index`."""

    name: str
    directory: str  #: relative to the index, e.g. ``"step"``
    duration_s: float
    seed: int
    metrics_by_controller: Mapping[str, Metrics]
    figure: str | None = None  #: the comparison PNG, relative to ``directory``


def render_index(entries: Sequence[IndexEntry], *, command: str) -> str:
    """The summary ``report.md`` of a multi-scenario run: a link to each scenario's report
    with its results table and comparison figure."""
    lines = ["# WECS walking experiments — summary", "", f"Produced by: `{command}`", ""]
    lines += [f"- [{e.name}]({e.directory}/report.md) — {e.duration_s:g} s, seed {e.seed}"
              for e in entries] + [""]
    for e in entries:
        lines += [f"## [{e.name}]({e.directory}/report.md)", ""]
        lines += metrics_table(e.metrics_by_controller) + [""]
        if e.figure:
            lines += [f"![{e.name}: comparison]({e.directory}/{e.figure})", ""]
    lines += ["Metric definitions: see each scenario's report and "
              "`wecs_experiments/metrics.py`; results per scenario in "
              "`<scenario>/results.json`.", ""]
    return "\n".join(lines)


def suite_table(results: Mapping[str, Mapping[str, Metrics]]) -> list[str]:
    """The suite table (one row per scenario × controller) as Markdown lines;
    ``results``: {scenario: {controller: metrics}}."""
    header = ["scenario", "controller"] + [f"{h} {u}".strip() for _, h, u in SUITE_COLUMNS]
    rows = []
    for scenario, per in results.items():
        for name in _ordered_controllers(per):
            rows.append([scenario, f"`{name}`"] + [format_number(per[name].get(k))
                                                   for k, _, _ in SUITE_COLUMNS])
    return _table(header, rows)


def render_suite(results: Mapping[str, Mapping[str, Metrics]], *, command: str) -> str:
    """``suite.md``: the suite table with the command that produced it."""
    lines = ["# Roadway suite", "", f"Command: `{command}`", "",
             "Path distance: the true position's distance to the closest point of the path "
             "(docs/guidance.md); limited: the share of the run the supervisor held the "
             "speed down; lag: arrival minus the reference's schedule.", ""]
    lines += suite_table(results)
    return "\n".join(lines) + "\n"


def suite_dict(results: Mapping[str, Mapping[str, Metrics]]) -> dict[str, object]:
    """``suite.json``: {"scenarios": {scenario: {controller: {metric: value}}}} (NaN as
    null)."""
    return {"scenarios": {sc: {name: {k: _json_value(v) for k, v in per[name].items()}
                               for name in _ordered_controllers(per)}
                          for sc, per in results.items()}}
