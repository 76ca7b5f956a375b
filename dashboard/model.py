"""The dashboard's state, pure (no zenoh, no viser): robots, rolling buffers, running metrics.

:class:`FleetModel` is fed with decoded telemetry messages (``ingest(key, message, now)``,
from the zenoh callbacks) and read by the GUI thread (``robot(id)``, ``robot_ids()``,
``update(now)``). Every read and write of a :class:`RobotModel` happens under the fleet's
lock; writers only append to bounded buffers, so a zenoh callback never waits long.

Memory is bounded over hours: every series lives in a fixed-size numpy ring buffer
(:class:`RingBuffer`), the trail and the reference path are thinned by distance and kept
in ring buffers too, events in a bounded deque.

Times: ``t`` in a telemetry message is the publisher's clock, s (state samples: the
service's, sim truth: the simulator's; the two are compared on the same time axis). ``now``
arguments are the dashboard's monotonic clock (:func:`time.monotonic`), s, used only for
staleness.

Running metrics (:class:`RunningMetrics`) use the definitions of
:mod:`wecs_experiments.metrics` (DESIGN.md §6), evaluated online from the speed step (the
first sample with a non-zero ``speed_ref``) to the latest sample: mean absolute X, Y and
heading error, along-track ``e_s`` and cross-track ``e_d`` error, and the settling time of
the walking speed (trailing :data:`~wecs_experiments.metrics.SETTLING_WINDOW_S` mean inside
±:data:`~wecs_experiments.metrics.SETTLING_BAND` of the reference).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from wecs_experiments.metrics import SETTLING_BAND, SETTLING_WINDOW_S, _track_errors

FloatArray = NDArray[np.float64]

STATE_COLUMNS: Final = (
    "t", "omega_left", "omega_right", "omega_ref_left", "omega_ref_right", "heading",
    "heading_ref", "u_left", "u_right", "s_left", "s_right", "s_heading", "f_hat_left",
    "f_hat_right", "f_hat_heading", "neurons_left", "neurons_right", "neurons_heading",
    "x_ref", "y_ref", "speed_ref",
)
"""Columns of ``wecs/<id>/telemetry/state`` samples (schema ``wecs.telemetry.state/1``)."""
TRUTH_COLUMNS: Final = (
    "t", "x", "y", "heading", "speed", "track_speed_left", "track_speed_right",
    "disturbance_left", "disturbance_right",
)
"""Columns of ``wecs/<id>/sim/truth`` samples (schema ``wecs.sim.truth/1``)."""
TOPICS: Final = ("telemetry/state", "status", "events", "sim/truth")
"""The topics under ``wecs/<robot_id>/`` the dashboard subscribes to."""
STALE_AFTER_S: Final = 1.0
"""A robot's telemetry is stale when its last message is older than this, s."""
SAMPLE_CAPACITY: Final = 65_536
"""Rows kept per series buffer (≥ 30 s at 1 kHz; ~11 min at 100 Hz)."""
PATH_CAPACITY: Final = 8_192
"""Points kept of the driven trail and of the reference path."""
PATH_SPACING_M: Final = 0.02
"""A trail/path point is added when it is this far from the previous one, m."""
EVENT_CAPACITY: Final = 200
"""Events kept per robot."""


def parse_key(key: str) -> tuple[str, str] | None:
    """Split ``wecs/<robot_id>/<topic>`` into ``(robot_id, topic)``; None if not ours.

    ``topic`` is one of :data:`TOPICS` (``"telemetry/state"``, ``"status"``, ``"events"``,
    ``"sim/truth"``); other keys (commands, unknown topics) give None.
    """
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != "wecs" or not parts[1]:
        return None
    topic = "/".join(parts[2:])
    return (parts[1], topic) if topic in TOPICS else None


def is_stale(last_rx: float | None, now: float, timeout_s: float = STALE_AFTER_S) -> bool:
    """True when nothing arrived (``last_rx`` None) or the last arrival is > ``timeout_s`` old."""
    return last_rx is None or now - last_rx > timeout_s


class RingBuffer:
    """A fixed-capacity table of float rows (named columns); the oldest rows are overwritten."""

    def __init__(self, columns: Sequence[str], capacity: int) -> None:
        """``columns``: names, the first one the time ``t`` (non-decreasing); ``capacity`` > 0."""
        if capacity <= 0:
            raise ValueError(f"capacity must be > 0, got {capacity!r}")
        self.columns = tuple(columns)
        self.capacity = capacity
        self.index = {name: i for i, name in enumerate(self.columns)}
        self._data = np.zeros((capacity, len(self.columns)))
        self._head = 0  # next row to write
        self._size = 0
        self.total = 0
        """Rows appended since creation (or :meth:`clear`), including overwritten ones."""

    def __len__(self) -> int:
        return self._size

    def clear(self) -> None:
        """Drop every row."""
        self._head = self._size = self.total = 0

    def extend(self, rows: FloatArray) -> None:
        """Append ``rows`` (shape ``(n, len(columns))``), oldest first."""
        rows = np.asarray(rows, dtype=float).reshape(-1, len(self.columns))
        n = rows.shape[0]
        self.total += n
        if n >= self.capacity:
            self._data[:] = rows[-self.capacity:]
            self._head, self._size = 0, self.capacity
            return
        end = self._head + n
        if end <= self.capacity:
            self._data[self._head:end] = rows
        else:
            split = self.capacity - self._head
            self._data[self._head:] = rows[:split]
            self._data[:n - split] = rows[split:]
        self._head = end % self.capacity
        self._size = min(self.capacity, self._size + n)

    def ordered(self) -> FloatArray:
        """A copy of every row, oldest first, shape ``(len, len(columns))``."""
        if self._size < self.capacity:
            return self._data[:self._size].copy()
        return np.concatenate((self._data[self._head:], self._data[:self._head]))

    def last(self) -> FloatArray | None:
        """The newest row (a copy), or None if empty."""
        return None if self._size == 0 else self._data[(self._head - 1) % self.capacity].copy()

    def since(self, t_min: float) -> FloatArray:
        """The rows with ``t >= t_min``, oldest first (a copy)."""
        data = self.ordered()
        return data[np.searchsorted(data[:, 0], t_min, side="left"):]

    def column(self, rows: FloatArray, name: str) -> FloatArray:
        """Column ``name`` of ``rows`` (as returned by :meth:`ordered`/:meth:`since`)."""
        return rows[:, self.index[name]]


def rows_from_samples(samples: Mapping[str, Any], columns: Sequence[str]) -> FloatArray:
    """The ``samples`` mapping of column → list as an ``(n, len(columns))`` array.

    Missing columns are NaN; lists of different lengths are cut to the shortest ``t``-aligned
    length. Raises ``ValueError`` if ``t`` is missing or a value is not numeric.
    """
    t = np.asarray(samples["t"], dtype=float).ravel()
    n = t.shape[0]
    out = np.full((n, len(columns)), np.nan)
    for i, name in enumerate(columns):
        if name in samples:
            col = np.asarray(samples[name], dtype=float).ravel()
            m = min(n, col.shape[0])
            out[:m, i] = col[:m]
    return out


def decimate(rows: FloatArray, max_points: int) -> FloatArray:
    """At most ``max_points`` rows of ``rows`` keeping each column's extremes (min/max).

    The rows are cut into ``max_points // 2`` buckets of equal size (the oldest
    ``len(rows) mod buckets`` rows are left out); each bucket gives two rows, at its first
    and last time, holding each column's minimum and maximum in the order they occur, so
    spikes and chattering stay visible. Column 0 (time) is not decimated this way. Up to
    ``max_points`` rows are returned unchanged. NaN values propagate to their bucket.
    """
    n, n_cols = rows.shape
    if n <= max_points or max_points < 2:
        return rows
    buckets = max_points // 2
    size = n // buckets
    blocks = rows[n - buckets * size:].reshape(buckets, size, n_cols)
    out = np.empty((2 * buckets, n_cols))
    out[0::2, 0] = blocks[:, 0, 0]
    out[1::2, 0] = blocks[:, -1, 0]
    values = blocks[:, :, 1:]
    i_lo, i_hi = np.argmin(values, axis=1), np.argmax(values, axis=1)
    lo = np.take_along_axis(values, i_lo[:, None, :], axis=1)[:, 0, :]
    hi = np.take_along_axis(values, i_hi[:, None, :], axis=1)[:, 0, :]
    lo_first = i_lo <= i_hi
    out[0::2, 1:] = np.where(lo_first, lo, hi)
    out[1::2, 1:] = np.where(lo_first, hi, lo)
    return out


class PathBuffer:
    """A polyline thinned by distance (points closer than ``spacing_m`` are skipped)."""

    def __init__(self, capacity: int = PATH_CAPACITY, spacing_m: float = PATH_SPACING_M) -> None:
        """Keep at most ``capacity`` points spaced at least ``spacing_m`` m apart."""
        self._ring = RingBuffer(("x", "y"), capacity)
        self.spacing_m = spacing_m
        self._last: tuple[float, float] | None = None
        self.version = 0
        """Incremented whenever a point is added or the path cleared (for redraws)."""

    def __len__(self) -> int:
        return len(self._ring)

    def clear(self) -> None:
        """Forget every point."""
        self._ring.clear()
        self._last = None
        self.version += 1

    def extend(self, xs: Iterable[float], ys: Iterable[float]) -> None:
        """Add the points (x, y), m, that lie ``spacing_m`` from the last one kept."""
        added = []
        for x, y in zip(xs, ys, strict=False):
            if not (math.isfinite(x) and math.isfinite(y)):
                continue
            if self._last is None or math.hypot(x - self._last[0],
                                                y - self._last[1]) >= self.spacing_m:
                self._last = (x, y)
                added.append((x, y))
        if added:
            self._ring.extend(np.asarray(added))
            self.version += 1

    def points(self) -> FloatArray:
        """The points, oldest first, shape ``(n, 2)``, m."""
        return self._ring.ordered()


@dataclass
class RunningMetrics:
    """Errors of the true pose against the reference, accumulated online (DESIGN.md §6).

    Only samples at or after the speed step (first non-zero ``speed_ref``) count. Means are
    of absolute errors: X, Y, along-track and cross-track in mm, heading in rad.
    """

    n: int = 0
    sum_abs_x_mm: float = 0.0
    sum_abs_y_mm: float = 0.0
    sum_abs_heading_rad: float = 0.0
    sum_abs_along_mm: float = 0.0
    sum_abs_cross_mm: float = 0.0
    t_step: float | None = None
    """Time of the speed step (first sample with a non-zero ``speed_ref``), s."""
    t_last_outside: float | None = None
    """Time of the latest judged speed sample outside the settling band, s."""
    t_first_inside_after: float | None = None
    """Time of the first judged sample after ``t_last_outside`` (None: last one outside)."""
    t_first_judged: float | None = None
    _speed_window: deque[tuple[float, float]] = field(default_factory=deque, repr=False)
    _speed_sum: float = 0.0

    def _mean(self, total: float) -> float:
        return total / self.n if self.n else math.nan

    @property
    def mae_x_mm(self) -> float:
        """Mean |x − x_ref|, mm."""
        return self._mean(self.sum_abs_x_mm)

    @property
    def mae_y_mm(self) -> float:
        """Mean |y − y_ref|, mm."""
        return self._mean(self.sum_abs_y_mm)

    @property
    def mae_heading_rad(self) -> float:
        """Mean |φ − φ_ref|, rad."""
        return self._mean(self.sum_abs_heading_rad)

    @property
    def mae_longitudinal_mm(self) -> float:
        """Mean |e_s| (along-track), mm."""
        return self._mean(self.sum_abs_along_mm)

    @property
    def mae_lateral_mm(self) -> float:
        """Mean |e_d| (cross-track), mm."""
        return self._mean(self.sum_abs_cross_mm)

    @property
    def settling_time_s(self) -> float:
        """Settling time of the walking speed so far, s (nan: not (yet) settled).

        As :func:`wecs_experiments.metrics.settling_time`, with "the rest of the run" read
        as "up to the latest sample": the first judged sample after the last one outside
        the band, minus the step time.
        """
        if self.t_step is None or self.t_first_judged is None:
            return math.nan
        if self.t_last_outside is None:
            return self.t_first_judged - self.t_step
        if self.t_first_inside_after is None:
            return math.nan
        return self.t_first_inside_after - self.t_step

    def add(self, t: FloatArray, x: FloatArray, y: FloatArray, heading: FloatArray,
            speed: FloatArray, x_ref: FloatArray, y_ref: FloatArray,
            heading_ref: FloatArray, speed_ref: FloatArray) -> None:
        """Take truth samples (t s, x/y m, heading rad, speed m/s) with the reference at t."""
        for k in range(t.shape[0]):
            self._add_speed(float(t[k]), float(speed[k]), float(speed_ref[k]))
        m = np.isfinite(x_ref) & np.isfinite(x)
        if self.t_step is not None:
            m &= t >= self.t_step
        else:
            m &= False
        if not np.any(m):
            return
        dx, dy = x[m] - x_ref[m], y[m] - y_ref[m]
        e_s, e_d = _track_errors(dx, dy, heading_ref[m])
        self.n += int(np.count_nonzero(m))
        self.sum_abs_x_mm += float(np.sum(np.abs(dx))) * 1e3
        self.sum_abs_y_mm += float(np.sum(np.abs(dy))) * 1e3
        self.sum_abs_heading_rad += float(np.sum(np.abs(heading[m] - heading_ref[m])))
        self.sum_abs_along_mm += float(np.sum(np.abs(e_s))) * 1e3
        self.sum_abs_cross_mm += float(np.sum(np.abs(e_d))) * 1e3

    def _add_speed(self, t: float, speed: float, speed_ref: float) -> None:
        window = self._speed_window
        if math.isfinite(speed):
            window.append((t, speed))
            self._speed_sum += speed
        while window and window[0][0] <= t - SETTLING_WINDOW_S:
            self._speed_sum -= window.popleft()[1]
        if self.t_step is None and speed_ref != 0.0 and math.isfinite(speed_ref):
            self.t_step = t
        if self.t_step is None or speed_ref == 0.0 or not window:
            return
        if self.t_first_judged is None:
            self.t_first_judged = t
        mean = self._speed_sum / len(window)
        if abs(mean - speed_ref) <= SETTLING_BAND * abs(speed_ref):
            if self.t_last_outside is not None and self.t_first_inside_after is None:
                self.t_first_inside_after = t
        else:
            self.t_last_outside = t
            self.t_first_inside_after = None


class RobotModel:
    """Everything the dashboard knows about one robot (read and written under the lock)."""

    def __init__(self, robot_id: str, capacity: int = SAMPLE_CAPACITY) -> None:
        """An empty robot ``robot_id``; series buffers hold ``capacity`` rows."""
        self.robot_id = robot_id
        self.state = RingBuffer(STATE_COLUMNS, capacity)
        self.truth = RingBuffer(TRUTH_COLUMNS, capacity)
        self.trail = PathBuffer()
        self.path = PathBuffer()
        self.status: dict[str, Any] = {}
        self.events: deque[dict[str, Any]] = deque(maxlen=EVENT_CAPACITY)
        self.metrics = RunningMetrics()
        self.last_rx: dict[str, float] = {}
        """Monotonic arrival time of the last message per topic, s."""
        self.invalid_messages = 0
        """Messages that could not be decoded."""
        self.runs = 0
        """Times the robot entered RUNNING (each one resets metrics, trail and path)."""
        self._metrics_t = -math.inf  # truth samples up to this time are in the metrics

    # -- writers (zenoh callbacks, under the lock) -------------------------------------

    def add_state(self, samples: Mapping[str, Any]) -> None:
        """Append a ``telemetry/state`` batch (a time going backwards clears the buffer)."""
        rows = rows_from_samples(samples, STATE_COLUMNS)
        self._append(self.state, rows)
        self.path.extend(rows[:, STATE_COLUMNS.index("x_ref")],
                         rows[:, STATE_COLUMNS.index("y_ref")])

    def add_truth(self, samples: Mapping[str, Any]) -> None:
        """Append a ``sim/truth`` batch (a time going backwards clears the buffer)."""
        rows = rows_from_samples(samples, TRUTH_COLUMNS)
        if self._append(self.truth, rows):
            self._metrics_t = -math.inf
        self.trail.extend(rows[:, 1], rows[:, 2])

    def _append(self, ring: RingBuffer, rows: FloatArray) -> bool:
        """Append rows; True if time went backwards and the buffer was cleared first."""
        if rows.shape[0] == 0:
            return False
        last = ring.last()
        restarted = last is not None and rows[0, 0] < last[0]
        if restarted:
            ring.clear()
        ring.extend(rows)
        return restarted

    def set_status(self, status: dict[str, Any]) -> None:
        """Take a ``status`` message; entering RUNNING starts a new run."""
        old = self.status.get("state")
        self.status = status
        if status.get("state") == "RUNNING" and old != "RUNNING":
            self.new_run()

    def add_event(self, event: dict[str, Any]) -> None:
        """Take an ``events`` message; a transition to RUNNING starts a new run."""
        self.events.append(event)
        if event.get("to") == "RUNNING" and self.status.get("state") != "RUNNING":
            self.status = {**self.status, "state": "RUNNING"}
            self.new_run()

    def new_run(self) -> None:
        """Reset what belongs to one run: metrics, trail, reference path."""
        self.runs += 1
        self.metrics = RunningMetrics()
        self.trail.clear()
        self.path.clear()
        last = self.truth.last()
        self._metrics_t = -math.inf if last is None else float(last[0])

    # -- readers (GUI thread, under the lock) ------------------------------------------

    def stale(self, now: float, timeout_s: float = STALE_AFTER_S) -> bool:
        """True if no message of any topic arrived in the last ``timeout_s`` s."""
        return is_stale(max(self.last_rx.values(), default=None), now, timeout_s)

    def has_truth(self) -> bool:
        """True if sim truth samples are present."""
        return len(self.truth) > 0

    def reference_at(self, t: FloatArray) -> dict[str, FloatArray]:
        """``x_ref``, ``y_ref``, ``heading_ref``, ``speed_ref`` interpolated at times ``t``.

        NaN outside the span of the state buffer (no extrapolation).
        """
        rows = self.state.ordered()
        out = {}
        for name in ("x_ref", "y_ref", "heading_ref", "speed_ref"):
            if rows.shape[0] < 2:
                out[name] = np.full(t.shape, np.nan)
                continue
            ts, vs = rows[:, 0], rows[:, STATE_COLUMNS.index(name)]
            out[name] = np.interp(t, ts, vs, left=np.nan, right=np.nan)
        return out

    def update_metrics(self) -> None:
        """Fold the truth samples covered by the reference into :attr:`metrics`."""
        last_ref = self.state.last()
        if last_ref is None:
            return
        rows = self.truth.since(self._metrics_t)
        rows = rows[(rows[:, 0] > self._metrics_t) & (rows[:, 0] <= last_ref[0])]
        if rows.shape[0] == 0:
            return
        ref = self.reference_at(rows[:, 0])
        covered = np.isfinite(ref["x_ref"])
        rows = rows[covered]
        if rows.shape[0] == 0:
            return
        ref = {k: v[covered] for k, v in ref.items()}
        c = self.truth.index
        self.metrics.add(rows[:, 0], rows[:, c["x"]], rows[:, c["y"]], rows[:, c["heading"]],
                         rows[:, c["speed"]], ref["x_ref"], ref["y_ref"], ref["heading_ref"],
                         ref["speed_ref"])
        self._metrics_t = float(rows[-1, 0])

    def pose(self) -> tuple[float, float, float, str] | None:
        """Latest pose (x m, y m, heading rad, source ``"truth"``/``"reference"``), or None."""
        truth = self.truth.last()
        if truth is not None:
            c = self.truth.index
            return float(truth[c["x"]]), float(truth[c["y"]]), float(truth[c["heading"]]), "truth"
        state = self.state.last()
        if state is None:
            return None
        c = self.state.index
        return (float(state[c["x_ref"]]), float(state[c["y_ref"]]),
                float(state[c["heading_ref"]]), "reference")


class FleetModel:
    """All robots seen on zenoh, keyed by robot id, behind one lock."""

    def __init__(self, capacity: int = SAMPLE_CAPACITY) -> None:
        """Robots get series buffers of ``capacity`` rows."""
        self.lock = threading.Lock()
        self.capacity = capacity
        self._robots: dict[str, RobotModel] = {}
        self.ignored = 0
        """Messages on keys that are not ours or could not be decoded."""

    def ingest(self, key: str, message: Any, now: float) -> str | None:
        """Take one decoded message (JSON value) from ``key`` at monotonic ``now`` s.

        Returns the robot id it was filed under, or None if the key or message was not
        understood (counted in :attr:`ignored`). Never raises.
        """
        parsed = parse_key(key)
        if parsed is None or not isinstance(message, dict):
            with self.lock:
                self.ignored += 1
            return None
        robot_id, topic = parsed
        with self.lock:
            robot = self._robots.get(robot_id)
            if robot is None:
                robot = self._robots[robot_id] = RobotModel(robot_id, self.capacity)
            robot.last_rx[topic] = now
            try:
                if topic == "telemetry/state":
                    robot.add_state(message["samples"])
                elif topic == "sim/truth":
                    robot.add_truth(message["samples"])
                elif topic == "status":
                    robot.set_status(message)
                else:
                    robot.add_event(message)
            except (KeyError, TypeError, ValueError):
                robot.invalid_messages += 1
                return None
        return robot_id

    def robot_ids(self) -> list[str]:
        """Ids of every robot seen, sorted."""
        with self.lock:
            return sorted(self._robots)

    def robot(self, robot_id: str) -> RobotModel | None:
        """The robot (read it under :attr:`lock`), or None if never seen."""
        return self._robots.get(robot_id)

    def update(self) -> None:
        """Fold new samples into every robot's running metrics (GUI thread)."""
        with self.lock:
            for robot in self._robots.values():
                robot.update_metrics()
