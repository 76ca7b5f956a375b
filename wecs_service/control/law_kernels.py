"""The control laws and the walking cascade, compiled (numba), over columns.

One set of functions, two users: the single-robot classes of
:mod:`wecs_service.control.laws` and :mod:`wecs_service.control.walking` (one column, N = 1)
and the batch simulator (``wecs_experiments.batch_control`` / ``batch_loop``: one column
per robot). So the controller of the service and the batch run the same arithmetic.

- :func:`pid_kernel`: the PID law (:class:`~wecs_service.control.laws.PIDLaw`).
- :func:`smc_kernel`: the integral sliding-mode law, SMC, and with its RBF observer
  (:mod:`wecs_service.control.observer_kernel`, eq. 15–20 and 38) SMC-SO
  (:class:`~wecs_service.control.laws.SlidingModeLaw`, eq. 21–37).
- :func:`heading_filter`: the complementary heading filter with gyro-bias estimation
  (:class:`~wecs_service.control.walking.HeadingFilter`).
- :func:`walking_kernel`: one period of the cascade of
  :class:`~wecs_service.control.walking.WalkingController` (heading filter → heading loop
  → differential motor speed Δ → two motor-speed loops → valve commands), in the paper's
  structure or in path-following mode (:mod:`wecs_service.control.guidance`).

Each law's state lives in arrays of M columns (a NamedTuple of arrays, updated in place);
the laws take the whole arrays and loop over the columns. Outputs are clamped as
Python's ``max(-lim, min(lim, u))`` is, NaN included (NaN → +lim).

These kernels compile in the functions of ``observer_kernel.py`` and ``guidance.py``;
numba's on-disk cache is keyed on this file alone, so :func:`~wecs_service.kernel_cache.
refresh` drops it when one of those sources changes.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numba import njit, types
from numba.experimental import structref
from numpy.typing import NDArray

from wecs_service.angles import TWO_PI
from wecs_service.control.guidance import (
    G_LAMBDA,
    G_S,
    G_V,
    guide_heading,
    guide_speed,
    note_valves,
    path_pose,
)
from wecs_service.control.observer_kernel import (
    C_INV_2B2,
    ObserverArrays,
    estimate_column,
    observer_arrays,
    update_column,
)
from wecs_service.kernel_cache import refresh

if TYPE_CHECKING:
    from wecs_service.control.laws import PIDGains, SMCGains

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Controller kinds of :class:`ControllerArrays` (``pid`` and ``pid-tuned`` are PID).
KIND_PID, KIND_SMC = 0, 1


@njit(cache=True, inline="always")
def wrap(a: float) -> float:
    """``wecs_service.angles.wrap_angle``: a (rad) wrapped to (−π, π]."""
    return a - TWO_PI * np.ceil((a - math.pi) / TWO_PI)


@njit(cache=True, inline="always")
def clamp(x: float, lim: float) -> float:
    """x clipped to [−lim, lim] as ``max(-lim, min(lim, x))`` (NaN → lim)."""
    x = x if x < lim else lim
    return x if x > -lim else -lim


@njit(cache=True, inline="always")
def sat(x: float) -> float:
    """The saturation function: x clipped to [−1, 1]."""
    return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)


# -- PID ---------------------------------------------------------------------------------


class PIDArrays(NamedTuple):
    """State and gains of the PID law on M columns."""

    kp: Array
    ki: Array
    kd: Array
    tf: Array  #: derivative filter time constants, s
    integral: Array  #: ∫e, units of e·s
    e_filt: Array  #: the filtered error
    derivative: Array  #: ė of the filtered error of the last step, units of e per s
    started: IntArray  #: (1,): 0 before the first step
    out: Array  #: the last outputs
    limit: Array  #: output bound per column (the heading law's follows the valves)


def pid_arrays(gains: list[PIDGains], limit: float) -> PIDArrays:
    """M = len(gains) PID laws (gains per column), all bounded by ±limit, at rest."""
    m = len(gains)
    return PIDArrays(
        np.array([g.kp for g in gains], dtype=float),
        np.array([g.ki for g in gains], dtype=float),
        np.array([g.kd for g in gains], dtype=float),
        np.array([g.derivative_filter_s for g in gains], dtype=float),
        np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(1, dtype=np.int64), np.zeros(m),
        np.full(m, float(limit)))


def pid_reset(p: PIDArrays) -> None:
    """Back to rest: integrator, filter and output cleared (the limits are kept)."""
    for a in (p.integral, p.e_filt, p.derivative, p.started, p.out):
        a[:] = 0


@njit(cache=True, nogil=True)
def pid_kernel(p: PIDArrays, e: Array, dt: float) -> None:
    """One period of u = −(k_P·e + k_I·∫e + k_D·ė) on every column, for errors e (M,)
    (e = y − y_ref) and the period dt (s), into ``p.out``.

    The derivative acts on the error filtered with time constant ``tf`` (first order);
    the first step takes the error as the filter's state. The integrator stops while the
    output is saturated in the direction the error drives it (conditional integration,
    anti-windup). u is clamped to ±limit (:func:`clamp`)."""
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
        p.derivative[j] = deriv
        trial = p.integral[j] + ej * dt
        kde = p.kp[j] * ej
        kdd = p.kd[j] * deriv
        u = -(kde + p.ki[j] * trial + kdd)
        if abs(u) > lim and (u > 0) == (-ej > 0):
            # saturated and the error pushes further: hold the integrator
            u = -(kde + p.ki[j] * p.integral[j] + kdd)
        else:
            p.integral[j] = trial
        p.out[j] = clamp(u, lim)


@njit(cache=True, nogil=True)
def pid_step(p: PIDArrays, e_buf: Array, e: float, dt: float) -> float:
    """:func:`pid_kernel` on one column (``e_buf`` (1,): scratch): the output."""
    e_buf[0] = e
    pid_kernel(p, e_buf, dt)
    return p.out[0]


# -- SMC / SMC-SO ------------------------------------------------------------------------


class SMCArrays(NamedTuple):
    """State and constants of the sliding-mode law on M columns, with its observers'
    hidden layers (a one-column placeholder when ``with_observer`` is False)."""

    gains: Array  #: k₁, k₂ + k₃, ε, Φ
    g: float  #: input gain of the nominal model (units of ẏ per unit of u)
    limit: Array  #: output bound per column
    integral: Array  #: ∫e
    s: Array  #: sliding variable of the last step
    f_hat: Array  #: observer estimate of the last step (0 without observer)
    u: Array  #: the last outputs
    with_observer: bool
    obs: ObserverArrays


def smc_arrays(gains: SMCGains, g: float, limit: float, columns: int,
               observer: ObserverArrays | None = None) -> SMCArrays:
    """M = ``columns`` sliding-mode laws at rest, bounded by ±limit, with the hidden
    layers ``observer`` (M columns: SMC-SO) or none (SMC: a one-column layer of a single
    unit stands in, never read)."""
    if observer is None:
        from wecs_service.control.observer import ObserverConfig
        obs = observer_arrays(ObserverConfig(max_neurons=1), 1)
    else:
        obs = observer
    return SMCArrays(
        np.array([gains.k1, gains.k2 + gains.k3, gains.eps, gains.boundary]), float(g),
        np.full(columns, float(limit)), np.zeros(columns), np.zeros(columns),
        np.zeros(columns), np.zeros(columns), observer is not None, obs)


def smc_reset(p: SMCArrays) -> None:
    """Back to rest: ∫e, s, F̂ and the output cleared (limits kept; the observers are
    reset by their owners)."""
    for a in (p.integral, p.s, p.f_hat, p.u):
        a[:] = 0.0


@njit(cache=True, nogil=True)
def smc_kernel(p: SMCArrays, e: Array, f0: Array, ref_rate: float, dt: float,
               z: Array) -> None:
    """One period of u = (1/g)·(ẏ_ref − f₀ − F̂ − k₁e − (k₂ + k₃)s − ε·sat(s/Φ))
    (eq. 27, 35, 37) on every column, into ``p.u``; s = e + k₁∫e (eq. 21, 29).

    e (M,): error y − y_ref; f0 (M,): the nominal model's drift; ref_rate: ẏ_ref;
    dt: period, s; z (M, dim): the observer's normalised inputs (read with an observer
    only). Without an observer (F̂ = 0) this is the paper's SMC with the saturated
    reaching law of eq. 24/32, where k₂s and k₃s of eq. 24 and 27 add up (docs/model.md,
    slip 7); with one it is SMC-SO (eq. 37–38). The output is clamped to ±limit; ∫e and
    the observer's weights are held while the output is saturated in the direction that
    would wind them up; a non-finite u gives 0 (then the clamp)."""
    k1, k23, eps, boundary = p.gains[0], p.gains[1], p.gains[2], p.gains[3]
    g, with_obs = p.g, p.with_observer
    o = p.obs
    c, w, n, h, d2 = o.c, o.w, o.n, o.h, o.d2
    inv_2b2 = o.cfg[C_INV_2B2]
    for j in range(e.shape[0]):
        lim = p.limit[j]
        ej = e[j]
        trial = p.integral[j] + ej * dt
        s = ej + k1 * trial
        fh = 0.0
        if with_obs:
            fh = estimate_column(c, w, h, d2, j, n[j], z, j, inv_2b2)
        u = (ref_rate - f0[j] - fh - k1 * ej - k23 * s - eps * sat(s / boundary)) / g
        big = abs(u) > lim
        if big and (u > 0) == (-ej * g > 0):
            # saturated and the error keeps pushing: freeze ∫e (anti-windup)
            s = ej + k1 * p.integral[j]
        else:
            p.integral[j] = trial
        p.s[j] = s
        # the observer would wind up as well: while the output is saturated in the
        # direction s drives F̂, the weights are held (same rule as for ∫e)
        if with_obs and not (big and (u > 0) == (-s * g > 0)):
            n[j], a, m = update_column(c, w, h, d2, j, n[j], z, j, s, dt, o.cfg)
            o.added[j] += a
            o.merged[j] += m
        p.f_hat[j] = fh
        if not math.isfinite(u):
            u = 0.0
        p.u[j] = clamp(u, lim)


@njit(cache=True, nogil=True)
def smc_step(p: SMCArrays, e_buf: Array, f0_buf: Array, z: Array, e: float, f0: float,
             ref_rate: float, dt: float) -> float:
    """:func:`smc_kernel` on one column (``e_buf``, ``f0_buf`` (1,): scratch; z (1, dim):
    the observer's inputs, loaded by the caller): the output."""
    e_buf[0] = e
    f0_buf[0] = f0
    smc_kernel(p, e_buf, f0_buf, ref_rate, dt, z)
    return p.u[0]


#: Inputs of a speed loop's observer: ω, ω_ref and ω_z,ref (``wecs_service.control.
#: walking.SPEED_INPUT_SCALE`` says why these and why the load pressure is not one).
N_SPEED_INPUTS = 3
#: Inputs of the heading loop's observer: e_φ and ω_z,ref.
N_HEADING_INPUTS = 2


# -- heading filter ----------------------------------------------------------------------


#: Time constant of the heading filter's gyro-bias estimate, s. A gyro's bias changes
#: over minutes (its bias instability), so the estimate need not be fast; every bit of
#: speed it has passes the heading sensor's noise into the filtered heading through the
#: integral path (gain k_i = 1/(τ·T_b)). 5 s is ten times the heading loop's response
#: (≈ 0.5 s, docs/guidance.md), so the estimate does not take part in the loop's
#: transients, and ≪ a run: a bias is 95 % gone after 3·T_b = 15 s of walking.
BIAS_TIME_S = 5.0
#: A heading residual larger than this is a jump of the heading signal, not what a gyro
#: bias or noise leaves, rad: the filter then takes the measured heading as it is (as at
#: its first sample) and the bias estimate does not learn from it. Twice the largest
#: steady residual of a bias within the gyro model's bound (|b| ≤ 0.1 rad/s, b·τ =
#: 0.02 rad) plus 5σ of the heading noise (1 mrad): 2·(0.02 + 0.005) = 0.05 rad. (A
#: heading jump would otherwise drive b̂ far off, and b̂ returns only over T_b: the
#: lockstep runs' first period sees heading 0 before the sensors' first sample, which on
#: a path starting at 0.46 rad left b̂ at −44 mrad/s and the heading 1–9 mrad off for 20 s.)
HEADING_JUMP_RAD = 0.05


@njit(cache=True, inline="always")
def heading_filter(value: float, bias: float, heading: float, yaw_rate: float, dt: float,
                   tau: float) -> tuple[float, float]:
    """One update of the complementary heading filter with gyro-bias estimation: the
    filtered heading φ̂ (rad) and the gyro-bias estimate b̂ (rad/s). The gyro's yaw rate
    (rad/s) less b̂ is integrated over dt (s) and pulled toward the measured heading (rad)
    with time constant τ (s); the heading residual e = wrap(φ_meas − φ̂) drives b̂:

        φ̂ ← φ̂ + (ω_z − b̂)·dt + min(1, dt/τ)·e,      b̂ ← b̂ − e·dt/(τ·T_b).

    With a gyro bias b the residual obeys ë + ė/τ + k_i·e = 0, k_i = 1/(τ·T_b)
    (T_b = :data:`BIAS_TIME_S` ≫ τ: overdamped, a fast pole near −1/τ and a slow one near
    −1/T_b), so b̂ → b and φ̂ → φ within a few T_b; without the b̂ term a bias leaves φ̂
    off by b·τ for good (docs/guidance.md, "Dead reckoning"). Without a bias the filter
    stays complementary (its heading and gyro paths still sum to one), so a clean gyro
    changes nothing. A residual beyond :data:`HEADING_JUMP_RAD` is a jump of the heading
    signal: the measurement is taken as it is and b̂ kept. The output is continuous
    (unwrapped). (The first sample, taken as
    it is with b̂ = 0, is the caller's.)"""
    v = value + (yaw_rate - bias) * dt
    gain = dt / tau
    e = wrap(heading - v)
    if abs(e) > HEADING_JUMP_RAD:
        return v + e, bias  # a jump of the heading signal: taken as it is
    return v + (gain if gain < 1.0 else 1.0) * e, bias - e * dt / (tau * BIAS_TIME_S)


@njit(cache=True, nogil=True)
def heading_filter_step(value: Array, bias: Array, started: IntArray, heading: float,
                        yaw_rate: float, dt: float, tau: float) -> float:
    """:func:`heading_filter` on one filter (value, bias, started (1,)): the filtered
    heading."""
    if started[0] == 0:
        started[0] = 1
        value[0] = heading
        bias[0] = 0.0
    else:
        value[0], bias[0] = heading_filter(value[0], bias[0], heading, yaw_rate, dt, tau)
    return value[0]


# -- the walking cascade -----------------------------------------------------------------


class ControllerArrays(NamedTuple):
    """Everything one walking controller on r robots keeps between periods: the heading
    filter, the heading law (r columns) and the speed law (2r columns: left, then right).
    The laws of the other kind are zero-column placeholders."""

    kind: int
    hf_value: Array  #: heading filter output, rad (r,)
    hf_started: IntArray  #: (1,): 0 before the first update
    hf_bias: Array  #: the heading filter's gyro-bias estimate, rad/s (r,)
    hf_tau: float  #: time constant of the heading filter, s
    pid_heading: PIDArrays
    pid_speed: PIDArrays
    smc_heading: SMCArrays
    smc_speed: SMCArrays
    # per-period work arrays
    e: Array  #: speed errors (2r,)
    f0: Array  #: nominal drift −a·ω (2r,), and the heading law's zero (first r)
    z: Array  #: speed observer inputs (2r, N_SPEED_INPUTS)
    e_phi: Array  #: heading errors (r,)
    z_h: Array  #: heading observer inputs (r, N_HEADING_INPUTS)
    # path following (``WalkingController.step_path``)
    follow: bool
    guidance: Array  #: the guidance state of each robot (r, N_GUIDANCE_STATES)
    path: Array  #: the path table (segments, 6)
    machine: Array  #: the guidance's machine constants
    yaw_ff: Array  #: the heading reference's yaw rate per robot, rad/s (r,)


def controller_arrays(kind: int, r: int, tau: float, pid_heading: PIDArrays,
                      pid_speed: PIDArrays, smc_heading: SMCArrays, smc_speed: SMCArrays,
                      follow: bool, guidance: Array, path: Array,
                      machine: Array) -> ControllerArrays:
    """The arrays of one controller on r robots around its laws (work arrays at zero)."""
    return ControllerArrays(kind, np.zeros(r), np.zeros(1, dtype=np.int64), np.zeros(r),
                            float(tau),
                            pid_heading, pid_speed, smc_heading, smc_speed, np.zeros(2 * r),
                            np.zeros(2 * r), np.zeros((2 * r, N_SPEED_INPUTS)), np.zeros(r),
                            np.zeros((r, N_HEADING_INPUTS)), follow, guidance, path, machine,
                            np.zeros(r))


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
                   heading: Array, yaw_rate: Array, roll: Array, pressure: Array, dt: float,
                   drift: float, speed_scale: Array, heading_scale: Array, u: Array,
                   omega_ref: Array, f_hat: Array, neurons: Array, ref: Array,
                   scale: Array) -> None:
    """One control period of the cascade on the robots in columns off … off + r − 1.

    Inputs: the measurements omega (2, N) rad/s, heading, yaw_rate (N,) rad, rad/s, roll
    (N,) rad (+ = the right side down; path following's dead reckoning only),
    pressure (2, N) MPa (the supervisor's; no observer input); dt, s; drift: the nominal
    model's a (f₀ = −a·ω), 1/s; the observers' input scales (ω, ω_ref, ω_z,ref) and
    (e_φ, ω_z,ref) (``N_SPEED_INPUTS``, ``N_HEADING_INPUTS``). Outputs: valve
    commands into u (2, N), V, and the diagnostics omega_ref (2, N), f_hat and neurons
    (3, N). ``ca.follow``: path following (``WalkingController.step_path``): the
    heading reference and the bound on Δ from :func:`~wecs_service.control.guidance.
    guide_heading`, the feed-forwards from ``guide_speed``, the reference followed into
    ref (4, N) (x m, y m, heading rad, speed m/s) and the speed scale into scale (N,);
    else the paper's structure (``WalkingController.step``) at the setpoint sp."""
    r = ca.hf_value.shape[0]
    # heading filter: the first sample as it is
    first = ca.hf_started[0] == 0
    ca.hf_started[0] = 1
    for i in range(r):
        hd = heading[off + i]
        if first:
            v = hd
            ca.hf_bias[i] = 0.0
        else:
            v, ca.hf_bias[i] = heading_filter(ca.hf_value[i], ca.hf_bias[i], hd,
                                              yaw_rate[off + i], dt, ca.hf_tau)
        ca.hf_value[i] = v
        if ca.follow:
            # the path loop's heading reference and the bound on Δ (guidance.py)
            href, yaw_ff, dmax = guide_heading(
                ca.guidance[i], ca.path, ca.machine, omega[0, off + i], omega[1, off + i],
                v, roll[off + i], pressure[0, off + i], pressure[1, off + i], dt)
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
    # valves (path following); its feed-forward is in ω̄_L,R, so ẏ_ref = 0 here
    if ca.kind == KIND_PID:
        pid_kernel(ca.pid_heading, ca.e_phi, dt)
        delta = ca.pid_heading.out
    else:
        sh = ca.smc_heading
        if sh.with_observer:
            for i in range(r):
                ca.z_h[i, 0] = ca.e_phi[i] / heading_scale[0]
                ca.z_h[i, 1] = ca.yaw_ff[i] / heading_scale[1]
        for i in range(r):
            ca.f0[i] = 0.0
        smc_kernel(sh, ca.e_phi, ca.f0, 0.0, dt, ca.z_h)
        delta = sh.u
    # speed references ω_ref,L = ω̄_L − Δ, ω_ref,R = ω̄_R + Δ and errors (left first)
    for i in range(r):
        if ca.follow:
            gi = ca.guidance[i]
            ff_l, ff_r = guide_speed(gi, ca.path, ca.machine, sp.v_des, delta[i], dt)
            px, py, ph, _ = path_pose(ca.path, gi[G_S])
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
                    ca.z[j, 2] = ca.yaw_ff[i] / speed_scale[2]
        smc_kernel(ss, ca.e, ca.f0, 0.0 if ca.follow else sp.acc, dt, ca.z)
        out = ss.u
        for i in range(r):
            f_hat[0, off + i] = ss.f_hat[i]
            f_hat[1, off + i] = ss.f_hat[r + i]
            f_hat[2, off + i] = ca.smc_heading.f_hat[i]
            if ss.with_observer and ca.smc_heading.with_observer:
                neurons[0, off + i] = ss.obs.n[i]
                neurons[1, off + i] = ss.obs.n[r + i]
                neurons[2, off + i] = ca.smc_heading.obs.n[i]
    lim = ca.pid_speed.limit if ca.kind == KIND_PID else ca.smc_speed.limit
    for i in range(r):
        u[0, off + i] = out[i]
        u[1, off + i] = out[r + i]
        if ca.follow:
            note_valves(ca.guidance[i], out[i], out[r + i], lim[i], lim[r + i], dt)


class CascadeIO(NamedTuple):
    """The measurement and output columns of :func:`walking_kernel` for one robot."""

    omega: Array  #: (2, 1) rad/s
    heading: Array  #: (1,) rad
    yaw_rate: Array  #: (1,) rad/s
    roll: Array  #: (1,) rad
    pressure: Array  #: (2, 1) MPa
    speed_scale: Array  #: (N_SPEED_INPUTS,)
    heading_scale: Array  #: (N_HEADING_INPUTS,)
    u: Array  #: (2, 1) V
    omega_ref: Array  #: (2, 1) rad/s
    f_hat: Array  #: (3, 1)
    neurons: Array  #: (3, 1)
    ref: Array  #: (4, 1)
    scale: Array  #: (1,)


def input_scales(speed_scale: tuple[float, ...],
                 heading_scale: tuple[float, ...]) -> tuple[Array, Array]:
    """The observers' input scales as the kernel's arrays. The kernel fills
    ``N_SPEED_INPUTS`` and ``N_HEADING_INPUTS`` inputs; a scale of another length (an
    input added to one and not to the other) raises ``ValueError`` instead of being
    ignored or read past."""
    for name, scale, n in (("speed", speed_scale, N_SPEED_INPUTS),
                           ("heading", heading_scale, N_HEADING_INPUTS)):
        if len(scale) != n:
            raise ValueError(f"{name} observer input scale has {len(scale)} entries; "
                             f"the cascade kernel fills {n} inputs")
    return np.array(speed_scale, dtype=float), np.array(heading_scale, dtype=float)


def cascade_io(speed_scale: tuple[float, ...], heading_scale: tuple[float, ...]) -> CascadeIO:
    """The columns of one robot, with the observers' input scales (:func:`input_scales`)."""
    return CascadeIO(np.zeros((2, 1)), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros((2, 1)),
                     *input_scales(speed_scale, heading_scale),
                     np.zeros((2, 1)), np.zeros((2, 1)), np.zeros((3, 1)), np.zeros((3, 1)),
                     np.zeros((4, 1)), np.ones(1))


@structref.register
class CascadeType(types.StructRef):
    """numba type of :class:`Cascade`."""

    def preprocess_fields(self, fields: Any) -> tuple[tuple[str, Any], ...]:
        return tuple((name, types.unliteral(t)) for name, t in fields)


class Cascade(structref.StructRefProxy):
    """One robot's cascade (its :class:`ControllerArrays` and :class:`CascadeIO`) as one
    compiled object: :func:`walking_step` takes it as one pointer, where the arrays
    themselves (about 70) would each be unboxed, and checked, at every call (≈ 6 µs of a
    ≈ 9 µs period). It holds the same arrays: what the kernel writes, they show."""

    ca: ControllerArrays
    io: CascadeIO

    def __new__(cls, ca: ControllerArrays, io: CascadeIO) -> Cascade:
        return structref.StructRefProxy.__new__(cls, ca, io)


structref.define_proxy(Cascade, CascadeType, ["ca", "io"])


@njit(cache=True)
def _new_cascade(ca: ControllerArrays, io: CascadeIO) -> Cascade:
    return Cascade(ca, io)


def cascade(ca: ControllerArrays, io: CascadeIO) -> Cascade:
    """The :class:`Cascade` of ``ca`` and ``io`` (built by cached compiled code: the
    proxy's own constructor would be compiled afresh in every process)."""
    return _new_cascade(ca, io)


@njit(cache=True, nogil=True)
def walking_step(st: Cascade, ff_l: float, ff_r: float, acc: float, heading_ref: float,
                 yaw_rate_ref: float, v_des: float, omega_l: float, omega_r: float,
                 heading: float, yaw_rate: float, roll: float, p_l: float, p_r: float,
                 dt: float, drift: float) -> tuple[float, float, float, float, float, float, float,
                                        float, float, float, float, float, int, int, int,
                                        float]:
    """:func:`walking_kernel` on one robot (``st``: its arrays, column 0): (u_L, u_R V,
    ω_ref,L, ω_ref,R rad/s, Δ rad/s, e_φ rad, s_L, s_R, s_φ, F̂_L, F̂_R, F̂_φ, neurons L,
    R, φ, speed scale λ). The values of the other kind of law are 0."""
    ca, io = st.ca, st.io
    io.omega[0, 0] = omega_l
    io.omega[1, 0] = omega_r
    io.heading[0] = heading
    io.yaw_rate[0] = yaw_rate
    io.roll[0] = roll
    io.pressure[0, 0] = p_l
    io.pressure[1, 0] = p_r
    sp = Setpoint(ff_l, ff_r, acc, heading_ref, yaw_rate_ref, v_des)
    walking_kernel(ca, 0, sp, io.omega, io.heading, io.yaw_rate, io.roll, io.pressure, dt,
                   drift, io.speed_scale, io.heading_scale, io.u, io.omega_ref, io.f_hat,
                   io.neurons, io.ref, io.scale)
    if ca.kind == KIND_PID:
        delta = ca.pid_heading.out[0]
        s_l = s_r = s_h = 0.0
    else:
        delta = ca.smc_heading.u[0]
        s_l, s_r, s_h = ca.smc_speed.s[0], ca.smc_speed.s[1], ca.smc_heading.s[0]
    nf = io.neurons
    return (io.u[0, 0], io.u[1, 0], io.omega_ref[0, 0], io.omega_ref[1, 0], delta,
            ca.e_phi[0], s_l, s_r, s_h, io.f_hat[0, 0], io.f_hat[1, 0], io.f_hat[2, 0],
            int(nf[0, 0]), int(nf[1, 0]), int(nf[2, 0]), io.scale[0])


refresh(__name__, ("wecs_service/angles.py", "wecs_service/control/law_kernels.py",
                   "wecs_service/control/observer_kernel.py",
                   "wecs_service/control/guidance.py"))
