"""The simulated vehicle: valves, hydraulic motors, reducers, tracks, chassis (pure).

Per side i ∈ {L, R} the states are the spool position x_i (normalised, ±1 = full
stroke), its rate, the load pressure p_i (Pa), the motor speed ω_i (rad/s) and angle
θ_i (rad); the chassis carries its pose X, Y (m), φ (rad) in the roadway frame.
Signs (DESIGN §4): body x forward, y left, φ counter-clockwise; a left turn has ω_z > 0.

Equations (paper numbers, with DESIGN §4's corrections noted where they apply):

- valve, second order: ẍ = ω_v²(u − x) − 2ζ_v ω_v ẋ, stroke limited to ±1 (eq. 7 with
  the spool dynamics the paper leaves out);
- orifice flow, nonlinear: q = K_u·x·sqrt((P_s − sgn(x)·p)/P_s). K_c of eq. 6 is the
  slope of this law and is *not* added again as a leak (DESIGN §4);
- continuity, eq. 6: ṗ = (4β_e/V_t)(q − D_m ω − C_m p − q_relief), with the safety
  relief valve of the paper's Fig. 2 opening above ``RELIEF_PRESSURE``;
- motor, eq. 6: J_m ω̇ = D_m p − B_m ω − T_m, with G_m = 0 (a travel motor turns without
  bound, so the spring term of Table 1 would grow without limit);
- reducer and sprocket, eq. 13–14: V_i = r·ω_i/n_m; the track force F_i loads the motor
  as T_m = F_i·r/(n_m·η);
- chassis dynamics, eq. 4–5, with the motion constrained by the tracks: the track forces
  accelerate the mass M and the yaw inertia I_z and overcome the rolling resistance
  R_i = f·(W/2)·sgn(V_i), the steering resistance moment
  M_r = μ_t·(W·L/4)·(1 − (2x_0/L)²) with μ_t = μ_max/(0.925 + 0.15·R_turn/B) (Wong), and
  the roadway grade (W/2)·dh/ds under each track (``roadway``). The vehicle's inertia so
  reaches the motors through the reducer (DESIGN §4 item 4) as a 2×2 mass matrix;
- kinematics, eq. 1–3, in the world-frame form (DESIGN §4 item 3, the paper's rotation
  matrix is transposed): Ẋ = v_x cos φ − v_y sin φ, Ẏ = v_x sin φ + v_y cos φ, φ̇ = ω_z,
  with the track instantaneous centres y_L = +χB/2, y_R = −χB/2 (Martínez et al. 2005):
  v_x = (V_R y_L − V_L y_R)/(y_L − y_R), ω_z = (V_R − V_L)/(y_L − y_R),
  v_y = −ω_z·x_0, the turning centre shifted by x_0 = F_c L/(2 μ_t W) under the
  centrifugal force F_c = M v_x ω_z. Track speeds on the ground carry the longitudinal
  slip V_i·(1 − k_s·F_i/(W/2)).

Integration: classic RK4 at a fixed sub-step (default 0.5 ms, two per 1 ms control
period; the stiffest terms — the smoothed resistances at standstill, ≈ 700 1/s — give
λ·h ≤ 0.35, well inside RK4's stability bound of 2.8, and the state after 3 s of a
varying command differs from a 62.5 µs reference run by < 1e-6 relative), the
valve command held constant over a control period (zero-order hold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import cos, sin, sqrt, tanh
from typing import NamedTuple

from vehicle_sim.params import PlantParams
from vehicle_sim.roadway import Roadway, slip_factor, step_load_torque
from wecs_service.scenario import DisturbanceSpec

#: Cracking pressure of the safety relief valves (paper Fig. 2, item 10), Pa.
RELIEF_PRESSURE = 25e6
#: Relief valve flow per pressure above cracking, m³/(s·Pa).
RELIEF_GAIN = 2e-10
#: Below this pressure drop across the metering land the orifice law is linearised
#: (keeps dq/dp finite), Pa.
ORIFICE_LINEAR_DP = 0.2e6

# indices into the state vector
XL, XR, VXL, VXR, PL, PR, WL, WR, TL, TR, X, Y, PHI = range(13)
N_STATES = 13  # Plant.step writes RK4 out over these 13


class Pose(NamedTuple):
    """Where the chassis is and how it moves at one instant (the light part of Truth)."""

    t: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    yaw_rate_radps: float
    omega_left: float
    omega_right: float


@dataclass(frozen=True)
class Truth:
    """What the vehicle really does at one instant (for metrics and telemetry)."""

    t: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    yaw_rate_radps: float
    omega_left: float
    omega_right: float
    theta_left: float
    theta_right: float
    pressure_left_pa: float
    pressure_right_pa: float
    spool_left: float
    spool_right: float
    track_speed_left_mps: float
    track_speed_right_mps: float
    pitch_rad: float
    roll_rad: float
    #: external load torque at each motor shaft beyond the nominal model, N·m
    load_torque_left: float
    load_torque_right: float


class Plant:
    """The whole vehicle as one ODE system with explicit state.

    ``step(u_left, u_right, dt)`` holds the valve commands (V, ±10 V full stroke) for
    ``dt`` seconds and integrates. No I/O, no clock: time is ``self.t``.
    """

    def __init__(
        self,
        params: PlantParams,
        disturbance: DisturbanceSpec | None = None,
        seed: int = 0,
        substep_s: float = 5e-4,
    ) -> None:
        self.p = params
        self.disturbance = disturbance if disturbance is not None else DisturbanceSpec(0.0)
        self.roadway = Roadway(self.disturbance.roughness, seed)
        self.substep_s = substep_s
        self.t = 0.0
        self.state = [0.0] * N_STATES
        self.stuck: list[float | None] = [None, None]  # stuck spool positions (fault)
        self._cmd = (0.0, 0.0)
        self._ext = (0.0, 0.0)  # external torques (grade + step load) held per period
        self._precompute()
        self._set_slip(1.0)

    # ------------------------------------------------------------------ parameters
    def _precompute(self) -> None:
        """Constants of the equations, computed once from the parameters.

        Each is a sub-expression made of parameters only, written as the equations below
        used to compute it on every call, so the arithmetic (and every rounding) is the same.
        """
        p = self.p
        k = p.track_per_motor
        eta = p.reducer_efficiency
        spacing = p.icr_spacing
        a_d = p.mass / 4.0 + p.yaw_inertia / (spacing * p.track_gauge)
        a_o = p.mass / 4.0 - p.yaw_inertia / (spacing * p.track_gauge)
        m11 = p.motor_inertia + k * k / eta * a_d
        m12 = k * k / eta * a_o
        det = m11 * m11 - m12 * m12
        self._minv = (m11 / det, -m12 / det)  # symmetric inverse: [[a, b], [b, a]]
        self._k = k
        self._load_per_force = k / eta
        w = p.weight
        # valve: ω_v² and 2ζ_v ω_v
        self._wv2 = p.valve_natural_freq * p.valve_natural_freq
        self._valve_damp = 2.0 * p.valve_damping * p.valve_natural_freq
        # orifice and continuity
        self._supply = p.supply_pressure
        self._rated_flow = p.rated_flow
        self._linear_root = math.sqrt(ORIFICE_LINEAR_DP * p.supply_pressure)
        self._hg = p.hydraulic_gain
        self._dm = p.motor_displacement
        self._leak = p.leakage
        self._bm = p.viscous_damping
        # resistances
        self._weight = w
        self._half_w = 0.5 * w
        self._roll = p.rolling_coeff * 0.5 * w  # f·(W/2)
        self._eps = p.smoothing_speed
        self._two_eps = 2.0 * p.smoothing_speed
        self._icr_spacing = spacing
        self._gauge = p.track_gauge
        self._mu_max = p.lateral_coeff_max
        self._mass = p.mass
        self._length = p.contact_length
        self._half_l = 0.5 * p.contact_length

    def _set_slip(self, factor: float) -> None:
        """Hold the slip factor of the period and the slip constants that follow from it."""
        p = self.p
        self._slip = factor
        self._slip_gain = p.slip_per_traction * factor  # k_s
        self._ground_spacing = (1.0 + (p.icr_expansion - 1.0) * factor) * p.track_gauge  # χB

    # ------------------------------------------------------------------ dynamics
    def _track_motion(self, vl: float, vr: float) -> tuple[float, float, float, float, float]:
        """Resistances and body motion at track speeds V_L, V_R (m/s).

        Returns the track resistance forces F_res_L, F_res_R (N) and the body velocities
        v_x, v_y (m/s), ω_z (rad/s). Resistances (Wong): rolling, steering with the
        turning-centre shift x_0; then the ground speed of each track with the
        longitudinal slip V·(1 − k_s·F/(W/2)), the ICR form with y_L,R = ±χB/2
        (DESIGN §4 item 3) and the side slip −ω_z·x_0 (eq. 1–3).
        """
        eps = self._eps
        w = self._weight
        vx = 0.5 * (vl + vr)
        wz = (vr - vl) / self._icr_spacing
        # rolling resistance, Wong: R_i = f (W/2) sgn(V_i), sgn smoothed near standstill
        roll_l = self._roll * tanh(vl / eps)
        roll_r = self._roll * tanh(vr / eps)
        # lateral coefficient, Wong: μ_t = μ_max/(0.925 + 0.15 R/B), R = |v_x/ω_z|,
        # written as μ_max|ω_z|/(0.925|ω_z| + 0.15|v_x|/B) so it is finite going straight
        awz = abs(wz)
        mu_t = self._mu_max * awz / (0.925 * awz + 0.15 * abs(vx) / self._gauge + 1e-9)
        # centrifugal force and turning-centre shift x_0 = F_c L/(2 μ_t W) (≤ L/2)
        f_c = self._mass * vx * wz
        half_l = self._half_l
        x0 = abs(f_c) * self._length / (2.0 * mu_t * w + 1e-9)
        x0 = half_l if half_l < x0 else x0  # min(x0, L/2)
        # steering resistance moment M_r = μ_t (W L/4)(1 − (2 x_0/L)²), against ω_z
        m_r = mu_t * w * self._length / 4.0 * (1.0 - (x0 / half_l) ** 2)
        m_r *= tanh(wz * self._gauge / self._two_eps)
        steer = m_r / self._gauge  # (F_R − F_L)·B/2 = M_r  →  ±M_r/B per track
        fres_l = roll_l - steer
        fres_r = roll_r + steer
        # ground speeds with the longitudinal slip k_s·F/(W/2), bounded to ±0.3
        half_w = self._half_w
        slip = self._slip_gain
        slip_l = slip * fres_l / half_w
        slip_r = slip * fres_r / half_w
        slip_l = 0.3 if slip_l > 0.3 else (-0.3 if slip_l < -0.3 else slip_l)
        slip_r = 0.3 if slip_r > 0.3 else (-0.3 if slip_r < -0.3 else slip_r)
        vgl = vl * (1.0 - slip_l)
        vgr = vr * (1.0 - slip_r)
        wz_g = (vgr - vgl) / self._ground_spacing
        return fres_l, fres_r, 0.5 * (vgl + vgr), -wz_g * x0, wz_g

    def _flow(self, x: float, pres: float) -> float:
        """Valve flow to the motor, m³/s (nonlinear orifice law, DESIGN §4)."""
        return _orifice_flow(x, pres, self._supply, self._rated_flow, self._linear_root)

    def _rhs(self, xl: float, xr: float, vxl: float, vxr: float, pl: float, pr: float,
             wl: float, wr: float, phi: float) -> tuple[float, ...]:
        """ds/dt (13 values, state order) from the states the dynamics depend on.

        The motor angles θ and the position X, Y feed back into nothing, so they are not
        arguments; the inputs are those held by :meth:`hold_inputs`.
        """
        ul, ur = self._cmd
        # valve spools (a stuck spool has no dynamics)
        wv2, damp = self._wv2, self._valve_damp
        dvxl = wv2 * (ul - xl) - damp * vxl
        dvxr = wv2 * (ur - xr) - damp * vxr
        stuck = self.stuck
        if stuck[0] is not None:
            dvxl = 0.0
        if stuck[1] is not None:
            dvxr = 0.0
        # continuity (eq. 6) with the relief valves
        hg, dm, leak = self._hg, self._dm, self._leak
        ps, rated, lin = self._supply, self._rated_flow, self._linear_root
        relief_l = _relief(pl) if pl > RELIEF_PRESSURE or pl < -RELIEF_PRESSURE else 0.0
        relief_r = _relief(pr) if pr > RELIEF_PRESSURE or pr < -RELIEF_PRESSURE else 0.0
        dpl = hg * (_orifice_flow(xl, pl, ps, rated, lin) - dm * wl - leak * pl - relief_l)
        dpr = hg * (_orifice_flow(xr, pr, ps, rated, lin) - dm * wr - leak * pr - relief_r)
        # motors + chassis through the reducer: M_eff ω̇ = τ − (r/(n η)) F_res − T_ext
        k = self._k
        vl, vr = k * wl, k * wr
        fres_l, fres_r, vx, vy, wz = self._track_motion(vl, vr)
        lpf, bm = self._load_per_force, self._bm
        ext_l, ext_r = self._ext
        tau_l = dm * pl - bm * wl - lpf * fres_l - ext_l
        tau_r = dm * pr - bm * wr - lpf * fres_r - ext_r
        a, b = self._minv
        c, sn = cos(phi), sin(phi)
        return (
            vxl, vxr, dvxl, dvxr, dpl, dpr, a * tau_l + b * tau_r, b * tau_l + a * tau_r,
            wl, wr, vx * c - vy * sn, vx * sn + vy * c, wz,
        )

    def derivatives(self, s: list[float]) -> list[float]:
        """Right-hand side ds/dt at state ``s`` with the inputs held (:meth:`hold_inputs`).

        Exposed so that another integrator can run the same equations (``wecs-bench``).
        """
        return list(self._rhs(s[XL], s[XR], s[VXL], s[VXR], s[PL], s[PR], s[WL], s[WR],
                              s[PHI]))

    # ------------------------------------------------------------------ stepping
    def hold_inputs(self, u_left: float, u_right: float) -> None:
        """Hold the valve commands (V) and the period's external loads and slip at ``t``.

        The commands are taken as Python floats: a numpy scalar would make every
        operation of the period ≈ 2.5× slower (the values are the same).
        """
        fs = self.p.command_full_scale_v
        self._cmd = (_clip(float(u_left) / fs, 1.0), _clip(float(u_right) / fs, 1.0))
        step_l, step_r = step_load_torque(self.disturbance, self.t)
        half_w = self._half_w
        grade_l = half_w * self.roadway.slope(0, self._k * self.state[TL]) * self._load_per_force
        grade_r = half_w * self.roadway.slope(1, self._k * self.state[TR]) * self._load_per_force
        self._ext = (grade_l + step_l, grade_r + step_r)
        slip = slip_factor(self.disturbance, self.t)
        if slip != self._slip:
            self._set_slip(slip)

    def step(self, u_left: float, u_right: float, dt: float) -> None:
        """Hold the valve commands (V) for ``dt`` s and integrate (RK4 sub-steps).

        Classic RK4, s ← s + h/6·(k1 + 2·k2 + 2·k3 + k4), written out over the states in
        plain floats (the stage states of θ and X, Y are never needed: nothing depends
        on them, so only their slopes enter the final sum).
        """
        self.hold_inputs(u_left, u_right)
        n = max(1, round(dt / self.substep_s))
        h = dt / n
        hh = 0.5 * h
        h6 = h / 6.0
        xl, xr, vxl, vxr, pl, pr, wl, wr, tl, tr, x, y, phi = self.state
        f = self._rhs
        stuck_l, stuck_r = self.stuck
        for _ in range(n):
            k1 = f(xl, xr, vxl, vxr, pl, pr, wl, wr, phi)
            k2 = f(xl + hh * k1[0], xr + hh * k1[1], vxl + hh * k1[2], vxr + hh * k1[3],
                   pl + hh * k1[4], pr + hh * k1[5], wl + hh * k1[6], wr + hh * k1[7],
                   phi + hh * k1[12])
            k3 = f(xl + hh * k2[0], xr + hh * k2[1], vxl + hh * k2[2], vxr + hh * k2[3],
                   pl + hh * k2[4], pr + hh * k2[5], wl + hh * k2[6], wr + hh * k2[7],
                   phi + hh * k2[12])
            k4 = f(xl + h * k3[0], xr + h * k3[1], vxl + h * k3[2], vxr + h * k3[3],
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
                xl = _clip(xl, 1.0)
                vxl = 0.0
            if xr > 1.0 or xr < -1.0:
                xr = _clip(xr, 1.0)
                vxr = 0.0
            if stuck_l is not None:
                xl = stuck_l
                vxl = 0.0
            if stuck_r is not None:
                xr = stuck_r
                vxr = 0.0
        self.state = [xl, xr, vxl, vxr, pl, pr, wl, wr, tl, tr, x, y, phi]
        self.t += dt

    # ------------------------------------------------------------------ observation
    def body_velocity(self) -> tuple[float, float]:
        """Forward speed v_x (m/s) and yaw rate ω_z (rad/s) of the chassis now."""
        s = self.state
        k = self._k
        _, _, vx, _, wz = self._track_motion(k * s[WL], k * s[WR])
        return vx, wz

    def tilt(self) -> tuple[float, float]:
        """Pitch and roll of the chassis now (rad), from the floor under the tracks."""
        s = self.state
        k = self._k
        road = self.roadway
        sl, sr = k * s[TL], k * s[TR]
        half_l = self._half_l
        pitch = 0.5 * (
            (road.height(0, sl + half_l) - road.height(0, sl - half_l))
            + (road.height(1, sr + half_l) - road.height(1, sr - half_l))
        ) / self._length
        roll = (road.height(1, sr) - road.height(0, sl)) / self._gauge
        return math.atan(pitch), math.atan(roll)

    def pose(self) -> Pose:
        """Where the chassis is and how fast it moves now (cheaper than :meth:`truth`)."""
        s = self.state
        vx, wz = self.body_velocity()
        return Pose(self.t, s[X], s[Y], s[PHI], vx, wz, s[WL], s[WR])

    def truth(self) -> Truth:
        """The true state of the vehicle now."""
        s = self.state
        k = self._k
        vx, wz = self.body_velocity()
        pitch, roll = self.tilt()
        return Truth(
            t=self.t,
            x_m=s[X],
            y_m=s[Y],
            heading_rad=s[PHI],
            speed_mps=vx,
            yaw_rate_radps=wz,
            omega_left=s[WL],
            omega_right=s[WR],
            theta_left=s[TL],
            theta_right=s[TR],
            pressure_left_pa=s[PL],
            pressure_right_pa=s[PR],
            spool_left=s[XL],
            spool_right=s[XR],
            track_speed_left_mps=k * s[WL],
            track_speed_right_mps=k * s[WR],
            pitch_rad=pitch,
            roll_rad=roll,
            load_torque_left=self._ext[0],
            load_torque_right=self._ext[1],
        )


def _clip(v: float, lim: float) -> float:
    return lim if v > lim else (-lim if v < -lim else v)


def _relief(pres: float) -> float:
    """Flow through the relief valve (both directions), m³/s."""
    excess = abs(pres) - RELIEF_PRESSURE
    if excess <= 0.0:
        return 0.0
    return math.copysign(RELIEF_GAIN * excess, pres)


def _orifice_flow(x: float, pres: float, ps: float, rated_flow: float,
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
