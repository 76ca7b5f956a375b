"""Batch closed-loop runs: N robots × controllers in lockstep at the 1 kHz control rate.

The same loop as :func:`wecs_experiments.runner.run_direct` — at t_k the controller reads
the latest sensor samples, the truth is recorded, the vehicle holds the commands over
[t_k, t_k+1] and its sensors sample — for many robots at once, each step a compiled
(numba) kernel over the columns (:mod:`~wecs_experiments.batch_plant`,
:mod:`~wecs_experiments.batch_sensors`, :mod:`~wecs_experiments.batch_control`,
:mod:`~wecs_experiments.batch_observer`, :mod:`~wecs_experiments.batch_metrics`); the
kernels release the GIL, so :func:`simulate` runs groups of robots in threads.

Numba's on-disk cache (``cache=True``) is invalidated only by a change of the file that
holds the compiled function, not of a module it calls or takes constants from: after
editing one ``batch_*`` module (or a constant they import from ``vehicle_sim``), delete
``wecs_experiments/__pycache__/batch*.nb[ic]``. Robot i is the scenario with
``plant = scales[i]`` and ``seed = seeds[i]`` (its roadway from ``seed``, its sensor noise
from ``seed + 7919``, as :class:`vehicle_sim.vehicle.Vehicle`), so it can be re-run alone
with ``run_direct(replace(scenario, plant=scales[i], seed=seeds[i]), controller)``.

Several controllers can run on the same robots in one batch (one column per controller
and robot): they share the kernel calls, so the per-call cost is spread wider.
Faults (``[faults]``) are not simulated (``run_direct`` ignores them too).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from vehicle_sim.params import PlantParams
from vehicle_sim.vehicle import ATTITUDE_PERIOD_S, PRESSURE_PERIOD_S
from wecs_experiments.batch_control import BatchWalking, wrap
from wecs_experiments.batch_metrics import StreamingMetrics
from wecs_experiments.batch_params import BatchRoadway, roadway_forward_m, robot_params
from wecs_experiments.batch_plant import PHI, PL, PR, TL, TR, WL, WR, BatchPlant
from wecs_experiments.batch_sensors import BatchEncoder, GaussStreams, draw_schedule
from wecs_experiments.runner import CONTROL_PERIOD_S
from wecs_experiments.trace import Trace
from wecs_service.control.laws import PIDGains
from wecs_service.control.nominal import NominalModel
from wecs_service.reference import Reference
from wecs_service.scenario import PlantScales, Scenario

Array = NDArray[np.float64]

#: Most threads :func:`simulate` uses by default.
MAX_THREADS = 2
#: Fewest robots per thread worth a thread of its own: every kernel call hands the GIL
#: over, and with fewer robots per call the hand-overs eat the gain (measured, 1 s of
#: ``step``: 1000 robots 740 robot-s/s on 1 thread, ≈ 700 on 2; 2000: 757 → 932;
#: 5000: 729 → 1250).
MIN_ROBOTS_PER_THREAD = 1000
#: Offset of the sensor-noise seed from the roadway seed (``Vehicle``).
SENSOR_SEED_OFFSET = 7919
#: Control periods per block of pre-drawn sensor noise (a multiple of 10).
NOISE_BLOCK = 500
#: Yaw-rate noise of the attitude sensor, rad/s (``vehicle_sim.sensors``).
_YAW_NOISE = 1e-3
_PRESSURE_NOISE = 0.02e6


@dataclass
class BatchResult:
    """Per-robot metrics of a batch run.

    ``metrics[controller][key]`` is an array over the robots (keys of
    :data:`~wecs_experiments.batch_metrics.METRIC_KEYS`; ``stable`` as 0.0/1.0);
    ``traces[(controller, i)]`` the full-rate trace of robot i where it was recorded.
    """

    scenario: Scenario
    controllers: tuple[str, ...]
    scales: list[PlantScales]
    seeds: list[int]
    metrics: dict[str, dict[str, Array]]
    traces: dict[tuple[str, int], Trace] = field(default_factory=dict)
    wall_time_s: float = 0.0
    #: of ``wall_time_s``: building the run (roadway profiles, noise streams), s
    setup_s: float = 0.0

    @property
    def n(self) -> int:
        """Robots per controller."""
        return len(self.seeds)

    def robot_metrics(self, controller: str, i: int) -> dict[str, float | bool]:
        """Robot i's metrics as ``compute_metrics`` returns them."""
        out: dict[str, float | bool] = {}
        for key, values in self.metrics[controller].items():
            out[key] = bool(values[i]) if key == "stable" else float(values[i])
        return out

    @property
    def robot_seconds_per_s(self) -> float:
        """Simulated robot-seconds (all controllers) per wall-clock second."""
        sim = self.scenario.duration_s * self.n * len(self.controllers)
        return sim / self.wall_time_s if self.wall_time_s > 0.0 else float("nan")


def run_batch(scenario: Scenario, controller: str, n: int, *,
              scales: Sequence[PlantScales] | None = None, seeds: Sequence[int] | None = None,
              duration_s: float | None = None, tuned: dict[str, PIDGains] | None = None,
              record: Sequence[int] = (), threads: int | None = None) -> BatchResult:
    """Run ``controller`` on n robots of ``scenario``; return their metrics.

    scales: each robot's plant scales (default: the scenario's for all); seeds: each
    robot's seed (default ``scenario.seed + i``); duration_s overrides the scenario's;
    record: robots whose full trace to keep (``BatchResult.traces``); threads: see
    :func:`simulate`.
    """
    return simulate(scenario, (controller,), n, scales=scales, seeds=seeds,
                    duration_s=duration_s, tuned=tuned, record=record, threads=threads)


def default_threads(n: int) -> int:
    """Threads :func:`simulate` uses for n robots by default: one per CPU (at most
    ``MAX_THREADS``), none with fewer than ``MIN_ROBOTS_PER_THREAD`` robots each."""
    return max(1, min(MAX_THREADS, os.cpu_count() or 1, n // MIN_ROBOTS_PER_THREAD))


def simulate(scenario: Scenario, controllers: Sequence[str], n: int, *,
             scales: Sequence[PlantScales] | None = None, seeds: Sequence[int] | None = None,
             duration_s: float | None = None, tuned: dict[str, PIDGains] | None = None,
             record: Sequence[int] = (), threads: int | None = None) -> BatchResult:
    """Run every controller in ``controllers`` on the same n robots, in one batch.

    threads: the robots are split into this many contiguous groups, each simulated by
    its own loop in its own thread (default :func:`default_threads`). The compiled
    kernels release the GIL and every robot's arithmetic is the same in any group, so
    the results do not depend on the thread count.
    """
    if n <= 0:
        raise ValueError(f"need at least one robot, got n={n}")
    scales = list(scales) if scales is not None else [scenario.plant] * n
    seeds = list(seeds) if seeds is not None else [scenario.seed + i for i in range(n)]
    if len(scales) != n or len(seeds) != n:
        raise ValueError(f"scales and seeds must have n={n} entries")
    duration = scenario.duration_s if duration_s is None else duration_s
    scenario = replace(scenario, duration_s=duration)
    ctrls = tuple(controllers)
    rec = [int(i) for i in record]
    for i in rec:
        if not 0 <= i < n:
            raise ValueError(f"record index {i} out of range 0..{n - 1}")
    groups = max(1, min(n, threads if threads is not None else default_threads(n)))
    bounds = [round(g * n / groups) for g in range(groups + 1)]
    spans = [(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]
    start = time.perf_counter()

    def build(span: tuple[int, int]) -> _Loop:
        a, b = span
        with np.errstate(all="ignore"):
            return _Loop(scenario, ctrls, scales[a:b], seeds[a:b], tuned,
                         [i - a for i in rec if a <= i < b])

    def run(loop: _Loop) -> tuple[dict[str, dict[str, Array]], dict[tuple[str, int], Trace]]:
        with np.errstate(all="ignore"):
            return loop.run()

    if len(spans) == 1:
        loops = [build(spans[0])]
        setup = time.perf_counter() - start
        parts = [run(loops[0])]
    else:
        with ThreadPoolExecutor(max_workers=len(spans)) as ex:
            loops = list(ex.map(build, spans))
            setup = time.perf_counter() - start
            parts = list(ex.map(run, loops))
    metrics = {name: {key: np.concatenate([p[0][name][key] for p in parts])
                      for key in parts[0][0][name]} for name in ctrls}
    traces = {(name, a + i): tr for (a, _), p in zip(spans, parts, strict=True)
              for (name, i), tr in p[1].items()}
    return BatchResult(scenario, ctrls, scales, seeds, metrics, traces,
                       time.perf_counter() - start, setup)


class _Loop:
    """State of one batch run (see :func:`simulate`)."""

    def __init__(self, scenario: Scenario, controllers: tuple[str, ...],
                 scales: list[PlantScales], seeds: list[int],
                 tuned: dict[str, PIDGains] | None, record: Sequence[int]) -> None:
        self.sc = scenario
        self.controllers = controllers
        self.r = len(seeds)
        self.g = len(controllers)
        self.n = self.r * self.g
        self.dt = CONTROL_PERIOD_S
        self.steps = round(scenario.duration_s / self.dt)
        nominal = PlantParams()
        robot = np.tile(np.arange(self.r), self.g)
        road = BatchRoadway(scenario.disturbance.roughness, seeds,
                            roadway_forward_m(scenario.duration_s))
        self.plant = BatchPlant(nominal, robot_params(scales, nominal), road, robot,
                                scenario.disturbance, self.dt)
        ctrl_model = NominalModel.from_params(nominal)
        self.ctrls = [BatchWalking(name, ctrl_model, self.r, tuned) for name in controllers]
        self.encoder = BatchEncoder(2 * self.n)
        self.streams = GaussStreams([s + SENSOR_SEED_OFFSET for s in seeds])
        ref = Reference.from_spec(scenario.reference)
        self.refs = [ref.sample(k * self.dt) for k in range(self.steps)]
        self.t = np.array([r.t for r in self.refs])
        self.metrics = StreamingMetrics(self.t, np.array([r.speed_mps for r in self.refs]),
                                        scenario.reference.start_time_s, self.n)
        sens = scenario.sensors
        self.sn = sens.speed_noise_std_radps
        self.hn = sens.heading_noise_std_rad
        self.att_every = max(1, round(ATTITUDE_PERIOD_S / self.dt))
        self.pres_every = max(1, round(PRESSURE_PERIOD_S / self.dt))
        self.block = NOISE_BLOCK
        self.sched = draw_schedule(1, self.block, self.sn > 0.0, self.hn > 0.0,
                                   self.att_every, self.pres_every)
        self.record = [int(i) for i in record]
        self.rec_cols = np.array([g * self.r + i for g in range(self.g) for i in self.record],
                                 dtype=np.int64)
        self.rec = np.zeros((self.steps, len(Trace.field_names()), self.rec_cols.size))

    def _noise_block(self) -> None:
        """Draw the next block of every robot's sensor noise (shape (ticks, …, R))."""
        z = self.streams.draw(self.sched.count)
        sc = self.sched
        self.nz_speed = np.ascontiguousarray((z[:, sc.speed] * self.sn).transpose(1, 2, 0)) \
            if self.sn > 0.0 else None
        att = z[:, sc.attitude]  # (R, B/5, 2)
        self.nz_head = np.ascontiguousarray((att[..., 0] * self.hn).T) if self.hn > 0.0 \
            else None
        self.nz_yaw = np.ascontiguousarray((att[..., 1] * _YAW_NOISE).T)
        self.nz_pres = np.ascontiguousarray((z[:, sc.pressure] * _PRESSURE_NOISE)
                                            .transpose(1, 2, 0))

    def run(self) -> tuple[dict[str, dict[str, Array]], dict[tuple[str, int], Trace]]:
        n, r, g, dt = self.n, self.r, self.g, self.dt
        plant = self.plant
        omega_m = np.zeros((2, n))
        heading_m = np.zeros(n)
        yaw_m = np.zeros(n)
        pres_m = np.zeros((2, n))
        theta_prev = np.zeros(2 * n)
        u = np.zeros((2, n))
        omega_ref = np.zeros((2, n))
        f_hat = np.zeros((3, n))
        neurons = np.zeros((3, n))
        for k in range(self.steps):
            i = k % self.block
            if i == 0:
                self._noise_block()
            ref = self.refs[k]
            for j, ctrl in enumerate(self.ctrls):
                sl = slice(j * r, (j + 1) * r)
                u[:, sl] = ctrl.step(omega_m[:, sl], heading_m[sl], yaw_m[sl], pres_m[:, sl],
                                     ref, dt)
                omega_ref[:, sl] = ctrl.diag.omega_ref
                f_hat[:, sl] = ctrl.diag.f_hat
                neurons[:, sl] = ctrl.diag.neurons
            s = plant.s
            self.metrics.add(k, plant.x, plant.y, s[PHI], plant.speed, s[WL:WR + 1],
                             omega_ref, u, f_hat, ref.x_m, ref.y_m, ref.heading_rad,
                             ref.speed_mps)
            if self.rec_cols.size:
                self._record(k, u, omega_ref, f_hat, neurons)
            t_prev = plant.t
            plant.step(u)
            tick = k + 1
            theta = plant.s[TL:TR + 1].reshape(-1).copy()
            w = self.encoder.sample(t_prev, theta_prev, plant.t, theta)
            theta_prev = theta
            if self.nz_speed is not None:
                w = (w.reshape(2, g, r) + self.nz_speed[i][:, None, :]).reshape(-1)
            omega_m = w.reshape(2, n)
            if tick % self.att_every == 0:
                a = (i + 1) // self.att_every - 1
                phi = plant.s[PHI]
                if self.nz_head is not None:
                    phi = (phi.reshape(g, r) + self.nz_head[a]).reshape(-1)
                heading_m = wrap(phi)
                yaw_m = (plant.yaw_rate.reshape(g, r) + self.nz_yaw[a]).reshape(-1)
            if tick % self.pres_every == 0:
                p = (i + 1) // self.pres_every - 1
                raw = plant.s[PL:PR + 1].reshape(2, g, r) + self.nz_pres[p][:, None, :]
                pres_m = (np.rint(raw / 1e4) / 100.0).reshape(2, n)
        res = self.metrics.result()
        metrics = {name: {key: v[j * r:(j + 1) * r].copy() for key, v in res.items()}
                   for j, name in enumerate(self.controllers)}
        return metrics, self._traces()

    def _record(self, k: int, u: Array, omega_ref: Array, f_hat: Array,
                neurons: Array) -> None:
        c = self.rec_cols
        p = self.plant
        s = p.s
        r = self.refs[k]
        row = (np.full(c.size, r.t), p.x[c], p.y[c], s[PHI, c], np.full(c.size, r.x_m),
               np.full(c.size, r.y_m), np.full(c.size, r.heading_rad), p.speed[c],
               np.full(c.size, r.speed_mps), s[WL, c], s[WR, c], omega_ref[0, c],
               omega_ref[1, c], u[0, c], u[1, c], f_hat[0, c], f_hat[1, c], f_hat[2, c],
               neurons[0, c], neurons[1, c], neurons[2, c])
        self.rec[k] = np.stack(row)

    def _traces(self) -> dict[tuple[str, int], Trace]:
        out: dict[tuple[str, int], Trace] = {}
        names = Trace.field_names()
        for col_i, col in enumerate(self.rec_cols):
            g, i = divmod(int(col), self.r)
            cols = {name: self.rec[:, f, col_i].tolist() for f, name in enumerate(names)}
            out[(self.controllers[g], i)] = Trace.from_columns(cols)
        return out
