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
  R_i = f_i·N_i·sgn(V_i) (f·W/2 on a level, even floor; the cross slope and the
  resistance asymmetry of docs/model.md change N_i and f_i), the steering resistance moment
  M_r = μ_t·(W·L/4)·(1 − (2x_0/L)²) with μ_t = μ_max/(0.925 + 0.15·R_turn/B) (Wong), and
  the roadway grade (W/2)·dh/ds under each track (``roadway``). The vehicle's inertia so
  reaches the motors through the reducer (DESIGN §4 item 4) as a 2×2 mass matrix;
- kinematics, eq. 1–3, in the world-frame form (DESIGN §4 item 3, the paper's rotation
  matrix is transposed): Ẋ = v_x cos φ − v_y sin φ, Ẏ = v_x sin φ + v_y cos φ, φ̇ = ω_z,
  with the track instantaneous centres y_L = +χB/2, y_R = −χB/2 (Martínez et al. 2005):
  v_x = (V_R y_L − V_L y_R)/(y_L − y_R), ω_z = (V_R − V_L)/(y_L − y_R),
  v_y = −ω_z·x_0, the turning centre shifted by x_0 = F_c L/(2 μ_t W) under the
  centrifugal force F_c = M v_x ω_z. Track speeds on the ground carry the longitudinal
  slip V_i·(1 − k_s·F_i/N_i); a cross slope θ adds the lateral creep −k_s tan θ·|v_x|
  (``plant_kernel.ground_motion``, docs/model.md "Cross slope").

Integration: classic RK4 at a fixed sub-step (default 0.5 ms, two per 1 ms control
period; the stiffest terms — the smoothed resistances at standstill, ≈ 700 1/s — give
λ·h ≤ 0.35, well inside RK4's stability bound of 2.8, and the state after 3 s of a
varying command differs from a 62.5 µs reference run by < 1e-6 relative), the
valve command held constant over a control period (zero-order hold).

The equations and the RK4 loop are compiled (numba, IEEE-exact: no fastmath) in
:mod:`vehicle_sim.plant_kernel`; :class:`Plant` holds the state and the inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vehicle_sim import plant_kernel as kernel
from vehicle_sim.params import PlantParams
from vehicle_sim.plant_kernel import ORIFICE_LINEAR_DP as ORIFICE_LINEAR_DP
from vehicle_sim.plant_kernel import RELIEF_GAIN as RELIEF_GAIN
from vehicle_sim.plant_kernel import RELIEF_PRESSURE as RELIEF_PRESSURE
from vehicle_sim.roadway import Roadway, slip_factor, step_load_torque
from wecs_service.machine import track_normal_loads, track_rolling_resistances
from wecs_service.scenario import DisturbanceSpec

# indices into the state vector
XL, XR, VXL, VXR, PL, PR, WL, WR, TL, TR, X, Y, PHI = range(13)
N_STATES = kernel.N_STATES  # Plant.step writes RK4 out over these 13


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
        self._dt, self._sub, self._n, self._h = 0.0, 0.0, 1, 0.0  # set by step for its dt
        self._precompute()
        self._set_slip(1.0)
        kernel.load()  # the compiled equations, ready before the first step

    # ------------------------------------------------------------------ parameters
    def place(self, x_m: float, y_m: float, heading_rad: float) -> None:
        """Put the machine at pose (x m, y m, heading rad) in the roadway frame (before
        the first step: the pose feeds back into nothing but the heading sensor)."""
        self.state[X], self.state[Y], self.state[PHI] = x_m, y_m, heading_rad

    def _precompute(self) -> None:
        """Constants of the equations, computed once from the parameters.

        Each is a sub-expression made of parameters only, written as the equations used
        to compute it on every call, so the arithmetic (and every rounding) is the same.
        They go into ``self._c`` (float64, indexed by ``plant_kernel``'s names) for the
        compiled equations; those the Python side needs are kept as floats too.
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
        w = p.weight
        self._k = k
        self._load_per_force = k / eta
        self._half_w = 0.5 * w
        self._length = p.contact_length
        self._half_l = 0.5 * p.contact_length
        self._gauge = p.track_gauge
        c = np.zeros(kernel.N_CONSTANTS)
        c[kernel.MINV_A] = m11 / det  # symmetric inverse: [[a, b], [b, a]]
        c[kernel.MINV_B] = -m12 / det
        c[kernel.K] = k
        c[kernel.LOAD_PER_FORCE] = self._load_per_force
        # valve: ω_v² and 2ζ_v ω_v
        c[kernel.WV2] = p.valve_natural_freq * p.valve_natural_freq
        c[kernel.VALVE_DAMP] = 2.0 * p.valve_damping * p.valve_natural_freq
        # orifice and continuity
        c[kernel.SUPPLY] = p.supply_pressure
        c[kernel.RATED_FLOW] = p.rated_flow
        c[kernel.LINEAR_ROOT] = math.sqrt(ORIFICE_LINEAR_DP * p.supply_pressure)
        c[kernel.HG] = p.hydraulic_gain
        c[kernel.DM] = p.motor_displacement
        c[kernel.LEAK] = p.leakage
        c[kernel.BM] = p.viscous_damping
        # resistances
        c[kernel.HALF_W] = self._half_w
        # the floor (docs/model.md "Cross slope"): normal loads N_L,R (load transfer),
        # rolling resistances f_L,R·N_L,R; f·(W/2) and W/2 each on a level, even floor
        dist = self.disturbance
        theta = dist.cross_slope_rad
        n_l, n_r = track_normal_loads(p, theta)
        c[kernel.ROLL_L], c[kernel.ROLL_R] = track_rolling_resistances(
            p, theta, dist.resistance_asymmetry)
        c[kernel.LOAD_L], c[kernel.LOAD_R] = n_l, n_r
        c[kernel.WEIGHT] = n_l + n_r  # W cos θ, the steering resistance's load (= W level)
        c[kernel.TAN_CROSS] = math.tan(theta)
        self._tan_cross = c[kernel.TAN_CROSS]
        c[kernel.EPS] = p.smoothing_speed
        c[kernel.TWO_EPS] = 2.0 * p.smoothing_speed
        c[kernel.ICR_SPACING] = spacing
        c[kernel.GAUGE] = p.track_gauge
        c[kernel.MU_MAX] = p.lateral_coeff_max
        c[kernel.MASS] = p.mass
        c[kernel.LENGTH] = p.contact_length
        c[kernel.HALF_L] = self._half_l
        self._c = c

    def _set_slip(self, factor: float) -> None:
        """Hold the slip factor of the period and the slip constants that follow from it."""
        p = self.p
        self._slip = factor
        self._c[kernel.SLIP_GAIN] = p.slip_per_traction * factor  # k_s
        self._c[kernel.CREEP] = self._c[kernel.SLIP_GAIN] * self._c[kernel.TAN_CROSS]
        # χB of the ground speeds
        self._c[kernel.GROUND_SPACING] = (1.0 + (p.icr_expansion - 1.0) * factor) * p.track_gauge

    # ------------------------------------------------------------------ dynamics
    def _track_motion(self, vl: float, vr: float) -> tuple[float, float, float, float, float]:
        """Resistances F_res_L, F_res_R (N) and body velocities v_x, v_y (m/s), ω_z
        (rad/s) at track speeds V_L, V_R (m/s): :func:`plant_kernel.track_motion`."""
        return kernel.track_motion(self._c, vl, vr)

    def _flow(self, x: float, pres: float) -> float:
        """Valve flow to the motor, m³/s (nonlinear orifice law, DESIGN §4)."""
        c = self._c
        return kernel.orifice_flow(
            x, pres, c[kernel.SUPPLY], c[kernel.RATED_FLOW], c[kernel.LINEAR_ROOT])

    def derivatives(self, s: list[float]) -> list[float]:
        """Right-hand side ds/dt at state ``s`` with the inputs held (:meth:`hold_inputs`).

        Exposed so that another integrator can run the same equations (``wecs-bench``);
        :meth:`derivatives_array` is the same for arrays.
        """
        ul, ur = self._cmd
        ext_l, ext_r = self._ext
        stuck_l, stuck_r = self.stuck
        return list(kernel.rhs(self._c, ul, ur, ext_l, ext_r, stuck_l is not None,
                               stuck_r is not None, s[XL], s[XR], s[VXL], s[VXR], s[PL],
                               s[PR], s[WL], s[WR], s[PHI]))

    def derivatives_array(self, s: np.ndarray) -> np.ndarray:
        """:meth:`derivatives` for a float64 array ``s`` (13 values), as a new array: one
        compiled call, for ODE solvers that work on arrays (``scipy.integrate``)."""
        ul, ur = self._cmd
        ext_l, ext_r = self._ext
        stuck_l, stuck_r = self.stuck
        return kernel.rhs_array(
            self._c, ul, ur, ext_l, ext_r, stuck_l is not None, stuck_r is not None, s)

    # ------------------------------------------------------------------ stepping
    def hold_inputs(self, u_left: float, u_right: float) -> None:
        """Hold the valve commands (V) and the period's external loads and slip at ``t``.

        The commands are taken as Python floats: a numpy scalar would make every
        operation of the period ≈ 2.5× slower (the values are the same).
        """
        fs = self.p.command_full_scale_v
        self._cmd = (_clip(float(u_left) / fs, 1.0), _clip(float(u_right) / fs, 1.0))
        t, dist = self.t, self.disturbance
        step_l, step_r = step_load_torque(dist, t)
        state, road, k = self.state, self.roadway, self._k
        half_w, lpf = self._half_w, self._load_per_force
        grade_l = half_w * road.slope(0, k * state[TL]) * lpf
        grade_r = half_w * road.slope(1, k * state[TR]) * lpf
        self._ext = (grade_l + step_l, grade_r + step_r)
        slip = slip_factor(dist, t)
        if slip != self._slip:
            self._set_slip(slip)

    def step(self, u_left: float, u_right: float, dt: float) -> None:
        """Hold the valve commands (V) for ``dt`` s and integrate (RK4 sub-steps).

        Classic RK4 at ``substep_s`` (:func:`plant_kernel.rk4_period`, one compiled call
        per period), with the spool end stops and stuck spools (``self.stuck``).
        """
        self.hold_inputs(u_left, u_right)
        if dt != self._dt or self.substep_s != self._sub:  # sub-steps of this period length
            n = max(1, round(dt / self.substep_s))
            self._dt, self._sub, self._n, self._h = dt, self.substep_s, n, dt / n
        ul, ur = self._cmd
        ext_l, ext_r = self._ext
        stuck_l, stuck_r = self.stuck
        self.state = list(kernel.rk4_period(
            self._c, ul, ur, ext_l, ext_r,
            stuck_l is not None, 0.0 if stuck_l is None else float(stuck_l),
            stuck_r is not None, 0.0 if stuck_r is None else float(stuck_r),
            self._n, self._h, *self.state))
        self.t += dt

    # ------------------------------------------------------------------ observation
    def body_velocity(self) -> tuple[float, float]:
        """Forward speed v_x (m/s) and yaw rate ω_z (rad/s) of the chassis now."""
        s = self.state
        k = self._k
        _, _, vx, _, wz = kernel.track_motion(self._c, k * s[WL], k * s[WR])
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
        # the cross slope θ (+ = left side higher) rolls the chassis the other way
        roll = (road.height(1, sr) - road.height(0, sl)) / self._gauge - self._tan_cross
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
    """v bounded to ±lim (Python floats; :func:`plant_kernel.clip` in the compiled code)."""
    return lim if v > lim else (-lim if v < -lim else v)
