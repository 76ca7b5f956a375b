"""The walking controller: two motor-speed loops and one heading loop (paper §3.2–3.4).

How the loops combine: a cascade. The reference gives the
walking speed v and yaw rate ω_z of the path; the expected track speeds follow from the
kinematics (V_L,R = v ∓ ω_z·χB/2, docs/model.md, slip 3) and so the feed-forward motor speeds
ω̄_L,R = V_L,R·n_m/r (eq. 13–14). The heading (lateral) loop corrects them with a
differential motor speed Δ: ω_ref,R = ω̄_R + Δ, ω_ref,L = ω̄_L − Δ, since the yaw rate
is what a speed difference makes (φ̇ = g_φ·Δ). Each motor's speed (longitudinal) loop
then drives its valve. The heading loop acts through the speed loops rather than by
adding an antisymmetric valve command because the speed loops would otherwise fight
that command as a disturbance; a cascade keeps each loop's job single.

The paper's heading law (eq. 35/37) carries φ̇_exp as its own feed-forward; here that
feed-forward is already in ω̄_L,R, so the heading law is used with ẏ_ref = 0 (adding
it twice would double the turn).

Controllers are named ``pid``, ``pid-tuned``, ``smc``, ``smc-so`` everywhere.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from typing import NamedTuple, Protocol

import numpy as np

from wecs_service.angles import wrap_angle
from wecs_service.control.guidance import (
    G_LAMBDA,
    G_S,
    G_V,
    LIMITED_BELOW,
    N_GUIDANCE_STATES,
    guide_heading,
    guide_speed,
    machine_constants,
    path_pose,
    path_table,
    reset_state,
)
from wecs_service.control.guidance import load as load_guidance_kernels
from wecs_service.control.laws import PIDGains, PIDLaw, SlidingModeLaw, SMCGains
from wecs_service.control.nominal import NominalModel
from wecs_service.control.observer import ObserverConfig, RBFObserver
from wecs_service.machine import MachineParams
from wecs_service.reference import Reference, ReferenceSample, expected_track_speeds

__all__ = ["CONTROLLERS", "Measurement", "WalkingController", "wrap_angle"]

CONTROLLERS = ("pid", "pid-tuned", "smc", "smc-so")

#: The paper's PID gains (§4.1), read as V per rad/s for the speed loops and as
#: rad/s of differential motor speed per rad for the heading loop (docs/model.md, "Units
#: of the paper's gains").
PAPER_PID = PIDGains(kp=13.0, ki=8.0, kd=0.06)
#: The paper's SMC/SMC-SO gains (§4.1), the same for both loops; Φ is ours.
PAPER_SMC_SPEED = SMCGains(k1=0.6, k2=8.0, k3=8.0, eps=2.0, boundary=0.2)
PAPER_SMC_HEADING = SMCGains(k1=0.6, k2=8.0, k3=8.0, eps=2.0, boundary=0.2)

#: Bound on the heading loop's differential motor speed Δ, rad/s (≈ 0.014 m/s of track
#: speed, a yaw-rate correction of ±0.015 rad/s on top of the path's feed-forward). The
#: feed-forward carries the turn itself; a larger bound lets a stiff heading law drive the
#: outer valve into saturation at a turn entry, which costs walking speed (see
#: docs/results.md). The same bound applies to every controller.
DELTA_LIMIT = 0.25
#: Observer inputs of a speed loop: (ω, ω_ref, load pressure), normalised by these
#: (rad/s, rad/s, MPa). The load pressure carries the load torque D_m·p that the nominal
#: model lacks, so F is a smooth function of these inputs.
SPEED_INPUT_SCALE = (6.0, 6.0, 10.0)
#: Observer inputs of the heading loop: (e_φ rad, ω_z,ref rad/s, p_R − p_L MPa).
HEADING_INPUT_SCALE = (0.02, 0.05, 10.0)
#: Time constant of the complementary heading filter, s: the gyro's yaw rate is
#: integrated and pulled toward the attitude sensor's heading with this time constant,
#: which takes the heading noise down by ≈ sqrt(T_att/(2τ)) (to ~1e-4 rad at 1e-3).
HEADING_FILTER_S = 0.2

#: Observer constants (ours: the paper gives none). Γ = 100 on the speed loops puts the
#: adaptation's natural frequency at ≈ 10 rad/s, well below the hydraulic mode; faster
#: settings (Γ ≥ 300) were seen to limit-cycle with the heading loop in the curve.
SPEED_OBSERVER = ObserverConfig(gain=100.0, learn_error_max=1.0)
HEADING_OBSERVER = ObserverConfig(gain=10.0)


class Measurement(NamedTuple):
    """The latest valid sensor values the controller acts on (immutable; a NamedTuple
    because one is built every control period and a frozen dataclass costs 3× as much)."""

    omega_left: float  #: motor speed, rad/s
    omega_right: float  #: motor speed, rad/s
    heading: float  #: rad (any wrapping; the error is wrapped to ±π)
    yaw_rate: float  #: rad/s
    pressure_left: float = 0.0  #: load pressure, MPa
    pressure_right: float = 0.0  #: load pressure, MPa


class ReferenceLike(Protocol):
    """What the controller reads from a reference sample (wecs_service.reference)."""

    @property
    def heading_rad(self) -> float: ...
    @property
    def speed_mps(self) -> float: ...
    @property
    def yaw_rate_radps(self) -> float: ...
    @property
    def accel_mps2(self) -> float: ...


@dataclass
class Diagnostics:
    """Internals after the last step (for telemetry and traces)."""

    omega_ref_left: float = 0.0
    omega_ref_right: float = 0.0
    delta: float = 0.0
    heading_error: float = 0.0
    s_left: float = 0.0
    s_right: float = 0.0
    s_heading: float = 0.0
    f_hat_left: float = 0.0
    f_hat_right: float = 0.0
    f_hat_heading: float = 0.0
    neurons_left: int = 0
    neurons_right: int = 0
    neurons_heading: int = 0
    #: the supervisor's speed scale λ (1 in the paper's structure and when not limited)
    speed_scale: float = 1.0


class WalkingController:
    """Left/right speed loops and the heading loop, one of the four laws in each."""

    def __init__(self, name: str, nominal: NominalModel, tuned: dict[str, PIDGains] | None = None,
                 machine: MachineParams | None = None):
        """``machine``: the parameters the path-following mode's supervisor reads (valve
        capacity, look-ahead); default :class:`~wecs_service.machine.MachineParams`."""
        if name not in CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
        self.name = name
        self.nominal = nominal
        self.diag = Diagnostics()
        self.heading_filter = HeadingFilter(HEADING_FILTER_S)
        u_max = nominal.u_max
        self._pid: tuple[PIDLaw, PIDLaw, PIDLaw] | None = None
        self._smc: tuple[SlidingModeLaw, SlidingModeLaw, SlidingModeLaw] | None = None
        if name in ("pid", "pid-tuned"):
            gains = {"speed": PAPER_PID, "heading": PAPER_PID}
            if name == "pid-tuned":
                gains = tuned if tuned is not None else load_tuned_pid()
            self._pid = (
                PIDLaw(gains["speed"], u_max),
                PIDLaw(gains["speed"], u_max),
                PIDLaw(gains["heading"], DELTA_LIMIT),
            )
        else:
            with_obs = name == "smc-so"

            def obs(cfg: ObserverConfig) -> RBFObserver | None:
                return RBFObserver(cfg) if with_obs else None

            self._smc = (
                SlidingModeLaw(PAPER_SMC_SPEED, nominal.g, u_max, obs(SPEED_OBSERVER)),
                SlidingModeLaw(PAPER_SMC_SPEED, nominal.g, u_max, obs(SPEED_OBSERVER)),
                SlidingModeLaw(PAPER_SMC_HEADING, nominal.g_heading, DELTA_LIMIT,
                               obs(HEADING_OBSERVER)),
            )
        self._heading_law: PIDLaw | SlidingModeLaw = (
            self._pid[2] if self._pid is not None else self._smc[2])  # type: ignore[index]
        load_guidance_kernels()  # compiled now, not in the first cycle of a run
        self._machine = machine_constants(machine if machine is not None else MachineParams())
        self.guidance = np.zeros(N_GUIDANCE_STATES)
        """The path-following state (:mod:`wecs_service.control.guidance`, ``G_*``)."""
        self._path: np.ndarray | None = None
        self._path_speed = 0.0
        self._path_start_s = 0.0
        self.path_sample: ReferenceSample | None = None
        """The reference followed in the last :meth:`step_path` (None before)."""

    def reset(self) -> None:
        """Clear every integrator and observer (used on stop/reset), and give the heading
        law back the paper structure's bound (path following sets its own every period)."""
        for law in (self._pid or ()) + (self._smc or ()):
            law.reset()
        self._heading_law.limit = DELTA_LIMIT
        self.diag = Diagnostics()
        self.heading_filter = HeadingFilter(HEADING_FILTER_S)

    def step(self, m: Measurement, ref: ReferenceLike, dt: float) -> tuple[float, float]:
        """One control period of the paper's structure (heading loop only, Δ bounded by
        :data:`DELTA_LIMIT`, the reference sampled in time): valve commands (u_left,
        u_right) in V."""
        nom = self.nominal
        # the fields at once (a NamedTuple's attributes are descriptor calls)
        omega_l, omega_r, heading_meas, yaw_rate, p_l, p_r = m
        yaw_rate_ref = ref.yaw_rate_radps
        v_l, v_r = expected_track_speeds(ref.speed_mps, yaw_rate_ref, nom.icr_spacing)
        ff_l, ff_r = nom.motor_speed(v_l), nom.motor_speed(v_r)
        acc = nom.motor_speed(ref.accel_mps2)
        heading = self.heading_filter.update(heading_meas, yaw_rate, dt)
        e_phi = wrap_angle(heading - ref.heading_rad)
        delta = self._heading_step(e_phi, yaw_rate_ref, p_l, p_r, dt)
        return self._speed_steps(omega_l, omega_r, ff_l - delta, ff_r + delta, p_l, p_r,
                                 acc, dt)

    def follow(self, reference: Reference) -> None:
        """Walk ``reference``'s path in path-following mode (:meth:`step_path`), from its
        start pose: the path parameter, the dead-reckoned position and the supervisor
        start afresh (the laws keep their state; :meth:`reset` clears those)."""
        self._path = path_table(reference.segments)
        self._path_speed = reference.speed_mps
        self._path_start_s = reference.start_time_s
        x0, y0, _ = reference.start_pose
        reset_state(self.guidance, x0, y0)
        self.path_sample = self._sample_path(0.0)

    def step_path(self, m: Measurement, t: float, dt: float) -> tuple[float, float]:
        """One control period with path following and the steering-priority supervisor
        (:mod:`wecs_service.control.guidance`) at run time ``t`` (s) of the path given to
        :meth:`follow`: valve commands (u_left, u_right) in V. :attr:`path_sample` is
        then the reference actually followed (the path at the advanced parameter)."""
        if self._path is None:
            raise RuntimeError("step_path needs a path: call follow(reference) first")
        omega_l, omega_r, heading_meas, yaw_rate, p_l, p_r = m
        heading = self.heading_filter.update(heading_meas, yaw_rate, dt)
        g, path, c = self.guidance, self._path, self._machine
        href, yaw_ff, dmax = guide_heading(g, path, c, omega_l, omega_r, heading, p_l, p_r,
                                           dt)
        self._heading_law.limit = dmax
        delta = self._heading_step(wrap_angle(heading - href), yaw_ff, p_l, p_r, dt)
        v_des = self._path_speed if t >= self._path_start_s else 0.0
        ff_l, ff_r = guide_speed(g, path, c, v_des, delta, dt)
        self.path_sample = self._sample_path(t)
        self.diag.speed_scale = g[G_LAMBDA]
        return self._speed_steps(omega_l, omega_r, ff_l - delta, ff_r + delta, p_l, p_r,
                                 0.0, dt)

    def _sample_path(self, t: float) -> ReferenceSample:
        """The reference the path-following mode follows at ``t``: the path at the
        guidance's parameter s, walked at the commanded speed."""
        g, path = self.guidance, self._path
        assert path is not None
        x, y, h, k = path_pose(path, g[G_S])
        v = g[G_V]
        return ReferenceSample(t, x, y, h, v, v * k, 0.0, 0.0)

    @property
    def speed_limited(self) -> bool:
        """Whether the supervisor holds the walking speed below the path's (path mode)."""
        return bool(self.guidance[G_LAMBDA] < LIMITED_BELOW)

    def _heading_step(self, e_phi: float, yaw_rate_ref: float, p_l: float, p_r: float,
                      dt: float) -> float:
        """The heading law: differential motor speed Δ (rad/s) for the heading error."""
        if self._pid is not None:
            delta = self._pid[2].step(e_phi, dt)
        else:
            assert self._smc is not None
            sh = HEADING_INPUT_SCALE
            z_h = [e_phi / sh[0], yaw_rate_ref / sh[1], (p_r - p_l) / sh[2]]
            delta = self._smc[2].step(e_phi, 0.0, 0.0, dt, z_h)
        d = self.diag
        d.delta = delta
        d.heading_error = e_phi
        return delta

    def _speed_steps(self, omega_l: float, omega_r: float, w_ref_l: float, w_ref_r: float,
                     p_l: float, p_r: float, acc: float, dt: float) -> tuple[float, float]:
        """The two motor-speed laws: valve commands (V) for the speed references (rad/s)."""
        d = self.diag
        if self._pid is not None:
            pid_l, pid_r, _ = self._pid
            u_l = pid_l.step(omega_l - w_ref_l, dt)
            u_r = pid_r.step(omega_r - w_ref_r, dt)
        else:
            assert self._smc is not None
            smc_l, smc_r, smc_h = self._smc
            u_l = self._speed_step(smc_l, omega_l, w_ref_l, p_l, acc, dt)
            u_r = self._speed_step(smc_r, omega_r, w_ref_r, p_r, acc, dt)
            d.s_left, d.s_right, d.s_heading = smc_l.s, smc_r.s, smc_h.s
            d.f_hat_left, d.f_hat_right, d.f_hat_heading = smc_l.f_hat, smc_r.f_hat, smc_h.f_hat
            obs_l, obs_r, obs_h = smc_l.observer, smc_r.observer, smc_h.observer
            d.neurons_left = obs_l.n_neurons if obs_l else 0
            d.neurons_right = obs_r.n_neurons if obs_r else 0
            d.neurons_heading = obs_h.n_neurons if obs_h else 0
        d.omega_ref_left, d.omega_ref_right = w_ref_l, w_ref_r
        return u_l, u_r

    def _speed_step(
        self, law: SlidingModeLaw, omega: float, omega_ref: float, pressure: float,
        acc: float, dt: float,
    ) -> float:
        sc = SPEED_INPUT_SCALE
        z = [omega / sc[0], omega_ref / sc[1], pressure / sc[2]]
        return law.step(omega - omega_ref, self.nominal.f0(omega), acc, dt, z)


class HeadingFilter:
    """Complementary filter: gyro yaw rate integrated, corrected toward the heading.

    φ̂ ← φ̂ + ω_z·dt + (dt/τ)·wrap(φ_meas − φ̂). The output is continuous (unwrapped).
    Every controller gets the same filtered heading, so the comparison stays fair.
    """

    def __init__(self, time_constant_s: float) -> None:
        self.tau = time_constant_s
        self.value: float | None = None

    def update(self, heading: float, yaw_rate: float, dt: float) -> float:
        if self.value is None:
            self.value = heading
            return heading
        v = self.value + yaw_rate * dt
        gain = dt / self.tau
        v += (gain if gain < 1.0 else 1.0) * wrap_angle(heading - v)  # min(1, dt/τ)
        self.value = v
        return v


def load_tuned_pid() -> dict[str, PIDGains]:
    """The shipped ``pid-tuned`` gains (found by ``wecs-experiment --tune pid``)."""
    text = (resources.files("wecs_service") / "tuned" / "pid_tuned.json").read_text()
    data = json.loads(text)
    return {loop: PIDGains(**data["gains"][loop]) for loop in ("speed", "heading")}
