"""Walking at the machine's limits: the path loop and the steering-priority supervisor.

Pure, compiled (numba) functions over an explicit state vector, so that one robot
(:class:`~wecs_service.control.walking.WalkingController`) and the batch simulator's
columns (``wecs_experiments.batch_control``) run the same code. docs/guidance.md gives
the derivations; in short, one control period in path-following mode is

1. :func:`guide_heading` — dead reckoning of the position from the measured motor speeds,
   the filtered heading and the measured roll (what the machine has: encoders and an
   attitude sensor; the roll gives the cross slope's sideways creep), the
   closest point of the path (parameter ``s_p``), the signed cross-track error
   ``e_y`` (+ left) and the heading reference of the path loop

       φ_ref = φ_path(s_p) − atan(e_y / L) − β,

   (β = atan(v_y/v), the crab angle of a cross slope's creep, :func:`slope_creep`: the
   law steers the ground track, not the heading) a look-ahead law: on ``φ = φ_ref`` the
   cross-track error obeys
   ``ė_y = −v·(e_y/L)/sqrt(1 + (e_y/L)²)``, an exponential decay over the distance
   ``L`` for small offsets and an approach at 45° at most for large ones. ``L`` is the
   track contact length (docs/guidance.md: a correction then asks a curvature of about
   ``e_y/L²``, far inside the machine's envelope). It also returns the bound on the
   heading loop's differential motor speed Δ: all that the valves can give at the
   measured load pressures, less the speed loops' reserve (steering has priority).
2. the heading law of the controller (PID, SMC or SMC-SO, unchanged) gives Δ;
3. :func:`guide_speed` — the supervisor: the largest speed scale λ ∈ [0, 1] such that
   both motors' demands ``λ·ω̄_L − Δ`` and ``λ·ω̄_R + Δ`` fit in the valves' flow
   capacity at the measured load pressures (orifice law with the supply pressure and
   the motor leakage, the model of the plausibility monitor), less the reserve of a
   valve that is using it (:func:`reserve`). λ scales the feed-forward of both tracks
   alike, so the path's curvature is kept; Δ is kept whole. λ falls at once and
   recovers at :data:`RECOVERY_PER_S`. The reference's path parameter then advances at
   the speed actually commanded, λ·v.
4. the speed laws of the controller (unchanged) give the valve commands;
5. :func:`note_valves` — the stroke each valve uses, for the next period's reserve.

When nothing saturates, λ = 1 and the supervisor does nothing.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from wecs_service.control.valve import orifice_root_kernel
from wecs_service.machine import MachineParams

Array = NDArray[np.float64]

#: Share ρ of each valve's flow capacity kept free for the motor-speed loops (their
#: authority to hold the speed against load changes). docs/guidance.md ("Constants"): the
#: capacity estimate's error, ±4.5 % of the rated flow from a ±30 % leakage mismatch at the
#: working load pressures (the leakage C_m·p is ≤ 15 % of the rated flow up to 15 MPa);
#: the roadway's pressure ripple is filtered out (:data:`PRESSURE_FILTER_S`). It is kept
#: on a valve that is using it (:func:`reserve`): a valve below ``1 − 2ρ`` of its stroke
#: shows that its speed loop has room whatever the estimate's error.
SPEED_LOOP_RESERVE = 0.05
#: Fastest recovery of the speed scale λ once a limit lifts, 1/s (a full recovery in
#: 1 s, several times the speed loops' settling time of 0.15–0.2 s, so the machine
#: follows the recovering reference without a new saturation).
RECOVERY_PER_S = 1.0
#: Time constant of the load-pressure filter the capacities are computed from, s. The
#: supervisor sizes the walk for the steady load (grade, track resistance, steering
#: resistance in a turn), not for the pressure peaks of an acceleration or of a speed
#: loop's transient, which last the speed loops' settling time (0.15–0.2 s) and are
#: what their reserve is for; a turn's steering resistance builds up within the heading
#: loop's response (≈ 0.5 s), so 0.5 s follows it.
PRESSURE_FILTER_S = 0.5
#: λ below this counts as "speed limited" (telemetry, events, metrics).
LIMITED_BELOW = 0.999
#: Time constant of the approach to the end of a finite path, s: the walking speed is
#: held at or below ``d/T`` for the distance ``d`` the machine has left (its
#: dead-reckoned closest point to the end). Around a speed loop of time constant τ
#: (settling 0.15–0.2 s, so τ ≈ 0.2 s) the position loop ``v = d/T`` has the
#: characteristic polynomial ``τT·s² + T·s + 1``, critically damped at ``T = 4τ``: no
#: overshoot past the end, and the approach starts ``v·T`` = 0.16 m before it at 0.2 m/s.
STOP_TIME_S = 0.8

# path table columns: one row per segment (wecs_service.reference.Segment)
P_S0, P_LEN, P_X0, P_Y0, P_H0, P_K = range(6)
N_PATH_COLUMNS = 6

# guidance state vector (float64), one per robot
(
    G_S,  # path parameter of the reference, advancing at the commanded speed, m
    G_SP,  # path parameter of the closest point to the dead-reckoned position, m
    G_X,  # dead-reckoned position, m
    G_Y,
    G_LAMBDA,  # speed scale λ of the supervisor
    G_V,  # commanded walking speed λ·v, m/s
    G_EY,  # cross-track error of the dead-reckoned position, m (+ left)
    G_HREF,  # heading reference of the path loop, rad
    G_KAPPA,  # path curvature at the closest point, 1/m
    G_DMAX,  # bound on Δ of this period, rad/s
    G_CAP_L,  # forward speed capacity of the left / right motor this period, rad/s
    G_CAP_R,
    G_P_L,  # load pressures filtered over PRESSURE_FILTER_S, Pa
    G_P_R,
    G_DELTA,  # the heading loop's Δ filtered over PRESSURE_FILTER_S, rad/s
    G_USE_L,  # stroke in use of the left / right valve, peak-held (note_valves), 0 … 1
    G_USE_R,
    G_BETA,  # the cross slope's crab angle filtered over PRESSURE_FILTER_S, rad
) = range(18)
N_GUIDANCE_STATES = 18

# machine constants vector (float64), from :func:`machine_constants`
(
    M_RATED_FLOW,  # Q_rated, m³/s
    M_SUPPLY,  # P_s, Pa
    M_LEAK,  # C_m, m³/(s·Pa)
    M_DM,  # D_m, m³/rad
    M_K,  # track speed per motor speed r/n_m, m/rad
    M_ICR,  # χB, m
    M_LOOKAHEAD,  # L of the path loop, m
    M_BM,  # B_m, motor viscous damping, N·m·s/rad
    M_FORCE_PER_TORQUE,  # η/k: track force per motor torque, N/(N·m) = 1/m
    M_SLIP_PER_FORCE,  # k_s/(W/2): longitudinal slip per track force on a level floor, 1/N
    M_SLIP_PER_TRACTION,  # k_s: slip per traction ratio, also the cross slope's creep per tan θ
) = range(11)
N_MACHINE_CONSTANTS = 11
#: Bound on a track's longitudinal slip ratio in the dead reckoning (as the plant's:
#: beyond it the linearised Janosi–Hanamoto law no longer holds, docs/model.md).
SLIP_BOUND = 0.3


def machine_constants(machine: MachineParams) -> Array:
    """The constants the guidance functions read, from the machine's parameters."""
    c = np.zeros(N_MACHINE_CONSTANTS)
    c[M_RATED_FLOW] = machine.rated_flow
    c[M_SUPPLY] = machine.supply_pressure
    c[M_LEAK] = machine.leakage
    c[M_DM] = machine.motor_displacement
    c[M_K] = machine.track_per_motor
    c[M_ICR] = machine.icr_spacing
    c[M_LOOKAHEAD] = machine.contact_length
    c[M_BM] = machine.viscous_damping
    c[M_FORCE_PER_TORQUE] = machine.reducer_efficiency / machine.track_per_motor
    c[M_SLIP_PER_FORCE] = machine.slip_per_traction / (0.5 * machine.weight)
    c[M_SLIP_PER_TRACTION] = machine.slip_per_traction
    return c


def path_table(segments: object) -> Array:
    """The path table (one row per segment: s0, length, x0, y0, heading0, curvature) of
    a sequence of :class:`wecs_service.reference.Segment`."""
    rows = [(g.s0_m, g.length_m, g.x0_m, g.y0_m, g.heading0_rad, g.curvature_1pm)
            for g in segments]  # type: ignore[attr-defined]
    return np.ascontiguousarray(np.array(rows, dtype=np.float64).reshape(-1, N_PATH_COLUMNS))


@njit(cache=True, inline="always")
def speed_capacity(c: Array, pressure_pa: float, forward: bool) -> float:
    """Steady motor speed the valve gives at full stroke, rad/s (≥ 0): the orifice law at
    the supply pressure (:func:`wecs_service.control.valve.orifice_root`, the law of the
    plausibility monitor and the envelope), ``q = Q_rated·sqrt((P_s ∓ p)/P_s)`` (``−``
    driving forward against the load pressure p, ``+`` backward), less the motor leakage
    ``C_m·p`` that the valve must supply too, divided by D_m
    (:func:`~wecs_service.control.valve.valve_speed_capacity`'s magnitude, ≥ 0)."""
    spool = 1.0 if forward else -1.0
    q = spool * (c[M_RATED_FLOW] * spool * orifice_root_kernel(c[M_SUPPLY], pressure_pa, spool)
                 - c[M_LEAK] * pressure_pa)
    return q / c[M_DM] if q > 0.0 else 0.0


@njit(cache=True, inline="always")
def path_pose(path: Array, s: float) -> tuple[float, float, float, float]:
    """Pose (x m, y m, heading rad) and curvature (1/m) of the path at parameter s (m),
    clamped to the path's ends (an endless last segment has length inf)."""
    n = path.shape[0]
    i = 0
    while i + 1 < n and s >= path[i + 1, P_S0]:
        i += 1
    if s < 0.0:
        s = 0.0
    d = s - path[i, P_S0]
    length = path[i, P_LEN]
    if d > length:
        d = length
    k = path[i, P_K]
    h0 = path[i, P_H0]
    if k == 0.0:
        return path[i, P_X0] + d * math.cos(h0), path[i, P_Y0] + d * math.sin(h0), h0, 0.0
    half = 0.5 * k * d
    chord = 2.0 * math.sin(half) / k
    mid = h0 + half
    return (path[i, P_X0] + chord * math.cos(mid), path[i, P_Y0] + chord * math.sin(mid),
            h0 + 2.0 * half, k)


@njit(cache=True, inline="always")
def path_length(path: Array) -> float:
    """Total length of the path, m (inf for an endless path)."""
    n = path.shape[0]
    return path[n - 1, P_S0] + path[n - 1, P_LEN]


@njit(cache=True, inline="always")
def project(path: Array, s: float, x: float, y: float) -> float:
    """The path parameter of the point of the path closest to (x, y), found from s by
    Newton steps along the tangent (the closest point moves a few mm per period, so
    three steps settle it to rounding), clamped to [0, length]."""
    total = path_length(path)
    for _ in range(3):
        px, py, h, k = path_pose(path, s)
        along = math.cos(h) * (x - px) + math.sin(h) * (y - py)
        cross = -math.sin(h) * (x - px) + math.cos(h) * (y - py)
        # d(along)/ds = −(1 − κ·cross): the closest point moves faster on the inside
        den = 1.0 - k * cross
        step = along / den if den > 0.1 else along / 0.1
        s += step
        if s < 0.0:
            s = 0.0
        elif s > total:
            s = total
        if abs(step) < 1e-9:
            break
    return s


@njit(cache=True, inline="always")
def reset_state(g: Array, x0: float, y0: float) -> None:
    """Start of a run at the path's start (x0, y0), m: s = s_p = 0, λ = 1."""
    for i in range(N_GUIDANCE_STATES):
        g[i] = 0.0
    g[G_X] = x0
    g[G_Y] = y0
    g[G_LAMBDA] = 1.0


@njit(cache=True, inline="always")
def filtered(x: float, target: float, dt: float) -> float:
    """One period (dt, s) of the supervisor's one-pole low-pass of time constant
    :data:`PRESSURE_FILTER_S`: x moved toward ``target`` by the share dt/(T + dt) (the load
    pressures, Δ, the valves' falling stroke in use and the crab angle all follow it)."""
    return x + dt / (PRESSURE_FILTER_S + dt) * (target - x)


@njit(cache=True, inline="always")
def ground_speed(c: Array, omega: float, pressure_pa: float) -> float:
    """A track's speed over the ground, m/s, from its motor speed ω (rad/s) and load
    pressure p (Pa): the track speed k·ω less the longitudinal slip of the linearised
    Janosi–Hanamoto law, ``k·ω·(1 − k_s·F/N)`` (docs/model.md, slip 3), with the track
    force of the motor's steady torque balance ``F = (D_m·p − B_m·ω)·η/k`` (eq. 6,
    13–14: the pressure carries the roadway's resistances, grade and loads) and the
    track's normal load N = W/2 of a level floor; the slip bounded to ±:data:`SLIP_BOUND`
    (docs/guidance.md "Dead reckoning")."""
    force = (c[M_DM] * pressure_pa - c[M_BM] * omega) * c[M_FORCE_PER_TORQUE]
    slip = c[M_SLIP_PER_FORCE] * force
    slip = SLIP_BOUND if slip > SLIP_BOUND else (-SLIP_BOUND if slip < -SLIP_BOUND else slip)
    return c[M_K] * omega * (1.0 - slip)


@njit(cache=True, inline="always")
def slope_creep(c: Array, v: float, roll: float) -> float:
    """The body-frame lateral velocity of the cross slope's creep, m/s (+ left), at the
    ground speed v (m/s) and the measured roll (rad, + = the right side down, the
    Attitude frame's convention): ``v_y = −k_s·tan(roll)·|v|`` with the nominal k_s
    (:data:`M_SLIP_PER_TRACTION`, the longitudinal slip model's constant). The plant
    creeps ``−k_s·tan θ·|v_x|`` on a cross slope θ (+ = the left side higher, docs/model.md
    "Cross slope") and the attitude sensor reads ``roll = atan((h_L − h_R)/B + tan θ)``, so
    ``tan(roll) = tan θ`` plus the roadway's height difference across the gauge, which has
    zero mean: on a steady slope this is the plant's nominal creep (docs/guidance.md "Dead
    reckoning").

    The roll is used as measured, not low-passed: the dead reckoning integrates v_y, which
    is a low-pass of its own. The sensor's noise (5e-4 rad, white, a sample every 5 ms)
    gives k_s·v·5e-4 = 2e-6 m/s per sample at 0.2 m/s, a random walk of ≈ 1 µm over a 75 s
    run. The roadway's height difference across the gauge (3 mrad RMS at roughness 1) has
    no content at wavelengths beyond 4 m (the roughness band), so its integral over the
    distance walked does not grow with it: ≈ k_s·√2·h_rms·(4 m/2π)/B ≈ 0.04 mm RMS
    (h_rms ≈ 3.5 mm), ≤ 0.12 mm over the whole 400 m profiles of seeds 3, 5, 21. A filter
    would remove neither error further and would only delay the creep after a change of
    the cross slope."""
    return -c[M_SLIP_PER_TRACTION] * math.tan(roll) * abs(v)


@njit(cache=True, inline="always")
def guide_heading(g: Array, path: Array, c: Array, omega_l: float, omega_r: float,
                  heading: float, roll: float, p_l_mpa: float, p_r_mpa: float,
                  dt: float) -> tuple[float, float, float]:
    """Step 1 of a period (module docstring): from the measured motor speeds (rad/s), the
    filtered heading and the measured roll (rad) and load pressures (MPa), update the
    dead-reckoned position, the closest point and the cross-track error; return the
    heading reference (rad), the yaw-rate feed-forward of the path at the commanded speed
    (rad/s) and the bound on Δ (rad/s).

    Dead reckoning: the mean ground speed v of the tracks (:func:`ground_speed`) along the
    heading φ and the cross slope's creep v_y (:func:`slope_creep`) across it,
    ``x += (v·cos φ − v_y·sin φ)·dt``, ``y += (v·sin φ + v_y·cos φ)·dt`` (on a level floor,
    roll 0, v_y = 0 and this is exactly the plain ``v·cos φ·dt``, ``v·sin φ·dt``)."""
    v = 0.5 * (ground_speed(c, omega_l, p_l_mpa * 1e6) + ground_speed(c, omega_r, p_r_mpa * 1e6))
    vy = slope_creep(c, v, roll)
    ch = math.cos(heading)
    sh = math.sin(heading)
    g[G_X] += (v * ch - vy * sh) * dt
    g[G_Y] += (v * sh + vy * ch) * dt
    sp = project(path, g[G_SP], g[G_X], g[G_Y])
    g[G_SP] = sp
    px, py, h, k = path_pose(path, sp)
    ey = -math.sin(h) * (g[G_X] - px) + math.cos(h) * (g[G_Y] - py)
    g[G_EY] = ey
    g[G_KAPPA] = k
    # the look-ahead law steers the ground track, which runs at the creep's crab angle
    # β = atan(v_y/v) to the heading: the heading reference is the track's less β, or the
    # path loop would leave the steady offset e_y = L·tan β (7 mm at θ = 0.15 rad). β
    # follows the cross slope, as the supervisor follows the steady load; the roll's
    # sample noise and the roadway's short waves would reach the valves through the
    # heading loop (SMC's control TV ×2.4 unfiltered), so it is filtered like the load
    # pressures, within the heading loop's response (≈ 0.5 s)
    beta = filtered(g[G_BETA], math.atan(slope_creep(c, 1.0, roll)), dt)
    g[G_BETA] = beta
    href = h - math.atan(ey / c[M_LOOKAHEAD]) - beta
    g[G_HREF] = href
    pf_l = filtered(g[G_P_L], p_l_mpa * 1e6, dt)
    pf_r = filtered(g[G_P_R], p_r_mpa * 1e6, dt)
    g[G_P_L] = pf_l
    g[G_P_R] = pf_r
    cap_l = speed_capacity(c, pf_l, True)
    cap_r = speed_capacity(c, pf_r, True)
    g[G_CAP_L] = cap_l
    g[G_CAP_R] = cap_r
    # steering priority: Δ may take all the capacity less the speed loops' reserve; the
    # supervisor (guide_speed) then slows the walk until the tracks' demands fit
    dmax = (1.0 - SPEED_LOOP_RESERVE) * (cap_l if cap_l < cap_r else cap_r)
    g[G_DMAX] = dmax
    return href, g[G_V] * k, dmax


@njit(cache=True, inline="always")
def reserve(use: float) -> float:
    """The share of a valve's capacity the supervisor keeps free for its speed loop, from
    the stroke the valve uses (``G_USE_*``, 0 … 1, peak-held by :func:`note_valves`):
    the whole reserve ρ (:data:`SPEED_LOOP_RESERVE`) from ``1 − ρ`` of the stroke up,
    none below ``1 − 2ρ``, linear between. The reserve covers the capacity estimate's
    error (±ρ); a valve with more than ρ of its stroke left has that room itself, and a
    reserve taken there would slow a machine whose valves are not short of flow (a
    controller whose speed loops lag their demand asks a demand its valves never see)."""
    x = (use - (1.0 - 2.0 * SPEED_LOOP_RESERVE)) / SPEED_LOOP_RESERVE
    return SPEED_LOOP_RESERVE * (0.0 if x < 0.0 else (1.0 if x > 1.0 else x))


@njit(cache=True, inline="always")
def _held(previous: float, use: float, dt: float) -> float:
    """A peak hold: up to ``use`` at once, down toward it as :func:`filtered`."""
    return use if use > previous else filtered(previous, use, dt)


@njit(cache=True, inline="always")
def note_valves(g: Array, u_l: float, u_r: float, limit_l: float, limit_r: float,
                dt: float) -> None:
    """Step 5 of a period, after the speed loops: the stroke each valve uses, ``|u|/u_max``
    (valve commands u and their bounds in V), held at its peaks: it rises at once and
    falls over :data:`PRESSURE_FILTER_S` (the supervisor sizes the walk for what the
    valves carry over the speed loops' transients, as it does for the load pressure)."""
    g[G_USE_L] = _held(g[G_USE_L], abs(u_l) / limit_l, dt)
    g[G_USE_R] = _held(g[G_USE_R], abs(u_r) / limit_r, dt)


@njit(cache=True, inline="always")
def _scale_bound(ff: float, delta: float, cap_fwd: float, cap_rev: float) -> float:
    """Largest λ ≥ 0 with −cap_rev ≤ λ·ff + delta ≤ cap_fwd (1.0 when ff cannot break a
    bound; 0.0 when even λ = 0 does not fit, which the bound on Δ prevents)."""
    if ff > 0.0:
        room = cap_fwd - delta
        return room / ff if room > 0.0 else 0.0
    if ff < 0.0:
        room = cap_rev + delta
        return room / -ff if room > 0.0 else 0.0
    return math.inf


@njit(cache=True, inline="always")
def guide_speed(g: Array, path: Array, c: Array, v_des: float, delta: float,
                dt: float) -> tuple[float, float]:
    """Step 3 of a period: the supervisor's speed scale λ for the desired walking speed
    v_des (m/s) and the heading loop's Δ (rad/s); advance the path parameter at λ·v_des.
    On a finite path the machine stops at its end by its own position: v_des is held at
    or below ``(length − s_p)/STOP_TIME_S`` (:data:`STOP_TIME_S`), the distance it has
    left by dead reckoning, however far the path parameter has run ahead of it (a speed
    loop that lags its demand in a corner leaves the machine behind the parameter).
    Returns the motor-speed feed-forwards (ω̄_L, ω̄_R) at the commanded speed, rad/s (Δ
    not included)."""
    total = path_length(path)
    approach = (total - g[G_SP]) / STOP_TIME_S
    if v_des > approach:
        v_des = approach if approach > 0.0 else 0.0
    k = c[M_K]
    kappa = g[G_KAPPA]
    half = 0.5 * v_des * kappa * c[M_ICR]
    ff_l = (v_des - half) / k
    ff_r = (v_des + half) / k
    r_l = 1.0 - reserve(g[G_USE_L])
    r_r = 1.0 - reserve(g[G_USE_R])
    rev_l = speed_capacity(c, g[G_P_L], False)
    rev_r = speed_capacity(c, g[G_P_R], False)
    # the steady part of Δ: its fast excursions are the speed loops' to carry (their
    # reserve), and λ following them would feed back into the heading loop
    df = filtered(g[G_DELTA], delta, dt)
    g[G_DELTA] = df
    lam_l = _scale_bound(ff_l, -df, r_l * g[G_CAP_L], r_l * rev_l)
    lam_r = _scale_bound(ff_r, df, r_r * g[G_CAP_R], r_r * rev_r)
    target = lam_l if lam_l < lam_r else lam_r
    if target > 1.0:
        target = 1.0
    lam = g[G_LAMBDA]
    if target < lam:
        lam = target
    else:
        up = lam + RECOVERY_PER_S * dt
        lam = up if up < target else target
    g[G_LAMBDA] = lam
    v = lam * v_des
    g[G_V] = v
    s = g[G_S] + v * dt
    g[G_S] = s if s < total else total
    return lam * ff_l, lam * ff_r


@njit(cache=True, inline="always")
def _endpoint(x: float, y: float, ex: float, ey: float, h: float) -> tuple[float, float]:
    """Distance (m) from (x, y) to a path end (ex, ey) of tangent heading h, and its sign
    (+1 left of the tangent, −1 right)."""
    dx, dy = x - ex, y - ey
    side = -math.sin(h) * dx + math.cos(h) * dy
    return math.hypot(dx, dy), 1.0 if side >= 0.0 else -1.0


@njit(cache=True)
def path_distance(path: Array, x: float, y: float) -> tuple[float, float]:
    """Signed distance (m, + left of the path's direction) from (x, y) to the closest
    point of the path, and that point's path parameter (m): the exact closest point of
    every segment (a line's foot point clamped to the segment, an arc's radial
    projection clamped to its ends), the nearest of them."""
    best, best_s = math.inf, 0.0
    for i in range(path.shape[0]):
        x0, y0, h0, k = path[i, P_X0], path[i, P_Y0], path[i, P_H0], path[i, P_K]
        length, s0 = path[i, P_LEN], path[i, P_S0]
        if k == 0.0:
            c, s = math.cos(h0), math.sin(h0)
            t = c * (x - x0) + s * (y - y0)
            t = 0.0 if t < 0.0 else (length if t > length else t)
            d, sign = _endpoint(x, y, x0 + t * c, y0 + t * s, h0)
            d *= sign
        else:
            radius = 1.0 / abs(k)
            xc, yc = x0 - math.sin(h0) / k, y0 + math.cos(h0) / k
            # angle swept from the segment's start to the point, in the turn's direction
            a = (math.atan2(y - yc, x - xc) - math.atan2(y0 - yc, x0 - xc)) * (1.0 if k > 0.0
                                                                               else -1.0)
            a = a % (2.0 * math.pi)
            sweep = abs(k) * length
            if a <= sweep:
                t = a * radius
                d = (radius - math.hypot(x - xc, y - yc)) * (1.0 if k > 0.0 else -1.0)
            else:
                # beyond the arc: the nearer of its two ends
                ex, ey, eh, _ = path_pose(path, s0 + length)
                d_end, sg_end = _endpoint(x, y, ex, ey, eh)
                d_start, sg_start = _endpoint(x, y, x0, y0, h0)
                if d_end < d_start:
                    t, d = length, d_end * sg_end
                else:
                    t, d = 0.0, d_start * sg_start
        if abs(d) < abs(best):
            best, best_s = d, s0 + t
    return best, best_s


@njit(cache=True)
def path_distances(path: Array, x: Array, y: Array) -> tuple[Array, Array, Array]:
    """:func:`path_distance` of every point (x[i], y[i]): signed distances (m), path
    parameters (m) and the path's heading there (rad)."""
    n = x.shape[0]
    d = np.empty(n)
    s = np.empty(n)
    h = np.empty(n)
    for i in range(n):
        d[i], s[i] = path_distance(path, x[i], y[i])
        h[i] = path_pose(path, s[i])[2]
    return d, s, h


_loaded = False


def load() -> None:
    """Make every compiled function of this module ready for the types the controller
    passes: numba compiles (the first time on a machine) or loads its cache (in a new
    process) at a function's first call, which must fall at start-up, never in a control
    cycle (the first one of a run in path-following mode). The walking controller calls
    this when it is built; calls after the first return at once."""
    global _loaded
    if _loaded:
        return
    path = np.zeros((1, N_PATH_COLUMNS))
    path[0, P_LEN] = math.inf
    g = np.zeros(N_GUIDANCE_STATES)
    c = machine_constants(MachineParams())
    reset_state(g, 0.0, 0.0)
    guide_heading(g, path, c, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1e-3)
    guide_speed(g, path, c, 0.0, 0.0, 1e-3)
    path_pose(path, 0.0)
    _loaded = True
