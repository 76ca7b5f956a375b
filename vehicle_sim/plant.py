"""The simulated vehicle: valves, hydraulic motors, reducers, tracks, chassis (pure).

Per side i ∈ {L, R} the states are the spool position x_i (normalised, ±1 = full
stroke), its rate, the load pressure p_i (Pa), the motor speed ω_i (rad/s) and angle
θ_i (rad); the chassis carries its pose X, Y (m), φ (rad) in the roadway frame.
Signs (docs/model.md, Conventions): body x forward, y left, φ counter-clockwise; a left
turn has ω_z > 0.

Equations (paper numbers, with the corrections of docs/model.md's "paper's slips"
noted where they apply):

- valve, second order: ẍ = ω_v²(u − x) − 2ζ_v ω_v ẋ, stroke limited to ±1 (eq. 7 with
  the spool dynamics the paper leaves out);
- orifice flow, nonlinear: q = K_u·x·sqrt((P_s − sgn(x)·p)/P_s). K_c of eq. 6 is the
  slope of this law and is *not* added again as a leak (docs/model.md, slip 2);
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
  reaches the motors through the reducer (docs/model.md, slip 4) as a 2×2 mass matrix;
- kinematics, eq. 1–3, in the world-frame form (docs/model.md, slip 3: the paper's rotation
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

The equations, the RK4 period and the roadway lookup are written once, compiled (numba,
no fastmath) over columns, in :mod:`vehicle_sim.plant_kernel`; :class:`Plant` is its
N = 1 wrapper (one robot's state as Python floats, one compiled call per period), and
the batch (``wecs_experiments.batch_plant``) runs the same kernel over N columns.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numba
import numpy as np

from vehicle_sim import plant_kernel as kernel
from vehicle_sim.params import PlantParams
from vehicle_sim.plant_kernel import ORIFICE_LINEAR_DP as ORIFICE_LINEAR_DP
from vehicle_sim.plant_kernel import RELIEF_GAIN as RELIEF_GAIN
from vehicle_sim.plant_kernel import RELIEF_PRESSURE as RELIEF_PRESSURE
from vehicle_sim.roadway import Roadway, slip_factor, step_load_torque
from wecs_service.scenario import DisturbanceSpec

# indices into the state vector
XL, XR, VXL, VXR, PL, PR, WL, WR, TL, TR, X, Y, PHI = range(13)
N_STATES = 13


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
    """The whole vehicle as one ODE system with explicit state: column 0 of the plant
    kernel (:mod:`vehicle_sim.plant_kernel`), its state held as Python floats.

    ``step(u_left, u_right, dt)`` holds the valve commands (V, ±10 V full stroke) for
    ``dt`` seconds and integrates. No I/O, no clock: time is ``self.t``. ``stuck[i]``: the
    position a spool is stuck at (the fault), or None.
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
        self.stuck: list[float | None] = [None, None]  # stuck spool positions (fault)
        #: the constants (1, N_CONSTANTS) of this robot on the scenario's floor
        self._c = kernel.constants(params, self.disturbance).reshape(1, kernel.N_CONSTANTS)
        self._k = float(self._c[0, kernel.K])
        self._cmd = (0.0, 0.0)  # normalised commands held by hold_inputs
        self._ext = (0.0, 0.0)  # external torques (grade + step load) held per period
        self._slip = 1.0  # slip factor of the period
        self._dt, self._sub, self._n, self._h = 0.0, 0.0, 1, 0.0  # set by step for its dt
        self._periods = 0
        kernel.load()  # the compiled equations, ready before the first step
        args = (self._c, self.roadway.slopes, 0.0, 0.0, 0.0, 0.0, 1.0, math.nan, math.nan,
                False, 0.0, 0.0, 0.0, 0.0, 0.0, False, 1.0, 0.0, 1, 5e-4, *(0.0,) * N_STATES)
        self._period = _compiled(kernel.plant_period, *args)
        self._motion = _compiled(kernel.motion, self._c, 1.0, 0.0, 0.0)
        self.state = [0.0] * N_STATES

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> list[float]:
        """The state vector (13 Python floats, indexed by ``XL`` … ``PHI``)."""
        return self._state

    @state.setter
    def state(self, value: list[float]) -> None:
        """Set the whole state (the body motion and cos φ, sin φ follow it)."""
        self._state = value
        self._trig = (math.cos(value[PHI]), math.sin(value[PHI]))
        self._motion_at: tuple[float, float, float, float, float] | None = None

    def place(self, x_m: float, y_m: float, heading_rad: float) -> None:
        """Put the machine at pose (x m, y m, heading rad) in the roadway frame (before
        the first step: the pose feeds back into nothing but the heading sensor)."""
        self._state[X], self._state[Y], self._state[PHI] = x_m, y_m, heading_rad
        self._trig = (math.cos(heading_rad), math.sin(heading_rad))

    # ------------------------------------------------------------------ dynamics
    def _track_motion(self, vl: float, vr: float) -> tuple[float, float, float, float, float]:
        """Resistances F_res_L, F_res_R (N) and body velocities v_x, v_y (m/s), ω_z
        (rad/s) at track speeds V_L, V_R (m/s): :func:`plant_kernel.track_motion`."""
        out: tuple[float, float, float, float, float] = self._motion(self._c, self._slip, vl, vr)
        return out

    def derivatives(self, s: list[float]) -> list[float]:
        """Right-hand side ds/dt at state ``s`` with the inputs held (:meth:`hold_inputs`).

        Exposed so that another integrator can run the same equations (``wecs-bench``);
        :meth:`derivatives_array` is the same for arrays.
        """
        out: list[float] = self.derivatives_array(np.asarray(s, dtype=float)).tolist()
        return out

    def derivatives_array(self, s: np.ndarray) -> np.ndarray:
        """:meth:`derivatives` for a float64 array ``s`` (13 values), as a new array: one
        compiled call (:func:`plant_kernel.rhs_array`), for ODE solvers that work on
        arrays (``scipy.integrate``)."""
        ul, ur = self._cmd
        ext_l, ext_r = self._ext
        stuck_l, stuck_r = self.stuck
        return kernel.rhs_array(self._c, ul, ur, ext_l, ext_r, stuck_l is not None,
                                stuck_r is not None, self._slip, s)

    # ------------------------------------------------------------------ stepping
    def hold_inputs(self, u_left: float, u_right: float) -> None:
        """Hold the valve commands (V) and the period's external loads and slip at ``t``
        for :meth:`derivatives` (:func:`plant_kernel.held_inputs`; :meth:`step` holds
        them itself)."""
        t, dist, s = self.t, self.disturbance, self._state
        step_l, step_r = step_load_torque(dist, t)
        ul, ur, el, er = kernel.hold(self._c, self.roadway.slopes, float(u_left),
                                     float(u_right), s[TL], s[TR], step_l, step_r)
        self._cmd, self._ext = (ul, ur), (el, er)
        self._slip = slip_factor(dist, t)

    def step(self, u_left: float, u_right: float, dt: float) -> None:
        """Hold the valve commands (V) for ``dt`` s and integrate (RK4 sub-steps).

        Classic RK4 at ``substep_s`` (:func:`plant_kernel.plant_period`, one compiled call
        per period), with the spool end stops and stuck spools (``self.stuck``). The
        commands are taken as Python floats: a numpy scalar would make every operation of
        the period slower (the values are the same).
        """
        if dt != self._dt or self.substep_s != self._sub:  # sub-steps of this period length
            n = max(1, round(dt / self.substep_s))
            self._dt, self._sub, self._n, self._h = dt, self.substep_s, n, dt / n
        t, dist = self.t, self.disturbance
        step_l, step_r = step_load_torque(dist, t)
        slip = slip_factor(dist, t)
        motion = self._motion_at
        reuse = motion is not None and slip == self._slip
        if motion is None:
            motion = (0.0, 0.0, 0.0, 0.0, 0.0)
        self._slip = slip
        stuck_l, stuck_r = self.stuck
        self._periods += 1
        cs, sn = self._trig
        el, er, *state, cs, sn, fl, fr, vx, vy, wz = self._period(
            self._c, self.roadway.slopes, float(u_left), float(u_right), step_l, step_r,
            slip, math.nan if stuck_l is None else float(stuck_l),
            math.nan if stuck_r is None else float(stuck_r), reuse, *motion,
            self._periods % kernel.TRIG_REFRESH == 0, cs, sn, self._n, self._h,
            *self._state)
        self._state, self._trig, self._ext = state, (cs, sn), (el, er)
        self._motion_at = (fl, fr, vx, vy, wz)
        self.t += dt

    # ------------------------------------------------------------------ observation
    def body_velocity(self) -> tuple[float, float]:
        """Forward speed v_x (m/s) and yaw rate ω_z (rad/s) of the chassis now."""
        motion = self._motion_at
        if motion is None:
            s, k = self._state, self._k
            motion = self._motion_at = self._motion(self._c, self._slip, k * s[WL], k * s[WR])
        return motion[2], motion[4]

    def tilt(self) -> tuple[float, float]:
        """Pitch and roll of the chassis now (rad), from the floor under the tracks
        (:func:`plant_kernel.tilt`)."""
        s, k = self._state, self._k
        pitch, roll = kernel.tilt(self.roadway.heights, self._c, 0, k * s[TL], k * s[TR])
        return pitch, roll

    def pose(self) -> Pose:
        """Where the chassis is and how fast it moves now (cheaper than :meth:`truth`)."""
        s = self._state
        vx, wz = self.body_velocity()
        return Pose(self.t, s[X], s[Y], s[PHI], vx, wz, s[WL], s[WR])

    def truth(self) -> Truth:
        """The true state of the vehicle now."""
        s = self._state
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


def _compiled(kernel_fn: Any, *args: Any) -> Callable[..., Any]:
    """The machine code of numba ``kernel_fn`` for the types of ``args``, callable directly.

    Calling a numba dispatcher types every argument and selects an overload on each call;
    a ``Plant`` always passes the same types (its arrays, Python floats, ints and bools),
    so it resolves the overload once, here, and calls its entry point (as
    ``wecs_service.control.observer`` does): the same compiled function, which still
    unboxes (and checks) every argument.
    """
    kernel_fn(*args)  # compiled, or loaded from numba's cache, for these types
    return kernel_fn.overloads[tuple(numba.typeof(a) for a in args)].entry_point
