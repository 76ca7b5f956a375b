"""The simulated vehicle of ``vehicle_sim.plant``, vectorised over N robots (numpy, float64).

Every robot (column) has its own true parameters (the nominal set × its ``PlantScales``,
:class:`~wecs_experiments.batch_params.RobotParams`) and its own roadway
(:class:`~wecs_experiments.batch_params.BatchRoadway`); all share the scenario's
disturbance timing. The equations are those of :class:`vehicle_sim.plant.Plant` — valve
2nd order with end stops, nonlinear orifice with its linear low-Δp branch, continuity
with the relief valves, motors through the 2×2 chassis mass matrix, Wong's rolling and
steering resistances with the turning-centre shift, ICR kinematics with the longitudinal
slip — integrated by the same RK4 (0.5 ms sub-steps, command held over the 1 ms
period). Read it side by side with ``plant.py``: every expression has its scalar twin.

Departures from the scalar code, all at rounding level (``tests/test_batch.py`` measures
the end result):

- Constant factors are pre-multiplied (``W·L/(4B)``, ``0.15/B``, ``1/(χB)``, …) and a few
  divisions by constants became multiplications by the inverse.
- The world-frame kinematics use ``cos φ₀, sin φ₀`` of the period's start and the small
  rotation by δ = φ − φ₀ of every RK stage (series, |δ| ≤ ``SMALL_ANGLE_RAD``, else
  ``np.cos/np.sin``): the stages integrate the body velocity turned by δ (rows XI, ETA)
  and X, Y advance once per period. X, Y feed back into nothing, so this is the same
  RK4 sum regrouped. cos φ₀, sin φ₀ follow φ by the same exact rotation and are
  recomputed every ``TRIG_REFRESH`` periods.
- The sensors' pitch and roll, the stuck-spool fault and the truth's other fields are
  not modelled: the controllers never read them (their random draws are still consumed).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from vehicle_sim import roadway as rw
from vehicle_sim.params import PlantParams
from vehicle_sim.plant import ORIFICE_LINEAR_DP, RELIEF_GAIN, RELIEF_PRESSURE
from wecs_experiments.batch_params import BatchRoadway, RobotParams
from wecs_service.scenario import DisturbanceSpec

Array = NDArray[np.float64]

#: Row indices of the batch state (rows × robots). Rows 0–8 feed back within a control
#: period; 9–12 are integrated only (motor angles and the period's local displacement).
XL, XR, VXL, VXR, PL, PR, WL, WR, PHI, TL, TR, XI, ETA = range(13)
N_ROWS = 13
N_CORE = 9
#: Largest stage heading change (rad) for the δ³ series (its error δ⁴/24 < 1e-17).
SMALL_ANGLE_RAD = 1e-4
#: Periods between exact recomputations of cos φ₀, sin φ₀.
TRIG_REFRESH = 64


def _rotate(c: Array, s: Array, delta: Array) -> tuple[Array, Array]:
    """cos and sin of (φ + δ) from c = cos φ, s = sin φ (exact series for |δ| ≤ 1e-3)."""
    if float(np.abs(delta).max(initial=0.0)) > 1e-3:
        cd, sd = np.cos(delta), np.sin(delta)
    else:
        d2 = delta * delta
        cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0))
        sd = delta * (1.0 - d2 * (1.0 / 6.0))
    return c * cd - s * sd, s * cd + c * sd


class _Motion:
    """Track speeds, resistances and body motion at one state (buffers, (2, N) / (N,))."""

    def __init__(self, n: int) -> None:
        self.v = np.zeros((2, n))  #: track speeds V_L, V_R, m/s
        self.f = np.zeros((2, n))  #: resistance forces, N
        self.x0 = np.zeros(n)  #: turning-centre shift, m
        self.vx = np.zeros(n)  #: body forward speed, m/s
        self.vy = np.zeros(n)  #: body side speed, m/s
        self.wz = np.zeros(n)  #: yaw rate, rad/s


class BatchPlant:
    """N vehicles as one ODE system, state ``self.s`` of shape (13, N) (see the rows).

    ``step(u)`` holds the valve commands u (2, N) in V for one control period ``dt`` and
    integrates; afterwards ``speed`` and ``yaw_rate`` hold the true body speed (m/s) and
    yaw rate (rad/s) at the new state as ``Plant.truth`` reports them, ``x``, ``y`` the
    position (m). ``robot`` maps each column to its row in ``params`` and ``roadway``
    (several columns — one per controller — may share a robot).
    """

    def __init__(self, nominal: PlantParams, params: RobotParams, roadway: BatchRoadway,
                 robot: NDArray[np.int64], disturbance: DisturbanceSpec,
                 dt: float = 1e-3, substep_s: float = 5e-4) -> None:
        self.p = p = nominal
        self.roadway = roadway
        self.robot = robot
        self.dist = disturbance
        self.n = n = int(robot.shape[0])
        self.dt = dt
        self.n_sub = max(1, round(dt / substep_s))
        self.h = dt / self.n_sub
        self.t = 0.0
        self.s = np.zeros((N_ROWS, n))
        self.x = np.zeros(n)
        self.y = np.zeros(n)
        c = RobotParams(**{name: getattr(params, name)[robot]
                           for name in RobotParams.__dataclass_fields__})
        self.c = c

        def pair(a: Array) -> Array:
            return np.ascontiguousarray(np.broadcast_to(a, (2, n)))

        self._hg2, self._leak2 = pair(c.hydraulic_gain), pair(c.leakage)
        self._visc2, self._roll2 = pair(c.viscous_damping), pair(c.rolling)
        self._ma2, self._mb2 = pair(c.minv_a), pair(c.minv_b)
        self._halfw2 = pair(c.half_weight)
        self._mass_l = c.mass * p.contact_length
        self._wv2 = p.valve_natural_freq * p.valve_natural_freq
        self._c2v = 2.0 * p.valve_damping * p.valve_natural_freq
        self._k = p.track_per_motor
        self._lpf = p.track_per_motor / p.reducer_efficiency
        self._inv_eps = 1.0 / p.smoothing_speed
        self._steer_arg = p.track_gauge / (2.0 * p.smoothing_speed)
        self._mu_c1 = 0.15 / p.track_gauge
        self._half_l = 0.5 * p.contact_length
        self._inv_half_l = 1.0 / self._half_l
        self._lin_root = math.sqrt(ORIFICE_LINEAR_DP * p.supply_pressure)
        self._u = np.zeros((2, n))
        self._ext = np.zeros((2, n))
        self._pb = [np.zeros((2, n)) for _ in range(4)]
        self._sb = [np.zeros(n) for _ in range(6)]
        self._k_buf = [np.zeros((N_ROWS, n)) for _ in range(2)]
        self._acc = np.zeros((N_ROWS, n))
        self._stage = np.zeros((N_CORE, n))
        self._motion = _Motion(n)
        self._truth = _Motion(n)
        self._truth_valid = False
        self._set_slip(1.0)
        self._periods = 0
        self._cos = np.ones(n)
        self._sin = np.zeros(n)
        self._update_truth()

    # ------------------------------------------------------------------ inputs
    def _set_slip(self, slipf: float) -> None:
        c = self.c
        self._slipf = slipf
        self._slip_c2 = np.ascontiguousarray(
            np.broadcast_to(c.slip * slipf / c.half_weight, (2, self.n)))
        self._inv_sp_g = 1.0 / ((1.0 + (c.icr_expansion - 1.0) * slipf) * self.p.track_gauge)

    def _hold_inputs(self, u: Array) -> None:
        """Command, grade + step load and slip factor held over the period (plant.py)."""
        np.divide(u, self.p.command_full_scale_v, out=self._u)
        np.clip(self._u, -1.0, 1.0, out=self._u)
        step_l, step_r = rw.step_load_torque(self.dist, self.t)
        slope = self.roadway.slope(self._k * self.s[TL:TR + 1], self.robot)
        np.multiply(self._halfw2, slope, out=self._ext)
        self._ext *= self._lpf
        self._ext[0] += step_l
        self._ext[1] += step_r
        slipf = rw.slip_factor(self.dist, self.t)
        if slipf != self._slipf:
            self._set_slip(slipf)
            self._truth_valid = False

    # ------------------------------------------------------------------ dynamics
    def _forces(self, w2: Array, mo: _Motion) -> None:
        """Track speeds, resistances (Wong) and body motion (ICR with slip) at ω = w2."""
        p, c = self.p, self.c
        s1, s2, s3, s4, s5, _ = self._sb
        p1 = self._pb[0]
        v, f, x0 = mo.v, mo.f, mo.x0
        np.multiply(w2, self._k, out=v)
        vl, vr = v[0], v[1]
        np.add(vl, vr, out=s1)
        s1 *= 0.5  # v_x
        np.subtract(vr, vl, out=s2)
        s2 *= c.inv_spacing  # ω_z
        # rolling resistance R_i = f (W/2) tanh(V_i/ε)
        np.multiply(v, self._inv_eps, out=p1)
        np.tanh(p1, out=p1)
        p1 *= self._roll2
        # μ_t = μ_max|ω_z|/(0.925|ω_z| + 0.15|v_x|/B + 1e-9)
        np.abs(s2, out=s3)
        np.abs(s1, out=s4)
        s4 *= self._mu_c1
        np.multiply(s3, 0.925, out=s5)
        s5 += s4
        s5 += 1e-9
        s3 *= p.lateral_coeff_max
        s3 /= s5  # μ_t
        # x_0 = min(|M v_x ω_z| L/(2 μ_t W + 1e-9), L/2)
        np.multiply(s1, self._mass_l, out=s4)
        s4 *= s2
        np.abs(s4, out=s4)
        np.multiply(s3, c.two_weight, out=s5)
        s5 += 1e-9
        np.divide(s4, s5, out=x0)
        np.minimum(x0, self._half_l, out=x0)
        # steering moment M_r = μ_t (W L/4)(1 − (2x_0/L)²) tanh(ω_z B/(2ε)), ±M_r/B per track
        np.multiply(x0, self._inv_half_l, out=s4)
        s4 *= s4
        np.subtract(1.0, s4, out=s4)
        np.multiply(s2, self._steer_arg, out=s5)
        np.tanh(s5, out=s5)
        s5 *= s4
        s5 *= s3
        s5 *= c.steer_moment
        np.subtract(p1[0], s5, out=f[0])
        np.add(p1[1], s5, out=f[1])
        # ground speeds V (1 − k_s F/(W/2)), ICR kinematics, side slip −ω_z x_0
        np.multiply(f, self._slip_c2, out=p1)
        np.clip(p1, -0.3, 0.3, out=p1)
        np.subtract(1.0, p1, out=p1)
        p1 *= v
        np.subtract(p1[1], p1[0], out=mo.wz)
        mo.wz *= self._inv_sp_g
        np.add(p1[0], p1[1], out=mo.vx)
        mo.vx *= 0.5
        np.multiply(mo.wz, x0, out=mo.vy)
        np.negative(mo.vy, out=mo.vy)

    def _derivatives(self, s: Array, d: Array, phi0: Array, first: bool) -> None:
        """d (13, N) ← d/dt of the rows at the core state s (≥ 9 rows); rows XI, ETA get
        the body velocity turned by δ = φ − φ₀ (the period's local frame)."""
        p = self.p
        p1, p2, p3, _ = self._pb
        s1, s2, s3, s4, _, s6 = self._sb
        x2, v2s, pr2, w2 = s[XL:XR + 1], s[VXL:VXR + 1], s[PL:PR + 1], s[WL:WR + 1]
        # valve spools: ẍ = ω_v²(u − x) − 2ζ_v ω_v ẋ
        d[XL:XR + 1] = v2s
        dv = d[VXL:VXR + 1]
        np.subtract(self._u, x2, out=dv)
        dv *= self._wv2
        np.multiply(v2s, self._c2v, out=p1)
        dv -= p1
        # orifice flow q = K_u x sqrt((P_s − sgn(x) p)/P_s), linear below ORIFICE_LINEAR_DP
        if float(x2.min()) >= 0.0:
            np.subtract(p.supply_pressure, pr2, out=p1)
        else:
            np.subtract(p.supply_pressure, np.where(x2 >= 0.0, pr2, -pr2), out=p1)
        np.divide(p1, p.supply_pressure, out=p2)
        np.sqrt(p2, out=p2)
        pmax = float(np.abs(pr2, out=p3).max())
        slow = not pmax < min(p.supply_pressure - ORIFICE_LINEAR_DP, RELIEF_PRESSURE)
        if slow:
            p2[:] = np.where(p1 >= ORIFICE_LINEAR_DP, p2,
                             np.where(p1 > 0.0, p1 / self._lin_root, 0.0))
        np.multiply(x2, p.rated_flow, out=p3)
        p3 *= p2
        # continuity ṗ = (4β_e/V_t)(q − D_m ω − C_m p − q_relief)
        np.multiply(w2, p.motor_displacement, out=p1)
        p3 -= p1
        np.multiply(pr2, self._leak2, out=p1)
        p3 -= p1
        if slow:
            excess = np.abs(pr2) - RELIEF_PRESSURE
            p3 -= np.where(excess > 0.0, np.copysign(RELIEF_GAIN * excess, pr2), 0.0)
        np.multiply(p3, self._hg2, out=d[PL:PR + 1])
        # motors + chassis: M_eff ω̇ = D_m p − B_m ω − (r/(n η)) F_res − T_ext
        if first and self._truth_valid:
            mo = self._truth
        else:
            mo = self._motion
            self._forces(w2, mo)
        np.multiply(pr2, p.motor_displacement, out=p1)
        np.multiply(w2, self._visc2, out=p2)
        p1 -= p2
        np.multiply(mo.f, self._lpf, out=p2)
        p1 -= p2
        p1 -= self._ext
        np.multiply(p1, self._ma2, out=p2)
        np.multiply(p1, self._mb2, out=p3)
        np.add(p2[0], p3[1], out=d[WL])
        np.add(p3[0], p2[1], out=d[WR])
        d[PHI] = mo.wz
        d[TL:TR + 1] = w2
        # kinematics in the local frame of φ₀: (v_x, v_y) turned by δ
        np.subtract(s[PHI], phi0, out=s1)
        if max(float(s1.max()), -float(s1.min())) <= SMALL_ANGLE_RAD:
            np.multiply(s1, s1, out=s2)
            s2 *= 0.5  # 1 − cos δ
            np.multiply(s2, 1.0 / 3.0, out=s3)
            s3 *= s1
            np.subtract(s1, s3, out=s3)  # sin δ = δ − δ³/6
            np.multiply(mo.vx, s2, out=s4)
            np.subtract(mo.vx, s4, out=d[XI])
            np.multiply(mo.vy, s3, out=s4)
            d[XI] -= s4
            np.multiply(mo.vx, s3, out=d[ETA])
            d[ETA] += mo.vy
            np.multiply(mo.vy, s2, out=s6)
            d[ETA] -= s6
        else:
            cd, sd = _rotate(np.ones(self.n), np.zeros(self.n), s1)
            d[XI] = mo.vx * cd - mo.vy * sd
            d[ETA] = mo.vx * sd + mo.vy * cd

    # ------------------------------------------------------------------ stepping
    def step(self, u: Array) -> None:
        """Hold the valve commands u (2, N), V, for one period ``dt`` and integrate."""
        self._hold_inputs(u)
        h = self.h
        hh = 0.5 * h
        h6 = h / 6.0
        s = self.s
        s[XI] = 0.0
        s[ETA] = 0.0
        phi0 = s[PHI].copy()
        f = self._derivatives
        k, kb = self._k_buf
        acc, st = self._acc, self._stage
        core = s[:N_CORE]
        for sub in range(self.n_sub):
            f(s, acc, phi0, sub == 0)  # k1 straight into the sum
            np.multiply(acc[:N_CORE], hh, out=st)
            st += core
            f(st, k, phi0, False)
            np.multiply(k[:N_CORE], hh, out=st)
            st += core
            k *= 2.0
            acc += k
            f(st, kb, phi0, False)
            np.multiply(kb[:N_CORE], h, out=st)
            st += core
            kb *= 2.0
            acc += kb
            f(st, k, phi0, False)
            acc += k
            acc *= h6
            s += acc
            xs = s[XL:XR + 1]
            if float(xs.max()) > 1.0 or float(xs.min()) < -1.0:
                over = np.abs(xs) > 1.0
                np.clip(xs, -1.0, 1.0, out=xs)
                s[VXL:VXR + 1][over] = 0.0
        c0, s0 = self._cos, self._sin
        self.x += c0 * s[XI] - s0 * s[ETA]
        self.y += s0 * s[XI] + c0 * s[ETA]
        self._periods += 1
        if self._periods % TRIG_REFRESH == 0:
            self._cos, self._sin = np.cos(s[PHI]), np.sin(s[PHI])
        else:
            self._cos, self._sin = _rotate(c0, s0, s[PHI] - phi0)
        self.t += self.dt
        self._truth_valid = False
        self._update_truth()

    def _update_truth(self) -> None:
        """Forces and body motion at the current state (reused by the next first stage)."""
        self._forces(self.s[WL:WR + 1], self._truth)
        self._truth_valid = True

    @property
    def speed(self) -> Array:
        """True body forward speed v_x, m/s (N,)."""
        return self._truth.vx

    @property
    def yaw_rate(self) -> Array:
        """True yaw rate ω_z, rad/s (N,)."""
        return self._truth.wz
