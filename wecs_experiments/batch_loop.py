"""The batch's control periods, compiled: many periods of every column in one call.

One period is :func:`wecs_experiments.runner.run_direct`'s, for every column: at t_k each
controller reads the latest sensor samples (:func:`~wecs_service.control.law_kernels.
walking_kernel`), the truth and the commands are recorded
(:func:`~wecs_experiments.metrics.add_kernel`), the vehicle holds the commands over
[t_k, t_k+1] (:func:`~vehicle_sim.plant_kernel.step_kernel` on the roadway slopes of
:func:`~vehicle_sim.plant_kernel.window_slopes`) and its sensors sample at t_k+1
(:func:`~vehicle_sim.encoder_kernel.encoder_kernel`, the pre-drawn noise, attitude
every 5th — its roll from the roadway heights under the tracks,
:func:`~vehicle_sim.plant_kernel.roll_angle` — and pressures every 10th tick).
:func:`run_periods` strings the periods together without returning to Python, so the
loop holds the GIL only while it is called, and the threads of
:func:`wecs_experiments.batch.simulate` run side by side.

It returns early, with a status, where Python has to act between two periods: the next
block of sensor noise is needed (:data:`NEED_NOISE`), an encoder's edge ring must grow
(:data:`NEED_RING`), or a track is outside its stored roadway window (:data:`NEED_ROAD`:
the caller fills the slopes and the heights from the full profile and resumes with
``slopes_ready``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from vehicle_sim.encoder_kernel import EncoderArrays, encoder_kernel
from vehicle_sim.plant_kernel import (
    PHI,
    PL,
    T_VX,
    T_WZ,
    TL,
    TR,
    WL,
    WR,
    roll_angle,
    step_kernel,
    window_slopes,
)
from vehicle_sim.plant_kernel import YAW_RATE_BIAS as K_YAW_RATE_BIAS
from vehicle_sim.plant_kernel import K as K_K
from wecs_experiments.kernel_cache import refresh
from wecs_experiments.metrics import MetricsArrays, RefSample, add_kernel
from wecs_service.control.law_kernels import ControllerArrays, Setpoint, walking_kernel, wrap

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: :func:`run_periods` statuses: all periods done, or what Python must do first.
DONE, NEED_NOISE, NEED_RING, NEED_ROAD = range(4)


class PlantArrays(NamedTuple):
    """:class:`~wecs_experiments.batch_plant.BatchPlant`'s arrays and constants."""

    s: Array
    pos: Array
    trig: Array
    truth: Array
    table: Array
    slope: Array
    outside: NDArray[np.bool_]
    dist: Array  #: track distances at the period's start (work array, (2, N))
    height: Array  #: floor heights under the tracks at an attitude sample, m (2, N)
    road: Array  #: the roadway slope windows (``BatchRoadway.table``)
    road_height: Array  #: the roadway height windows (``BatchRoadway.heights``)
    robot: IntArray
    n_profile: int
    n_fwd: int
    n_back: int
    n_sub: int
    h: float


class Schedule(NamedTuple):
    """Per-period inputs of the whole run that depend on time alone (arrays over k)."""

    t: Array  #: plant time at the start of period k, s (k = 0 … steps; t[steps]: the end)
    ref_t: Array  #: the reference's time of period k, k·dt, s
    step_l: Array
    step_r: Array
    slipf: Array
    reuse: NDArray[np.bool_]
    refresh: NDArray[np.bool_]
    ff_l: Array  #: the controllers' setpoint (``Setpoint``) per period
    ff_r: Array
    acc: Array
    heading: Array
    yaw_rate: Array
    ref_x: Array  #: the reference pose and speed per period (metrics, traces)
    ref_y: Array
    ref_cos: Array
    ref_sin: Array
    ref_speed: Array
    v_des: Array  #: the desired walking speed of path following per period, m/s


class Sensors(NamedTuple):
    """What the controllers read (the latest samples), the encoder and the noise block."""

    omega: Array  #: motor speeds, rad/s (2, N)
    heading: Array  #: rad (N,)
    yaw_rate: Array  #: rad/s (N,)
    roll: Array  #: rad (N,), + = the right side down
    pressure: Array  #: MPa (2, N)
    theta_prev: Array  #: true motor angles at the last sample (2N,)
    theta: Array  #: work array (2N,)
    encoder: EncoderArrays
    nz_speed: Array  #: (B, 2, R) speed noise per tick of the block (B = 0: none)
    nz_head: Array  #: (B/5, R) heading noise (first dim 0: none)
    nz_yaw: Array  #: (B/5, R)
    nz_roll: Array  #: (B/5, R)
    nz_pres: Array  #: (B/10, 2, R)
    block: int  #: periods per noise block (B)
    att_every: int
    pres_every: int


class Record(NamedTuple):
    """Full-rate traces of some columns: ``rows[k, field, i]`` for column ``cols[i]``
    (the fields of ``Trace``, in order)."""

    cols: IntArray
    rows: Array


class Outputs(NamedTuple):
    """The commands and diagnostics of the current period (all columns)."""

    u: Array  #: valve commands, V (2, N)
    omega_ref: Array  #: (2, N)
    f_hat: Array  #: (3, N)
    neurons: Array  #: (3, N)
    ref: Array  #: the reference each column followed: x m, y m, heading rad, speed m/s (4, N)
    scale: Array  #: the supervisor's speed scale λ (N,) (1 in the paper's structure)


@njit(cache=True, nogil=True)
def _sample_sensors(p: PlantArrays, sn: Sensors, r: int, tick: int, row: int) -> None:
    """The vehicle's sensors at tick (the end of a period; ``row``: its period's row in
    the noise block), as ``Vehicle.step``: M/T motor speeds (``sn.encoder.speed``, just
    sampled) + noise every tick, heading, yaw rate and roll every ``att_every``-th (the
    roll from the floor heights ``p.height`` under the tracks at tick, as
    ``Plant.tilt``), pressures (0.01 MPa steps) every ``pres_every``-th. ``sn.theta``
    holds the true motor angles at tick."""
    n = p.s.shape[1]
    speed = sn.encoder.speed
    noisy = sn.nz_speed.shape[0] > 0
    for j in range(n):
        sn.theta_prev[j] = sn.theta[j]
        sn.theta_prev[n + j] = sn.theta[n + j]
        rj = j % r
        for side in range(2):
            w = speed[side * n + j]
            if noisy:
                w = w + sn.nz_speed[row, side, rj]
            sn.omega[side, j] = w
    if tick % sn.att_every == 0:
        a = (row + 1) // sn.att_every - 1
        head = sn.nz_head.shape[0] > 0
        for j in range(n):
            phi = p.s[PHI, j]
            if head:
                phi = phi + sn.nz_head[a, j % r]
            sn.heading[j] = wrap(phi)
            sn.yaw_rate[j] = (p.truth[T_WZ, j] + sn.nz_yaw[a, j % r]
                              + p.table[j, K_YAW_RATE_BIAS])  # gyro bias
            sn.roll[j] = (roll_angle(p.height[0, j], p.height[1, j], p.table, j)
                          + sn.nz_roll[a, j % r])
    if tick % sn.pres_every == 0:
        q = (row + 1) // sn.pres_every - 1
        for j in range(n):
            for side in range(2):
                raw = p.s[PL + side, j] + sn.nz_pres[q, side, j % r]
                sn.pressure[side, j] = np.rint(raw / 1e4) / 100.0


@njit(cache=True, nogil=True)
def _road(p: PlantArrays, heights: bool) -> bool:
    """The roadway under the tracks at the current state from the stored windows: the
    slopes of the next period into ``p.slope`` and, if ``heights``, the floor heights of
    an attitude sample into ``p.height``. Whether every lookup was in the windows (else
    the caller fills them from the full profiles)."""
    n = p.s.shape[1]
    for j in range(n):
        p.dist[0, j] = p.table[j, K_K] * p.s[TL, j]
        p.dist[1, j] = p.table[j, K_K] * p.s[TR, j]
    ok = window_slopes(p.road, p.robot, p.dist, p.n_profile, p.n_fwd, p.n_back, p.slope,
                       p.outside)
    if heights:
        ok = window_slopes(p.road_height, p.robot, p.dist, p.n_profile, p.n_fwd, p.n_back,
                           p.height, p.outside) and ok
    return ok


@njit(cache=True, nogil=True)
def _record(rec: Record, k: int, sc: Schedule, p: PlantArrays, out: Outputs) -> None:
    """Trace row k of the recorded columns (``Trace.field_names()`` order)."""
    cols = rec.cols
    for i in range(cols.shape[0]):
        c = cols[i]
        vals = (sc.ref_t[k], p.pos[0, c], p.pos[1, c], p.s[PHI, c], out.ref[0, c],
                out.ref[1, c], out.ref[2, c], p.truth[T_VX, c], out.ref[3, c], p.s[WL, c],
                p.s[WR, c], out.omega_ref[0, c], out.omega_ref[1, c], out.u[0, c],
                out.u[1, c], out.f_hat[0, c], out.f_hat[1, c], out.f_hat[2, c],
                out.neurons[0, c], out.neurons[1, c], out.neurons[2, c], out.scale[c])
        f = 0
        for v in vals:
            rec.rows[k, f, i] = v
            f += 1


@njit(cache=True, nogil=True)
def run_periods(k: int, k_end: int, sensors_due: bool, slopes_ready: bool, noise_base: int,
                p: PlantArrays, ctrls: tuple[ControllerArrays, ...], r: int,
                sc: Schedule, sn: Sensors, ma: MetricsArrays, out: Outputs, rec: Record,
                dt: float, drift: float, speed_scale: Array,
                heading_scale: Array) -> tuple[int, int, bool, int]:
    """Run periods k … k_end − 1 of every column (r robots per controller group).

    sensors_due: the sensors still have to sample the end of period k − 1 (the first
    call: False); slopes_ready: ``p.slope`` already holds period k's slopes (and
    ``p.height`` the floor heights under the tracks, if k is an attitude tick: the same
    state, so the roadway is looked up before the sensors sample, and a lookup outside
    the windows returns before the encoder has run);
    noise_base: the period whose sensor sample is row 0 of the noise block. Returns
    (status, the next period, sensors_due, encoder ring slots needed).
    """
    n = p.s.shape[1]
    while k < k_end:
        if sensors_due:
            row = k - 1 - noise_base
            if row >= sn.block:
                return NEED_NOISE, k, True, 0
            if not slopes_ready:
                if not _road(p, k % sn.att_every == 0):
                    return NEED_ROAD, k, True, 0
                slopes_ready = True
            for j in range(n):
                sn.theta[j] = p.s[TL, j]
                sn.theta[n + j] = p.s[TR, j]
            need = encoder_kernel(sn.encoder, sc.t[k - 1], sn.theta_prev, sc.t[k], sn.theta)
            if need:
                return NEED_RING, k, True, need
            _sample_sensors(p, sn, r, k, row)
            sensors_due = False
        if not slopes_ready and not _road(p, False):
            return NEED_ROAD, k, False, 0
        slopes_ready = False
        sp = Setpoint(sc.ff_l[k], sc.ff_r[k], sc.acc[k], sc.heading[k], sc.yaw_rate[k],
                      sc.v_des[k])
        any_follow = False
        for g in range(len(ctrls)):
            ca = ctrls[g]
            walking_kernel(ca, g * r, sp, sn.omega, sn.heading, sn.yaw_rate, sn.roll,
                           sn.pressure, dt, drift, speed_scale, heading_scale, out.u,
                           out.omega_ref, out.f_hat, out.neurons, out.ref, out.scale)
            if ca.follow:
                any_follow = True
            else:
                for j in range(g * r, (g + 1) * r):
                    out.ref[0, j] = sc.ref_x[k]
                    out.ref[1, j] = sc.ref_y[k]
                    out.ref[2, j] = sc.heading[k]
                    out.ref[3, j] = sc.ref_speed[k]
                    out.scale[j] = 1.0
        add_kernel(ma, k, RefSample(sc.ref_x[k], sc.ref_y[k], sc.heading[k],
                                    sc.ref_speed[k], sc.ref_cos[k], sc.ref_sin[k]),
                   out.ref if any_follow else out.ref[:, :0], p.pos[0], p.pos[1], p.s[PHI],
                   p.truth[T_VX], p.s[WL:WR + 1], out.omega_ref, out.u, out.f_hat,
                   out.neurons, out.scale)
        if rec.cols.shape[0] > 0:
            _record(rec, k, sc, p, out)
        step_kernel(p.s, p.pos, p.trig, p.truth, out.u, p.table, sc.slipf[k],
                    sc.step_l[k], sc.step_r[k], sc.reuse[k], p.n_sub, p.h, sc.refresh[k],
                    p.slope)
        sensors_due = True
        k += 1
    return DONE, k, sensors_due, 0


refresh(__name__)
