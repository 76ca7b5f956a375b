"""The simulated vehicle of ``vehicle_sim.plant`` for N robots: compiled (numba), float64.

Every robot (column) has its own true parameters (the nominal set × its ``PlantScales``,
:class:`~wecs_experiments.batch_params.RobotParams`) and its own roadway
(:class:`~wecs_experiments.batch_params.BatchRoadway`); all share the scenario's
disturbance timing. The equations are those of :class:`vehicle_sim.plant.Plant` — valve
2nd order with end stops, nonlinear orifice with its linear low-Δp branch, continuity
with the relief valves, motors through the 2×2 chassis mass matrix, Wong's rolling and
steering resistances with the turning-centre shift, ICR kinematics with the longitudinal
slip — integrated by the same RK4 (0.5 ms sub-steps, command held over the 1 ms
period). Read it side by side with ``plant.py``: :func:`track_motion`, :func:`rhs`,
:func:`orifice_flow` and :func:`relief_flow` are its ``_track_motion``, ``_rhs``,
``_orifice_flow`` and ``_relief`` for one robot, on the robot's constant vector
(:func:`~wecs_experiments.batch_params.plant_constants`), and :func:`step_kernel` runs
``hold_inputs`` + ``step`` column by column (no numpy temporaries: the whole period of a
robot stays in registers). They hold no batch logic, so the single-robot
``vehicle_sim.plant`` could call the same kernels.

Departures from the scalar code, all at rounding level (``tests/test_batch.py`` measures
the end result):

- In :func:`track_motion` the divisions by constants are multiplications by the inverse
  (``K_INV_*``), and ``W·L/4`` is pre-multiplied; the divisions by states remain. The
  ground motion after the resistances (slip on each track's normal load, ICR kinematics,
  side slip, the cross slope's creep) is not a copy: it is
  :func:`vehicle_sim.plant_kernel.ground_motion`, compiled into both.
- The world-frame kinematics use ``cos φ₀, sin φ₀`` of the period's start and the small
  rotation by δ = φ − φ₀ of every RK stage (series, |δ| ≤ ``SMALL_ANGLE_RAD``, else
  ``cos/sin``): the stages integrate the body velocity turned by δ (rows XI, ETA)
  and X, Y advance once per period. X, Y feed back into nothing, so this is the same
  RK4 sum regrouped. cos φ₀, sin φ₀ follow φ by the same exact rotation and are
  recomputed every ``TRIG_REFRESH`` periods.
- The sensors' pitch and roll, the stuck-spool fault and the truth's other fields are
  not modelled: the controllers never read them (their random draws are still consumed).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from vehicle_sim import roadway as rw
from vehicle_sim.params import PlantParams
from vehicle_sim.plant import ORIFICE_LINEAR_DP, RELIEF_GAIN, RELIEF_PRESSURE
from vehicle_sim.plant_kernel import ground_motion
from wecs_experiments.batch_params import (
    K_BM,
    K_DM,
    K_FULL_SCALE,
    K_GAUGE,
    K_HALF_L,
    K_HALF_W,
    K_HG,
    K_ICR_EXPANSION,
    K_INV_EPS,
    K_INV_GAUGE,
    K_INV_HALF_L,
    K_INV_ICR_SPACING,
    K_K,
    K_LEAK,
    K_LENGTH,
    K_LINEAR_ROOT,
    K_LOAD_L,
    K_LOAD_PER_FORCE,
    K_LOAD_R,
    K_MASS,
    K_MINV_A,
    K_MINV_B,
    K_MU_MAX,
    K_RATED_FLOW,
    K_ROLL_L,
    K_ROLL_R,
    K_SLIP_PER_TRACTION,
    K_STEER_ARG,
    K_STEER_MOMENT,
    K_SUPPLY,
    K_TAN_CROSS,
    K_VALVE_DAMP,
    K_WEIGHT,
    K_WV2,
    BatchRoadway,
    RobotParams,
    window_slopes,
)
from wecs_experiments.kernel_cache import refresh
from wecs_service.scenario import DisturbanceSpec

Array = NDArray[np.float64]

#: Row indices of the batch state (rows × robots). Rows 0–8 feed back within a control
#: period; 9–12 are integrated only (motor angles and the period's local displacement).
XL, XR, VXL, VXR, PL, PR, WL, WR, PHI, TL, TR, XI, ETA = range(13)
N_ROWS = 13
#: Rows of ``BatchPlant.truth``: track resistances F_L, F_R (N), body v_x, v_y (m/s), ω_z.
T_FL, T_FR, T_VX, T_VY, T_WZ = range(5)
#: Largest stage heading change (rad) for the δ³ series (its error δ⁴/24 < 1e-17).
SMALL_ANGLE_RAD = 1e-4
#: Periods between exact recomputations of cos φ₀, sin φ₀.
TRIG_REFRESH = 64


# ---------------------------------------------------------------------- one robot (compiled)
# The functions below are vehicle_sim.plant's equations for ONE robot, operation for
# operation (same order, same divisions), on its constant vector c (batch_params.K_*).
# They hold no batch logic, so vehicle_sim/plant.py can call the same kernels.

#: |x| beyond which tanh(x) rounds to ±1.0 exactly in float64 (the crossing is at
#: 19.0615…); the rolling resistances' tanh(V/ε) sit there at any walking speed.
TANH_ONE = 19.5


@njit(cache=True, inline="always")
def tanh(x: float) -> float:
    """math.tanh, bit for bit, without the libm call where the result is ±1.0."""
    if x > TANH_ONE:
        return 1.0
    if x < -TANH_ONE:
        return -1.0
    return math.tanh(x)


@njit(cache=True, inline="always")
def track_motion(vl: float, vr: float, c: Array, ci: int, slip_gain: float,
                 ground_spacing: float) -> tuple[float, float, float, float, float]:
    """``Plant._track_motion``: resistances F_res_L, F_res_R (N) and body v_x, v_y (m/s),
    ω_z (rad/s) at track speeds V_L, V_R (m/s) (Wong; ICR kinematics, eq. 1–3).

    The scalar code's divisions by constants are multiplications by their inverses
    (``K_INV_*``, rounding level); the two divisions by states remain. The ground motion
    (slip, ICR kinematics, side slip and the cross slope's creep) is the single plant's
    own compiled :func:`vehicle_sim.plant_kernel.ground_motion`.
    """
    vx = 0.5 * (vl + vr)
    wz = (vr - vl) * c[ci, K_INV_ICR_SPACING]
    # rolling resistance, Wong: R_i = f_i N_i sgn(V_i), sgn smoothed near standstill
    roll_l = c[ci, K_ROLL_L] * tanh(vl * c[ci, K_INV_EPS])
    roll_r = c[ci, K_ROLL_R] * tanh(vr * c[ci, K_INV_EPS])
    # lateral coefficient μ_t = μ_max|ω_z|/(0.925|ω_z| + 0.15|v_x|/B) (Wong)
    awz = abs(wz)
    mu_t = c[ci, K_MU_MAX] * awz / (0.925 * awz + 0.15 * abs(vx) * c[ci, K_INV_GAUGE] + 1e-9)
    # centrifugal force and turning-centre shift x_0 = F_c L/(2 μ_t W) (≤ L/2)
    f_c = c[ci, K_MASS] * vx * wz
    half_l = c[ci, K_HALF_L]
    x0 = abs(f_c) * c[ci, K_LENGTH] / (2.0 * mu_t * c[ci, K_WEIGHT] + 1e-9)
    x0 = half_l if half_l < x0 else x0
    # steering resistance moment M_r = μ_t (W L/4)(1 − (2 x_0/L)²), against ω_z
    r = x0 * c[ci, K_INV_HALF_L]
    m_r = mu_t * c[ci, K_STEER_MOMENT] * (1.0 - r * r)
    m_r *= tanh(wz * c[ci, K_STEER_ARG])
    steer = m_r * c[ci, K_INV_GAUGE]  # ±M_r/B per track
    fres_l = roll_l - steer
    fres_r = roll_r + steer
    vgx, vgy, wz_g = ground_motion(vl, vr, fres_l, fres_r, x0, slip_gain, c[ci, K_LOAD_L],
                                   c[ci, K_LOAD_R], ground_spacing,
                                   slip_gain * c[ci, K_TAN_CROSS])
    return fres_l, fres_r, vgx, vgy, wz_g


@njit(cache=True, inline="always")
def orifice_flow(x: float, pres: float, ps: float, rated_flow: float,
                 linear_root: float) -> float:
    """q = K_u·x·sqrt((P_s − sgn(x)·p)/P_s), m³/s, linear below ORIFICE_LINEAR_DP."""
    dp = ps - pres if x >= 0.0 else ps + pres
    if dp >= ORIFICE_LINEAR_DP:
        root = math.sqrt(dp / ps)
    elif dp > 0.0:
        root = dp / linear_root
    else:
        root = 0.0
    return rated_flow * x * root


@njit(cache=True, inline="always")
def relief_flow(pres: float) -> float:
    """Flow through the relief valve (both directions) above cracking, m³/s."""
    excess = abs(pres) - RELIEF_PRESSURE
    if excess <= 0.0:
        return 0.0
    return math.copysign(RELIEF_GAIN * excess, pres)


@njit(cache=True, inline="always")
def rhs(xl: float, xr: float, vxl: float, vxr: float, pl: float, pr: float, wl: float,
        wr: float, ul: float, ur: float, ext_l: float, ext_r: float, fres_l: float,
        fres_r: float, c: Array, ci: int) -> tuple[float, float, float, float, float, float,
                                            float, float]:
    """``Plant._rhs`` for the valve, hydraulic and motor states: d/dt of x_L,R, ẋ_L,R,
    p_L,R, ω_L,R, given the held commands u (normalised), external torques (N·m) and the
    track resistances F_res (:func:`track_motion` at ω). dθ/dt = ω, dφ/dt = ω_z."""
    # valve spools: ẍ = ω_v²(u − x) − 2ζ_v ω_v ẋ
    wv2, damp = c[ci, K_WV2], c[ci, K_VALVE_DAMP]
    dvxl = wv2 * (ul - xl) - damp * vxl
    dvxr = wv2 * (ur - xr) - damp * vxr
    # continuity (eq. 6) with the relief valves
    hg, dm, leak = c[ci, K_HG], c[ci, K_DM], c[ci, K_LEAK]
    ps, rated, lin = c[ci, K_SUPPLY], c[ci, K_RATED_FLOW], c[ci, K_LINEAR_ROOT]
    relief_l = relief_flow(pl) if pl > RELIEF_PRESSURE or pl < -RELIEF_PRESSURE else 0.0
    relief_r = relief_flow(pr) if pr > RELIEF_PRESSURE or pr < -RELIEF_PRESSURE else 0.0
    dpl = hg * (orifice_flow(xl, pl, ps, rated, lin) - dm * wl - leak * pl - relief_l)
    dpr = hg * (orifice_flow(xr, pr, ps, rated, lin) - dm * wr - leak * pr - relief_r)
    # motors + chassis through the reducer (eq. 4–6, 13–14): M_eff ω̇ = τ − (r/(n η)) F − T
    lpf, bm = c[ci, K_LOAD_PER_FORCE], c[ci, K_BM]
    tau_l = dm * pl - bm * wl - lpf * fres_l - ext_l
    tau_r = dm * pr - bm * wr - lpf * fres_r - ext_r
    a, b = c[ci, K_MINV_A], c[ci, K_MINV_B]
    return vxl, vxr, dvxl, dvxr, dpl, dpr, a * tau_l + b * tau_r, b * tau_l + a * tau_r


@njit(cache=True, inline="always")
def _turn(vx: float, vy: float, delta: float) -> tuple[float, float]:
    """(v_x, v_y) turned by δ (the stage's heading change in the period's frame)."""
    if abs(delta) <= SMALL_ANGLE_RAD:
        omc = delta * delta * 0.5  # 1 − cos δ
        sd = delta - omc * (1.0 / 3.0) * delta  # sin δ = δ − δ³/6
        return vx - vx * omc - vy * sd, vx * sd + vy - vy * omc
    cd, sd = math.cos(delta), math.sin(delta)
    return vx * cd - vy * sd, vx * sd + vy * cd


@njit(cache=True, inline="always")
def _rotate1(c: float, s: float, delta: float) -> tuple[float, float]:
    """cos and sin of (φ + δ) from c = cos φ, s = sin φ (series for |δ| ≤ 1e-3)."""
    if abs(delta) > 1e-3:
        cd, sd = math.cos(delta), math.sin(delta)
    else:
        d2 = delta * delta
        cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0))
        sd = delta * (1.0 - d2 * (1.0 / 6.0))
    return c * cd - s * sd, s * cd + c * sd


@njit(cache=True, inline="always")
def _clip1(v: float) -> float:
    return 1.0 if v > 1.0 else (-1.0 if v < -1.0 else v)


@njit(cache=True, nogil=True)
def step_kernel(s: Array, pos: Array, trig: Array, truth: Array, u: Array, table: Array,
                slipf: float, step_l: float, step_r: float, reuse_truth: bool,
                n_sub: int, h: float, refresh: bool, slope: Array) -> None:
    """One control period of every column: ``Plant.hold_inputs`` and ``Plant.step``
    (RK4 with the command held), the same arithmetic per column, on the floor slopes
    ``slope`` (2, N) under the tracks at the period's start."""
    hh = 0.5 * h
    h6 = h / 6.0
    for i in range(s.shape[1]):
        slip_gain = table[i, K_SLIP_PER_TRACTION] * slipf
        gsp = (1.0 + (table[i, K_ICR_EXPANSION] - 1.0) * slipf) * table[i, K_GAUGE]
        fs = table[i, K_FULL_SCALE]
        k = table[i, K_K]
        ul = _clip1(u[0, i] / fs)
        ur = _clip1(u[1, i] / fs)
        # grade (W/2)·dh/ds·r/(n η) under each track + the step load (hold_inputs)
        sl, sr = slope[0, i], slope[1, i]
        el = table[i, K_HALF_W] * sl * table[i, K_LOAD_PER_FORCE] + step_l
        er = table[i, K_HALF_W] * sr * table[i, K_LOAD_PER_FORCE] + step_r
        xl, xr, vxl, vxr = s[XL, i], s[XR, i], s[VXL, i], s[VXR, i]
        pl, pr, wl, wr = s[PL, i], s[PR, i], s[WL, i], s[WR, i]
        phi, tl, tr = s[PHI, i], s[TL, i], s[TR, i]
        phi0 = phi
        xi = 0.0
        eta = 0.0
        for sub in range(n_sub):
            # k1
            if sub == 0 and reuse_truth:
                fl, fr, vx, vy, wz = (truth[T_FL, i], truth[T_FR, i], truth[T_VX, i],
                                      truth[T_VY, i], truth[T_WZ, i])
            else:
                fl, fr, vx, vy, wz = track_motion(k * wl, k * wr, table, i, slip_gain, gsp)
            a0, a1, a2, a3, a4, a5, a6, a7 = rhs(xl, xr, vxl, vxr, pl, pr, wl, wr, ul, ur,
                                                 el, er, fl, fr, table, i)
            a8, a9 = wl, wr
            a10, a11 = _turn(vx, vy, phi - phi0)
            a12 = wz
            # k2 at s + h/2·k1
            sw_l, sw_r = wl + hh * a6, wr + hh * a7
            fl, fr, vx, vy, wz = track_motion(k * sw_l, k * sw_r, table, i, slip_gain, gsp)
            b0, b1, b2, b3, b4, b5, b6, b7 = rhs(
                xl + hh * a0, xr + hh * a1, vxl + hh * a2, vxr + hh * a3, pl + hh * a4,
                pr + hh * a5, sw_l, sw_r, ul, ur, el, er, fl, fr, table, i)
            b8, b9 = sw_l, sw_r
            b10, b11 = _turn(vx, vy, phi + hh * a12 - phi0)
            b12 = wz
            # k3 at s + h/2·k2
            sw_l, sw_r = wl + hh * b6, wr + hh * b7
            fl, fr, vx, vy, wz = track_motion(k * sw_l, k * sw_r, table, i, slip_gain, gsp)
            c0, c1, c2, c3, c4, c5, c6, c7 = rhs(
                xl + hh * b0, xr + hh * b1, vxl + hh * b2, vxr + hh * b3, pl + hh * b4,
                pr + hh * b5, sw_l, sw_r, ul, ur, el, er, fl, fr, table, i)
            c8, c9 = sw_l, sw_r
            c10, c11 = _turn(vx, vy, phi + hh * b12 - phi0)
            c12 = wz
            # k4 at s + h·k3
            sw_l, sw_r = wl + h * c6, wr + h * c7
            fl, fr, vx, vy, wz = track_motion(k * sw_l, k * sw_r, table, i, slip_gain, gsp)
            d0, d1, d2, d3, d4, d5, d6, d7 = rhs(
                xl + h * c0, xr + h * c1, vxl + h * c2, vxr + h * c3, pl + h * c4,
                pr + h * c5, sw_l, sw_r, ul, ur, el, er, fl, fr, table, i)
            d8, d9 = sw_l, sw_r
            d10, d11 = _turn(vx, vy, phi + h * c12 - phi0)
            d12 = wz
            # s ← s + h/6 (k1 + 2 k2 + 2 k3 + k4)
            xl = xl + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
            xr = xr + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
            vxl = vxl + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
            vxr = vxr + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
            pl = pl + h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
            pr = pr + h6 * (a5 + 2.0 * b5 + 2.0 * c5 + d5)
            wl = wl + h6 * (a6 + 2.0 * b6 + 2.0 * c6 + d6)
            wr = wr + h6 * (a7 + 2.0 * b7 + 2.0 * c7 + d7)
            tl = tl + h6 * (a8 + 2.0 * b8 + 2.0 * c8 + d8)
            tr = tr + h6 * (a9 + 2.0 * b9 + 2.0 * c9 + d9)
            xi = xi + h6 * (a10 + 2.0 * b10 + 2.0 * c10 + d10)
            eta = eta + h6 * (a11 + 2.0 * b11 + 2.0 * c11 + d11)
            phi = phi + h6 * (a12 + 2.0 * b12 + 2.0 * c12 + d12)
            # spool end stops
            if xl > 1.0 or xl < -1.0:
                xl = _clip1(xl)
                vxl = 0.0
            if xr > 1.0 or xr < -1.0:
                xr = _clip1(xr)
                vxr = 0.0
        s[XL, i], s[XR, i], s[VXL, i], s[VXR, i] = xl, xr, vxl, vxr
        s[PL, i], s[PR, i], s[WL, i], s[WR, i] = pl, pr, wl, wr
        s[PHI, i], s[TL, i], s[TR, i], s[XI, i], s[ETA, i] = phi, tl, tr, xi, eta
        # the period's displacement, turned into the world frame by φ₀
        cs, sn = trig[0, i], trig[1, i]
        pos[0, i] += cs * xi - sn * eta
        pos[1, i] += sn * xi + cs * eta
        if refresh:
            trig[0, i], trig[1, i] = math.cos(phi), math.sin(phi)
        else:
            trig[0, i], trig[1, i] = _rotate1(cs, sn, phi - phi0)
        # truth at the new state (reused by the next period's first stage)
        fl, fr, vx, vy, wz = track_motion(k * wl, k * wr, table, i, slip_gain, gsp)
        truth[T_FL, i], truth[T_FR, i], truth[T_VX, i] = fl, fr, vx
        truth[T_VY, i], truth[T_WZ, i] = vy, wz


@njit(cache=True, nogil=True)
def _truth_kernel(s: Array, truth: Array, table: Array, slipf: float) -> None:
    """Truth (forces, body motion) of every column at its current state."""
    for i in range(s.shape[1]):
        slip_gain = table[i, K_SLIP_PER_TRACTION] * slipf
        gsp = (1.0 + (table[i, K_ICR_EXPANSION] - 1.0) * slipf) * table[i, K_GAUGE]
        k = table[i, K_K]
        fl, fr, vx, vy, wz = track_motion(k * s[WL, i], k * s[WR, i], table, i, slip_gain, gsp)
        truth[T_FL, i], truth[T_FR, i], truth[T_VX, i] = fl, fr, vx
        truth[T_VY, i], truth[T_WZ, i] = vy, wz


class PlantSchedule(NamedTuple):
    """The inputs of consecutive control periods that depend on time alone (arrays over
    the periods), as ``Plant.hold_inputs`` derives them from the disturbance at the
    period's start."""

    t: Array  #: plant time at the period's end, s (accumulated ``t += dt``, as ``Plant``)
    step_l: Array  #: step load torque, left motor, N·m
    step_r: Array  #: step load torque, right motor, N·m
    slipf: Array  #: factor on the slip parameters
    reuse: NDArray[np.bool_]  #: slip factor as in the period before: the truth is reusable
    refresh: NDArray[np.bool_]  #: recompute cos φ, sin φ exactly after this period


class BatchPlant:
    """N vehicles, state ``self.s`` of shape (13, N) (see the rows), stepped by a compiled
    kernel that runs ``Plant.step`` on every column (:func:`step_kernel`).

    ``step(u)`` holds the valve commands u (2, N) in V for one control period ``dt`` and
    integrates; afterwards ``speed`` and ``yaw_rate`` hold the true body speed (m/s) and
    yaw rate (rad/s) at the new state as ``Plant.truth`` reports them, ``x``, ``y`` the
    position (m). ``robot`` maps each column to its row in ``params`` and ``roadway``
    (several columns — one per controller — may share a robot). The batch loop
    (:mod:`~wecs_experiments.batch_loop`) runs the same kernels on the same arrays from
    compiled code: :meth:`schedule`, :meth:`track_distances`, :meth:`fill_slopes` and
    :meth:`advance` are the parts of a step it shares.
    """

    def __init__(self, nominal: PlantParams, params: RobotParams, roadway: BatchRoadway,
                 robot: NDArray[np.int64], disturbance: DisturbanceSpec,
                 dt: float = 1e-3, substep_s: float = 5e-4) -> None:
        self.p = nominal
        self.roadway = roadway
        self.robot = robot
        self.dist = disturbance
        self.n = n = int(robot.shape[0])
        self.dt = dt
        self.n_sub = max(1, round(dt / substep_s))
        self.h = dt / self.n_sub
        self.t = 0.0
        self.s = np.zeros((N_ROWS, n))
        self.pos = np.zeros((2, n))
        self.x, self.y = self.pos[0], self.pos[1]
        self.table = np.ascontiguousarray(params.table[robot])
        self.trig = np.zeros((2, n))  #: cos φ₀, sin φ₀ of the period's start
        self.trig[0] = 1.0
        self.truth = np.zeros((5, n))
        self.slope = np.zeros((2, n))  #: floor slopes under the tracks, this period
        self.outside = np.zeros((2, n), dtype=np.bool_)  #: lookups outside the window
        self._slipf = 1.0
        self._periods = 0
        _truth_kernel(self.s, self.truth, self.table, self._slipf)

    def place(self, x_m: float, y_m: float, heading_rad: float) -> None:
        """Put every machine at pose (x m, y m, heading rad) (``Plant.place``)."""
        self.pos[0], self.pos[1] = x_m, y_m
        self.s[PHI] = heading_rad
        self.trig[0], self.trig[1] = math.cos(heading_rad), math.sin(heading_rad)

    def schedule(self, periods: int) -> PlantSchedule:
        """The time-dependent inputs of the next ``periods`` periods (nothing changes)."""
        t, slipf_prev, dt = self.t, self._slipf, self.dt
        out = PlantSchedule(np.empty(periods), np.empty(periods), np.empty(periods),
                            np.empty(periods), np.empty(periods, dtype=np.bool_),
                            np.empty(periods, dtype=np.bool_))
        for m in range(periods):
            out.step_l[m], out.step_r[m] = rw.step_load_torque(self.dist, t)
            slipf = rw.slip_factor(self.dist, t)
            out.slipf[m] = slipf
            out.reuse[m] = slipf == slipf_prev
            out.refresh[m] = (self._periods + m + 1) % TRIG_REFRESH == 0
            slipf_prev = slipf
            t += dt
            out.t[m] = t
        return out

    def advance(self, schedule: PlantSchedule, periods: int) -> None:
        """Note that the first ``periods`` periods of ``schedule`` were integrated."""
        if periods > 0:
            self.t = float(schedule.t[periods - 1])
            self._slipf = float(schedule.slipf[periods - 1])
            self._periods += periods

    def track_distances(self) -> Array:
        """Distance each track has run, k·θ (2, N), m (where its roadway slope is read)."""
        out: Array = self.table[:, K_K] * self.s[TL:TR + 1]
        return out

    def fill_slopes(self) -> None:
        """``slope`` at the current state: from the stored windows, and from the full
        profiles (``BatchRoadway.slope``) for tracks outside them."""
        dist = self.track_distances()
        rd = self.roadway
        if not window_slopes(rd.table, self.robot, dist, rd.n, rd.n_fwd, rd.n_back,
                             self.slope, self.outside):
            self.slope[:] = rd.slope(dist, self.robot)

    def step(self, u: Array) -> None:
        """Hold the valve commands u (2, N), V, for one period ``dt`` and integrate."""
        sc = self.schedule(1)
        self.fill_slopes()
        step_kernel(self.s, self.pos, self.trig, self.truth, np.ascontiguousarray(u),
                    self.table, sc.slipf[0], sc.step_l[0], sc.step_r[0], bool(sc.reuse[0]),
                    self.n_sub, self.h, bool(sc.refresh[0]), self.slope)
        self.advance(sc, 1)

    @property
    def speed(self) -> Array:
        """True body forward speed v_x, m/s (N,)."""
        return self.truth[T_VX]

    @property
    def yaw_rate(self) -> Array:
        """True yaw rate ω_z, rad/s (N,)."""
        return self.truth[T_WZ]


refresh(__name__)
