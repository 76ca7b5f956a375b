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
N_STATES = 13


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
        self._slip = 1.0
        self._precompute()

    # ------------------------------------------------------------------ parameters
    def _precompute(self) -> None:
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

    # ------------------------------------------------------------------ dynamics
    def _resistances(self, vl: float, vr: float) -> tuple[float, float, float, float]:
        """Track resistance forces (F_res_L, F_res_R, N), turning shift x_0 (m), μ_t."""
        p = self.p
        w = p.weight
        eps = p.smoothing_speed
        spacing = p.icr_spacing
        vx = 0.5 * (vl + vr)
        wz = (vr - vl) / spacing
        # rolling resistance, Wong: R_i = f (W/2) sgn(V_i), sgn smoothed near standstill
        roll_l = p.rolling_coeff * 0.5 * w * math.tanh(vl / eps)
        roll_r = p.rolling_coeff * 0.5 * w * math.tanh(vr / eps)
        # lateral coefficient, Wong: μ_t = μ_max/(0.925 + 0.15 R/B), R = |v_x/ω_z|,
        # written as μ_max|ω_z|/(0.925|ω_z| + 0.15|v_x|/B) so it is finite going straight
        awz = abs(wz)
        mu_t = p.lateral_coeff_max * awz / (0.925 * awz + 0.15 * abs(vx) / p.track_gauge + 1e-9)
        # centrifugal force and turning-centre shift x_0 = F_c L/(2 μ_t W) (≤ L/2)
        f_c = p.mass * vx * wz
        half_l = 0.5 * p.contact_length
        x0 = min(abs(f_c) * p.contact_length / (2.0 * mu_t * w + 1e-9), half_l)
        # steering resistance moment M_r = μ_t (W L/4)(1 − (2 x_0/L)²), against ω_z
        m_r = mu_t * w * p.contact_length / 4.0 * (1.0 - (x0 / half_l) ** 2)
        m_r *= math.tanh(wz * p.track_gauge / (2.0 * eps))
        steer = m_r / p.track_gauge  # (F_R − F_L)·B/2 = M_r  →  ±M_r/B per track
        return roll_l - steer, roll_r + steer, x0, mu_t

    def _flow(self, x: float, pres: float) -> float:
        """Valve flow to the motor, m³/s (nonlinear orifice law, DESIGN §4)."""
        p = self.p
        dp = p.supply_pressure - pres if x >= 0.0 else p.supply_pressure + pres
        if dp >= ORIFICE_LINEAR_DP:
            root = math.sqrt(dp / p.supply_pressure)
        elif dp > 0.0:
            root = dp / math.sqrt(ORIFICE_LINEAR_DP * p.supply_pressure)
        else:
            root = 0.0
        return p.rated_flow * x * root

    def _derivatives(self, s: list[float]) -> list[float]:
        p = self.p
        wv = p.valve_natural_freq
        zv = p.valve_damping
        k = self._k
        ul, ur = self._cmd
        # valve spools (a stuck spool has no dynamics)
        dvxl = wv * wv * (ul - s[XL]) - 2.0 * zv * wv * s[VXL]
        dvxr = wv * wv * (ur - s[XR]) - 2.0 * zv * wv * s[VXR]
        if self.stuck[0] is not None:
            dvxl = 0.0
        if self.stuck[1] is not None:
            dvxr = 0.0
        # continuity (eq. 6) with the relief valves
        pl, pr = s[PL], s[PR]
        wl, wr = s[WL], s[WR]
        hg = p.hydraulic_gain
        dpl = hg * (self._flow(s[XL], pl) - p.motor_displacement * wl - p.leakage * pl
                    - _relief(pl))
        dpr = hg * (self._flow(s[XR], pr) - p.motor_displacement * wr - p.leakage * pr
                    - _relief(pr))
        # motors + chassis through the reducer: M_eff ω̇ = τ − (r/(n η)) F_res − T_ext
        vl, vr = k * wl, k * wr
        fres_l, fres_r, x0, mu_t = self._resistances(vl, vr)
        lpf = self._load_per_force
        tau_l = p.motor_displacement * pl - p.viscous_damping * wl - lpf * fres_l - self._ext[0]
        tau_r = p.motor_displacement * pr - p.viscous_damping * wr - lpf * fres_r - self._ext[1]
        a, b = self._minv
        dwl = a * tau_l + b * tau_r
        dwr = b * tau_l + a * tau_r
        vx, vy, wz = self._ground_motion(vl, vr, fres_l, fres_r, x0)
        c, sn = math.cos(s[PHI]), math.sin(s[PHI])
        return [
            s[VXL], s[VXR], dvxl, dvxr, dpl, dpr, dwl, dwr, wl, wr,
            vx * c - vy * sn, vx * sn + vy * c, wz,
        ]

    def _ground_motion(
        self, vl: float, vr: float, fres_l: float, fres_r: float, x0: float
    ) -> tuple[float, float, float]:
        """Body velocities (v_x, v_y m/s, ω_z rad/s) from the track speeds (eq. 1–3).

        Ground speed of each track with the longitudinal slip V·(1 − k_s·F/(W/2)), then
        the ICR form with y_L,R = ±χB/2 (DESIGN §4 item 3) and the side slip −ω_z·x_0.
        """
        p = self.p
        half_w = 0.5 * p.weight
        slip = p.slip_per_traction * self._slip
        vgl = vl * (1.0 - _clip(slip * fres_l / half_w, 0.3))
        vgr = vr * (1.0 - _clip(slip * fres_r / half_w, 0.3))
        spacing = (1.0 + (p.icr_expansion - 1.0) * self._slip) * p.track_gauge
        wz = (vgr - vgl) / spacing
        return 0.5 * (vgl + vgr), -wz * x0, wz

    # ------------------------------------------------------------------ stepping
    def _hold_inputs(self, u_left: float, u_right: float) -> None:
        p = self.p
        fs = p.command_full_scale_v
        self._cmd = (_clip(u_left / fs, 1.0), _clip(u_right / fs, 1.0))
        step_l, step_r = step_load_torque(self.disturbance, self.t)
        half_w = 0.5 * p.weight
        grade_l = half_w * self.roadway.slope(0, self._k * self.state[TL]) * self._load_per_force
        grade_r = half_w * self.roadway.slope(1, self._k * self.state[TR]) * self._load_per_force
        self._ext = (grade_l + step_l, grade_r + step_r)
        self._slip = slip_factor(self.disturbance, self.t)

    def step(self, u_left: float, u_right: float, dt: float) -> None:
        """Hold the valve commands (V) for ``dt`` s and integrate (RK4 sub-steps)."""
        self._hold_inputs(u_left, u_right)
        n = max(1, round(dt / self.substep_s))
        h = dt / n
        s = self.state
        f = self._derivatives
        for _ in range(n):
            k1 = f(s)
            k2 = f([si + 0.5 * h * ki for si, ki in zip(s, k1, strict=True)])
            k3 = f([si + 0.5 * h * ki for si, ki in zip(s, k2, strict=True)])
            k4 = f([si + h * ki for si, ki in zip(s, k3, strict=True)])
            s = [
                si + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
                for si, a, b, c, d in zip(s, k1, k2, k3, k4, strict=True)
            ]
            # spool end stops
            for i, vi in ((XL, VXL), (XR, VXR)):
                if s[i] > 1.0 or s[i] < -1.0:
                    s[i] = _clip(s[i], 1.0)
                    s[vi] = 0.0
            for side, i in ((0, XL), (1, XR)):
                stuck = self.stuck[side]
                if stuck is not None:
                    s[i] = stuck
                    s[i + 2] = 0.0
        self.state = s
        self.t += dt

    # ------------------------------------------------------------------ observation
    def truth(self) -> Truth:
        """The true state of the vehicle now."""
        s = self.state
        p = self.p
        k = self._k
        vl, vr = k * s[WL], k * s[WR]
        fres_l, fres_r, x0, _ = self._resistances(vl, vr)
        vx, _, wz = self._ground_motion(vl, vr, fres_l, fres_r, x0)
        road = self.roadway
        sl, sr = k * s[TL], k * s[TR]
        half_l = 0.5 * p.contact_length
        pitch = 0.5 * (
            (road.height(0, sl + half_l) - road.height(0, sl - half_l))
            + (road.height(1, sr + half_l) - road.height(1, sr - half_l))
        ) / p.contact_length
        roll = (road.height(1, sr) - road.height(0, sl)) / p.track_gauge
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
            track_speed_left_mps=vl,
            track_speed_right_mps=vr,
            pitch_rad=math.atan(pitch),
            roll_rad=math.atan(roll),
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
