"""What a page shows of one robot, computed once per GUI tick: :class:`RobotView`.

:func:`build_view` copies what it needs from a :class:`~dashboard.model.RobotModel`
(call it under the fleet lock), then the plot series and HTML snippets are ready for
every client showing that robot. Plots cover the last ``window_s`` seconds and are
decimated (min/max per bucket) to at most ``max_points`` points.

HTML elements carry ids for tests and scripts: ``wecs-state``, ``wecs-pose-x``,
``wecs-pose-y``, ``wecs-pose-heading``, ``wecs-samples-state``, ``wecs-samples-truth``,
``wecs-loop-rate``, ``wecs-banner``.
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from dashboard.buffers import FloatArray, decimate
from dashboard.model import RobotModel
from wecs_experiments.metrics import track_errors
from wecs_service.control.guidance import LIMITED_BELOW

NO_ROBOT: Final = "(waiting for robots)"
STATE_COLOURS: Final = {"RUNNING": "#2f9e44", "READY": "#1c7ed6", "FAULT": "#e03131",
                        "ESTOP": "#e03131"}
"""Badge colour per service state (others grey)."""
WINDOW_S: Final = 30.0
"""Rolling plot window, s."""
MAX_POINTS: Final = 600
"""Points per plot at most, after decimation."""


@dataclass(frozen=True)
class PlotSpec:
    """One uPlot chart: key, title, series (first = x) and optional scales/axes."""

    key: str
    title: str
    series: tuple[dict[str, Any], ...]
    scales: dict[str, Any] | None = field(default_factory=lambda: {"x": {"time": False}})
    axes: tuple[dict[str, Any], ...] | None = None


def _s(label: str, colour: str, dash: bool = False, scale: str = "y") -> dict[str, Any]:
    out: dict[str, Any] = {"label": label, "stroke": colour, "width": 1.5, "scale": scale}
    if dash:
        out["dash"] = [6, 4]
    return out


_X: Final = {"label": "t, s"}
PLOTS: Final = (
    PlotSpec("speeds", "Motor speed vs reference, rad/s",
             (_X, _s("ω left", "#1c7ed6"), _s("ω_ref left", "#1c7ed6", True),
              _s("ω right", "#e8590c"), _s("ω_ref right", "#e8590c", True))),
    PlotSpec("heading", "Heading vs reference, rad",
             (_X, _s("φ", "#2f9e44"), _s("φ_ref", "#2f9e44", True))),
    PlotSpec("errors", "Tracking error (sim truth), mm",
             (_X, _s("along-track e_s", "#7048e8"), _s("cross-track e_d", "#d6336c"))),
    PlotSpec("valves", "Valve commands u",
             (_X, _s("u left", "#1c7ed6"), _s("u right", "#e8590c"))),
    PlotSpec("observer", "Observer F̂ (left axis) vs true disturbance (right axis)",
             (_X, _s("F̂ left", "#1c7ed6"), _s("F̂ right", "#e8590c"),
              _s("dist. left", "#1c7ed6", True, "d"), _s("dist. right", "#e8590c", True, "d")),
             scales={"x": {"time": False}, "y": {"auto": True}, "d": {"auto": True}},
             axes=({}, {"scale": "y"}, {"scale": "d", "side": 1, "grid": {"show": False}})),
)
"""The live plots, in page order."""


@dataclass
class RobotView:
    """Everything a page shows of one robot at one tick."""

    robot_id: str
    state: str
    stale: bool
    age_s: float
    pose: tuple[float, float, float] | None
    state_html: str
    pose_html: str
    metrics_html: str
    samples_html: str
    events_md: str
    plot_version: tuple[int, int]
    controller: str = ""
    scenario: str = ""
    plots: dict[str, tuple[FloatArray, ...]] = field(default_factory=dict)
    """Chart data per plot key: x then one array per series (after :meth:`finish`)."""
    tables: dict[str, FloatArray] = field(default_factory=dict, repr=False)
    """The raw windows (rows: t, series...) copied under the lock, before decimation."""
    t_end: float = 0.0
    window_s: float = WINDOW_S

    def finish(self, max_points: int = MAX_POINTS) -> RobotView:
        """Decimate :attr:`tables` into :attr:`plots` (outside the fleet lock)."""
        for key, table in self.tables.items():
            table = decimate(_hold_gaps(table[np.isfinite(table[:, 0])]), max_points)
            if table.shape[0] < 2 or not table[-1, 0] > table[0, 0]:
                table = placeholder(table.shape[1], self.t_end, self.window_s)
            self.plots[key] = tuple(np.ascontiguousarray(table[:, i])
                                    for i in range(table.shape[1]))
        self.tables = {}
        return self


def banner_html(text: str) -> str:
    """A red warning banner with ``text`` (empty ``text``: no banner)."""
    if not text:
        return ""
    return ('<div id="wecs-banner" style="background:#e03131;color:white;font-weight:700;'
            'padding:8px 10px;margin:0 0.6em 0.5em;border-radius:6px">&#9888; '
            f"{html.escape(text)}</div>")


def _fmt(value: Any, digits: int = 1) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not math.isfinite(value):
            return "–"
        return f"{value:.{digits}f}" if isinstance(value, float) else str(value)
    return "–" if value is None else html.escape(str(value))


def _state_html(robot: RobotModel, stale: bool) -> str:
    status = robot.status
    state = str(status.get("state", "UNKNOWN"))
    colour = "#868e96" if stale else STATE_COLOURS.get(state, "#868e96")
    faults = status.get("faults") or []
    fault_text = ", ".join(html.escape(str(f)) for f in faults) if faults else "none"
    return (f'<div style="padding:0 0.6em 0.4em"><span id="wecs-state" '
            f'style="background:{colour};color:white;font-weight:800;padding:4px 12px;'
            f'border-radius:6px;font-size:1.15em">{html.escape(state)}</span>'
            f'<span style="margin-left:0.8em;font-size:0.85em">faults: '
            f'<span id="wecs-faults">{fault_text}</span></span>'
            f'{_limit_html(robot, stale)}</div>')


def _limit_html(robot: RobotModel, stale: bool) -> str:
    """``speed limited (valve)`` while the latest sample's speed scale says the supervisor
    holds the walking speed down (docs/guidance.md); nothing otherwise."""
    last = robot.state.last()
    if last is None or stale:
        return ""
    scale = float(robot.state.column(last[None, :], "speed_scale")[0])
    if not (math.isfinite(scale) and scale < LIMITED_BELOW):
        return ""
    return (f'<span id="wecs-speed-limited" style="margin-left:0.8em;background:#f08c00;'
            f'color:white;font-weight:700;padding:2px 8px;border-radius:6px;font-size:0.85em"'
            f'>speed limited (valve) ×{scale:.2f}</span>')


def _pose_html(pose: tuple[float, float, float, str] | None) -> str:
    if pose is None:
        return '<div style="padding:0 0.8em;font-size:0.9em">pose: –</div>'
    x, y, h, source = pose
    return (f'<div style="padding:0 0.8em 0.4em;font-size:0.9em;font-family:monospace">'
            f'X = <span id="wecs-pose-x">{x:.3f}</span> m &nbsp; '
            f'Y = <span id="wecs-pose-y">{y:.3f}</span> m &nbsp; '
            f'φ = <span id="wecs-pose-heading">{h:.3f}</span> rad '
            f'<span style="color:#868e96">({source})</span></div>')


def _metrics_html(robot: RobotModel) -> str:
    s, m = robot.status, robot.metrics
    frames = s.get("frames") or {}
    invalid = sum(int(v.get("invalid", 0)) for v in frames.values() if isinstance(v, dict))
    rows = [
        ("Controller", _fmt(s.get("controller")), "controller"),
        ("Scenario", _fmt(s.get("scenario")), "scenario"),
        ("MAE X, mm", _fmt(m.mae_x_mm), "mae-x"),
        ("MAE Y, mm", _fmt(m.mae_y_mm), "mae-y"),
        ("MAE heading, rad", _fmt(m.mae_heading_rad, 4), "mae-heading"),
        ("MAE along-track, mm", _fmt(m.mae_longitudinal_mm), "mae-along"),
        ("MAE cross-track, mm", _fmt(m.mae_lateral_mm), "mae-cross"),
        ("Settling time, s", _fmt(m.settling_time_s, 2), "settling"),
        ("Loop rate, Hz", _fmt(s.get("loop_rate_hz")), "loop-rate"),
        ("Cycle p99, µs", _fmt(s.get("cycle_time_us_p99"), 0), "cycle-p99"),
        ("Overruns", _fmt(s.get("overruns")), "overruns"),
        ("Late cycles", _fmt(s.get("late_cycles")), "late"),
        ("Invalid frames", _fmt(invalid), "invalid"),
        ("Telemetry drops", _fmt(s.get("telemetry_drops")), "drops"),
        ("Remote control", _fmt(s.get("remote_control")), "remote"),
    ]
    if not robot.has_truth():
        rows[2:8] = [("Errors", "need sim truth", "errors")]
    body = "".join(f'<tr><td style="color:#868e96;padding-right:1em">{name}</td>'
                   f'<td id="wecs-{key}" style="text-align:right;font-family:monospace">'
                   f"{value}</td></tr>" for name, value, key in rows)
    return f'<table style="font-size:0.85em;margin:0 0.8em 0.5em;width:92%">{body}</table>'


def _events_md(robot: RobotModel) -> str:
    lines = []
    for e in list(robot.events)[-8:][::-1]:
        t = e.get("t")
        when = f"{t:.2f} s" if isinstance(t, (int, float)) else "?"
        lines.append(f"- `{when}` **{e.get('kind', '?')}** {e.get('from', '')} → "
                     f"{e.get('to', '')} {e.get('cause', '') or ''}".rstrip())
    return "\n".join(lines) if lines else "_no events yet_"


def build_view(robot: RobotModel, now: float, *, window_s: float = WINDOW_S,
               stale_after_s: float = 1.0) -> RobotView:
    """The view of ``robot`` at monotonic time ``now`` s (call under the fleet lock).

    Only copies and cheap arithmetic happen here; call :meth:`RobotView.finish` after
    releasing the lock to get the decimated :attr:`RobotView.plots`.
    """
    last = max(robot.last_rx.values(), default=None)
    age = math.inf if last is None else now - last
    stale = age > stale_after_s
    pose = robot.pose()
    view = RobotView(
        robot_id=robot.robot_id, state=str(robot.status.get("state", "UNKNOWN")),
        stale=stale, age_s=age, pose=None if pose is None else pose[:3],
        state_html=_state_html(robot, stale), pose_html=_pose_html(pose),
        metrics_html=_metrics_html(robot),
        samples_html=(f'<div style="font-size:0.8em;color:#868e96;padding:0 0.8em">'
                      f'state samples: <span id="wecs-samples-state">{robot.state.total}</span>'
                      f' · truth samples: <span id="wecs-samples-truth">{robot.truth.total}'
                      f"</span> · window {window_s:g} s</div>"),
        events_md=_events_md(robot),
        plot_version=(robot.state.total, robot.truth.total),
        controller=str(robot.status.get("controller") or ""),
        scenario=str(robot.status.get("scenario") or ""),
    )
    view.t_end, view.tables = _plot_tables(robot, window_s)
    view.window_s = window_s
    return view


def placeholder(n_cols: int, t_end: float = 0.0, window_s: float = WINDOW_S) -> FloatArray:
    """Two rows of zeros spanning the window: what a chart shows when it has no data.

    A uPlot chart of viser must never get empty data or a zero time span: viser keeps the
    x range relative to the previous data's span, and an empty span (±inf) turns that range
    into NaN for the rest of the chart's life (an empty plot that never recovers).
    """
    t1 = t_end if np.isfinite(t_end) else window_s
    out = np.zeros((2, n_cols))
    out[:, 0] = (t1 - window_s, t1)
    return out


def _hold_gaps(table: FloatArray) -> FloatArray:
    """``table`` with each non-finite value replaced by the last finite one above it in its
    column (0 before the first): the reference is undefined outside RUNNING, and a line
    that holds its last value reads better than one that drops to zero."""
    values = table[:, 1:]
    bad = ~np.isfinite(values)
    if not bad.any():
        return table
    idx = np.where(bad, 0, np.arange(values.shape[0])[:, None])
    np.maximum.accumulate(idx, axis=0, out=idx)
    filled = np.take_along_axis(values, idx, axis=0)
    filled[~np.isfinite(filled)] = 0.0
    out = table.copy()
    out[:, 1:] = filled
    return out


def _plot_tables(robot: RobotModel, window_s: float) -> tuple[float, dict[str, FloatArray]]:
    """(end time of the window, raw rows per plot), state time axis, s."""
    st, tr = robot.state, robot.truth
    last = st.last()
    t_end = float(last[0]) if last is not None else -math.inf
    last_truth = tr.last()
    if last is None and last_truth is not None:
        t_end = float(last_truth[0]) + robot.truth_shift()
    shift = robot.truth_shift()
    t0 = t_end - window_s

    def window(*names: str) -> FloatArray:
        return st.since(t0, columns=("t", *names))

    plots: dict[str, FloatArray] = {
        "speeds": window("omega_left", "omega_ref_left", "omega_right", "omega_ref_right"),
        "heading": window("heading", "heading_ref"),
        "valves": window("u_left", "u_right"),
    }
    truth = tr.since(t0 - shift, columns=("t", "x", "y", "disturbance_left",
                                          "disturbance_right"))
    truth_t = truth[:, 0] + shift  # on the state time axis
    if truth.shape[0] and plots["heading"].shape[0] >= 2:
        ref = robot.reference_at(truth_t)
        ok = np.isfinite(ref["x_ref"])
        e_s, e_d = track_errors(truth[ok, 1] - ref["x_ref"][ok], truth[ok, 2] - ref["y_ref"][ok],
                                 ref["heading_ref"][ok])
        plots["errors"] = np.column_stack((truth_t[ok], e_s * 1e3, e_d * 1e3))
    else:
        plots["errors"] = np.zeros((0, 3))
    obs = window("f_hat_left", "f_hat_right")
    if truth.shape[0]:
        dist = [np.interp(obs[:, 0], truth_t, truth[:, i]) for i in (3, 4)]
    else:
        dist = [np.zeros(obs.shape[0]), np.zeros(obs.shape[0])]
    plots["observer"] = np.column_stack((obs, *dist))
    return t_end, plots
