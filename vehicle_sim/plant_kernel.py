"""The plant's equations and its RK4 integrator, compiled with numba (pure, no state).

:class:`vehicle_sim.plant.Plant` is a thin class around these functions; the equations,
their paper numbers and the sign conventions are listed in :mod:`vehicle_sim.plant`.
Each function takes the plant's parameters explicitly: ``c``, a float64 array of the
constants :meth:`Plant._precompute` derives from ``PlantParams`` (indexed by the names
below), plus the inputs held over the period as scalars.

The functions are ``@njit(cache=True)``, never ``fastmath``: every operation is the IEEE
operation of the Python code it replaced, in the same order, so the results are the
same bit for bit (``tests/test_determinism.py``). ``Plant.step`` makes one call per
control period (:func:`rk4_period`): a call from Python costs ≈ 0.2 µs plus ≈ 30 ns per
scalar argument (≈ 150 ns per array), so the stages are never called one by one.
"""

from __future__ import annotations

import math
from math import cos, sin, sqrt, tanh

import numpy as np
from numba import njit

#: Cracking pressure of the safety relief valves (paper Fig. 2, item 10), Pa.
RELIEF_PRESSURE = 25e6
#: Relief valve flow per pressure above cracking, m³/(s·Pa).
RELIEF_GAIN = 2e-10
#: Below this pressure drop across the metering land the orifice law is linearised
#: (keeps dq/dp finite), Pa.
ORIFICE_LINEAR_DP = 0.2e6

# indices into the constants array ``c`` (units: SI; filled by Plant._precompute)
(
    WV2,  # ω_v², 1/s²
    VALVE_DAMP,  # 2 ζ_v ω_v, 1/s
    SUPPLY,  # P_s, Pa
    RATED_FLOW,  # K_u, m³/s
    LINEAR_ROOT,  # sqrt(ORIFICE_LINEAR_DP·P_s), Pa
    HG,  # hydraulic gain 4β_e/V_t, Pa/m³
    DM,  # D_m, m³/rad
    LEAK,  # C_m, m³/(s·Pa)
    BM,  # B_m, N·m·s/rad
    K,  # r/n_m, m/rad (track speed per motor speed)
    LOAD_PER_FORCE,  # r/(n_m η), m
    MINV_A,  # inverse mass matrix [[a, b], [b, a]]: a, 1/(kg·m²)
    MINV_B,  # b, 1/(kg·m²)
    WEIGHT,  # W, N
    HALF_W,  # W/2, N
    ROLL_L,  # R_L = f_L·N_L, rolling resistance of the left track, N
    EPS,  # smoothing speed of sgn(V), m/s
    TWO_EPS,  # 2·EPS, m/s
    ICR_SPACING,  # χ B of the motor-speed kinematics, m
    GAUGE,  # B, m
    MU_MAX,  # μ_max
    MASS,  # M, kg
    LENGTH,  # L, m
    HALF_L,  # L/2, m
    SLIP_GAIN,  # k_s of the period (slip factor applied)
    GROUND_SPACING,  # χB of the ground speeds (slip factor applied), m
    ROLL_R,  # R_R = f_R·N_R, N
    LOAD_L,  # N_L, normal load on the left track (W/2 on a level floor), N
    LOAD_R,  # N_R, N
    TAN_CROSS,  # tan θ of the cross slope (+ = the left side higher)
    CREEP,  # k_s·tan θ, the cross slope's lateral creep per forward speed (slip applied)
) = range(31)
N_CONSTANTS = 31

N_STATES = 13


@njit(cache=True)
def clip(v: float, lim: float) -> float:
    """v bounded to ±lim."""
    return lim if v > lim else (-lim if v < -lim else v)


@njit(cache=True)
def relief(pres: float) -> float:
    """Flow through the relief valve (both directions), m³/s."""
    excess = abs(pres) - RELIEF_PRESSURE
    if excess <= 0.0:
        return 0.0
    return math.copysign(RELIEF_GAIN * excess, pres)


@njit(cache=True)
def orifice_flow(x: float, pres: float, ps: float, rated_flow: float,
                 linear_root: float) -> float:
    """Valve flow q = K_u·x·sqrt((P_s − sgn(x)·p)/P_s), m³/s, linear below
    ``ORIFICE_LINEAR_DP`` across the land (``linear_root`` = sqrt(ORIFICE_LINEAR_DP·P_s))."""
    dp = ps - pres if x >= 0.0 else ps + pres
    if dp >= ORIFICE_LINEAR_DP:
        root = sqrt(dp / ps)
    elif dp > 0.0:
        root = dp / linear_root
    else:
        root = 0.0
    return rated_flow * x * root


@njit(cache=True)
def track_motion(c: np.ndarray, vl: float,
                 vr: float) -> tuple[float, float, float, float, float]:
    """Resistances and body motion at track speeds V_L, V_R (m/s).

    Returns the track resistance forces F_res_L, F_res_R (N) and the body velocities
    v_x, v_y (m/s), ω_z (rad/s). Resistances (Wong): rolling f_i·N_i on each track's
    normal load, steering with the turning-centre shift x_0 on the total W cos θ; then
    :func:`ground_motion`: the ground speed of each track with the longitudinal slip
    V·(1 − k_s·F/N_i), the ICR form with y_L,R = ±χB/2 (DESIGN §4 item 3), the side
    slip −ω_z·x_0 (eq. 1–3) and the cross slope's creep (docs/model.md).
    """
    eps = c[EPS]
    w = c[WEIGHT]
    vx = 0.5 * (vl + vr)
    wz = (vr - vl) / c[ICR_SPACING]
    # rolling resistance, Wong: R_i = f_i N_i sgn(V_i), sgn smoothed near standstill
    roll_l = c[ROLL_L] * tanh(vl / eps)
    roll_r = c[ROLL_R] * tanh(vr / eps)
    # lateral coefficient, Wong: μ_t = μ_max/(0.925 + 0.15 R/B), R = |v_x/ω_z|,
    # written as μ_max|ω_z|/(0.925|ω_z| + 0.15|v_x|/B) so it is finite going straight
    awz = abs(wz)
    mu_t = c[MU_MAX] * awz / (0.925 * awz + 0.15 * abs(vx) / c[GAUGE] + 1e-9)
    # centrifugal force and turning-centre shift x_0 = F_c L/(2 μ_t W) (≤ L/2)
    f_c = c[MASS] * vx * wz
    half_l = c[HALF_L]
    x0 = abs(f_c) * c[LENGTH] / (2.0 * mu_t * w + 1e-9)
    x0 = half_l if half_l < x0 else x0  # min(x0, L/2)
    # steering resistance moment M_r = μ_t (W L/4)(1 − (2 x_0/L)²), against ω_z
    m_r = mu_t * w * c[LENGTH] / 4.0 * (1.0 - (x0 / half_l) ** 2)
    m_r *= tanh(wz * c[GAUGE] / c[TWO_EPS])
    steer = m_r / c[GAUGE]  # (F_R − F_L)·B/2 = M_r  →  ±M_r/B per track
    fres_l = roll_l - steer
    fres_r = roll_r + steer
    vgx, vgy, wz_g = ground_motion(vl, vr, fres_l, fres_r, x0, c[SLIP_GAIN], c[LOAD_L],
                                   c[LOAD_R], c[GROUND_SPACING], c[CREEP])
    return fres_l, fres_r, vgx, vgy, wz_g


@njit(cache=True, inline="always")
def ground_motion(vl: float, vr: float, fres_l: float, fres_r: float, x0: float,
                  slip_gain: float, load_l: float, load_r: float, ground_spacing: float,
                  creep: float) -> tuple[float, float, float]:
    """Body velocity over the ground v_x, v_y (m/s), ω_z (rad/s) from the track speeds
    V_L, V_R (m/s) and the tracks' forces F_res (N): the one implementation for the
    single plant (:func:`track_motion`) and the batch (``wecs_experiments.batch_plant``).

    - longitudinal slip of each track, Janosi–Hanamoto linearised: V_i·(1 − k_s F_i/N_i)
      on the track's own normal load N_i (``load_l``, ``load_r``: W/2 each on a level
      floor), bounded to ±0.3;
    - ICR kinematics of the ground speeds, ω_z = (V_gR − V_gL)/(χB) (``ground_spacing``);
    - side slip: −ω_z·x_0 of the turning-centre shift x_0 (Wong), plus the cross slope's
      lateral creep −k_s·tan θ·|v_x| (``creep`` = k_s·tan θ; docs/model.md "Cross slope").
    """
    slip_l = slip_gain * fres_l / load_l
    slip_r = slip_gain * fres_r / load_r
    slip_l = 0.3 if slip_l > 0.3 else (-0.3 if slip_l < -0.3 else slip_l)
    slip_r = 0.3 if slip_r > 0.3 else (-0.3 if slip_r < -0.3 else slip_r)
    vgl = vl * (1.0 - slip_l)
    vgr = vr * (1.0 - slip_r)
    wz_g = (vgr - vgl) / ground_spacing
    vgx = 0.5 * (vgl + vgr)
    return vgx, -wz_g * x0 - creep * abs(vgx), wz_g


@njit(cache=True)
def rhs(c: np.ndarray, ul: float, ur: float, ext_l: float, ext_r: float, stuck_l: bool,
        stuck_r: bool, xl: float, xr: float, vxl: float, vxr: float, pl: float, pr: float,
        wl: float, wr: float, phi: float) -> tuple[float, float, float, float, float, float,
                                                   float, float, float, float, float, float,
                                                   float]:
    """ds/dt (13 values, state order) from the states the dynamics depend on.

    Inputs held over the period: the normalised valve commands ``ul``, ``ur`` (±1), the
    external torques at the motor shafts ``ext_l``, ``ext_r`` (N·m: grade and step
    load) and whether each spool is stuck (a stuck spool has no dynamics). The motor
    angles θ and the position X, Y feed back into nothing, so they are not arguments.
    """
    # valve spools, ẍ = ω_v²(u − x) − 2ζ_v ω_v ẋ (a stuck spool has no dynamics)
    wv2, damp = c[WV2], c[VALVE_DAMP]
    dvxl = wv2 * (ul - xl) - damp * vxl
    dvxr = wv2 * (ur - xr) - damp * vxr
    if stuck_l:
        dvxl = 0.0
    if stuck_r:
        dvxr = 0.0
    # continuity (eq. 6) with the relief valves
    hg, dm, leak = c[HG], c[DM], c[LEAK]
    ps, rated, lin = c[SUPPLY], c[RATED_FLOW], c[LINEAR_ROOT]
    relief_l = relief(pl) if pl > RELIEF_PRESSURE or pl < -RELIEF_PRESSURE else 0.0
    relief_r = relief(pr) if pr > RELIEF_PRESSURE or pr < -RELIEF_PRESSURE else 0.0
    dpl = hg * (orifice_flow(xl, pl, ps, rated, lin) - dm * wl - leak * pl - relief_l)
    dpr = hg * (orifice_flow(xr, pr, ps, rated, lin) - dm * wr - leak * pr - relief_r)
    # motors + chassis through the reducer (eq. 6, 13–14): M_eff ω̇ = τ − (r/(n η)) F_res − T_ext
    k = c[K]
    vl, vr = k * wl, k * wr
    fres_l, fres_r, vx, vy, wz = track_motion(c, vl, vr)
    lpf, bm = c[LOAD_PER_FORCE], c[BM]
    tau_l = dm * pl - bm * wl - lpf * fres_l - ext_l
    tau_r = dm * pr - bm * wr - lpf * fres_r - ext_r
    a, b = c[MINV_A], c[MINV_B]
    # kinematics (eq. 1–3, world frame)
    cs, sn = cos(phi), sin(phi)
    return (
        vxl, vxr, dvxl, dvxr, dpl, dpr, a * tau_l + b * tau_r, b * tau_l + a * tau_r,
        wl, wr, vx * cs - vy * sn, vx * sn + vy * cs, wz,
    )


@njit(cache=True)
def rhs_array(c: np.ndarray, ul: float, ur: float, ext_l: float, ext_r: float,
              stuck_l: bool, stuck_r: bool, s: np.ndarray) -> np.ndarray:
    """:func:`rhs` at the state array ``s`` (13 values), as a new float64 array: the
    same equations for an ODE solver that works on arrays (``scipy.integrate``)."""
    d = rhs(c, ul, ur, ext_l, ext_r, stuck_l, stuck_r,
            s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[12])
    out = np.empty(N_STATES)
    for i in range(N_STATES):
        out[i] = d[i]
    return out


@njit(cache=True)
def rk4_period(c: np.ndarray, ul: float, ur: float, ext_l: float, ext_r: float,
               stuck_l: bool, x_stuck_l: float, stuck_r: bool, x_stuck_r: float,
               n: int, h: float,
               xl: float, xr: float, vxl: float, vxr: float, pl: float, pr: float,
               wl: float, wr: float, tl: float, tr: float, x: float, y: float,
               phi: float) -> tuple[float, float, float, float, float, float, float, float,
                                    float, float, float, float, float]:
    """``n`` classic RK4 sub-steps of ``h`` s with the inputs held; returns the new state.

    s ← s + h/6·(k1 + 2·k2 + 2·k3 + k4), written out over the states (the stage states
    of θ and X, Y are never needed: nothing depends on them, so only their slopes enter
    the final sum). After each sub-step the spools stop at their end stops (±1, rate 0)
    and a stuck spool (``stuck_l``/``stuck_r``) is held at ``x_stuck_l``/``x_stuck_r``.
    """
    hh = 0.5 * h
    h6 = h / 6.0
    for _ in range(n):
        k1 = rhs(c, ul, ur, ext_l, ext_r, stuck_l, stuck_r,
                 xl, xr, vxl, vxr, pl, pr, wl, wr, phi)
        k2 = rhs(c, ul, ur, ext_l, ext_r, stuck_l, stuck_r,
                 xl + hh * k1[0], xr + hh * k1[1], vxl + hh * k1[2], vxr + hh * k1[3],
                 pl + hh * k1[4], pr + hh * k1[5], wl + hh * k1[6], wr + hh * k1[7],
                 phi + hh * k1[12])
        k3 = rhs(c, ul, ur, ext_l, ext_r, stuck_l, stuck_r,
                 xl + hh * k2[0], xr + hh * k2[1], vxl + hh * k2[2], vxr + hh * k2[3],
                 pl + hh * k2[4], pr + hh * k2[5], wl + hh * k2[6], wr + hh * k2[7],
                 phi + hh * k2[12])
        k4 = rhs(c, ul, ur, ext_l, ext_r, stuck_l, stuck_r,
                 xl + h * k3[0], xr + h * k3[1], vxl + h * k3[2], vxr + h * k3[3],
                 pl + h * k3[4], pr + h * k3[5], wl + h * k3[6], wr + h * k3[7],
                 phi + h * k3[12])
        xl = xl + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        xr = xr + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        vxl = vxl + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
        vxr = vxr + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
        pl = pl + h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
        pr = pr + h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])
        wl = wl + h6 * (k1[6] + 2.0 * k2[6] + 2.0 * k3[6] + k4[6])
        wr = wr + h6 * (k1[7] + 2.0 * k2[7] + 2.0 * k3[7] + k4[7])
        tl = tl + h6 * (k1[8] + 2.0 * k2[8] + 2.0 * k3[8] + k4[8])
        tr = tr + h6 * (k1[9] + 2.0 * k2[9] + 2.0 * k3[9] + k4[9])
        x = x + h6 * (k1[10] + 2.0 * k2[10] + 2.0 * k3[10] + k4[10])
        y = y + h6 * (k1[11] + 2.0 * k2[11] + 2.0 * k3[11] + k4[11])
        phi = phi + h6 * (k1[12] + 2.0 * k2[12] + 2.0 * k3[12] + k4[12])
        # spool end stops
        if xl > 1.0 or xl < -1.0:
            xl = clip(xl, 1.0)
            vxl = 0.0
        if xr > 1.0 or xr < -1.0:
            xr = clip(xr, 1.0)
            vxr = 0.0
        if stuck_l:
            xl = x_stuck_l
            vxl = 0.0
        if stuck_r:
            xr = x_stuck_r
            vxr = 0.0
    return xl, xr, vxl, vxr, pl, pr, wl, wr, tl, tr, x, y, phi


_loaded = False


def load() -> None:
    """Make every compiled function ready for the argument types ``Plant`` passes.

    Numba compiles (≈ 2 s, the first time on a machine) or loads from its cache
    (``__pycache__``, ≈ 0.25 s in a new process) at a function's first call. ``Plant``
    calls this on construction so that the cost falls there, not on the first step of a
    real-time loop. Calls after the first return at once.
    """
    global _loaded
    if _loaded:
        return
    c = np.ones(N_CONSTANTS)
    zeros = (0.0,) * N_STATES
    rk4_period(c, 0.0, 0.0, 0.0, 0.0, False, 0.0, False, 0.0, 0, 5e-4, *zeros)
    rhs(c, 0.0, 0.0, 0.0, 0.0, False, False, *zeros[:9])
    rhs_array(c, 0.0, 0.0, 0.0, 0.0, False, False, np.zeros(N_STATES))
    track_motion(c, 0.0, 0.0)
    orifice_flow(0.0, 0.0, c[SUPPLY], c[RATED_FLOW], c[LINEAR_ROOT])
    _loaded = True
