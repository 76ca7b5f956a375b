"""Batch closed-loop runs: N robots × controllers in lockstep at the 1 kHz control rate.

The same loop as :func:`wecs_experiments.runner.run_direct` — at t_k the controller reads
the latest sensor samples, the truth is recorded, the vehicle holds the commands over
[t_k, t_k+1] and its sensors sample — for many robots at once, compiled (numba):
:func:`wecs_experiments.batch_loop.run_periods` runs whole blocks of periods of every
column (the plant kernel of :mod:`vehicle_sim.plant_kernel`,
:mod:`~vehicle_sim.encoder_kernel`, :mod:`~wecs_experiments.batch_control`,
:mod:`~wecs_experiments.batch_observer`, :mod:`~wecs_experiments.metrics`) without
the GIL, so :func:`simulate` runs groups of robots in threads side by side. Python
draws the sensor noise a block at a time and steps in where the loop cannot go on alone
(an encoder ring to grow, a track outside its stored roadway window).

Numba's on-disk cache of these kernels is dropped by
:mod:`~wecs_experiments.kernel_cache` whenever a source they are compiled from changes.
Robot i is the scenario with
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
from vehicle_sim.sensors import (
    ATTITUDE,
    PRESSURE,
    PRESSURE_NOISE,
    SPEED,
    TILT_NOISE,
    YAW_RATE_NOISE,
    EncoderBank,
    NoiseStreams,
)
from vehicle_sim.vehicle import ATTITUDE_PERIOD_S, PRESSURE_PERIOD_S
from wecs_experiments.batch_control import BatchWalking
from wecs_experiments.batch_loop import (
    DONE,
    NEED_NOISE,
    NEED_RING,
    Outputs,
    PlantArrays,
    Record,
    Schedule,
    Sensors,
    run_periods,
)
from wecs_experiments.batch_params import BatchRoadway, roadway_forward_m, robot_params
from wecs_experiments.batch_plant import BatchPlant
from wecs_experiments.metrics import StreamingMetrics
from wecs_experiments.runner import CONTROL_PERIOD_S
from wecs_experiments.trace import Trace
from wecs_service.control import walking as wk
from wecs_service.control.law_kernels import input_scales
from wecs_service.control.laws import PIDGains
from wecs_service.control.nominal import NominalModel
from wecs_service.reference import Reference
from wecs_service.scenario import PlantScales, Scenario

Array = NDArray[np.float64]

#: Most threads :func:`simulate` uses by default.
MAX_THREADS = 2
#: Fewest robots per thread worth a thread of its own (a thread holds the GIL only to
#: start a block of 500 periods; measured, 2 s of ``step``, SMC-SO: 1000 robots 430 → 796
#: robot-s/s on 1 → 2 threads, 200 robots 465 → 804).
MIN_ROBOTS_PER_THREAD = 50
#: Offset of the sensor-noise seed from the roadway seed (``Vehicle``).
SENSOR_SEED_OFFSET = 7919
#: Control periods per block of pre-drawn sensor noise (a multiple of 10).
NOISE_BLOCK = 500


@dataclass
class BatchResult:
    """Per-robot metrics of a batch run.

    ``metrics[controller][key]`` is an array over the robots (keys of
    :data:`~wecs_experiments.metrics.METRIC_KEYS`; ``stable`` as 0.0/1.0);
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
        self.plant = BatchPlant(nominal, robot_params(scales, nominal, scenario.disturbance,
                                                      scenario.sensors),
                                road, robot, scenario.disturbance, self.dt)
        self.nominal = NominalModel.from_params(nominal)
        ref = Reference.from_spec(scenario.reference)
        self.plant.place(*ref.start_pose)  # as Vehicle: where the path begins
        path = ref if scenario.control.path_following else None
        self.ctrls = [BatchWalking(name, self.nominal, self.r, tuned, path=path,
                                   machine=nominal)
                      for name in controllers]
        self.encoder = EncoderBank(2 * self.n)
        self.streams = NoiseStreams([s + SENSOR_SEED_OFFSET for s in seeds])
        self.refs = [ref.sample(k * self.dt) for k in range(self.steps)]
        self.t = np.array([r.t for r in self.refs])
        self.v_des = np.where(self.t >= ref.start_time_s, ref.speed_mps, 0.0)
        self.metrics = StreamingMetrics(self.t, scenario.reference.start_time_s, self.n)
        sens = scenario.sensors
        self.sn = sens.speed_noise_std_radps
        self.hn = sens.heading_noise_std_rad
        self.att_every = max(1, round(ATTITUDE_PERIOD_S / self.dt))
        self.pres_every = max(1, round(PRESSURE_PERIOD_S / self.dt))
        self.block = NOISE_BLOCK
        self.record = [int(i) for i in record]
        self.rec_cols = np.array([g * self.r + i for g in range(self.g) for i in self.record],
                                 dtype=np.int64)
        self.rec = np.zeros((self.steps, len(Trace.field_names()), self.rec_cols.size))

    def _schedule(self) -> Schedule:
        """The time-dependent inputs of every period (plant, setpoints, reference)."""
        ps = self.plant_schedule = self.plant.schedule(self.steps)
        refs = self.refs
        sp = [self.ctrls[0].setpoint(r) for r in refs]
        heading = [r.heading_rad for r in refs]
        return Schedule(
            np.concatenate(([self.plant.t], ps.t)), self.t, ps.step_l, ps.step_r, ps.slipf,
            ps.reuse, ps.refresh, np.array([s.ff_l for s in sp]),
            np.array([s.ff_r for s in sp]), np.array([s.acc for s in sp]), np.array(heading),
            np.array([r.yaw_rate_radps for r in refs]), np.array([r.x_m for r in refs]),
            np.array([r.y_m for r in refs]), np.array([float(np.cos(h)) for h in heading]),
            np.array([float(np.sin(h)) for h in heading]),
            np.array([r.speed_mps for r in refs]), self.v_des)

    def _noise(self, sensors: Sensors) -> Sensors:
        """The next block of every robot's sensor noise (shape (ticks, …, R)) in
        ``sensors``, from its :class:`~vehicle_sim.sensors.NoiseStreams` (the draws of
        ``SensorSuite``); zero-length arrays for noise that is off."""
        b, r, st = self.block, self.r, self.streams
        att = st.draw(ATTITUDE, b // self.att_every)  # (R, B/5, 4)
        return sensors._replace(
            nz_speed=np.ascontiguousarray((st.draw(SPEED, b) * self.sn).transpose(1, 2, 0))
            if self.sn > 0.0 else np.zeros((0, 2, r)),
            nz_head=np.ascontiguousarray((att[..., 0] * self.hn).T) if self.hn > 0.0
            else np.zeros((0, r)),
            nz_yaw=np.ascontiguousarray((att[..., 1] * YAW_RATE_NOISE).T),
            nz_roll=np.ascontiguousarray((att[..., 3] * TILT_NOISE).T),
            nz_pres=np.ascontiguousarray((st.draw(PRESSURE, b // self.pres_every)
                                          * PRESSURE_NOISE).transpose(1, 2, 0)))

    def run(self) -> tuple[dict[str, dict[str, Array]], dict[tuple[str, int], Trace]]:
        n, r = self.n, self.r
        plant, road, enc = self.plant, self.plant.roadway, self.encoder
        sched = self._schedule()
        pa = PlantArrays(plant.s, plant.pos, plant.trig, plant.truth, plant.table,
                         plant.slope, plant.outside, np.zeros((2, n)), plant.height,
                         road.table, road.heights, plant.robot, road.n, road.n_fwd,
                         road.n_back, plant.n_sub, plant.h)
        empty = np.zeros((0, 0))
        sensors = self._noise(Sensors(
            np.zeros((2, n)), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros((2, n)),
            np.zeros(2 * n), np.zeros(2 * n), enc.arrays, np.zeros((0, 0, 0)), empty, empty,
            empty, np.zeros((0, 0, 0)), self.block, self.att_every, self.pres_every))
        out = Outputs(np.zeros((2, n)), np.zeros((2, n)), np.zeros((3, n)), np.zeros((3, n)),
                      np.zeros((4, n)), np.ones(n))
        ctrls = tuple(c.arrays for c in self.ctrls)
        rec = Record(self.rec_cols, self.rec)
        speed_scale, heading_scale = input_scales(wk.SPEED_INPUT_SCALE, wk.HEADING_INPUT_SCALE)
        k, due, ready, base = 0, False, False, 0
        while True:
            status, k, due, need = run_periods(
                k, self.steps, due, ready, base, pa, ctrls, r, sched, sensors,
                self.metrics.arrays, out, rec, self.dt, self.nominal.a, speed_scale,
                heading_scale)
            ready = False
            if status == DONE:
                break
            if status == NEED_NOISE:
                base += self.block
                sensors = self._noise(sensors)
            elif status == NEED_RING:
                enc.grow(need)
                sensors = sensors._replace(encoder=enc.arrays)
            else:  # NEED_ROAD: a track outside the stored window, from the full profile
                plant.fill_slopes()
                plant.fill_heights()
                ready = True
        plant.advance(self.plant_schedule, self.steps)
        res = self.metrics.result()
        metrics = {name: {key: v[j * r:(j + 1) * r].copy() for key, v in res.items()}
                   for j, name in enumerate(self.controllers)}
        return metrics, self._traces()

    def _traces(self) -> dict[tuple[str, int], Trace]:
        out: dict[tuple[str, int], Trace] = {}
        names = Trace.field_names()
        for col_i, col in enumerate(self.rec_cols):
            g, i = divmod(int(col), self.r)
            cols = {name: self.rec[:, f, col_i].tolist() for f, name in enumerate(names)}
            out[(self.controllers[g], i)] = Trace.from_columns(cols)
        return out
