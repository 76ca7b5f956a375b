"""The walking controller: two motor-speed loops and one heading loop (paper §3.2–3.4).

How the loops combine (DESIGN §5 asks us to say it): a cascade. The reference gives the
walking speed v and yaw rate ω_z of the path; the expected track speeds follow from the
kinematics (V_L,R = v ∓ ω_z·χB/2, DESIGN §4 item 3) and so the feed-forward motor speeds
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

from wecs_service.angles import wrap_angle
from wecs_service.control.laws import PIDGains, PIDLaw, SlidingModeLaw, SMCGains
from wecs_service.control.nominal import NominalModel
from wecs_service.control.observer import ObserverConfig, RBFObserver
from wecs_service.reference import expected_track_speeds

__all__ = ["CONTROLLERS", "Measurement", "WalkingController", "wrap_angle"]

CONTROLLERS = ("pid", "pid-tuned", "smc", "smc-so")

#: The paper's PID gains (§4.1), read as V per rad/s for the speed loops and as
#: rad/s of differential motor speed per rad for the heading loop (DESIGN §4 item 7).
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


class WalkingController:
    """Left/right speed loops and the heading loop, one of the four laws in each."""

    def __init__(self, name: str, nominal: NominalModel, tuned: dict[str, PIDGains] | None = None):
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

    def reset(self) -> None:
        """Clear every integrator and observer (used on stop/reset)."""
        for law in (self._pid or ()) + (self._smc or ()):
            law.reset()
        self.diag = Diagnostics()
        self.heading_filter = HeadingFilter(HEADING_FILTER_S)

    def step(self, m: Measurement, ref: ReferenceLike, dt: float) -> tuple[float, float]:
        """One control period: valve commands (u_left, u_right) in V."""
        nom = self.nominal
        d = self.diag
        # the fields at once (a NamedTuple's attributes are descriptor calls)
        omega_l, omega_r, heading_meas, yaw_rate, p_l, p_r = m
        yaw_rate_ref = ref.yaw_rate_radps
        v_l, v_r = expected_track_speeds(ref.speed_mps, yaw_rate_ref, nom.icr_spacing)
        ff_l, ff_r = nom.motor_speed(v_l), nom.motor_speed(v_r)
        acc = nom.motor_speed(ref.accel_mps2)
        heading = self.heading_filter.update(heading_meas, yaw_rate, dt)
        e_phi = wrap_angle(heading - ref.heading_rad)
        if self._pid is not None:
            pid_l, pid_r, pid_h = self._pid
            delta = pid_h.step(e_phi, dt)
            w_ref_l, w_ref_r = ff_l - delta, ff_r + delta
            u_l = pid_l.step(omega_l - w_ref_l, dt)
            u_r = pid_r.step(omega_r - w_ref_r, dt)
        else:
            assert self._smc is not None
            smc_l, smc_r, smc_h = self._smc
            sh = HEADING_INPUT_SCALE
            z_h = [e_phi / sh[0], yaw_rate_ref / sh[1], (p_r - p_l) / sh[2]]
            delta = smc_h.step(e_phi, 0.0, 0.0, dt, z_h)
            w_ref_l, w_ref_r = ff_l - delta, ff_r + delta
            u_l = self._speed_step(smc_l, omega_l, w_ref_l, p_l, acc, dt)
            u_r = self._speed_step(smc_r, omega_r, w_ref_r, p_r, acc, dt)
            d.s_left, d.s_right, d.s_heading = smc_l.s, smc_r.s, smc_h.s
            d.f_hat_left, d.f_hat_right, d.f_hat_heading = smc_l.f_hat, smc_r.f_hat, smc_h.f_hat
            obs_l, obs_r, obs_h = smc_l.observer, smc_r.observer, smc_h.observer
            d.neurons_left = obs_l.n_neurons if obs_l else 0
            d.neurons_right = obs_r.n_neurons if obs_r else 0
            d.neurons_heading = obs_h.n_neurons if obs_h else 0
        d.omega_ref_left, d.omega_ref_right = w_ref_l, w_ref_r
        d.delta = delta
        d.heading_error = e_phi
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
