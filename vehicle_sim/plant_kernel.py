"""The plant, written once: equations, RK4 control period and roadway lookup over columns.

The equations, their paper numbers and the sign conventions are listed in
:mod:`vehicle_sim.plant`. Every robot is a *column*: its constants are one row of a float64
table ``c`` (R, N_CONSTANTS) built by :func:`constants` from its ``PlantParams`` and the
scenario's floor (indexed by the names below), its state a column of a (N_ROWS, N) array
(rows below), its body motion at that state a column of a (N_TRUTH, N) array. The physics
is in the ``inline="always"`` functions (:func:`track_motion`, :func:`rhs`,
:func:`held_inputs`, :func:`period`); two entry points run it:

- :func:`step_kernel`: one control period of every column of a batch
  (``wecs_experiments.batch_plant.BatchPlant``, ``wecs_experiments.batch_loop``);
- :func:`plant_period`: one control period of one robot on Python floats
  (:class:`vehicle_sim.plant.Plant`, the N = 1 wrapper), which also looks up the floor's
  slope under the tracks on the robot's full profile.

Both compile the same :func:`period` body, so a robot gives the same numbers bit for bit
alone or as any column of a batch (``tests/test_plant.py``). :func:`rhs_array` is the same
right-hand side on a state array, for ODE solvers (``scipy.integrate``, ``wecs-bench``).

Arithmetic (never ``fastmath``: every operation is an IEEE operation in a fixed order):

- the equations are evaluated as written, divisions by constants included: a
  multiplication by the inverse rounds differently, and the closed loop (encoder edges,
  the observer's unit additions) turns a rounding-level change of a fed-back state into
  ≈ 1e-4 relative on the paper's metrics within 20 s (``tests/test_determinism.py``).
  Where tanh(V/ε) or tanh(ω_z B/(2ε)) is ±1.0 whatever the rounding (|argument| >
  ``TANH_ONE``) the division and the libm call are skipped (:func:`tanh_ratio`);
- the world-frame kinematics (eq. 1–3) are regrouped: within a period the RK stages
  integrate the body velocity turned by δ = φ − φ₀ of the stage (δ³ series for
  |δ| ≤ ``SMALL_ANGLE_RAD``, else cos/sin) into the period's displacement ξ, η, which
  ``cos φ₀, sin φ₀`` of the period's start turn into the world frame once per period.
  X, Y feed back into nothing, so this is the same RK4 sum regrouped (X, Y differ from
  the per-stage cos/sin form by ≈ 1e-14 m; every other state is the same to the bit).
  cos φ₀, sin φ₀ follow φ by the exact rotation of :func:`_rotate1` and are recomputed
  from φ every ``TRIG_REFRESH`` periods. :func:`rhs_array` keeps the plain form
  Ẋ = v_x cos φ − v_y sin φ, Ẏ = v_x sin φ + v_y cos φ.

A call from Python costs ≈ 0.2 µs plus ≈ 30 ns per scalar argument (≈ 150 ns per array),
so a period is one call, never one per stage.
"""

from __future__ import annotations

import math
from math import cos, sin, sqrt

import numpy as np
from numba import njit
from numpy.typing import NDArray

from vehicle_sim.params import PlantParams
from wecs_service.machine import track_normal_loads, track_rolling_resistances
from wecs_service.scenario import DisturbanceSpec

Array = NDArray[np.float64]

#: Cracking pressure of the safety relief valves (paper Fig. 2, item 10), Pa.
RELIEF_PRESSURE = 25e6
#: Relief valve flow per pressure above cracking, m³/(s·Pa).
RELIEF_GAIN = 2e-10
#: Below this pressure drop across the metering land the orifice law is linearised
#: (keeps dq/dp finite), Pa.
ORIFICE_LINEAR_DP = 0.2e6
#: Spatial grid step of the roadway profiles, m (``vehicle_sim.roadway``).
PROFILE_STEP_M = 0.01

# columns of the constants table ``c`` (units: SI; filled by :func:`constants`)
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
    MINV_A,  # inverse mass matrix [[a, b], [b, a]]: a, 1/(kg·m²)
    MINV_B,  # b, 1/(kg·m²)
    K,  # r/n_m, m/rad (track speed per motor speed)
    LOAD_PER_FORCE,  # r/(n_m η), m
    WEIGHT,  # W cos θ, the steering resistance's load (= W on a level floor), N
    HALF_W,  # W/2, the grade force's load per track, N
    ROLL_L,  # R_L = f_L·N_L, rolling resistance of the left track, N
    ROLL_R,  # R_R = f_R·N_R, N
    LOAD_L,  # N_L, normal load on the left track (W/2 on a level floor), N
    LOAD_R,  # N_R, N
    TAN_CROSS,  # tan θ of the cross slope (+ = the left side higher)
    GAUGE,  # B, m
    MU_MAX,  # μ_max
    MASS,  # M, kg
    LENGTH,  # L, m
    HALF_L,  # L/2, m
    SLIP_PER_TRACTION,  # k_s before the period's slip factor
    ICR_EXPANSION,  # χ before the period's slip factor
    FULL_SCALE,  # valve command of full stroke, V
    EPS,  # ε, the smoothing speed of sgn(V), m/s
    TWO_EPS,  # 2ε, m/s
    EPS_SAT,  # TANH_ONE·ε: beyond it tanh(V/ε) is ±1.0, m/s
    TWO_EPS_SAT,  # TANH_ONE·2ε, m/s
    ICR_SPACING,  # χB of the motor-speed kinematics, m
    YAW_RATE_BIAS,  # the gyro's bias, rad/s (read by the batch's sensors, not the plant)
) = range(34)
N_CONSTANTS = 34

#: Rows of a column's state (N_ROWS, N): spools x (±1), their rates (1/s), load pressures
#: (Pa), motor speeds (rad/s), heading φ (rad), motor angles θ (rad), and the position
#: a spool is stuck at (NaN: the spool is free; the stuck-spool fault).
XL, XR, VXL, VXR, PL, PR, WL, WR, PHI, TL, TR, STUCK_L, STUCK_R = range(13)
N_ROWS = 13
#: Rows of a column's body motion at its state (N_TRUTH, N): track resistances F_L, F_R
#: (N), body v_x, v_y (m/s), ω_z (rad/s).
T_FL, T_FR, T_VX, T_VY, T_WZ = range(5)
N_TRUTH = 5
#: Largest stage heading change (rad) for the δ³ series (its error δ⁴/24 < 1e-17).
SMALL_ANGLE_RAD = 1e-4
#: Periods between exact recomputations of cos φ₀, sin φ₀.
TRIG_REFRESH = 64
#: |x| beyond which tanh(x) rounds to ±1.0 exactly in float64 (the crossing is at
#: 19.0615…); the rolling resistances' tanh(V/ε) sit there at any walking speed.
TANH_ONE = 19.5


def constants(p: PlantParams, world: DisturbanceSpec | None = None,
              yaw_rate_bias: float = 0.0) -> Array:
    """The constants of one robot, a float64 vector indexed by the names above (SI).

    ``world``: the scenario's floor (cross slope and resistance asymmetry, docs/model.md
    "Cross slope": the normal loads N_L,R with their load transfer and the rolling
    resistances f_L,R·N_L,R of ``wecs_service.machine``; None: a level, even floor);
    ``yaw_rate_bias``: the gyro bias the batch's sensors add, rad/s. The 2×2 mass matrix
    of eq. 4–6 through the reducer (docs/model.md, slip 4) is inverted here.
    """
    k = p.track_per_motor
    eta = p.reducer_efficiency
    spacing = p.icr_spacing
    a_d = p.mass / 4.0 + p.yaw_inertia / (spacing * p.track_gauge)
    a_o = p.mass / 4.0 - p.yaw_inertia / (spacing * p.track_gauge)
    m11 = p.motor_inertia + k * k / eta * a_d
    m12 = k * k / eta * a_o
    det = m11 * m11 - m12 * m12
    theta = world.cross_slope_rad if world is not None else 0.0
    asym = world.resistance_asymmetry if world is not None else 0.0
    n_l, n_r = track_normal_loads(p, theta)
    roll_l, roll_r = track_rolling_resistances(p, theta, asym)
    w_n = n_l + n_r  # W cos θ (= W on a level floor)
    c = np.empty(N_CONSTANTS)
    c[WV2] = p.valve_natural_freq * p.valve_natural_freq
    c[VALVE_DAMP] = 2.0 * p.valve_damping * p.valve_natural_freq
    c[SUPPLY] = p.supply_pressure
    c[RATED_FLOW] = p.rated_flow
    c[LINEAR_ROOT] = math.sqrt(ORIFICE_LINEAR_DP * p.supply_pressure)
    c[HG] = p.hydraulic_gain
    c[DM] = p.motor_displacement
    c[LEAK] = p.leakage
    c[BM] = p.viscous_damping
    c[MINV_A] = m11 / det  # symmetric inverse: [[a, b], [b, a]]
    c[MINV_B] = -m12 / det
    c[K] = k
    c[LOAD_PER_FORCE] = k / eta
    c[WEIGHT] = w_n
    c[HALF_W] = 0.5 * p.weight
    c[ROLL_L] = roll_l
    c[ROLL_R] = roll_r
    c[LOAD_L] = n_l
    c[LOAD_R] = n_r
    c[TAN_CROSS] = math.tan(theta)
    c[GAUGE] = p.track_gauge
    c[MU_MAX] = p.lateral_coeff_max
    c[MASS] = p.mass
    c[LENGTH] = p.contact_length
    c[HALF_L] = 0.5 * p.contact_length
    c[SLIP_PER_TRACTION] = p.slip_per_traction
    c[ICR_EXPANSION] = p.icr_expansion
    c[FULL_SCALE] = p.command_full_scale_v
    c[EPS] = p.smoothing_speed
    c[TWO_EPS] = 2.0 * p.smoothing_speed
    c[EPS_SAT] = TANH_ONE * c[EPS]
    c[TWO_EPS_SAT] = TANH_ONE * c[TWO_EPS]
    c[ICR_SPACING] = spacing
    c[YAW_RATE_BIAS] = yaw_rate_bias
    return c


# ---------------------------------------------------------------------- roadway lookup


@njit(cache=True, inline="always")
def profile_point(s: float, n: int) -> tuple[int, int, float]:
    """Where track distance s (m) falls on a periodic profile of n samples: the samples
    i, j = i + 1 (mod n) either side and the fraction between them. Python's float
    modulo (fmod, then towards the divisor's sign); a distance a hair below 0 rounds up
    to exactly n and wraps to sample 0."""
    pos = s / PROFILE_STEP_M
    if not 0.0 <= pos < n:  # (fmod is the identity on [0, n): spare the libm call there)
        pos = np.fmod(pos, float(n))
        if pos < 0.0:
            pos += n
    i = int(pos)
    if i >= n:
        i, pos = 0, 0.0
    j = i + 1 if i + 1 < n else 0
    return i, j, pos - i


@njit(cache=True, inline="always")
def profile_value(table: Array, side: int, s: float) -> float:
    """Profile ``table[side]`` (height m, or slope) at track distance s, m, linear between
    the samples (``vehicle_sim.roadway.Roadway``); 0.0 for a non-finite distance (a
    diverged robot has no roadway)."""
    if not math.isfinite(s):
        return 0.0
    i, j, frac = profile_point(s, table.shape[1])
    ti = table[side, i]
    return ti + frac * (table[side, j] - ti)


@njit(cache=True)
def profile_lookup(table: Array, side: int, s: float) -> float:
    """:func:`profile_value` callable from Python (``Roadway.height``, ``Roadway.slope``)."""
    return profile_value(table, side, s)


@njit(cache=True, nogil=True)
def window_slopes(road: Array, robot: NDArray[np.int64], dist: Array, n: int, n_fwd: int,
                  n_back: int, out: Array, outside: NDArray[np.bool_]) -> bool:
    """Slope under each track of every column from stored windows of the profiles (or the
    height, from windows of the height profiles: the lookup is the same): ``out[side, j]``
    at track distance ``dist[side, j]`` (m) on robot ``robot[j]``'s profile of ``n``
    samples, of which ``road`` (R, 2, W) keeps samples 0 … n_fwd and the last n_back
    (``wecs_experiments.batch_params.BatchRoadway``); the same point and interpolation as
    :func:`profile_value`. 0.0 for a non-finite distance (a diverged robot has no
    roadway). ``outside[side, j]`` tells where a sample outside the window is needed;
    there ``out`` is left to the caller (the full profile). Returns whether every lookup
    was in the window."""
    shift = n - n_fwd - 1 - n_back  # window slot = profile index − shift behind the start
    ok = True
    for j in range(dist.shape[1]):
        r = robot[j]
        for side in range(2):
            d = dist[side, j]
            outside[side, j] = False
            if not math.isfinite(d):
                out[side, j] = 0.0
                continue
            i, k, frac = profile_point(d, n)
            if not ((i <= n_fwd or i >= n - n_back) and (k <= n_fwd or k >= n - n_back)):
                outside[side, j] = True
                ok = False
                continue
            wi = i if i <= n_fwd else i - shift
            wk = k if k <= n_fwd else k - shift
            ti = road[r, side, wi]
            out[side, j] = ti + frac * (road[r, side, wk] - ti)
    return ok


@njit(cache=True, inline="always")
def roll_angle(h_l: float, h_r: float, c: Array, i: int) -> float:
    """Roll of column i's chassis (rad, + = the right side down, the Attitude frame's
    convention in wecs_service/wecs.dbc, ISO 8855's) with the floor at heights h_l, h_r
    (m) under the left and right track: ``atan((h_L − h_R)/B + tan θ)``, the height
    difference across the gauge B plus the cross slope θ (+ = the left side higher, so
    the right side down). The one formula of :func:`tilt` and of the
    batch's attitude samples (``wecs_experiments.batch_loop``)."""
    return math.atan((h_l - h_r) / c[i, GAUGE] + c[i, TAN_CROSS])


@njit(cache=True)
def tilt(height: Array, c: Array, i: int, sl: float, sr: float) -> tuple[float, float]:
    """Pitch and roll of the chassis (rad) with the tracks at distances sl, sr (m) on the
    height profiles ``height`` (2, n): pitch from the mean rise of both tracks over the
    contact length L, roll from the height difference across the gauge B, less the cross
    slope θ (:func:`roll_angle`)."""
    half_l = c[i, HALF_L]
    pitch = 0.5 * (
        (profile_value(height, 0, sl + half_l) - profile_value(height, 0, sl - half_l))
        + (profile_value(height, 1, sr + half_l) - profile_value(height, 1, sr - half_l))
    ) / c[i, LENGTH]
    roll = roll_angle(profile_value(height, 0, sl), profile_value(height, 1, sr), c, i)
    return math.atan(pitch), roll


# ---------------------------------------------------------------------- equations


@njit(cache=True, inline="always")
def tanh(x: float) -> float:
    """math.tanh, bit for bit, without the libm call where the result is ±1.0."""
    if x > TANH_ONE:
        return 1.0
    if x < -TANH_ONE:
        return -1.0
    return math.tanh(x)


@njit(cache=True, inline="always")
def tanh_ratio(a: float, b: float, sat: float) -> float:
    """tanh(a/b) for b > 0, bit for bit, without the division where |a| > ``sat`` =
    TANH_ONE·b (then |a/b| > TANH_ONE·(1 − 2⁻⁵²) and the result is ±1.0)."""
    if a > sat:
        return 1.0
    if a < -sat:
        return -1.0
    return tanh(a / b)


@njit(cache=True, inline="always")
def clip1(v: float) -> float:
    """v bounded to ±1."""
    return 1.0 if v > 1.0 else (-1.0 if v < -1.0 else v)


@njit(cache=True, inline="always")
def relief(pres: float) -> float:
    """Flow through the relief valve (both directions) above cracking, m³/s."""
    excess = abs(pres) - RELIEF_PRESSURE
    if excess <= 0.0:
        return 0.0
    return math.copysign(RELIEF_GAIN * excess, pres)


@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
def slip_constants(c: Array, i: int, slipf: float) -> tuple[float, float]:
    """The slip gain k_s and the ICR spacing χB of the ground speeds (m) of column i's
    robot under the period's factor ``slipf`` on its slip parameters."""
    return (c[i, SLIP_PER_TRACTION] * slipf,
            (1.0 + (c[i, ICR_EXPANSION] - 1.0) * slipf) * c[i, GAUGE])


@njit(cache=True, inline="always")
def ground_motion(vl: float, vr: float, fres_l: float, fres_r: float, x0: float,
                  slip_gain: float, load_l: float, load_r: float, ground_spacing: float,
                  creep: float) -> tuple[float, float, float]:
    """Body velocity over the ground v_x, v_y (m/s), ω_z (rad/s) from the track speeds
    V_L, V_R (m/s) and the tracks' forces F_res (N).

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


@njit(cache=True, inline="always")
def track_motion(vl: float, vr: float, c: Array, i: int, slip_gain: float,
                 ground_spacing: float) -> tuple[float, float, float, float, float]:
    """Resistances and body motion of column i's robot at track speeds V_L, V_R (m/s).

    Returns the track resistance forces F_res_L, F_res_R (N) and the body velocities
    v_x, v_y (m/s), ω_z (rad/s). Resistances (Wong): rolling f_i·N_i on each track's
    normal load, steering with the turning-centre shift x_0 on the total W cos θ; then
    :func:`ground_motion`: the ground speed of each track with the longitudinal slip
    V·(1 − k_s·F/N_i), the ICR form with y_L,R = ±χB/2 (docs/model.md, slip 3), the side
    slip −ω_z·x_0 (eq. 1–3) and the cross slope's creep (docs/model.md). ``slip_gain``,
    ``ground_spacing``: :func:`slip_constants` of the period.
    """
    eps = c[i, EPS]
    w = c[i, WEIGHT]
    vx = 0.5 * (vl + vr)
    wz = (vr - vl) / c[i, ICR_SPACING]
    # rolling resistance, Wong: R_i = f_i N_i sgn(V_i), sgn smoothed near standstill
    roll_l = c[i, ROLL_L] * tanh_ratio(vl, eps, c[i, EPS_SAT])
    roll_r = c[i, ROLL_R] * tanh_ratio(vr, eps, c[i, EPS_SAT])
    # lateral coefficient, Wong: μ_t = μ_max/(0.925 + 0.15 R/B), R = |v_x/ω_z|,
    # written as μ_max|ω_z|/(0.925|ω_z| + 0.15|v_x|/B) so it is finite going straight
    awz = abs(wz)
    mu_t = c[i, MU_MAX] * awz / (0.925 * awz + 0.15 * abs(vx) / c[i, GAUGE] + 1e-9)
    # centrifugal force and turning-centre shift x_0 = F_c L/(2 μ_t W) (≤ L/2)
    f_c = c[i, MASS] * vx * wz
    half_l = c[i, HALF_L]
    x0 = abs(f_c) * c[i, LENGTH] / (2.0 * mu_t * w + 1e-9)
    x0 = half_l if half_l < x0 else x0  # min(x0, L/2)
    # steering resistance moment M_r = μ_t (W L/4)(1 − (2 x_0/L)²), against ω_z
    m_r = mu_t * w * c[i, LENGTH] * 0.25 * (1.0 - (x0 / half_l) ** 2)  # ·¼ ≡ /4, exactly
    m_r *= tanh_ratio(wz * c[i, GAUGE], c[i, TWO_EPS], c[i, TWO_EPS_SAT])
    steer = m_r / c[i, GAUGE]  # (F_R − F_L)·B/2 = M_r  →  ±M_r/B per track
    fres_l = roll_l - steer
    fres_r = roll_r + steer
    vgx, vgy, wz_g = ground_motion(vl, vr, fres_l, fres_r, x0, slip_gain, c[i, LOAD_L],
                                   c[i, LOAD_R], ground_spacing,
                                   slip_gain * c[i, TAN_CROSS])
    return fres_l, fres_r, vgx, vgy, wz_g


@njit(cache=True, inline="always")
def rhs(xl: float, xr: float, vxl: float, vxr: float, pl: float, pr: float, wl: float,
        wr: float, ul: float, ur: float, ext_l: float, ext_r: float, fres_l: float,
        fres_r: float, stuck_l: bool, stuck_r: bool, c: Array,
        i: int) -> tuple[float, float, float, float, float, float, float, float]:
    """d/dt of the valve, hydraulic and motor states x_L,R, ẋ_L,R, p_L,R, ω_L,R of column i.

    Inputs held over the period: the normalised valve commands ``ul``, ``ur`` (±1), the
    external torques at the motor shafts ``ext_l``, ``ext_r`` (N·m: grade and step load),
    whether each spool is stuck (a stuck spool has no dynamics); ``fres_l``, ``fres_r``:
    the track resistances (N) of :func:`track_motion` at ω. dθ/dt = ω, dφ/dt = ω_z; the
    motor angles θ and the position X, Y feed back into nothing.
    """
    # valve spools, ẍ = ω_v²(u − x) − 2ζ_v ω_v ẋ (a stuck spool has no dynamics)
    wv2, damp = c[i, WV2], c[i, VALVE_DAMP]
    dvxl = wv2 * (ul - xl) - damp * vxl
    dvxr = wv2 * (ur - xr) - damp * vxr
    if stuck_l:
        dvxl = 0.0
    if stuck_r:
        dvxr = 0.0
    # continuity (eq. 6) with the relief valves
    hg, dm, leak = c[i, HG], c[i, DM], c[i, LEAK]
    ps, rated, lin = c[i, SUPPLY], c[i, RATED_FLOW], c[i, LINEAR_ROOT]
    relief_l = relief(pl) if pl > RELIEF_PRESSURE or pl < -RELIEF_PRESSURE else 0.0
    relief_r = relief(pr) if pr > RELIEF_PRESSURE or pr < -RELIEF_PRESSURE else 0.0
    dpl = hg * (orifice_flow(xl, pl, ps, rated, lin) - dm * wl - leak * pl - relief_l)
    dpr = hg * (orifice_flow(xr, pr, ps, rated, lin) - dm * wr - leak * pr - relief_r)
    # motors + chassis through the reducer (eq. 4–6, 13–14): M_eff ω̇ = τ − (r/(n η)) F_res − T_ext
    lpf, bm = c[i, LOAD_PER_FORCE], c[i, BM]
    tau_l = dm * pl - bm * wl - lpf * fres_l - ext_l
    tau_r = dm * pr - bm * wr - lpf * fres_r - ext_r
    a, b = c[i, MINV_A], c[i, MINV_B]
    return vxl, vxr, dvxl, dvxr, dpl, dpr, a * tau_l + b * tau_r, b * tau_l + a * tau_r


@njit(cache=True, inline="always")
def held_inputs(c: Array, i: int, u_l: float, u_r: float, slope_l: float, slope_r: float,
                step_l: float, step_r: float) -> tuple[float, float, float, float]:
    """What column i holds over a period: the valve commands u_L,R (V) normalised to
    ±1 of full stroke, and the external torques at the motor shafts (N·m): the grade
    (W/2)·dh/ds·r/(n_m η) of the floor slope under each track plus the step load."""
    fs = c[i, FULL_SCALE]
    lpf = c[i, LOAD_PER_FORCE]
    return (clip1(u_l / fs), clip1(u_r / fs),
            c[i, HALF_W] * slope_l * lpf + step_l, c[i, HALF_W] * slope_r * lpf + step_r)


@njit(cache=True)
def hold(c: Array, road: Array, u_l: float, u_r: float, tl: float, tr: float,
         step_l: float, step_r: float) -> tuple[float, float, float, float]:
    """:func:`held_inputs` of robot 0 with the slopes of its full profile ``road`` (2, n)
    at the tracks' distances k·θ (``Plant.hold_inputs``)."""
    k = c[0, K]
    return held_inputs(c, 0, u_l, u_r, profile_value(road, 0, k * tl),
                       profile_value(road, 1, k * tr), step_l, step_r)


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
def period(c: Array, i: int, held: tuple[float, float, float, float], slipf: float,
           stuck: tuple[float, float], reuse: bool,
           motion: tuple[float, float, float, float, float], refresh: bool,
           trig: tuple[float, float], n_sub: int, h: float,
           state: tuple[float, float, float, float, float, float, float, float, float,
                        float, float, float, float]
           ) -> tuple[float, float, float, float, float, float, float, float, float, float,
                      float, float, float, float, float, float, float, float, float, float]:
    """One control period of column i: ``n_sub`` classic RK4 sub-steps of ``h`` s with the
    inputs ``held`` (u_L, u_R, T_ext,L, T_ext,R of :func:`held_inputs`) and the slip
    factor ``slipf``.

    s ← s + h/6·(k1 + 2·k2 + 2·k3 + k4), written out over the states (the stage states
    of θ and of the displacement are never needed: nothing depends on them, so only their
    slopes enter the final sum). After each sub-step the spools stop at their end stops
    (±1, rate 0) and a stuck spool (``stuck``: its position, NaN: free) is held there.
    ``motion``: F_L, F_R, v_x, v_y, ω_z at the state (reused for k1 if ``reuse``: the
    slip factor is the previous period's); ``trig``: cos φ, sin φ at the start (turned
    along, recomputed if ``refresh``); ``state``: x_L, x_R, ẋ_L, ẋ_R, p_L, p_R, ω_L, ω_R,
    φ, θ_L, θ_R, X, Y. (Calls of more than 30 arguments cannot be inlined: hence tuples.)

    Returns the state in that order, cos φ, sin φ and the body motion at the end.
    """
    ul, ur, el, er = held
    xs_l, xs_r = stuck
    fl, fr, vx, vy, wz = motion
    cs, sn = trig
    xl, xr, vxl, vxr, pl, pr, wl, wr, phi, tl, tr, x, y = state
    hh = 0.5 * h
    h6 = h / 6.0
    slip_gain, gsp = slip_constants(c, i, slipf)
    k = c[i, K]
    stuck_l = not math.isnan(xs_l)
    stuck_r = not math.isnan(xs_r)
    phi0 = phi
    xi = 0.0
    eta = 0.0
    for sub in range(n_sub):
        # k1
        if sub > 0 or not reuse:
            fl, fr, vx, vy, wz = track_motion(k * wl, k * wr, c, i, slip_gain, gsp)
        a0, a1, a2, a3, a4, a5, a6, a7 = rhs(xl, xr, vxl, vxr, pl, pr, wl, wr, ul, ur,
                                             el, er, fl, fr, stuck_l, stuck_r, c, i)
        a8, a9 = wl, wr
        a10, a11 = _turn(vx, vy, phi - phi0)
        a12 = wz
        # k2 at s + h/2·k1
        sw_l, sw_r = wl + hh * a6, wr + hh * a7
        fl, fr, vx, vy, wz = track_motion(k * sw_l, k * sw_r, c, i, slip_gain, gsp)
        b0, b1, b2, b3, b4, b5, b6, b7 = rhs(
            xl + hh * a0, xr + hh * a1, vxl + hh * a2, vxr + hh * a3, pl + hh * a4,
            pr + hh * a5, sw_l, sw_r, ul, ur, el, er, fl, fr, stuck_l, stuck_r, c, i)
        b8, b9 = sw_l, sw_r
        b10, b11 = _turn(vx, vy, phi + hh * a12 - phi0)
        b12 = wz
        # k3 at s + h/2·k2
        sw_l, sw_r = wl + hh * b6, wr + hh * b7
        fl, fr, vx, vy, wz = track_motion(k * sw_l, k * sw_r, c, i, slip_gain, gsp)
        c0, c1, c2, c3, c4, c5, c6, c7 = rhs(
            xl + hh * b0, xr + hh * b1, vxl + hh * b2, vxr + hh * b3, pl + hh * b4,
            pr + hh * b5, sw_l, sw_r, ul, ur, el, er, fl, fr, stuck_l, stuck_r, c, i)
        c8, c9 = sw_l, sw_r
        c10, c11 = _turn(vx, vy, phi + hh * b12 - phi0)
        c12 = wz
        # k4 at s + h·k3
        sw_l, sw_r = wl + h * c6, wr + h * c7
        fl, fr, vx, vy, wz = track_motion(k * sw_l, k * sw_r, c, i, slip_gain, gsp)
        d0, d1, d2, d3, d4, d5, d6, d7 = rhs(
            xl + h * c0, xr + h * c1, vxl + h * c2, vxr + h * c3, pl + h * c4,
            pr + h * c5, sw_l, sw_r, ul, ur, el, er, fl, fr, stuck_l, stuck_r, c, i)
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
        # spool end stops, then a stuck spool held where it stuck
        if xl > 1.0 or xl < -1.0:
            xl = clip1(xl)
            vxl = 0.0
        if xr > 1.0 or xr < -1.0:
            xr = clip1(xr)
            vxr = 0.0
        if stuck_l:
            xl = xs_l
            vxl = 0.0
        if stuck_r:
            xr = xs_r
            vxr = 0.0
    # the period's displacement, turned into the world frame by φ₀ (eq. 1–3)
    x = x + (cs * xi - sn * eta)
    y = y + (sn * xi + cs * eta)
    if refresh:
        cs, sn = math.cos(phi), math.sin(phi)
    else:
        cs, sn = _rotate1(cs, sn, phi - phi0)
    # body motion at the new state (the next period's k1 if the slip stays)
    fl, fr, vx, vy, wz = track_motion(k * wl, k * wr, c, i, slip_gain, gsp)
    return (xl, xr, vxl, vxr, pl, pr, wl, wr, phi, tl, tr, x, y, cs, sn,
            fl, fr, vx, vy, wz)


# ---------------------------------------------------------------------- entry points


@njit(cache=True, nogil=True)
def step_kernel(s: Array, pos: Array, trig: Array, truth: Array, u: Array, c: Array,
                slipf: float, step_l: float, step_r: float, reuse: bool, n_sub: int,
                h: float, refresh: bool, slope: Array) -> None:
    """One control period of every column, in place: the valve commands ``u`` (2, N), V,
    held; ``slope`` (2, N) the floor slopes under the tracks at the period's start
    (:func:`window_slopes`); ``slipf``, ``step_l``, ``step_r`` (N·m) the disturbance of
    the period (``vehicle_sim.roadway``); ``reuse``: the slip factor is the previous
    period's (``truth`` still holds the body motion at the state); ``refresh``: recompute
    cos φ, sin φ. ``s`` (N_ROWS, N), ``pos`` (X, Y; 2, N), ``trig`` (cos φ, sin φ; 2, N)
    and ``truth`` (N_TRUTH, N) advance by :func:`period`."""
    for i in range(s.shape[1]):
        held = held_inputs(c, i, u[0, i], u[1, i], slope[0, i], slope[1, i], step_l, step_r)
        (s[XL, i], s[XR, i], s[VXL, i], s[VXR, i], s[PL, i], s[PR, i], s[WL, i], s[WR, i],
         s[PHI, i], s[TL, i], s[TR, i], pos[0, i], pos[1, i], trig[0, i], trig[1, i],
         truth[T_FL, i], truth[T_FR, i], truth[T_VX, i], truth[T_VY, i],
         truth[T_WZ, i]) = period(
            c, i, held, slipf, (s[STUCK_L, i], s[STUCK_R, i]), reuse,
            (truth[T_FL, i], truth[T_FR, i], truth[T_VX, i], truth[T_VY, i],
             truth[T_WZ, i]), refresh, (trig[0, i], trig[1, i]), n_sub, h,
            (s[XL, i], s[XR, i], s[VXL, i], s[VXR, i], s[PL, i], s[PR, i], s[WL, i],
             s[WR, i], s[PHI, i], s[TL, i], s[TR, i], pos[0, i], pos[1, i]))


@njit(cache=True, nogil=True)
def truth_kernel(s: Array, truth: Array, c: Array, slipf: float) -> None:
    """``truth`` (N_TRUTH, N): the body motion of every column at its state, under the slip
    factor ``slipf`` (:func:`track_motion`)."""
    for i in range(s.shape[1]):
        slip_gain, gsp = slip_constants(c, i, slipf)
        k = c[i, K]
        (truth[T_FL, i], truth[T_FR, i], truth[T_VX, i], truth[T_VY, i],
         truth[T_WZ, i]) = track_motion(k * s[WL, i], k * s[WR, i], c, i, slip_gain, gsp)


@njit(cache=True)
def plant_period(c: Array, road: Array, u_l: float, u_r: float, step_l: float,
                 step_r: float, slipf: float, xs_l: float, xs_r: float, reuse: bool,
                 fl: float, fr: float, vx: float, vy: float, wz: float, refresh: bool,
                 cs: float, sn: float, n_sub: int, h: float, xl: float, xr: float,
                 vxl: float, vxr: float, pl: float, pr: float, wl: float, wr: float,
                 tl: float, tr: float, x: float, y: float,
                 phi: float) -> tuple[float, float, float, float, float, float, float,
                                      float, float, float, float, float, float, float,
                                      float, float, float, float, float, float, float,
                                      float]:
    """One control period of robot 0 of ``c`` (``Plant.step``), on Python floats: the
    valve commands u_L,R (V) held, the slopes of the full profiles ``road`` (2, n) under
    the tracks at the start; the arguments as :func:`period`'s, the state in ``Plant``'s
    order (… θ_L, θ_R, X, Y, φ). Returns the held external torques T_ext,L,R (N·m), the
    new state in that order, cos φ, sin φ and the body motion F_L, F_R, v_x, v_y, ω_z."""
    k = c[0, K]
    held = held_inputs(c, 0, u_l, u_r, profile_value(road, 0, k * tl),
                       profile_value(road, 1, k * tr), step_l, step_r)
    (xl, xr, vxl, vxr, pl, pr, wl, wr, phi, tl, tr, x, y, cs, sn,
     fl, fr, vx, vy, wz) = period(c, 0, held, slipf, (xs_l, xs_r), reuse,
                                  (fl, fr, vx, vy, wz), refresh, (cs, sn), n_sub, h,
                                  (xl, xr, vxl, vxr, pl, pr, wl, wr, phi, tl, tr, x, y))
    return (held[2], held[3], xl, xr, vxl, vxr, pl, pr, wl, wr, tl, tr, x, y, phi, cs, sn,
            fl, fr, vx, vy, wz)


@njit(cache=True)
def motion(c: Array, slipf: float, vl: float,
           vr: float) -> tuple[float, float, float, float, float]:
    """:func:`track_motion` of robot 0 at track speeds V_L, V_R (m/s) under the slip
    factor ``slipf``: F_res_L, F_res_R (N), v_x, v_y (m/s), ω_z (rad/s)."""
    slip_gain, gsp = slip_constants(c, 0, slipf)
    return track_motion(vl, vr, c, 0, slip_gain, gsp)


@njit(cache=True)
def rhs_array(c: Array, ul: float, ur: float, ext_l: float, ext_r: float, stuck_l: bool,
              stuck_r: bool, slipf: float, s: Array) -> Array:
    """ds/dt of robot 0 at the state array ``s`` (13 values, ``Plant``'s order) with the
    inputs held (``ul``, ``ur`` normalised; ``ext_l``, ``ext_r`` N·m), as a new float64
    array: :func:`rhs` and :func:`track_motion` with the world-frame kinematics of
    eq. 1–3, Ẋ = v_x cos φ − v_y sin φ, Ẏ = v_x sin φ + v_y cos φ, φ̇ = ω_z, for an ODE
    solver that works on arrays (``scipy.integrate``)."""
    slip_gain, gsp = slip_constants(c, 0, slipf)
    k = c[0, K]
    wl, wr, phi = s[6], s[7], s[12]
    fl, fr, vx, vy, wz = track_motion(k * wl, k * wr, c, 0, slip_gain, gsp)
    d = rhs(s[0], s[1], s[2], s[3], s[4], s[5], wl, wr, ul, ur, ext_l, ext_r, fl, fr,
            stuck_l, stuck_r, c, 0)
    out = np.empty(13)
    for j in range(8):
        out[j] = d[j]
    cs, sn = cos(phi), sin(phi)
    out[8], out[9] = wl, wr
    out[10], out[11], out[12] = vx * cs - vy * sn, vx * sn + vy * cs, wz
    return out


_loaded = False


def load() -> None:
    """Make every compiled function ready for the argument types ``Plant`` passes.

    Numba compiles (seconds, the first time on a machine) or loads from its cache
    (``__pycache__``, a fraction of a second in a new process) at a function's first
    call. ``Plant`` calls this on construction so that the cost falls there, not on the
    first step of a real-time loop. Calls after the first return at once.
    """
    global _loaded
    if _loaded:
        return
    c = np.ones((1, N_CONSTANTS))
    road = np.zeros((2, 4))
    zeros = (0.0,) * 13
    plant_period(c, road, 0.0, 0.0, 0.0, 0.0, 1.0, math.nan, math.nan, False,
                 0.0, 0.0, 0.0, 0.0, 0.0, False, 1.0, 0.0, 0, 5e-4, *zeros)
    hold(c, road, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    motion(c, 1.0, 0.0, 0.0)
    rhs_array(c, 0.0, 0.0, 0.0, 0.0, False, False, 1.0, np.zeros(13))
    profile_lookup(road, 0, 0.0)
    tilt(road, c, 0, 0.0, 0.0)
    _loaded = True
