"""Control laws (wecs_service.control): PID, SMC, SMC-SO's RBF observer, the walking
controller — against closed-form answers on the reduced model ω̇ = f₀(ω) + g·u + d."""

from __future__ import annotations

import copy
import math
import pickle
import random

import numpy as np
import pytest

from vehicle_sim.params import PlantParams
from wecs_service.control.law_kernels import (
    Setpoint,
    input_scales,
    pid_arrays,
    pid_kernel,
    smc_arrays,
    smc_kernel,
    walking_kernel,
    wrap,
)
from wecs_service.control.laws import PIDGains, PIDLaw, SlidingModeLaw, SMCGains, sat
from wecs_service.control.nominal import NominalModel
from wecs_service.control.observer import ObserverConfig, RBFObserver
from wecs_service.control.observer_kernel import observer_arrays
from wecs_service.control.walking import (
    CONTROLLERS,
    DELTA_LIMIT,
    HEADING_INPUT_SCALE,
    SPEED_INPUT_SCALE,
    SPEED_OBSERVER,
    HeadingFilter,
    Measurement,
    WalkingController,
    controller_arrays,
    feed_forward,
    wrap_angle,
)
from wecs_service.reference import Reference, ReferenceSample
from wecs_service.scenario import load_scenario

DT = 1e-3
NOMINAL = NominalModel.from_params(PlantParams())
TUNED = {"speed": PIDGains(kp=2.0, ki=1.0, kd=0.0), "heading": PIDGains(kp=3.0, ki=0.5, kd=0.0)}


# --------------------------------------------------------------------------- PID


@pytest.mark.parametrize("e", [0.3, -1.7])
def test_pid_constant_error_closed_form(e: float) -> None:
    """kd = 0, constant e for n steps: ∫e = n·e·dt (the integrator adds e·dt each step,
    this step included), so u_n = −(kp·e + ki·e·n·dt) — while unsaturated."""
    gains = PIDGains(kp=13.0, ki=8.0, kd=0.0)
    law = PIDLaw(gains, limit=1e6)
    for n in range(1, 501):
        u = law.step(e, DT)
        assert u == pytest.approx(-(gains.kp * e + gains.ki * e * n * DT), rel=1e-12)
    assert law.integral == pytest.approx(500 * e * DT, rel=1e-12)


def test_pid_derivative_of_a_ramp() -> None:
    """kp = ki = 0, e = c·t: the filtered derivative (first-order filter, τ_f = 5 ms) of a
    ramp tends to c, so u → −kd·c (after ≫ τ_f; at 0.2 s the lag term is e^(−40) small)."""
    law = PIDLaw(PIDGains(kp=0.0, ki=0.0, kd=0.5), limit=1e6)
    c = 2.0
    for k in range(200):
        u = law.step(c * k * DT, DT)
    assert u == pytest.approx(-0.5 * c, rel=1e-6)


def test_pi_on_first_order_plant_matches_analytic_response() -> None:
    """ẏ = −a y + b u under u = −(kp e + ki ∫e), e = y − r, r = 1, y(0) = 0.

    Continuous: ë + (a + b kp) ė + b ki e = 0; with a = 2, b = 1, kp = 3, ki = 4 the poles
    are −1 and −4 (s² + 5s + 4). e(0) = −1, ė(0) = −a·y(0) − b kp e(0) = 3, so
    e(t) = −(1/3)e^(−t) − (2/3)e^(−4t). The discrete loop (ZOH, exact plant step
    y⁺ = φy + γu, φ = e^(−a dt), γ = b(1 − φ)/a, dt = 1 ms) differs by O(dt·|ė|max) ≈ 3e-3,
    tolerance 5e-3. The discrete closed loop is linear: x_k = (y_k, I_{k−1}) evolves by a
    fixed 2×2 matrix, so x_k = M^k(x_0 − x*) + x* — compared to 1e-9."""
    a, b, kp, ki, r = 2.0, 1.0, 3.0, 4.0, 1.0
    law = PIDLaw(PIDGains(kp=kp, ki=ki, kd=0.0), limit=1e6)
    phi = math.exp(-a * DT)
    gam = b * (1.0 - phi) / a
    n = 5000
    y = 0.0
    ys = np.empty(n + 1)
    ys[0] = y
    for k in range(n):
        u = law.step(y - r, DT)
        y = phi * y + gam * u
        ys[k + 1] = y
    t = np.arange(n + 1) * DT
    y_cont = 1.0 - np.exp(-t) / 3.0 - 2.0 * np.exp(-4.0 * t) / 3.0
    assert float(np.max(np.abs(ys - y_cont))) < 5e-3
    assert ys[-1] == pytest.approx(1.0, abs=0.01)  # e^(−5)/3 = 2.2e-3 left
    # exact discrete closed form: I_k = I_{k−1} + (y_k − r)dt, u_k = −kp(y_k − r) − ki I_k
    # y_{k+1} = φ y_k + γ u_k  →  [y, I]_{k+1 state} = M [y, I_prev] + c
    m = np.array([
        [phi - gam * (kp + ki * DT), -gam * ki],
        [DT, 1.0],
    ])
    c = np.array([gam * (kp + ki * DT) * r, -DT * r])
    x_star = np.linalg.solve(np.eye(2) - m, c)
    assert x_star[0] == pytest.approx(r, rel=1e-12)  # integral action: no offset
    x0 = np.array([0.0, 0.0])
    for k in (1, 10, 100, 1000, 5000):
        xk = np.linalg.matrix_power(m, k) @ (x0 - x_star) + x_star
        assert ys[k] == pytest.approx(xk[0], abs=1e-9)


def test_pid_anti_windup_holds_the_integrator() -> None:
    """kp = 1, ki = 10, limit 1, e = −5: u = 5 + … > 1 saturates in the direction the
    error drives it, so ∫e stays 0 (conditional integration). When the error reverses to
    +0.5 the output leaves saturation at once: u = −(0.5 + 10·0.5·dt) = −0.505. A wound-up
    integrator would have held ∫e = −5·1000·dt = −5 and kept u at +1 for a long time."""
    law = PIDLaw(PIDGains(kp=1.0, ki=10.0, kd=0.0), limit=1.0)
    for _ in range(1000):
        assert law.step(-5.0, DT) == 1.0
    assert law.integral == 0.0
    assert law.step(0.5, DT) == pytest.approx(-(0.5 + 10.0 * 0.5 * DT), rel=1e-12)


def test_pid_integrates_when_saturated_against_the_error() -> None:
    """If the output is saturated but the error pulls it back (e and u of the same sign),
    the integrator keeps running (that unwinds it)."""
    law = PIDLaw(PIDGains(kp=0.0, ki=100.0, kd=0.0), limit=1.0)
    law.integral = -1.0  # u = +100 > limit
    law.step(0.1, DT)
    assert law.integral == pytest.approx(-1.0 + 0.1 * DT, rel=1e-12)


# --------------------------------------------------------------------------- SMC


def test_sat() -> None:
    assert [sat(v) for v in (-3.0, -1.0, -0.25, 0.0, 0.5, 1.0, 7.0)] == [
        -1.0, -1.0, -0.25, 0.0, 0.5, 1.0, 1.0]


def _reduced_loop(d: float, with_observer: bool, duration_s: float = 5.0,
                  omega_ref: float = 3.57) -> dict[str, np.ndarray]:
    """The reduced model ω̇ = −aω + g u + d (NominalModel's a and g) integrated exactly
    over each 1 ms ZOH period, closed by the SMC / SMC-SO speed law at ω_ref = 3.57 rad/s
    (0.2 m/s), starting on the reference. Observer inputs as the walking controller's
    (ω, ω_ref, ω_z,ref)/scale, walking straight (ω_z,ref = 0)."""
    nom = NOMINAL
    obs = RBFObserver(SPEED_OBSERVER) if with_observer else None
    law = SlidingModeLaw(SMCGains(), nom.g, nom.u_max, obs)
    phi = math.exp(-nom.a * DT)
    w = omega_ref
    n = int(round(duration_s / DT))
    out = {k: np.empty(n) for k in ("e", "s", "f_hat", "u")}
    for k in range(n):
        z = [w / SPEED_INPUT_SCALE[0], omega_ref / SPEED_INPUT_SCALE[1], 0.0]
        u = law.step(w - omega_ref, nom.f0(w), 0.0, DT, z)
        w = w * phi + (nom.g * u + d) * (1.0 - phi) / nom.a
        out["e"][k], out["s"][k], out["f_hat"][k], out["u"][k] = w - omega_ref, law.s, \
            law.f_hat, u
    return out


def test_nominal_model_constants() -> None:
    """a = (D_m²/K_ce + B_m)/J = (2.56e-8/5.6e-11 + 0.353)/27.413 = 16.69 1/s,
    g = D_m K_q/(K_ce J U_fs) = 1.6e-4·1e-3/(5.6e-11·27.413·10) = 10.42 rad/s² per V,
    g_φ = 2(r/n_m)/(χB) = 0.112/1.92 = 0.0583."""
    j = 1.28 + 0.5 * 15_000.0 * 0.056**2 / 0.9
    assert NOMINAL.a == pytest.approx((1.6e-4**2 / 5.6e-11 + 0.353) / j, rel=1e-9)
    assert NOMINAL.a == pytest.approx(16.69, rel=1e-3)
    assert NOMINAL.g == pytest.approx(1.6e-4 * 1e-3 / (5.6e-11 * j * 10.0), rel=1e-9)
    assert NOMINAL.g_heading == pytest.approx(0.112 / 1.92, rel=1e-12)
    assert NOMINAL.motor_speed(0.2) == pytest.approx(0.2 / 0.056, rel=1e-12)


@pytest.mark.parametrize("d", [20.0, -20.0])
def test_smc_without_observer_bounded_s_and_slow_error_decay(d: float) -> None:
    """Closed loop (u unsaturated): ė = −k₁e − (k₂+k₃)s − ε sat(s/Φ) + d, so
    ṡ = ė + k₁e = −16 s − 2 sat(s/Φ) + d. Outside the layer s → s* = (|d| − ε)/16·sgn d
    = 1.125·sgn d; inside (|s| < Φ = 0.2) ṡ = d − 26 s. Then ė = −k₁e + ṡ: e decays only
    at k₁ = 0.6 1/s. Closed form with s(0) = 0: s reaches Φ at t₁ = −ln(1 − 26Φ/|d|)/26
    = 11.6 ms, and for T ≫ 1/16 s, e(T) = e^(−k₁T)·[d(e^((k₁−26)t₁) − 1)/(k₁ − 26)
    + 16(s* − Φ)·e^(k₁t₁)/(16 − k₁)] ≈ 0.058 at T = 5 s. Tolerance 5 % (the 1 ms sampling
    shifts the fast rates by O(26·dt))."""
    k1, kk, eps, phi_b = 0.6, 16.0, 2.0, 0.2
    r = _reduced_loop(d, with_observer=False)
    sgn = math.copysign(1.0, d)
    s_star = (abs(d) - eps) / kk * sgn
    assert np.max(np.abs(r["s"])) <= abs(s_star) * 1.01
    assert r["s"][-1] == pytest.approx(s_star, rel=1e-3)
    assert np.max(np.abs(r["u"])) < NOMINAL.u_max  # the closed form assumes no clamp
    t1 = -math.log(1.0 - 26.0 * phi_b / abs(d)) / 26.0
    bracket = d * (math.exp((k1 - 26.0) * t1) - 1.0) / (k1 - 26.0) + kk * (
        s_star - phi_b * sgn) * math.exp(k1 * t1) / (kk - k1)
    e_T = math.exp(-k1 * 5.0) * bracket
    assert abs(e_T) == pytest.approx(0.058, rel=0.02)
    assert r["e"][-1] == pytest.approx(e_T, rel=0.05)
    # e → 0 but slowly: after 5 s still ≈ 6 % of its peak
    assert abs(r["e"][-1]) < 0.1 * np.max(np.abs(r["e"]))
    assert abs(r["e"][-1]) > 0.03
    assert np.all(r["f_hat"] == 0.0)


@pytest.mark.parametrize("d", [20.0, -20.0])
def test_smc_so_learns_the_constant_disturbance(d: float) -> None:
    """SMC-SO: ṡ = −26 s + d − F̂ in the layer, Ŵ̇ = Γ(h s − σŴ). At rest every weight is
    w_j = h_j s/σ, so F̂ = (Σh_j²/σ)·s and d = (26 + Σh²/σ)s: F̂/d = Σh²/(26σ + Σh²)
    ≥ 1/(1 + 26·1e-3) = 0.975 when Σh² ≥ 1 (a unit sits at the operating point). F̂ has the
    SAME sign as d (u = (… − F̂)/g cancels +d). Convergence: s² + 26s + Γh² poles
    (−4.7, −21.3) 1/s, so 5 s is plenty. The error converges faster than without it."""
    so = _reduced_loop(d, with_observer=True)
    smc = _reduced_loop(d, with_observer=False)
    f_hat = so["f_hat"][-1]
    assert math.copysign(1.0, f_hat) == math.copysign(1.0, d)
    assert f_hat == pytest.approx(d, rel=0.05)
    assert f_hat / d > 0.97
    iae_so = float(np.sum(np.abs(so["e"]))) * DT
    iae_smc = float(np.sum(np.abs(smc["e"]))) * DT
    assert iae_so < 0.5 * iae_smc
    assert abs(so["e"][-1]) < abs(smc["e"][-1])
    assert abs(so["s"][-1]) < 0.05 * abs(smc["s"][-1])


def test_smc_so_equilibrium_matches_sigma_modification() -> None:
    """At the end of a long run F̂ equals (Σh²/σ)·s exactly as derived above (to 1 %),
    checked against the observer's own units at the final input."""
    d = 20.0
    nom = NOMINAL
    obs = RBFObserver(SPEED_OBSERVER)
    law = SlidingModeLaw(SMCGains(), nom.g, nom.u_max, obs)
    phi = math.exp(-nom.a * DT)
    w_ref = 3.57
    w = w_ref
    z = [0.0, 0.0, 0.0]
    for _ in range(8000):
        z = [w / SPEED_INPUT_SCALE[0], w_ref / SPEED_INPUT_SCALE[1], 0.0]
        u = law.step(w - w_ref, nom.f0(w), 0.0, DT, z)
        w = w * phi + (nom.g * u + d) * (1.0 - phi) / nom.a
    h = obs.activations(z)
    sum_h2 = sum(x * x for x in h)
    assert law.f_hat == pytest.approx(sum_h2 / SPEED_OBSERVER.leakage * law.s, rel=0.01)


def test_smc_so_needs_observer_inputs() -> None:
    law = SlidingModeLaw(SMCGains(), 1.0, 10.0, RBFObserver(ObserverConfig()))
    with pytest.raises(ValueError):
        law.step(0.1, 0.0, 0.0, DT)


# --------------------------------------------------------------------------- observer


def _cfg(**kw: float | int) -> ObserverConfig:
    base: dict[str, float | int] = dict(n_inputs=3, width=0.6, add_distance=0.5,
                                        add_error=0.01, merge_distance=0.2,
                                        max_neurons=16, gain=100.0, leakage=1e-3,
                                        centre_rate=2e-4, max_weight=1e3)
    base.update(kw)
    return ObserverConfig(**base)  # type: ignore[arg-type]


def test_gaussian_activation_eq16() -> None:
    """h = exp(−‖z − c‖²/(2b²)): at distance 0.6 = b, h = e^(−1/2)."""
    obs = RBFObserver(_cfg(width=0.6))
    assert obs.activations([0.6, 0.0, 0.0]) == [pytest.approx(math.exp(-0.5), rel=1e-12)]
    assert obs.activations([0.0, 0.0, 0.0]) == [1.0]


def test_far_sample_with_large_s_adds_a_unit_with_zero_weight() -> None:
    """eq. 17: nearest centre (the origin) at distance 1 > δ = 0.5 and |s| = 0.5 > 0.01:
    a unit is added AT the sample with weight 0, so F̂ at that instant is unchanged
    (dt = 0 isolates the structure step from the weight law)."""
    obs = RBFObserver(_cfg())
    obs.weights = [2.0]
    z = [1.0, 0.0, 0.0]
    before = obs.estimate(z)
    assert before == pytest.approx(2.0 * math.exp(-1.0 / 0.72), rel=1e-12)
    obs.update(z, 0.5, 0.0)
    assert obs.n_neurons == 2 and obs.added == 1
    assert obs.centres[-1] == z
    assert obs.weights[-1] == 0.0
    assert obs.estimate(z) == pytest.approx(before, rel=1e-12)
    # with a real period the new unit then learns with the normalised law:
    # w = Γ·dt·h·s/Σh², h = 1 for the new unit, h₀ = exp(−1/0.72) for the old one
    # (|s| = 0.25 is inside the learning clip)
    obs.update(z, 0.25, DT)
    sum_h2 = 1.0 + math.exp(-1.0 / 0.72) ** 2
    assert obs.weights[-1] == pytest.approx(100.0 * DT * 0.25 / sum_h2, rel=1e-12)


def test_no_unit_for_a_near_sample_or_a_small_error() -> None:
    obs = RBFObserver(_cfg())
    obs.update([0.3, 0.0, 0.0], 0.5, 0.0)  # closer than δ
    assert obs.n_neurons == 1
    # the winner moved toward the sample by centre_rate: c = 2e-4·0.3
    assert obs.centres[0][0] == pytest.approx(2e-4 * 0.3, rel=1e-12)
    obs.update([2.0, 0.0, 0.0], 0.005, 0.0)  # far, but |s| < add_error
    assert obs.n_neurons == 1


def test_observer_copies_and_pickles_learn_on_identically() -> None:
    """An observer (its kernels' entry points and input view are rebuilt, not copied)
    survives deepcopy and pickle: the copies go on exactly as the original."""
    obs = RBFObserver(_cfg())
    for i in range(5):
        obs.update([0.8 * i, 0.1, -0.2], 0.4, DT)
    copies = [obs, copy.deepcopy(obs), pickle.loads(pickle.dumps(obs))]
    runs = []
    for o in copies:
        run = []
        for i in range(20):
            z = [0.3 * i, -0.1, 0.05 * i]
            run.append(o.estimate(z))
            o.update(z, 0.2 - 0.03 * i, DT)
        runs.append((run, o.centres, o.weights, o.added, o.merged))
    assert runs[0] == runs[1] == runs[2]
    assert copies[1]._z_flat.obj is copies[1]._z  # the copy writes its own input array


def test_never_more_than_max_neurons() -> None:
    obs = RBFObserver(_cfg(max_neurons=4))
    for i in range(1, 20):
        obs.update([float(i), 0.0, 0.0], 1.0, DT)
        assert obs.n_neurons <= 4
    assert obs.n_neurons == 4 and obs.added == 3


def test_merge_puts_one_unit_at_the_midpoint_with_summed_weight() -> None:
    """eq. 18: σ̄ = (σ_p + σ_q)/2, and the weights add."""
    obs = RBFObserver(_cfg())
    obs.centres = [[0.0, 0.0, 0.0], [1.0, 2.0, -1.0], [0.5, 0.5, 0.5]]
    obs.weights = [1.0, 2.0, 3.0]
    obs.merge(0, 2)
    assert obs.n_neurons == 2 and obs.merged == 1
    assert [0.25, 0.25, 0.25] in obs.centres
    i = obs.centres.index([0.25, 0.25, 0.25])
    assert obs.weights[i] == 4.0
    assert obs.centres[1 - i] == [1.0, 2.0, -1.0] and obs.weights[1 - i] == 2.0


def test_update_merges_centres_that_move_within_merge_distance() -> None:
    """Centres at 0 and 0.25 (> ω₁ = 0.2 apart). Sample z = 0.1 (x axis): the winner is the
    origin (0.1 < 0.15); with centre_rate 0.6 it moves to 0.06, now 0.19 < 0.2 from the
    other → they merge at (0.06 + 0.25)/2 = 0.155 with weight 1 + 2 = 3."""
    obs = RBFObserver(_cfg(centre_rate=0.6))
    obs.centres = [[0.0, 0.0, 0.0], [0.25, 0.0, 0.0]]
    obs.weights = [1.0, 2.0]
    obs.update([0.1, 0.0, 0.0], 0.0, 0.0)
    assert obs.n_neurons == 1 and obs.merged == 1
    assert obs.centres[0][0] == pytest.approx(0.155, rel=1e-12)
    assert obs.weights[0] == pytest.approx(3.0, rel=1e-12)


def test_weights_bounded_by_projection_under_random_s() -> None:
    """With a large gain and |s| = 10 of random sign, every |w| ≤ max_weight always."""
    obs = RBFObserver(_cfg(gain=1e4, max_weight=5.0))
    rng = random.Random(0)
    for _ in range(5000):
        obs.update([0.0, 0.0, 0.0], rng.choice((-10.0, 10.0)), DT)
        assert all(abs(w) <= 5.0 for w in obs.weights)


def test_sigma_modification_bounds_the_weight() -> None:
    """Single unit at z (h = 1), no projection: w⁺ = (1 − Γdtσ)w + Γdt·s. With constant
    s₀ the fixed point is w* = s₀/σ; with |s| ≤ s₀ of any sign, |w| ≤ Γdt s₀/(Γdtσ) = s₀/σ
    for ever (geometric series). Γ = 100, σ = 1 → Γdtσ = 0.1, s₀ = 2 → bound 2."""
    cfg = _cfg(gain=100.0, leakage=1.0, max_weight=1e12, learn_error_max=1e12)
    obs = RBFObserver(cfg)
    rng = random.Random(1)
    for _ in range(20_000):
        obs.update([0.0, 0.0, 0.0], rng.choice((-2.0, 2.0)), DT)
        assert abs(obs.weights[0]) <= 2.0 + 1e-12
    obs = RBFObserver(cfg)
    for _ in range(500):  # 0.9^500 ≈ 1e-23
        obs.update([0.0, 0.0, 0.0], 2.0, DT)
    assert obs.weights[0] == pytest.approx(2.0 / 1.0, rel=1e-9)


def test_weight_law_learns_from_clipped_s() -> None:
    """The weight law uses s clipped to ±learn_error_max: one period at h = 1 from w = 0
    gives w = Γ·dt·sat(s/s_max)·s_max, i.e. 100·1e-3·0.3 = 0.03 for s = 5 and −0.03 for −5."""
    for s_val in (5.0, -5.0):
        obs = RBFObserver(_cfg(learn_error_max=0.3))
        obs.update([0.0, 0.0, 0.0], s_val, DT)
        assert obs.weights[0] == pytest.approx(math.copysign(100.0 * DT * 0.3, s_val),
                                               rel=1e-12)


def test_observer_reset() -> None:
    obs = RBFObserver(_cfg(), initial_centre=[0.1, 0.2, 0.3])
    obs.update([2.0, 0.0, 0.0], 1.0, DT)
    obs.reset()
    assert obs.centres == [[0.1, 0.2, 0.3]] and obs.weights == [0.0] and obs.added == 0
    with pytest.raises(ValueError):
        RBFObserver(_cfg(), initial_centre=[0.0, 0.0])


# --------------------------------------------------------------------------- walking


def _ref(heading: float = 0.0, speed: float = 0.0, yaw_rate: float = 0.0) -> ReferenceSample:
    return ReferenceSample(t=0.0, x_m=0.0, y_m=0.0, heading_rad=heading, speed_mps=speed,
                           yaw_rate_radps=yaw_rate, accel_mps2=0.0, yaw_accel_radps2=0.0)


def _controller(name: str) -> WalkingController:
    return WalkingController(name, NOMINAL, tuned=TUNED if name == "pid-tuned" else None)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_zero_error_zero_reference_gives_zero_command(name: str) -> None:
    ctl = _controller(name)
    m = Measurement(omega_left=0.0, omega_right=0.0, heading=0.0, yaw_rate=0.0)
    for _ in range(50):
        u_l, u_r = ctl.step(m, _ref(), DT)
        assert u_l == 0.0 and u_r == 0.0
    assert ctl.diag.delta == 0.0


def test_unknown_controller_name() -> None:
    with pytest.raises(ValueError) as info:
        WalkingController("lqr", NOMINAL)
    msg = str(info.value)
    assert "lqr" in msg
    for name in CONTROLLERS:
        assert name in msg


@pytest.mark.parametrize("name", CONTROLLERS)
def test_heading_left_of_reference_turns_right(name: str) -> None:
    """Heading 1e-4 rad left of the reference (e_φ > 0) must give ω_ref,R − ω_ref,L < 0
    (a right turn, ω_z < 0) and so u_R < u_L from standstill.

    First step values: PID (paper gains) Δ = −(13 e + 8 e dt) (the filtered derivative
    starts at 0), ω_ref,R − ω_ref,L = 2Δ. SMC/SMC-SO (F̂ = 0 at start): s = e(1 + k₁dt),
    Δ = −(k₁e + 16 s + 2 s/Φ)/g_φ with g_φ = 0.0583."""
    e = 1e-4
    ctl = _controller(name)
    m = Measurement(omega_left=0.0, omega_right=0.0, heading=e, yaw_rate=0.0)
    u_l, u_r = ctl.step(m, _ref(heading=0.0), DT)
    diff = ctl.diag.omega_ref_right - ctl.diag.omega_ref_left
    assert diff < 0.0
    assert u_r < u_l
    assert ctl.diag.heading_error == pytest.approx(e, rel=1e-12)
    if name == "pid":
        assert diff == pytest.approx(2.0 * -(13.0 * e + 8.0 * e * DT), rel=1e-9)
    elif name == "pid-tuned":
        assert diff == pytest.approx(2.0 * -(3.0 * e + 0.5 * e * DT), rel=1e-9)
    else:
        s = e * (1.0 + 0.6 * DT)
        delta = -(0.6 * e + 16.0 * s + 2.0 * s / 0.2) / NOMINAL.g_heading
        assert abs(delta) < DELTA_LIMIT
        assert diff == pytest.approx(2.0 * delta, rel=1e-9)


@pytest.mark.parametrize("name", CONTROLLERS)
def test_heading_right_of_reference_turns_left(name: str) -> None:
    ctl = _controller(name)
    m = Measurement(omega_left=0.0, omega_right=0.0, heading=-1e-4, yaw_rate=0.0)
    ctl.step(m, _ref(heading=0.0), DT)
    assert ctl.diag.omega_ref_right - ctl.diag.omega_ref_left > 0.0


def test_feed_forward_track_speeds_of_a_turn() -> None:
    """Zero heading error, reference v = 0.2 m/s and ω_z = 0.05 rad/s: the motor-speed
    references are the kinematic ones, V_L,R = v ∓ ω_z χB/2 = 0.2 ∓ 0.048 m/s, divided by
    r/n_m = 0.056 (Δ = 0 on the first step, as the error is 0)."""
    ctl = _controller("smc")
    m = Measurement(omega_left=0.0, omega_right=0.0, heading=0.0, yaw_rate=0.0)
    ctl.step(m, _ref(speed=0.2, yaw_rate=0.05), DT)
    assert ctl.diag.omega_ref_left == pytest.approx((0.2 - 0.05 * 1.92 / 2) / 0.056, rel=1e-9)
    assert ctl.diag.omega_ref_right == pytest.approx((0.2 + 0.05 * 1.92 / 2) / 0.056,
                                                     rel=1e-9)


def test_wrap_angle() -> None:
    assert wrap_angle(3.0 * math.pi / 2.0) == pytest.approx(-math.pi / 2.0, abs=1e-12)
    assert wrap_angle(-3.0 * math.pi / 2.0) == pytest.approx(math.pi / 2.0, abs=1e-12)
    assert wrap_angle(0.1 + 8.0 * math.pi) == pytest.approx(0.1, abs=1e-12)
    assert wrap_angle(-0.1) == pytest.approx(-0.1, abs=1e-15)


def test_wrap_angle_range_edge() -> None:
    for a in (math.pi, -math.pi, 3.0 * math.pi):
        assert wrap_angle(a) == pytest.approx(math.pi, abs=1e-12)


def test_heading_filter_converges_to_a_constant_heading() -> None:
    """Zero yaw rate, constant measurement φ_m = 0.04 rad after starting at 0 (inside
    HEADING_JUMP_RAD): the residual ε = φ_m − φ̂ obeys ε'' + ε'/τ + ε/(τ·T_b) = 0 with
    ε(0) = φ_m and ε'(0) = −ε(0)/τ (b̂ = 0 at the start): ε = A·e^(p₁t) + B·e^(p₂t) over
    the two real roots, up to the discretisation at dt/τ = 0.005; the bias estimate
    returns to zero."""
    from wecs_service.control.law_kernels import BIAS_TIME_S

    tau = 0.2
    root = math.sqrt(1.0 / tau**2 - 4.0 / (tau * BIAS_TIME_S))
    p1, p2 = (-1.0 / tau + root) / 2.0, (-1.0 / tau - root) / 2.0  # slow, fast
    step = 0.04
    b = (-step / tau - step * p1) / (p2 - p1)
    a = step - b
    f = HeadingFilter(tau)
    assert f.update(0.0, 0.0, DT) == 0.0  # first call: the measurement itself
    v = 0.0
    for n in range(1, 40_001):
        v = f.update(step, 0.0, DT)
        if n in (100, 400, 1600, 5000, 20_000):
            t = n * DT
            eps = a * math.exp(p1 * t) + b * math.exp(p2 * t)
            assert step - v == pytest.approx(eps, abs=0.01 * step), n
    assert v == pytest.approx(step, abs=1e-5) and abs(f.bias) < 1e-5


@pytest.mark.parametrize("bias", [0.02, -0.01])
def test_heading_filter_estimates_the_gyro_bias(bias: float) -> None:
    """A gyro reading ω + b on a machine turning at 0.1 rad/s: the bias estimate settles
    on b and the filtered heading on the true one; a filter without the estimate (b̂ held
    at 0, the filter of the paper structure before) stays b·τ off."""
    tau = 0.2
    f = HeadingFilter(tau)
    plain = 0.0
    for k in range(40_001):  # 40 s, eight times the estimate's time constant
        phi = 0.1 * k * DT
        v = f.update(wrap_angle(phi), 0.1 + bias, DT)
        plain = phi if k == 0 else (plain + (0.1 + bias) * DT
                                    + DT / tau * wrap_angle(phi - plain - (0.1 + bias) * DT))
    assert f.bias == pytest.approx(bias, rel=1e-3)
    assert v - phi == pytest.approx(0.0, abs=1e-5)
    assert plain - phi == pytest.approx(bias * tau, rel=0.01)


def test_heading_filter_takes_a_heading_jump_as_it_is() -> None:
    """A heading signal that jumps by more than HEADING_JUMP_RAD (a lockstep run's first
    period sees 0 before the sensor's first sample; a re-initialised sensor): the filter
    takes the new heading at once and its bias estimate learns nothing from the jump;
    a residual inside the bound is filtered as usual."""
    from wecs_service.control.law_kernels import HEADING_JUMP_RAD

    f = HeadingFilter(0.2)
    f.update(0.0, 0.0, DT)
    assert f.update(0.46, 0.0, DT) == pytest.approx(0.46)
    assert f.bias == 0.0
    for _ in range(1000):
        f.update(0.46, 0.0, DT)
    assert f.value == pytest.approx(0.46) and f.bias == 0.0
    small = 0.8 * HEADING_JUMP_RAD
    v = f.update(0.46 + small, 0.0, DT)
    assert v == pytest.approx(0.46 + small * DT / 0.2) and f.bias < 0.0


def test_heading_filter_integrates_the_yaw_rate_and_stays_unwrapped() -> None:
    """Measured heading (wrapped) and gyro consistent with φ = 3 + 1·t: the prediction
    v + ω dt lands exactly on the new heading, so the filter follows it with zero error
    and keeps going past π (unwrapped): after 1 s, 4.0 rad."""
    f = HeadingFilter(0.2)
    v = f.update(3.0, 1.0, DT)
    for k in range(1, 1001):
        v = f.update(wrap_angle(3.0 + k * DT), 1.0, DT)
    assert v == pytest.approx(4.0, abs=1e-9)
    # with a huge τ the correction vanishes and the output is the gyro's integral (kept
    # inside HEADING_JUMP_RAD of the measurement, beyond which it would be taken)
    g = HeadingFilter(1e12)
    g.update(0.0, 0.0, DT)
    for _ in range(1000):
        w = g.update(0.0, 0.03, DT)
    assert w == pytest.approx(0.03, rel=1e-9)


def test_walking_controller_reset_clears_state() -> None:
    ctl = _controller("smc-so")
    m = Measurement(omega_left=1.0, omega_right=2.0, heading=0.01, yaw_rate=0.0,
                    pressure_left=2.0, pressure_right=3.0)
    first = ctl.step(m, _ref(speed=0.1), DT)
    for _ in range(100):
        ctl.step(m, _ref(speed=0.1), DT)
    ctl.reset()
    assert ctl.step(m, _ref(speed=0.1), DT) == pytest.approx(first, rel=1e-12)


# ----------------------------------------------- one kernel: N = 1 wrappers vs N = 64 columns

COLUMNS = 64


def test_pid_wrapper_is_one_column_of_the_kernel() -> None:
    """64 PIDLaw (random gains and bounds) against pid_kernel on 64 columns: the same
    outputs, integrators and derivatives bit for bit, over random errors with
    saturation and NaN (clamped as Python's max(-lim, min(lim, u)): NaN → +lim)."""
    rng = np.random.default_rng(21)
    gains = [PIDGains(*rng.uniform(0.0, 15.0, 3), rng.uniform(1e-3, 1e-2))
             for _ in range(COLUMNS)]
    limits = rng.uniform(0.1, 10.0, COLUMNS)
    laws = [PIDLaw(g, float(lim)) for g, lim in zip(gains, limits, strict=True)]
    p = pid_arrays(gains, 1.0)
    p.limit[:] = limits
    for k in range(300):
        e = rng.normal(0.0, 2.0, COLUMNS)
        if k % 50 == 7:
            e[::5] = np.nan
        pid_kernel(p, e, DT)
        want = [law.step(float(x), DT) for law, x in zip(laws, e, strict=True)]
        np.testing.assert_array_equal(p.out, want)
        np.testing.assert_array_equal(p.integral, [law.integral for law in laws])
        np.testing.assert_array_equal(p.derivative, [law.derivative for law in laws])
    assert laws[0].output == p.out[0]
    nan = PIDLaw(gains[0], 3.0)
    assert nan.step(math.nan, DT) == 3.0


@pytest.mark.parametrize("with_observer", [False, True], ids=["smc", "smc-so"])
def test_smc_wrapper_is_one_column_of_the_kernel(with_observer: bool) -> None:
    """64 SlidingModeLaw (with an RBFObserver each for SMC-SO) against smc_kernel on 64
    columns: outputs, s, F̂, ∫e and the observers' layers bit for bit, over random
    errors, drifts and (random-walk) observer inputs, with saturation."""
    rng = np.random.default_rng(22)
    cfg = SPEED_OBSERVER
    g = NOMINAL.g
    limits = rng.uniform(0.5, 10.0, COLUMNS)
    obs = [RBFObserver(cfg) if with_observer else None for _ in range(COLUMNS)]
    laws = [SlidingModeLaw(SMCGains(), g, float(lim), o)
            for lim, o in zip(limits, obs, strict=True)]
    p = smc_arrays(SMCGains(), g, 1.0, COLUMNS,
                   observer_arrays(cfg, COLUMNS) if with_observer else None)
    p.limit[:] = limits
    z = np.zeros((COLUMNS, cfg.n_inputs))
    for _ in range(400):
        e = rng.normal(0.0, 0.5, COLUMNS)
        f0 = rng.normal(0.0, 20.0, COLUMNS)
        ref_rate = float(rng.normal(0.0, 1.0))
        z = 0.98 * z + rng.normal(0.0, 0.1, (COLUMNS, cfg.n_inputs))
        smc_kernel(p, e, f0, ref_rate, DT, z)
        want = [law.step(float(e[j]), float(f0[j]), ref_rate, DT, z[j].tolist())
                for j, law in enumerate(laws)]
        np.testing.assert_array_equal(p.u, want)
        np.testing.assert_array_equal(p.s, [law.s for law in laws])
        np.testing.assert_array_equal(p.f_hat, [law.f_hat for law in laws])
        np.testing.assert_array_equal(p.integral, [law.integral for law in laws])
    if with_observer:
        for j, o in enumerate(obs):
            assert o is not None
            n = o.n_neurons
            assert p.obs.n[j] == n
            np.testing.assert_array_equal(p.obs.w[j, :n], o.weights)
            np.testing.assert_array_equal(p.obs.c[j, :n], o.centres)
            assert (p.obs.added[j], p.obs.merged[j]) == (o.added, o.merged)
        assert p.obs.added.sum() > COLUMNS  # the layers grew
        assert np.any(p.f_hat != 0.0)
    else:
        assert np.all(p.f_hat == 0.0)


def _cascade_columns(name: str, follow: bool) -> None:
    """64 WalkingController against walking_kernel on 64 columns of controller_arrays,
    each column with its own random measurements (a random walk about walking at
    0.2 m/s, on a roll about a cross slope of 0.15 rad): valve commands, diagnostics,
    the heading filter and (path following) the guidance state, its slope creep included,
    and the reference followed, bit for bit."""
    rng = np.random.default_rng(23 + CONTROLLERS.index(name) + 10 * follow)
    machine = PlantParams()
    ref = Reference.from_spec(load_scenario("curve").reference)
    ctrls = [WalkingController(name, NOMINAL, tuned=TUNED, machine=machine)
             for _ in range(COLUMNS)]
    ca = controller_arrays(name, NOMINAL, COLUMNS, TUNED, ref if follow else None, machine)
    if follow:
        for c in ctrls:
            c.follow(ref)
    n = COLUMNS
    omega = np.full((2, n), 3.5)
    heading, yaw_rate = np.zeros(n), np.zeros(n)
    roll = np.full(n, -0.15)
    pressure = np.full((2, n), 5.0)
    u, omega_ref = np.zeros((2, n)), np.zeros((2, n))
    f_hat, neurons = np.zeros((3, n)), np.zeros((3, n))
    ref_out, scale = np.zeros((4, n)), np.zeros(n)
    speed_scale, heading_scale = input_scales(SPEED_INPUT_SCALE, HEADING_INPUT_SCALE)
    for k in range(300):
        t = k * DT
        omega += rng.normal(0.0, 0.05, (2, n))
        heading += rng.normal(0.0, 2e-3, n)
        yaw_rate = rng.normal(0.0, 0.02, n)
        roll = -0.15 + rng.normal(0.0, 5e-3, n)
        pressure += rng.normal(0.0, 0.3, (2, n))
        r = ref.sample(t)
        v_des = ref.speed_mps if t >= ref.start_time_s else 0.0
        sp = Setpoint(*feed_forward(NOMINAL, r.speed_mps, r.yaw_rate_radps, r.accel_mps2),
                      r.heading_rad, r.yaw_rate_radps, v_des)
        walking_kernel(ca, 0, sp, omega, heading, yaw_rate, roll, pressure, DT, NOMINAL.a,
                       speed_scale, heading_scale, u, omega_ref, f_hat, neurons, ref_out,
                       scale)
        for j, c in enumerate(ctrls):
            m = Measurement(omega[0, j], omega[1, j], heading[j], yaw_rate[j],
                            pressure[0, j], pressure[1, j], roll[j])
            got = c.step_path(m, t, DT) if follow else c.step(m, r, DT)
            assert got == (u[0, j], u[1, j])
            d = c.diag
            assert (d.omega_ref_left, d.omega_ref_right) == (omega_ref[0, j], omega_ref[1, j])
            assert (d.f_hat_left, d.f_hat_right, d.f_hat_heading) == tuple(f_hat[:, j])
            assert (d.neurons_left, d.neurons_right, d.neurons_heading) == tuple(neurons[:, j])
            assert d.heading_error == ca.e_phi[j]
            assert c.heading_filter.value == ca.hf_value[j]
            if follow:
                np.testing.assert_array_equal(c.guidance, ca.guidance[j])
                s = c.path_sample
                assert s is not None
                assert (s.x_m, s.y_m, s.heading_rad, s.speed_mps) == tuple(ref_out[:, j])
                assert d.speed_scale == scale[j]
    assert np.all(np.abs(u) <= NOMINAL.u_max)
    assert np.any(u != 0.0)


@pytest.mark.parametrize("follow", [False, True], ids=["paper", "path"])
@pytest.mark.parametrize("name", CONTROLLERS)
def test_walking_controller_is_one_column_of_the_cascade(name: str, follow: bool) -> None:
    _cascade_columns(name, follow)


def test_kernel_wrap_is_wrap_angle() -> None:
    for x in (-7.0, -math.pi, 0.0, math.pi, 3.5, 100.0, -1e3):
        assert wrap(x) == wrap_angle(x)


@pytest.mark.parametrize("follow", [False, True], ids=["paper", "path"])
@pytest.mark.parametrize("name", CONTROLLERS)
def test_reset_controller_runs_as_a_new_one(name: str, follow: bool) -> None:
    """After a run, reset() (and follow() again) gives the commands and diagnostics of a
    new controller, bit for bit: every integrator, filter, observer layer and the
    heading filter of the cascade's arrays back at rest."""
    ref = Reference.from_spec(load_scenario("curve").reference)
    rng = np.random.default_rng(5)
    ms = [Measurement(*rng.normal(3.5, 0.2, 2), rng.normal(0.0, 0.02), rng.normal(0.0, 0.01),
                      *rng.normal(5.0, 1.0, 2)) for _ in range(300)]

    def run(c: WalkingController) -> list[tuple[object, ...]]:
        if follow:
            c.follow(ref)
        out: list[tuple[object, ...]] = []
        for k, m in enumerate(ms):
            t = k * DT
            u = c.step_path(m, t, DT) if follow else c.step(m, ref.sample(t), DT)
            out.append((u, tuple(vars(c.diag).values())))
        return out

    used = WalkingController(name, NOMINAL, tuned=TUNED, machine=PlantParams())
    first = run(used)
    used.reset()
    assert run(used) == first == run(WalkingController(name, NOMINAL, tuned=TUNED,
                                                       machine=PlantParams()))


def test_yaw_rate_input_scale_is_the_largest_yaw_rate_the_machine_walks() -> None:
    """The speed observers' ω_z,ref is normalised by its range, κ·v_max(κ) over the
    speed–curvature envelope of the nominal machine: largest at the tightest curvature
    the envelope covers (inner track at standstill), 0.090 rad/s."""
    from wecs_service.control.envelope import max_speed, tightest_curvature
    from wecs_service.machine import MachineParams

    m = MachineParams()
    top = tightest_curvature(m)
    yaw = [k * max_speed(m, k) for k in np.linspace(0.01, top, 60)]
    assert max(yaw) == pytest.approx(top * max_speed(m, top), rel=1e-9)
    assert SPEED_INPUT_SCALE[2] == pytest.approx(max(yaw), rel=0.01)


def test_observer_input_scales_must_match_what_the_kernel_fills() -> None:
    """The cascade kernel fills three inputs per speed observer (ω, ω_ref, ω_z,ref) and two
    for the heading observer (e_φ, ω_z,ref); a scale tuple of another length, e.g. a
    pressure input put back in the scale only, is refused rather than silently ignored."""
    speed, heading = input_scales(SPEED_INPUT_SCALE, HEADING_INPUT_SCALE)
    assert speed.shape == (3,) and heading.shape == (2,)
    with pytest.raises(ValueError, match="speed observer input scale has 4 entries"):
        input_scales((*SPEED_INPUT_SCALE, 20.0), HEADING_INPUT_SCALE)
    with pytest.raises(ValueError, match="heading observer input scale has 1 entries"):
        input_scales(SPEED_INPUT_SCALE, HEADING_INPUT_SCALE[:1])
