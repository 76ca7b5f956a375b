"""The walking controller of ``wecs_service.control`` over N robots (SMC laws compiled).

Mirrors, line by line, :class:`~wecs_service.control.laws.PIDLaw`,
:class:`~wecs_service.control.laws.SlidingModeLaw` (SMC, and SMC-SO with
:class:`~wecs_experiments.batch_observer.BatchRBF`),
:class:`~wecs_service.control.walking.HeadingFilter` and the cascade of
:class:`~wecs_service.control.walking.WalkingController` (heading loop → differential motor
speed Δ, bounded by ``DELTA_LIMIT`` → two motor-speed loops → valve commands, V).
Python's ``max(-lim, min(lim, u))`` is reproduced with its NaN behaviour (NaN → +lim).
The left and right speed loops run as one law over 2N columns (left first).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from wecs_experiments.batch_observer import C_INV_2B2, BatchRBF, estimate_column, update_column
from wecs_experiments.kernel_cache import refresh
from wecs_service.angles import TWO_PI
from wecs_service.control import walking as wk
from wecs_service.control.guidance import (
    G_LAMBDA,
    G_S,
    G_V,
    N_GUIDANCE_STATES,
    N_PATH_COLUMNS,
    guide_heading,
    guide_speed,
    machine_constants,
    path_pose,
    path_table,
    reset_state,
)
from wecs_service.control.laws import PIDGains, SMCGains
from wecs_service.control.nominal import NominalModel
from wecs_service.control.observer import ObserverConfig
from wecs_service.machine import MachineParams
from wecs_service.reference import Reference, expected_track_speeds

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


@njit(cache=True, inline="always")
def wrap(a: float) -> float:
    """``wecs_service.angles.wrap_angle``: a (rad) wrapped to (−π, π]."""
    return a - TWO_PI * np.ceil((a - math.pi) / TWO_PI)


class PIDArrays(NamedTuple):
    """State and gains of :class:`~wecs_service.control.laws.PIDLaw` on M columns."""

    kp: Array
    ki: Array
    kd: Array
    tf: Array  #: derivative filter time constants, s
    integral: Array
    e_filt: Array
    started: IntArray  #: (1,): 0 before the first step
    out: Array  #: the last outputs
    limit: Array  #: output bound per column (the heading law's follows the valves)


@njit(cache=True, nogil=True)
def pid_kernel(p: PIDArrays, e: Array, dt: float) -> None:
    """``PIDLaw.step`` on every column: u = −(k_p e + k_i ∫e + k_d ė_f), ė_f from the
    first-order filtered error, ∫e frozen while saturated and pushing (anti-windup),
    u clamped to ±limit as Python's ``max(-lim, min(lim, u))`` (NaN → +lim)."""
    first = p.started[0] == 0
    p.started[0] = 1
    for j in range(e.shape[0]):
        lim = p.limit[j]
        ej = e[j]
        ef_old = ej if first else p.e_filt[j]
        alpha = dt / (p.tf[j] + dt)
        ef = ef_old + alpha * (ej - ef_old)
        deriv = (ef - ef_old) / dt
        p.e_filt[j] = ef
        trial = p.integral[j] + ej * dt
        kde = p.kp[j] * ej
        kdd = p.kd[j] * deriv
        u = -(kde + p.ki[j] * trial + kdd)
        if abs(u) > lim and (u > 0) == (-ej > 0):
            u = -(kde + p.ki[j] * p.integral[j] + kdd)
        else:
            p.integral[j] = trial
        m = u if u < lim else lim
        p.out[j] = m if m > -lim else -lim


class BatchPID:
    """:class:`~wecs_service.control.laws.PIDLaw` over M columns (gains per column)."""

    def __init__(self, gains: list[PIDGains], limit: float) -> None:
        m = len(gains)
        self.arrays = PIDArrays(
            np.array([g.kp for g in gains], dtype=float),
            np.array([g.ki for g in gains], dtype=float),
            np.array([g.kd for g in gains], dtype=float),
            np.array([g.derivative_filter_s for g in gains], dtype=float),
            np.zeros(m), np.zeros(m), np.zeros(1, dtype=np.int64), np.zeros(m),
            np.full(m, float(limit)))

    def step(self, e: Array, dt: float) -> Array:
        """One period: output (M,) for errors e (M,)."""
        pid_kernel(self.arrays, np.ascontiguousarray(e, dtype=float), dt)
        return self.arrays.out.copy()


class SMCArrays(NamedTuple):
    """State and constants of :class:`~wecs_service.control.laws.SlidingModeLaw` on M
    columns, with the arrays of its :class:`~wecs_experiments.batch_observer.BatchRBF`
    (placeholders of one column when ``with_observer`` is False)."""

    gains: Array  #: k₁, k₂ + k₃, ε, Φ
    g: float  #: input gain of the nominal model
    limit: Array  #: output bound per column
    integral: Array
    s: Array  #: sliding variable of the last step
    f_hat: Array  #: observer estimate of the last step (0 without observer)
    u: Array  #: the last outputs
    with_observer: bool
    c: Array
    w: Array
    n: IntArray
    added: IntArray
    merged: IntArray
    h: Array
    d2: Array
    cfg: Array


@njit(cache=True, nogil=True)
def smc_kernel(p: SMCArrays, e: Array, f0: Array, ref_rate: float, dt: float,
               z: Array) -> None:
    """``SlidingModeLaw.step`` on every column (with its RBF observer if with_observer;
    z (M, dim): its normalised inputs): u = (ẏ_ref − f₀ − F̂ − k₁e − (k₂ + k₃)s −
    ε sat(s/Φ))/g, s = e + k₁∫e (eq. 21–37)."""
    k1, k23, eps, boundary = p.gains[0], p.gains[1], p.gains[2], p.gains[3]
    g, obs = p.g, p.with_observer
    c, w, n, h, d2 = p.c, p.w, p.n, p.h, p.d2
    inv_2b2 = p.cfg[C_INV_2B2]
    for j in range(e.shape[0]):
        lim = p.limit[j]
        ej = e[j]
        trial = p.integral[j] + ej * dt
        s = ej + k1 * trial
        fh = 0.0
        if obs:
            fh = estimate_column(c, w, h, d2, j, n[j], z, j, inv_2b2)
        x = s / boundary
        sat = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
        u = (ref_rate - f0[j] - fh - k1 * ej - k23 * s - eps * sat) / g
        big = abs(u) > lim
        if big and (u > 0) == (-ej * g > 0):
            # saturated and the error keeps pushing: freeze ∫e (anti-windup)
            s = ej + k1 * p.integral[j]
        else:
            p.integral[j] = trial
        p.s[j] = s
        if obs and not (big and (u > 0) == (-s * g > 0)):
            n[j], a, m = update_column(c, w, h, d2, j, n[j], z, j, s, dt, p.cfg)
            p.added[j] += a
            p.merged[j] += m
        p.f_hat[j] = fh
        if not math.isfinite(u):
            u = 0.0
        u = u if u < lim else lim
        p.u[j] = u if u > -lim else -lim


class BatchSMC:
    """:class:`~wecs_service.control.laws.SlidingModeLaw` over M columns (compiled)."""

    def __init__(self, gains: SMCGains, g: float, limit: float, columns: int,
                 observer: BatchRBF | None = None) -> None:
        self.gains = gains
        self.observer = observer
        o = observer if observer is not None else BatchRBF(ObserverConfig(max_neurons=1), 1)
        self.arrays = SMCArrays(
            np.array([gains.k1, gains.k2 + gains.k3, gains.eps, gains.boundary]), float(g),
            np.full(columns, float(limit)), np.zeros(columns), np.zeros(columns), np.zeros(columns),
            np.zeros(columns), observer is not None, o.c, o.w, o.n, o.added, o.merged, o.h,
            o.d2, o.cfg)

    def step(self, e: Array, f0: Array | float, ref_rate: float, dt: float,
             z: Array | None = None) -> Array:
        """One period (see the scalar law); z (M, dim): normalised observer inputs."""
        if self.observer is not None and z is None:
            raise ValueError("SMC-SO needs observer inputs z")
        f0a = np.broadcast_to(np.asarray(f0, dtype=float), e.shape)
        zz = z if z is not None else self.arrays.h
        smc_kernel(self.arrays, np.ascontiguousarray(e, dtype=float),
                   np.ascontiguousarray(f0a), float(ref_rate), dt, np.ascontiguousarray(zz))
        return self.arrays.u.copy()


#: Controller kinds of :class:`ControllerArrays` (``pid`` and ``pid-tuned`` are PID).
KIND_PID, KIND_SMC = 0, 1


class ControllerArrays(NamedTuple):
    """Everything one walking controller on r robots keeps between periods (the cascade
    of :class:`~wecs_service.control.walking.WalkingController`): the heading filter,
    the heading law (r columns) and the speed law (2r columns: left, then right). The
    laws of the other kind are zero-column placeholders."""

    kind: int
    hf_value: Array  #: heading filter output, rad (r,)
    hf_started: IntArray  #: (1,): 0 before the first update
    hf_gain: float  #: min(1, dt/τ) of the heading filter
    pid_heading: PIDArrays
    pid_speed: PIDArrays
    smc_heading: SMCArrays
    smc_speed: SMCArrays
    # per-period work arrays
    e: Array  #: speed errors (2r,)
    f0: Array  #: nominal drift −a·ω (2r,), and the heading law's zero (first r)
    z: Array  #: speed observer inputs (2r, 3)
    e_phi: Array  #: heading errors (r,)
    z_h: Array  #: heading observer inputs (r, 3)
    # path following (``WalkingController.step_path``; zero-row placeholders when off)
    follow: bool
    guidance: Array  #: the guidance state of each robot (r, N_GUIDANCE_STATES)
    path: Array  #: the path table (segments, 6)
    machine: Array  #: the guidance's machine constants
    yaw_ff: Array  #: the path loop's yaw-rate feed-forward per robot, rad/s (r,)


class Setpoint(NamedTuple):
    """What the walking cascade takes from the reference at one period (same for every
    robot): motor-speed feed-forwards and acceleration (rad/s, rad/s²), heading (rad),
    yaw rate (rad/s), and the desired walking speed of path following (m/s)."""

    ff_l: float
    ff_r: float
    acc: float
    heading: float
    yaw_rate: float
    v_des: float


@njit(cache=True, nogil=True)
def walking_kernel(ca: ControllerArrays, off: int, sp: Setpoint, omega: Array,
                   heading: Array, yaw_rate: Array, pressure: Array, dt: float,
                   drift: float, speed_scale: Array, heading_scale: Array, u: Array,
                   omega_ref: Array, f_hat: Array, neurons: Array, ref: Array,
                   scale: Array) -> None:
    """One period of the controller on the robots in columns off … off + r − 1 of the
    measurements omega (2, N) rad/s, heading, yaw_rate (N,) rad, rad/s, pressure (2, N)
    MPa: valve commands into u (2, N), V, and the diagnostics omega_ref (2, N), f_hat and
    neurons (3, N) (``WalkingController.step``, or ``step_path`` with ``ca.follow``;
    drift: the nominal model's a). With ``ca.follow`` also the reference followed, into
    ref (4, N) (x m, y m, heading rad, speed m/s), and the speed scale into scale (N,)."""
    r = ca.hf_value.shape[0]
    # heading filter (HeadingFilter.update): the first sample as it is
    first = ca.hf_started[0] == 0
    ca.hf_started[0] = 1
    for i in range(r):
        hd = heading[off + i]
        if first:
            v = hd
        else:
            v = ca.hf_value[i] + yaw_rate[off + i] * dt
            v += ca.hf_gain * wrap(hd - v)
        ca.hf_value[i] = v
        if ca.follow:
            # the path loop's heading reference and the bound on Δ (guidance.py)
            href, yaw_ff, dmax = guide_heading(
                ca.guidance[i], ca.path, ca.machine, omega[0, off + i], omega[1, off + i],
                v, pressure[0, off + i], pressure[1, off + i], dt)
            ca.e_phi[i] = wrap(v - href)
            ca.yaw_ff[i] = yaw_ff
            if ca.kind == KIND_PID:
                ca.pid_heading.limit[i] = dmax
            else:
                ca.smc_heading.limit[i] = dmax
        else:
            ca.e_phi[i] = wrap(v - sp.heading)
            ca.yaw_ff[i] = sp.yaw_rate
    # heading loop → Δ (rad/s), bounded by DELTA_LIMIT (the paper's structure) or by the
    # valves (path following)
    if ca.kind == KIND_PID:
        pid_kernel(ca.pid_heading, ca.e_phi, dt)
        delta = ca.pid_heading.out
    else:
        sh = ca.smc_heading
        if sh.with_observer:
            for i in range(r):
                ca.z_h[i, 0] = ca.e_phi[i] / heading_scale[0]
                ca.z_h[i, 1] = ca.yaw_ff[i] / heading_scale[1]
                ca.z_h[i, 2] = (pressure[1, off + i] - pressure[0, off + i]) / heading_scale[2]
        for i in range(r):
            ca.f0[i] = 0.0
        smc_kernel(sh, ca.e_phi, ca.f0, 0.0, dt, ca.z_h)
        delta = sh.u
    # speed references and errors (left columns first)
    for i in range(r):
        if ca.follow:
            gi = ca.guidance[i]
            ff_l, ff_r = guide_speed(gi, ca.path, ca.machine, sp.v_des, delta[i], dt)
            px, py, ph, pk = path_pose(ca.path, gi[G_S])
            ref[0, off + i] = px
            ref[1, off + i] = py
            ref[2, off + i] = ph
            ref[3, off + i] = gi[G_V]
            scale[off + i] = gi[G_LAMBDA]
        else:
            ff_l, ff_r = sp.ff_l, sp.ff_r
        wl = ff_l - delta[i]
        wr = ff_r + delta[i]
        omega_ref[0, off + i] = wl
        omega_ref[1, off + i] = wr
        ca.e[i] = omega[0, off + i] - wl
        ca.e[r + i] = omega[1, off + i] - wr
    if ca.kind == KIND_PID:
        pid_kernel(ca.pid_speed, ca.e, dt)
        out = ca.pid_speed.out
    else:
        ss = ca.smc_speed
        for side in range(2):
            for i in range(r):
                j = side * r + i
                om = omega[side, off + i]
                ca.f0[j] = -drift * om
                if ss.with_observer:
                    ca.z[j, 0] = om / speed_scale[0]
                    ca.z[j, 1] = omega_ref[side, off + i] / speed_scale[1]
                    ca.z[j, 2] = pressure[side, off + i] / speed_scale[2]
        smc_kernel(ss, ca.e, ca.f0, 0.0 if ca.follow else sp.acc, dt, ca.z)
        out = ss.u
        for i in range(r):
            f_hat[0, off + i] = ss.f_hat[i]
            f_hat[1, off + i] = ss.f_hat[r + i]
            f_hat[2, off + i] = ca.smc_heading.f_hat[i]
            if ss.with_observer and ca.smc_heading.with_observer:
                neurons[0, off + i] = ss.n[i]
                neurons[1, off + i] = ss.n[r + i]
                neurons[2, off + i] = ca.smc_heading.n[i]
    for i in range(r):
        u[0, off + i] = out[i]
        u[1, off + i] = out[r + i]


class BatchWalking:
    """One controller (``pid``, ``pid-tuned``, ``smc``, ``smc-so``) on r robots: the
    arrays (:attr:`arrays`) that :func:`walking_kernel` steps."""

    def __init__(self, name: str, nominal: NominalModel, n: int, dt: float,
                 tuned: dict[str, PIDGains] | None = None,
                 path: Reference | None = None, machine: MachineParams | None = None) -> None:
        """``path``: follow it (path-following mode, ``WalkingController.step_path``)
        with the guidance of ``machine`` (default ``MachineParams()``); None: the paper's
        structure."""
        if name not in wk.CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}; choose from "
                             f"{', '.join(wk.CONTROLLERS)}")
        self.name = name
        self.nominal = nominal
        self.n = n
        u_max = nominal.u_max
        if name in ("pid", "pid-tuned"):
            gains = {"speed": wk.PAPER_PID, "heading": wk.PAPER_PID}
            if name == "pid-tuned":
                gains = tuned if tuned is not None else wk.load_tuned_pid()
            kind = KIND_PID
            pid_h = BatchPID([gains["heading"]] * n, wk.DELTA_LIMIT)
            pid_s = BatchPID([gains["speed"]] * 2 * n, u_max)
            smc_h = BatchSMC(wk.PAPER_SMC_HEADING, nominal.g_heading, wk.DELTA_LIMIT, 0)
            smc_s = BatchSMC(wk.PAPER_SMC_SPEED, nominal.g, u_max, 0)
        else:
            kind = KIND_SMC
            with_obs = name == "smc-so"
            pid_h = BatchPID([], wk.DELTA_LIMIT)
            pid_s = BatchPID([], u_max)
            smc_h = BatchSMC(wk.PAPER_SMC_HEADING, nominal.g_heading, wk.DELTA_LIMIT, n,
                             BatchRBF(wk.HEADING_OBSERVER, n) if with_obs else None)
            smc_s = BatchSMC(wk.PAPER_SMC_SPEED, nominal.g, u_max, 2 * n,
                             BatchRBF(wk.SPEED_OBSERVER, 2 * n) if with_obs else None)
        if path is not None:
            table = path_table(path.segments)
            guidance = np.zeros((n, N_GUIDANCE_STATES))
            x0, y0, _ = path.start_pose
            for i in range(n):
                reset_state(guidance[i], x0, y0)
        else:
            table = np.zeros((1, N_PATH_COLUMNS))
            guidance = np.zeros((0, N_GUIDANCE_STATES))
        self.arrays = ControllerArrays(
            kind, np.zeros(n), np.zeros(1, dtype=np.int64),
            min(1.0, dt / wk.HEADING_FILTER_S), pid_h.arrays, pid_s.arrays, smc_h.arrays,
            smc_s.arrays, np.zeros(2 * n), np.zeros(2 * n), np.zeros((2 * n, 3)),
            np.zeros(n), np.zeros((n, 3)), path is not None, guidance, table,
            machine_constants(machine if machine is not None else MachineParams()),
            np.zeros(n))

    def setpoint(self, ref: wk.ReferenceLike, v_des: float = 0.0) -> Setpoint:
        """The reference sample as the cascade uses it (``WalkingController.step``), with
        the desired walking speed of path following v_des (m/s)."""
        nom = self.nominal
        v_l, v_r = expected_track_speeds(ref.speed_mps, ref.yaw_rate_radps, nom.icr_spacing)
        return Setpoint(nom.motor_speed(v_l), nom.motor_speed(v_r),
                        nom.motor_speed(ref.accel_mps2), ref.heading_rad, ref.yaw_rate_radps,
                        v_des)


refresh(__name__)
