"""Comparison figures of one scenario, like the paper's Fig. 6/7 (PNG, matplotlib Agg).

:func:`plot_comparison` writes, for scenario ``NAME``:

* ``NAME_speed.png`` — walking speed vs time, one line per controller, reference dashed;
* ``NAME_x_error.png``, ``NAME_y_error.png`` — inertial X / Y position error, mm;
* ``NAME_heading_error.png`` — heading error, rad;
* ``NAME_path.png`` — the path in the X-Y plane (reference and each controller), equal axes;
* ``NAME_comparison.png`` — all of the above plus the left valve command in one 2×3 grid.

Figures are built with :class:`matplotlib.figure.Figure` and the Agg canvas directly (no
pyplot, no global state, no display needed). Traces are decimated (every
:data:`DECIMATE`-th sample) for plotting. Files are written atomically.
"""

from __future__ import annotations

import io
import os
import pathlib
from collections.abc import Callable, Mapping

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from wecs_experiments.report import atomic_write_bytes
from wecs_experiments.trace import Array, Trace
from wecs_service.control.walking import CONTROLLERS

#: One colour per controller, the same in every figure.
COLORS: dict[str, str] = {
    "pid": "#d62728",  # red
    "pid-tuned": "#ff7f0e",  # orange
    "smc": "#1f77b4",  # blue
    "smc-so": "#2ca02c",  # green
}
#: Colour of controllers not in :data:`COLORS`.
OTHER_COLOR = "#9467bd"
REFERENCE_STYLE: dict[str, object] = {"color": "black", "linestyle": "--", "linewidth": 1.2}
LABELS = {"pid": "PID", "pid-tuned": "PID (tuned)", "smc": "SMC", "smc-so": "SMC-SO"}
#: Plot every DECIMATE-th sample (10 → 100 Hz from the 1 kHz traces).
DECIMATE = 10
DPI = 110
SINGLE_SIZE_IN = (6.4, 4.0)
GRID_SIZE_IN = (15.0, 8.4)

PlotFn = Callable[[Axes, Mapping[str, Trace]], None]


def _color(name: str) -> str:
    return COLORS.get(name, OTHER_COLOR)


def _label(name: str) -> str:
    return LABELS.get(name, name)


def _ordered(traces: Mapping[str, Trace]) -> list[str]:
    return [c for c in CONTROLLERS if c in traces] + [c for c in traces if c not in CONTROLLERS]


def _d(values: Array) -> Array:
    """Decimated copy with non-finite values as NaN (drawn as gaps)."""
    v = np.asarray(values[::DECIMATE], dtype=float)
    return np.where(np.isfinite(v), v, np.nan)


def _first(traces: Mapping[str, Trace]) -> Trace:
    return traces[_ordered(traces)[0]]


def _plot_speed(ax: Axes, traces: Mapping[str, Trace]) -> None:
    ref = _first(traces)
    for name in _ordered(traces):
        tr = traces[name]
        ax.plot(_d(tr.t), _d(tr.speed), color=_color(name), label=_label(name), linewidth=1.2)
    ax.plot(_d(ref.t), _d(ref.speed_ref), label="reference", **REFERENCE_STYLE)  # type: ignore[arg-type]
    ax.set(title="Walking speed", xlabel="time t (s)", ylabel="speed v (m/s)")


def _error_plot(field: str, ref_field: str, scale: float, title: str, ylabel: str) -> PlotFn:
    def plot(ax: Axes, traces: Mapping[str, Trace]) -> None:
        for name in _ordered(traces):
            tr = traces[name]
            err = (getattr(tr, field) - getattr(tr, ref_field)) * scale
            ax.plot(_d(tr.t), _d(err), color=_color(name), label=_label(name), linewidth=1.0)
        ax.axhline(0.0, color="black", linewidth=0.6, alpha=0.5)
        ax.set(title=title, xlabel="time t (s)", ylabel=ylabel)

    return plot


def _plot_path(ax: Axes, traces: Mapping[str, Trace]) -> None:
    ref = _first(traces)
    for name in _ordered(traces):
        tr = traces[name]
        ax.plot(_d(tr.x), _d(tr.y), color=_color(name), label=_label(name), linewidth=1.2)
    ax.plot(_d(ref.x_ref), _d(ref.y_ref), label="reference", **REFERENCE_STYLE)  # type: ignore[arg-type]
    ax.set_aspect("equal", adjustable="datalim")
    ax.set(title="Path in the X-Y plane", xlabel="X (m)", ylabel="Y (m)")


def _plot_valve(ax: Axes, traces: Mapping[str, Trace]) -> None:
    for name in _ordered(traces):
        tr = traces[name]
        ax.plot(_d(tr.t), _d(tr.u_left), color=_color(name), label=_label(name), linewidth=0.8)
    ax.set(title="Left valve command", xlabel="time t (s)", ylabel="command u (V)")


#: (file suffix, plot function) of the single figures, in the order of the grid.
PANELS: tuple[tuple[str, PlotFn], ...] = (
    ("speed", _plot_speed),
    ("x_error", _error_plot("x", "x_ref", 1e3, "X position error", "X − X_ref (mm)")),
    ("y_error", _error_plot("y", "y_ref", 1e3, "Y position error", "Y − Y_ref (mm)")),
    ("heading_error", _error_plot("heading", "heading_ref", 1.0, "Heading error",
                                  "φ − φ_ref (rad)")),
    ("path", _plot_path),
)
#: The extra panel that fills the 2×3 grid (not written as a single figure).
EXTRA_PANEL: PlotFn = _plot_valve


def _save(fig: Figure, path: pathlib.Path) -> pathlib.Path:
    """Render ``fig`` to PNG in memory, then write it atomically."""
    buf = io.BytesIO()
    FigureCanvasAgg(fig).print_png(buf)
    return atomic_write_bytes(path, buf.getvalue())


def plot_comparison(traces: Mapping[str, Trace], scenario_name: str,
                    out_dir: str | os.PathLike[str]) -> list[pathlib.Path]:
    """Write the comparison PNGs of one scenario into ``out_dir`` (which must exist).

    ``traces`` maps controller name → trace (all of the same scenario; the reference is
    taken from the first in the order pid, pid-tuned, smc, smc-so). ``scenario_name`` is
    the file-name prefix. Returns the paths written: the single figures in the order
    speed, x_error, y_error, heading_error, path, then ``NAME_comparison.png``. Raises
    ``ValueError`` if ``traces`` is empty.
    """
    if not traces:
        raise ValueError("no traces to plot")
    out = pathlib.Path(out_dir)
    written: list[pathlib.Path] = []
    for suffix, plot in PANELS:
        fig = Figure(figsize=SINGLE_SIZE_IN, dpi=DPI, layout="constrained")
        ax = fig.add_subplot()
        plot(ax, traces)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small")
        ax.set_title(f"{ax.get_title()} — scenario {scenario_name}")
        written.append(_save(fig, out / f"{scenario_name}_{suffix}.png"))

    fig = Figure(figsize=GRID_SIZE_IN, dpi=DPI, layout="constrained")
    axes = fig.subplots(2, 3)
    for ax, (_, plot) in zip(axes.flat, [*PANELS, ("valve", EXTRA_PANEL)], strict=True):
        plot(ax, traces)
        ax.grid(True, alpha=0.3)
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels))
    fig.suptitle(f"WECS walking control — scenario {scenario_name}: "
                 + ", ".join(_label(n) for n in _ordered(traces)))
    written.append(_save(fig, out / f"{scenario_name}_comparison.png"))
    return written
