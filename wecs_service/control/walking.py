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

The cascade is the compiled :func:`~wecs_service.control.law_kernels.walking_kernel`,
the one the batch simulator runs over many robots: :class:`WalkingController` holds one
robot's column of its arrays (:func:`controller_arrays`) and calls it once a period.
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
    N_PATH_COLUMNS,
    machine_constants,
    path_pose,
    path_table,
    reset_state,
)
from wecs_service.control.guidance import load as load_guidance_kernels
from wecs_service.control.law_kernels import (
    KIND_PID,
    KIND_SMC,
    N_HEADING_INPUTS,
    N_SPEED_INPUTS,
    ControllerArrays,
    cascade,
    cascade_io,
    heading_filter_step,
    pid_arrays,
    pid_reset,
    smc_arrays,
    smc_reset,
    walking_step,
)
from wecs_service.control.law_kernels import controller_arrays as cascade_arrays
from wecs_service.control.laws import (
    PIDGains,
    PIDLaw,
    SlidingModeLaw,
    SMCGains,
    resolved_entry,
)
from wecs_service.control.nominal import NominalModel
from wecs_service.control.observer import ObserverConfig
from wecs_service.control.observer_kernel import observer_arrays, observer_reset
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
#: Observer inputs of a speed loop: (ω, ω_ref, ω_z,ref), normalised by these (rad/s,
#: rad/s, rad/s) — each by its range, so that distances mean something: the motor speed
#: and its reference by the no-load top speed (6.25 rad/s at full stroke), the reference
#: yaw rate by the largest the machine walks, κ·v_max(κ) over the speed–curvature
#: envelope (0.090 rad/s, at the tightest turn, ``envelope.max_speed``;
#: tests/test_control_laws.py checks it). ω and ω_ref are the state and the reference of
#: the reduced model the law is designed on (eq. 21–27), as are the heading observer's;
#: ω_z,ref is the path's turn, which sets the steering resistance each track carries
#: (Wong: a function of the radius, docs/model.md) — a reference, known ahead, so no loop
#: through the valve (docs/guidance.md, "SMC-SO near inner-track standstill"). The load
#: pressure is not an input, and neither is the heading observer's p_R − p_L: in the
#: reduced model the pressure is not a state but follows the valve command (at a stalled
#: motor within ≈ 5 ms, V_t/(4β_e(C_m + K_c))), so F̂(p) makes the law
#: u = (… − F̂(p(u)))/g implicit, an inner loop whose gain ∂F̂/∂p·∂p/∂u is whatever the
#: weights learned. With it, SMC-SO's inner-track speed loop limit-cycled at 3–5 Hz in
#: tight and in sustained turns.
SPEED_INPUT_SCALE = (6.0, 6.0, 0.09)
#: Observer inputs of the heading loop: (e_φ rad, ω_z,ref rad/s).
HEADING_INPUT_SCALE = (0.02, 0.05)
#: Time constant of the complementary heading filter, s: the gyro's yaw rate is
#: integrated and pulled toward the attitude sensor's heading with this time constant,
#: which takes the heading noise down by ≈ sqrt(T_att/(2τ)) (to ~1e-4 rad at 1e-3).
HEADING_FILTER_S = 0.2

#: Observer constants (ours: the paper gives none). Γ = 100 on the speed loops puts the
#: adaptation's natural frequency at ≈ 10 rad/s, well below the hydraulic mode; faster
#: settings (Γ ≥ 300) were seen to limit-cycle with the heading loop in the curve.
SPEED_OBSERVER = ObserverConfig(n_inputs=N_SPEED_INPUTS, gain=100.0,
                                learn_error_max=1.0)
HEADING_OBSERVER = ObserverConfig(n_inputs=N_HEADING_INPUTS, gain=10.0)


class Measurement(NamedTuple):
    """The latest valid sensor values the controller acts on (immutable; a NamedTuple
    because one is built every control period and a frozen dataclass costs 3× as much)."""

    omega_left: float  #: motor speed, rad/s
    omega_right: float  #: motor speed, rad/s
    heading: float  #: rad (any wrapping; the error is wrapped to ±π)
    yaw_rate: float  #: rad/s
    pressure_left: float = 0.0  #: load pressure, MPa
    pressure_right: float = 0.0  #: load pressure, MPa
    #: rad, + = the right side down (the Attitude frame's Roll): path following's dead
    #: reckoning reads the cross slope's creep from it (docs/guidance.md "Dead reckoning")
    roll: float = 0.0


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


def feed_forward(nominal: NominalModel, speed: float, yaw_rate: float,
                 accel: float) -> tuple[float, float, float]:
    """The cascade's feed-forward for the reference's walking speed (m/s), yaw rate
    (rad/s) and acceleration (m/s²): the motor speeds ω̄_L,R of the expected track
    speeds V_L,R = v ∓ ω_z·χB/2 (eq. 13–14, docs/model.md slip 3), rad/s, and the motor
    acceleration, rad/s²."""
    v_l, v_r = expected_track_speeds(speed, yaw_rate, nominal.icr_spacing)
    return nominal.motor_speed(v_l), nominal.motor_speed(v_r), nominal.motor_speed(accel)


def controller_arrays(name: str, nominal: NominalModel, n: int,
                      tuned: dict[str, PIDGains] | None = None,
                      path: Reference | None = None,
                      machine: MachineParams | None = None) -> ControllerArrays:
    """The arrays of controller ``name`` on n robots, at rest: the laws with the paper's
    (or the tuned) gains, the heading law bounded by :data:`DELTA_LIMIT` and the speed
    laws by the valve range, the observers of SMC-SO. ``path``: follow it
    (path-following mode) with the guidance of ``machine`` (default ``MachineParams()``),
    from its start pose; None: the paper's structure."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
    u_max = nominal.u_max
    if name in ("pid", "pid-tuned"):
        gains = {"speed": PAPER_PID, "heading": PAPER_PID}
        if name == "pid-tuned":
            gains = tuned if tuned is not None else load_tuned_pid()
        kind = KIND_PID
        pid_h = pid_arrays([gains["heading"]] * n, DELTA_LIMIT)
        pid_s = pid_arrays([gains["speed"]] * 2 * n, u_max)
        smc_h = smc_arrays(PAPER_SMC_HEADING, nominal.g_heading, DELTA_LIMIT, 0)
        smc_s = smc_arrays(PAPER_SMC_SPEED, nominal.g, u_max, 0)
    else:
        kind = KIND_SMC
        with_obs = name == "smc-so"
        pid_h = pid_arrays([], DELTA_LIMIT)
        pid_s = pid_arrays([], u_max)
        smc_h = smc_arrays(PAPER_SMC_HEADING, nominal.g_heading, DELTA_LIMIT, n,
                           observer_arrays(HEADING_OBSERVER, n) if with_obs else None)
        smc_s = smc_arrays(PAPER_SMC_SPEED, nominal.g, u_max, 2 * n,
                           observer_arrays(SPEED_OBSERVER, 2 * n) if with_obs else None)
    guidance = np.zeros((n, N_GUIDANCE_STATES))
    if path is not None:
        table = path_table(path.segments)
        x0, y0, _ = path.start_pose
        for i in range(n):
            reset_state(guidance[i], x0, y0)
    else:
        table = np.zeros((1, N_PATH_COLUMNS))
    return cascade_arrays(kind, n, HEADING_FILTER_S, pid_h, pid_s, smc_h, smc_s,
                          path is not None, guidance, table,
                          machine_constants(machine if machine is not None else MachineParams()))


class WalkingController:
    """Left/right speed loops and the heading loop, one of the four laws in each: one
    robot's column of :func:`controller_arrays`, stepped by the compiled cascade."""

    def __init__(self, name: str, nominal: NominalModel, tuned: dict[str, PIDGains] | None = None,
                 machine: MachineParams | None = None):
        """``machine``: the parameters the path-following mode's supervisor reads (valve
        capacity, look-ahead); default :class:`~wecs_service.machine.MachineParams`."""
        self.name = name
        self.nominal = nominal
        self.diag = Diagnostics()
        load_guidance_kernels()  # compiled now, not in the first cycle of a run
        ca = controller_arrays(name, nominal, 1, tuned, machine=machine)
        self.arrays = ca
        """The cascade's state: one robot's column of :func:`controller_arrays`."""
        self._io = cascade_io(SPEED_INPUT_SCALE, HEADING_INPUT_SCALE)
        self._paper = cascade(ca, self._io)
        self._path_cascade = self._paper  # with follow=True and the path after follow()
        ph = ca.pid_heading
        self._heading_law: PIDLaw | SlidingModeLaw = (
            PIDLaw.on(PIDGains(float(ph.kp[0]), float(ph.ki[0]), float(ph.kd[0]),
                               float(ph.tf[0])), ph) if ca.kind == KIND_PID
            else SlidingModeLaw.on(PAPER_SMC_HEADING, ca.smc_heading))
        """The heading law (its state: one column of the cascade's)."""
        self.heading_filter = HeadingFilter.on(HEADING_FILTER_S, ca.hf_value, ca.hf_started,
                                               ca.hf_bias)
        """The heading filter (its state: the cascade's)."""
        self._walk = resolved_entry("walking", walking_step, lambda: (cascade(
            controller_arrays(name, nominal, 1, tuned),
            cascade_io(SPEED_INPUT_SCALE, HEADING_INPUT_SCALE)), *([0.0] * 13), 1e-3, 0.0))
        self._machine = ca.machine
        self.guidance = ca.guidance[0]
        """The path-following state (:mod:`wecs_service.control.guidance`, ``G_*``)."""
        self._path: np.ndarray | None = None
        self._path_speed = 0.0
        self._path_start_s = 0.0
        self.path_sample: ReferenceSample | None = None
        """The reference followed in the last :meth:`step_path` (None before)."""

    def reset(self) -> None:
        """Clear every integrator and observer (used on stop/reset), and give the heading
        law back the paper structure's bound (path following sets its own every period)."""
        ca = self.arrays
        pid_reset(ca.pid_heading)
        pid_reset(ca.pid_speed)
        for smc in (ca.smc_heading, ca.smc_speed):
            smc_reset(smc)
            if smc.with_observer:
                observer_reset(smc.obs)
        self._heading_law.limit = DELTA_LIMIT
        self.diag = Diagnostics()
        self.heading_filter.reset()

    def step(self, m: Measurement, ref: ReferenceLike, dt: float) -> tuple[float, float]:
        """One control period of the paper's structure (heading loop only, Δ bounded by
        :data:`DELTA_LIMIT`, the reference sampled in time): valve commands (u_left,
        u_right) in V."""
        nom = self.nominal
        # the fields at once (a NamedTuple's attributes are descriptor calls)
        omega_l, omega_r, heading_meas, yaw_rate, p_l, p_r, roll = m
        yaw_rate_ref = ref.yaw_rate_radps
        ff_l, ff_r, acc = feed_forward(nom, ref.speed_mps, yaw_rate_ref, ref.accel_mps2)
        d = self.diag
        (u_l, u_r, d.omega_ref_left, d.omega_ref_right, d.delta, d.heading_error, d.s_left,
         d.s_right, d.s_heading, d.f_hat_left, d.f_hat_right, d.f_hat_heading,
         d.neurons_left, d.neurons_right, d.neurons_heading, _) = self._walk(
            self._paper, ff_l, ff_r, acc, ref.heading_rad, yaw_rate_ref, 0.0, omega_l,
            omega_r, heading_meas, yaw_rate, roll, p_l, p_r, dt, nom.a)
        return u_l, u_r

    def follow(self, reference: Reference) -> None:
        """Walk ``reference``'s path in path-following mode (:meth:`step_path`), from its
        start pose: the path parameter, the dead-reckoned position and the supervisor
        start afresh (the laws keep their state; :meth:`reset` clears those)."""
        self._path = path_table(reference.segments)
        self._path_cascade = cascade(self.arrays._replace(follow=True, path=self._path),
                                     self._io)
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
        omega_l, omega_r, heading_meas, yaw_rate, p_l, p_r, roll = m
        v_des = self._path_speed if t >= self._path_start_s else 0.0
        d = self.diag
        (u_l, u_r, d.omega_ref_left, d.omega_ref_right, d.delta, d.heading_error, d.s_left,
         d.s_right, d.s_heading, d.f_hat_left, d.f_hat_right, d.f_hat_heading,
         d.neurons_left, d.neurons_right, d.neurons_heading, d.speed_scale) = self._walk(
            self._path_cascade, 0.0, 0.0, 0.0, 0.0, 0.0, v_des, omega_l, omega_r,
            heading_meas, yaw_rate, roll, p_l, p_r, dt, self.nominal.a)
        self.path_sample = self._sample_path(t)
        return u_l, u_r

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


class HeadingFilter:
    """Complementary filter: gyro yaw rate integrated, corrected toward the heading.

    φ̂ ← φ̂ + (ω_z − b̂)·dt + min(1, dt/τ)·e, with e = wrap(φ_meas − φ̂) and the gyro-bias
    estimate b̂ ← b̂ − e·dt/(τ·T_b) (:func:`~wecs_service.control.law_kernels.
    heading_filter`). The output is continuous (unwrapped). Every controller gets the
    same filtered heading, so the comparison stays fair.
    """

    def __init__(self, time_constant_s: float) -> None:
        self._bind(time_constant_s, np.zeros(1), np.zeros(1, dtype=np.int64), np.zeros(1))

    @classmethod
    def on(cls, time_constant_s: float, value: np.ndarray, started: np.ndarray,
           bias: np.ndarray) -> HeadingFilter:
        """The filter on state that others hold (value (1,) rad, started (1,), bias (1,)
        rad/s)."""
        f = cls.__new__(cls)
        f._bind(time_constant_s, value, started, bias)
        return f

    def _bind(self, tau: float, value: np.ndarray, started: np.ndarray,
              bias: np.ndarray) -> None:
        self.tau = tau
        self._value, self._started, self._bias = value, started, bias
        self._update = resolved_entry("heading_filter", heading_filter_step, lambda: (
            np.zeros(1), np.zeros(1), np.zeros(1, dtype=np.int64), 0.0, 0.0, 1e-3, 1.0))

    @property
    def bias(self) -> float:
        """The gyro-bias estimate, rad/s."""
        return float(self._bias[0])

    @property
    def value(self) -> float | None:
        """The filtered heading, rad (None before the first update)."""
        return float(self._value[0]) if self._started[0] else None

    def reset(self) -> None:
        """Back to no heading: the next update takes its sample as it is."""
        self._started[0] = 0

    def update(self, heading: float, yaw_rate: float, dt: float) -> float:
        """One update for the measured heading (rad) and yaw rate (rad/s): φ̂ (rad)."""
        return self._update(self._value, self._bias, self._started, heading, yaw_rate, dt,
                            self.tau)


def load_tuned_pid() -> dict[str, PIDGains]:
    """The shipped ``pid-tuned`` gains (found by ``wecs-experiment --tune pid``)."""
    text = (resources.files("wecs_service") / "tuned" / "pid_tuned.json").read_text()
    data = json.loads(text)
    return {loop: PIDGains(**data["gains"][loop]) for loop in ("speed", "heading")}
