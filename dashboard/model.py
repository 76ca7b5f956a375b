"""The dashboard's state, pure (no zenoh, no viser): robots, rolling buffers, running metrics.

:class:`FleetModel` is fed with decoded telemetry messages (``ingest(key, message, now)``,
from the zenoh callbacks) and read by the GUI thread (``robot(id)``, ``robot_ids()``,
``update(now)``). Every read and write of a :class:`RobotModel` happens under the fleet's
lock; writers only append to bounded buffers, so a zenoh callback never waits long.

Memory is bounded over hours: every series lives in a fixed-size numpy ring buffer
(:class:`~dashboard.buffers.RingBuffer`), the trail and the reference path are thinned by
distance and kept in ring buffers too, events in a bounded deque.

Times: ``t`` in a telemetry message is the publisher's clock, s: state samples carry the
service's run time, sim truth the simulator's node time. The two clocks start at different
instants and drift apart when the simulator skips wall time under load, so truth is put on
the service's time axis through the ``wall_time`` (unix s) each batch carries: a
:class:`ClockOffset` per stream estimates ``wall_time − t`` (the minimum over recent
batches: publication latency only adds), and a truth sample at ``t`` is compared with the
reference at ``t + offset_truth − offset_state``. Schema version 2 carries each sample's
acquisition time (``time_ns``, Unix ns): the offset then comes from the last sample's
``time_ns`` instead of ``wall_time`` (:func:`batch_wall_time`) and is exact up to the
jitter of reading the clock. Without either the clocks are taken as one. ``now``
arguments are the dashboard's monotonic clock (:func:`time.monotonic`), s, used only for
staleness.

Running metrics (:class:`RunningMetrics`) use the definitions of
:mod:`wecs_experiments.metrics` (their docstring), evaluated online from the speed step (the
first sample with a non-zero ``speed_ref``) to the latest sample: mean absolute X, Y and
heading error, along-track ``e_s`` and cross-track ``e_d`` error, and the settling time of
the walking speed (trailing :data:`~wecs_experiments.metrics.SETTLING_WINDOW_S` mean inside
±:data:`~wecs_experiments.metrics.SETTLING_BAND` of the reference).
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Mapping
from typing import Any, Final

import numpy as np

from dashboard.buffers import (
    ClockOffset,
    FloatArray,
    PathBuffer,
    RingBuffer,
    rows_from_samples,
)
from wecs_experiments import metrics as mt
from wecs_service.telemetry.schema import STATE_COLUMNS, TIME_COLUMN, TRUTH_COLUMNS

__all__ = ["STATE_COLUMNS", "TRUTH_COLUMNS", "FleetModel", "RobotModel", "RunningMetrics",
           "is_stale", "parse_key"]

TOPICS: Final = ("telemetry/state", "status", "events", "sim/truth")
"""The topics under ``wecs/<robot_id>/`` the dashboard subscribes to."""
STALE_AFTER_S: Final = 1.0
"""A robot's telemetry is stale when its last message is older than this, s."""
SAMPLE_CAPACITY: Final = 65_536
"""Rows kept per series buffer (≥ 30 s at 1 kHz; ~11 min at 100 Hz)."""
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


class RunningMetrics:
    """Errors of the true pose against the reference, accumulated online.

    The definitions are :mod:`wecs_experiments.metrics`'s, and so is the arithmetic: this
    is its accumulator (:func:`~wecs_experiments.metrics.add_samples`) on one column,
    fed with the samples as they arrive.

    Only samples at or after the speed step (first non-zero ``speed_ref``) count. Means are
    of absolute errors: X, Y, along-track and cross-track in mm, heading in rad. Samples
    with a non-finite position, reference or speed are left out (a gap in the telemetry,
    not a diverged run). The trailing window of the settling test holds at most
    :data:`WINDOW_SAMPLES` samples (the latest ones; 20 kHz over 100 ms).
    """

    #: Most samples the trailing speed window holds.
    WINDOW_SAMPLES: Final = 2000

    def __init__(self) -> None:
        self._ma = mt.metric_arrays(mt.clock(np.zeros(0), np.zeros(0, dtype=bool)), 1,
                                    ring=self.WINDOW_SAMPLES + 2)
        self._k = 0  # samples taken so far
        self._window: deque[tuple[float, int]] = deque()  # (t, sample number)
        self.t_step: float | None = None
        """Time of the speed step (first sample with a non-zero ``speed_ref``), s."""

    @property
    def n(self) -> int:
        """Samples evaluated so far (at or after the step)."""
        return int(self._ma.n_eval[0])

    def _mean(self, row: int, factor: float) -> float:
        return float(self._ma.e_sum[row, 0]) * factor / self.n if self.n else math.nan

    @property
    def mae_x_mm(self) -> float:
        """Mean |x − x_ref|, mm."""
        return self._mean(0, 1e3)

    @property
    def mae_y_mm(self) -> float:
        """Mean |y − y_ref|, mm."""
        return self._mean(1, 1e3)

    @property
    def mae_heading_rad(self) -> float:
        """Mean |φ − φ_ref|, rad."""
        return self._mean(2, 1.0)

    @property
    def mae_longitudinal_mm(self) -> float:
        """Mean |e_s| (along-track), mm."""
        return self._mean(3, 1e3)

    @property
    def mae_lateral_mm(self) -> float:
        """Mean |e_d| (cross-track), mm."""
        return self._mean(4, 1e3)

    @property
    def settling_time_s(self) -> float:
        """Settling time of the walking speed so far, s (nan: not (yet) settled).

        As :func:`wecs_experiments.metrics.settling_time`, with "the rest of the run" read
        as "up to the latest sample": the first judged sample after the last one outside
        the band, minus the step time.
        """
        if self.t_step is None:
            return math.nan
        return float(self._ma.settle_t[0]) - self.t_step

    def add(self, t: FloatArray, x: FloatArray, y: FloatArray, heading: FloatArray,
            speed: FloatArray, x_ref: FloatArray, y_ref: FloatArray,
            heading_ref: FloatArray, speed_ref: FloatArray) -> None:
        """Take truth samples (t s, x/y m, heading rad, speed m/s) with the reference at t."""
        ok = (np.isfinite(t) & np.isfinite(x) & np.isfinite(y) & np.isfinite(heading)
              & np.isfinite(speed) & np.isfinite(x_ref) & np.isfinite(y_ref)
              & np.isfinite(heading_ref) & np.isfinite(speed_ref))
        t = np.ascontiguousarray(t[ok], dtype=float)
        n = t.shape[0]
        if n == 0:
            return
        if self.t_step is None:
            moving = np.flatnonzero(speed_ref[ok] != 0.0)
            if moving.size:
                self.t_step = float(t[moving[0]])
        evaluated = (t >= self.t_step) if self.t_step is not None else np.zeros(n, dtype=bool)
        first = np.empty(n, dtype=np.int64)
        window, k0 = self._window, self._k
        for i in range(n):  # the trailing window (t_i − SETTLING_WINDOW_S, t_i]
            window.append((float(t[i]), k0 + i))
            while window[0][0] <= t[i] - mt.SETTLING_WINDOW_S or len(window) > \
                    self.WINDOW_SAMPLES:
                window.popleft()
            first[i] = window[0][1]
        self._ma = self._ma._replace(clock=mt.Clock(t, first, evaluated, k0))
        self._k = k0 + n

        def col(v: FloatArray) -> FloatArray:
            return np.ascontiguousarray(v[ok], dtype=float)

        zeros = np.zeros((3, n))
        mt.add_samples(self._ma, np.vstack([col(x_ref), col(y_ref), col(heading_ref),
                                            col(speed_ref)]),
                       col(x), col(y), col(heading), col(speed), zeros[:2], zeros[:2],
                       zeros[:2], zeros, zeros, np.ones(n))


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
        self.state_clock = ClockOffset()
        self.truth_clock = ClockOffset()
        self._metrics_t = -math.inf  # truth samples up to this time are in the metrics
        self._run_t0 = -math.inf  # start of the current run, state time axis, s
        self._state_events = False

    # -- writers (zenoh callbacks, under the lock) -------------------------------------

    def add_state(self, samples: Mapping[str, Any], wall_time: Any = None) -> None:
        """Append a ``telemetry/state`` batch (a time going backwards clears the buffer)."""
        rows = rows_from_samples(samples, STATE_COLUMNS)
        if self._append(self.state, rows):
            self.state_clock.reset()
        if rows.shape[0]:
            self.state_clock.add(wall_time, float(rows[-1, 0]))
        run = rows[rows[:, 0] >= self._run_t0]  # the path of this run only
        self.path.extend(run[:, STATE_COLUMNS.index("x_ref")],
                         run[:, STATE_COLUMNS.index("y_ref")])

    def add_truth(self, samples: Mapping[str, Any], wall_time: Any = None) -> None:
        """Append a ``sim/truth`` batch (a time going backwards clears the buffer)."""
        rows = rows_from_samples(samples, TRUTH_COLUMNS)
        if self._append(self.truth, rows):
            self.truth_clock.reset()
            self._metrics_t = -math.inf
        if rows.shape[0]:
            self.truth_clock.add(wall_time, float(rows[-1, 0]))
        run = rows[rows[:, 0] + self.truth_shift() >= self._run_t0]  # late ones of the last
        self.trail.extend(run[:, 1], run[:, 2])                         # run stay out

    def _append(self, ring: RingBuffer, rows: FloatArray) -> bool:
        """Append rows; True if time went backwards and the buffer was cleared first.

        Rows without a finite time are dropped; the rows of one batch are taken in order.
        """
        rows = rows[np.isfinite(rows[:, 0])]
        if rows.shape[0] > 1 and np.any(np.diff(rows[:, 0]) < 0):
            rows = rows[np.argsort(rows[:, 0], kind="stable")]
        if rows.shape[0] == 0:
            return False
        last = ring.last()
        restarted = last is not None and rows[0, 0] < last[0]
        if restarted:
            ring.clear()
        ring.extend(rows)
        return restarted

    def set_status(self, status: dict[str, Any]) -> None:
        """Take a ``status`` message. Entering RUNNING starts a new run, unless the robot
        sends state events (they are exact; a status at 5 Hz can miss a quick
        RUNNING → READY → RUNNING)."""
        old = self.status.get("state")
        self.status = status
        if status.get("state") == "RUNNING" and old != "RUNNING" and not self._state_events:
            self.new_run()

    def add_event(self, event: dict[str, Any]) -> None:
        """Take an ``events`` message; a state event into RUNNING starts a new run."""
        self.events.append(event)
        if event.get("kind", "state") != "state":
            return
        self._state_events = True
        if event.get("to") == "RUNNING":
            self.status = {**self.status, "state": "RUNNING"}
            t = event.get("t")
            self.new_run(float(t) if isinstance(t, (int, float)) else None)

    def new_run(self, t_start: float | None = None) -> None:
        """Reset what belongs to one run: metrics, trail, reference path.

        ``t_start``: when the run began, on the state (service) time axis, s; samples from
        before it are kept out of the new run (default: the latest state sample's time).
        """
        self.runs += 1
        self.metrics = RunningMetrics()
        self.trail.clear()
        self.path.clear()
        if t_start is None:
            last = self.state.last()
            t_start = -math.inf if last is None else float(last[0])
        self._run_t0 = t_start
        self._metrics_t = t_start - self.truth_shift()

    # -- readers (GUI thread, under the lock) ------------------------------------------

    def stale(self, now: float, timeout_s: float = STALE_AFTER_S) -> bool:
        """True if no message of any topic arrived in the last ``timeout_s`` s."""
        return is_stale(max(self.last_rx.values(), default=None), now, timeout_s)

    def has_truth(self) -> bool:
        """True if sim truth samples are present."""
        return len(self.truth) > 0

    def truth_shift(self) -> float:
        """Add this to a truth time to put it on the state (service) time axis, s."""
        a, b = self.truth_clock.value, self.state_clock.value
        return 0.0 if a is None or b is None else a - b

    def reference_at(self, t: FloatArray) -> dict[str, FloatArray]:
        """``x_ref``, ``y_ref``, ``heading_ref``, ``speed_ref`` at state times ``t``, s.

        Interpolated; NaN outside the span of the state buffer (no extrapolation).
        """
        names = ("x_ref", "y_ref", "heading_ref", "speed_ref")
        if t.shape[0] == 0:
            return {name: np.zeros(0) for name in names}
        margin = 0.5  # s: the state rows just around the requested times
        rows = self.state.since(float(np.min(t)) - margin, float(np.max(t)) + margin,
                                ("t", *names))
        out = {}
        for i, name in enumerate(names, start=1):
            if rows.shape[0] < 2:
                out[name] = np.full(t.shape, np.nan)
            else:
                out[name] = np.interp(t, rows[:, 0], rows[:, i], left=np.nan, right=np.nan)
        return out

    def update_metrics(self) -> None:
        """Fold the truth samples covered by the reference into :attr:`metrics`."""
        last_ref = self.state.last()
        if last_ref is None:
            return
        shift = self.truth_shift()
        rows = self.truth.since(self._metrics_t)
        rows = rows[(rows[:, 0] > self._metrics_t) & (rows[:, 0] + shift <= last_ref[0])]
        if rows.shape[0] == 0:
            return
        ref = self.reference_at(rows[:, 0] + shift)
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


def batch_wall_time(message: Mapping[str, Any]) -> Any:
    """The Unix time, s, of a batch's last sample: its acquisition time ``time_ns``
    (schema version 2, exact), else the batch's ``wall_time`` (version 1: when it was put,
    an upper bound); None if neither is there."""
    samples = message.get("samples")
    times = samples.get(TIME_COLUMN) if isinstance(samples, Mapping) else None
    if isinstance(times, list) and times and isinstance(times[-1], int):
        return times[-1] * 1e-9
    return message.get("wall_time")


class FleetModel:
    """All robots seen on zenoh, keyed by robot id, behind one lock."""

    def __init__(self, capacity: int = SAMPLE_CAPACITY) -> None:
        """Robots get series buffers of ``capacity`` rows."""
        mt.load()  # the metrics' compiled accumulator, ready before the first samples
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
                    robot.add_state(message["samples"], batch_wall_time(message))
                elif topic == "sim/truth":
                    robot.add_truth(message["samples"], batch_wall_time(message))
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
