"""The simulated vehicle (vehicle_sim.params, plant, roadway) against physics.

Every expected value is derived in a comment from the equations of docs/model.md and the
paper (eq. 6–14); the plant is driven open loop (constant valve commands, roughness 0
unless the test is about the roadway). Plant time per test stays at a few seconds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_sim import plant_kernel
from vehicle_sim.params import (
    PlantParams,
    common_mode_inertia,
    hydraulic_damping_ratio,
    hydraulic_natural_frequency,
    steering_mode_inertia,
)
from vehicle_sim.plant import PHI, PL, PR, TL, TR, VXL, VXR, WL, WR, XL, XR, Plant, X, Y
from vehicle_sim.roadway import (
    SLOPE_RMS,
    WAVELENGTH_MAX_M,
    WAVELENGTH_MIN_M,
    Roadway,
    slip_factor,
    step_load_torque,
)
from wecs_service.scenario import DisturbanceSpec

FLAT = DisturbanceSpec(roughness=0.0)
DT = 1e-3


def _settle(plant: Plant, u_left: float, u_right: float, duration_s: float,
            dt: float = DT) -> None:
    for _ in range(int(round(duration_s / dt))):
        plant.step(u_left, u_right, dt)


def _orifice_slope(p: PlantParams, x: float, pres: float) -> float:
    """K_c = −∂q/∂p of q = K_u·x·sqrt((P_s − p)/P_s) for x > 0:
    K_c = K_u·x/(2·P_s·sqrt(1 − p/P_s)), m³/(s·Pa)."""
    ps = p.supply_pressure
    return p.rated_flow * x / (2.0 * ps * math.sqrt(1.0 - pres / ps))


# --------------------------------------------------------------------------- eq. 9–10


def test_hydraulic_frequency_and_damping_formulas_by_hand() -> None:
    p = PlantParams()
    # common-mode inertia (docs/model.md, slip 4): J = J_m + (M/2)(r/n_m)²/η
    #   = 1.28 + 7500·(0.28/5)²/0.9 = 1.28 + 7500·0.003136/0.9 = 1.28 + 26.1333 = 27.4133
    j_cm = 1.28 + 0.5 * 15_000.0 * (0.28 / 5.0) ** 2 / 0.9
    assert j_cm == pytest.approx(27.41333, rel=1e-5)
    assert common_mode_inertia(p) == pytest.approx(j_cm, rel=1e-12)
    # steering mode: J_m + 2·I_z/(χ·B²)·(r/n_m)²/η = 1.28 + 2·5e4/(1.2·2.56)·0.003136/0.9
    j_st = 1.28 + 2.0 * 5e4 / (1.2 * 1.6**2) * (0.28 / 5.0) ** 2 / 0.9
    assert steering_mode_inertia(p) == pytest.approx(j_st, rel=1e-12)
    # eq. 9 corrected (J to the first power): ω_h = sqrt(4 β_e D_m² / (V_t J))
    #   = sqrt(4·1.7e9·2.56e-8 / (2e-3·27.4133)) = sqrt(174.08/0.054827) = 56.35 rad/s
    w_h = math.sqrt(4.0 * 1.7e9 * (1.6e-4) ** 2 / (2e-3 * j_cm))
    assert 56.0 < w_h < 59.0
    assert hydraulic_natural_frequency(p, j_cm) == pytest.approx(w_h, rel=1e-12)
    # J² (the paper's typo) would give sqrt(174.08/(2e-3·27.41²)) = 10.8 rad/s: not this
    assert hydraulic_natural_frequency(p, j_cm) > 50.0
    # eq. 10 with K_ce = K_c + C_m = 5.6e-11:
    #   (K_ce/D_m)·sqrt(β_e J/V_t) + (B_m/(4 D_m))·sqrt(V_t/(β_e J))
    k_ce = 4.6e-11 + 1e-11
    zeta = (k_ce / 1.6e-4) * math.sqrt(1.7e9 * j_cm / 2e-3) + (
        0.353 / (4 * 1.6e-4)) * math.sqrt(2e-3 / (1.7e9 * j_cm))
    assert hydraulic_damping_ratio(p, j_cm, k_ce) == pytest.approx(zeta, rel=1e-12)
    # the identity behind eq. 10: 2 ζ_h ω_h = 4β_e K_ce/V_t + B_m/J (sum of the two poles)
    assert 2.0 * zeta * w_h == pytest.approx(4 * 1.7e9 * k_ce / 2e-3 + 0.353 / j_cm, rel=1e-12)


def test_plant_inertia_matrix_reaches_the_motors() -> None:
    """At rest (no resistance: tanh(0) = 0) a pressure p₀ on both motors accelerates each
    by ω̇ = D_m p₀/J_common, and ∓p₀ (steering) by ω̇ = D_m p₀/J_steering (docs/model.md,
    slip 4): the vehicle's mass and yaw inertia are in the motors' dynamics."""
    p = PlantParams()
    plant = Plant(p, FLAT)
    p0 = 1e6
    s = [0.0] * len(plant.state)
    s[PL] = s[PR] = p0
    d = plant.derivatives(s)
    assert p.motor_displacement * p0 / d[WL] == pytest.approx(common_mode_inertia(p), rel=1e-9)
    assert d[WR] == pytest.approx(d[WL], rel=1e-12)
    s[PL] = -p0
    d = plant.derivatives(s)
    assert p.motor_displacement * p0 / d[WR] == pytest.approx(steering_mode_inertia(p), rel=1e-9)
    assert d[WL] == pytest.approx(-d[WR], rel=1e-12)


def _common_mode_theory(p: PlantParams, x: float, pres: float) -> tuple[float, float]:
    """(σ, ω_d) of the common mode at spool x and load pressure p from eq. 6–11.

    Linearising eq. 6 (valve held, rolling resistance constant at speed since tanh(V/ε)
    is flat there): ṗ = (4β_e/V_t)(−K_ce δp − D_m δω), J δω̇ = D_m δp − B_m δω, with
    K_ce = K_c(x, p) + C_m. Characteristic s² + 2ζ_hω_h s + ω_h²(1 + K_ce B_m/D_m²) = 0, so
    σ = ζ_h ω_h and ω_d = sqrt(ω_h²(1 + K_ce B_m/D_m²) − σ²).
    """
    j = common_mode_inertia(p)
    k_ce = _orifice_slope(p, x, pres) + p.leakage
    w_h = hydraulic_natural_frequency(p, j)
    zeta = hydraulic_damping_ratio(p, j, k_ce)
    sigma = zeta * w_h
    w_n2 = w_h**2 * (1.0 + k_ce * p.viscous_damping / p.motor_displacement**2)
    return sigma, math.sqrt(w_n2 - sigma**2)


def test_linearised_plant_common_mode_is_eq9_10() -> None:
    """Numerical Jacobian of the plant at a steady operating point (5 V both sides), reduced
    to the common mode (δp_L = δp_R, δω_L = δω_R): its eigenvalues are −σ ± jω_d from
    eq. 9–10 with the orifice's K_c at that point. With the defaults: K_c = 1.31e-11,
    ζ_h = 0.696, σ = 39.2 1/s, ω_d = 40.4 rad/s (ω_h = 56.3). Tolerance 1 %: the plant *is*
    eq. 6 with the orifice law, so only finite-difference error remains."""
    p = PlantParams()
    plant = Plant(p, FLAT)
    _settle(plant, 5.0, 5.0, 1.5)
    base = list(plant.state)
    x, pres = base[XL], base[PL]
    sigma, w_d = _common_mode_theory(p, x, pres)
    assert 0.6 < sigma / hydraulic_natural_frequency(p, common_mode_inertia(p)) < 0.8

    def deriv(dp: float, dw: float) -> tuple[float, float]:
        s = list(base)
        s[PL] += dp
        s[PR] += dp
        s[WL] += dw
        s[WR] += dw
        d = plant.derivatives(s)
        return d[PL], d[WL]

    hp, hw = 10.0, 1e-5  # Pa, rad/s
    a = np.empty((2, 2))
    for j, (dp, dw, h) in enumerate(((hp, 0.0, hp), (0.0, hw, hw))):
        fp = deriv(dp, dw)
        fm = deriv(-dp, -dw)
        a[0, j] = (fp[0] - fm[0]) / (2 * h)
        a[1, j] = (fp[1] - fm[1]) / (2 * h)
    ev = np.linalg.eigvals(a)
    lam = ev[np.argmax(ev.imag)]
    assert -lam.real == pytest.approx(sigma, rel=0.01)
    assert lam.imag == pytest.approx(w_d, rel=0.01)


def test_step_response_oscillates_at_eq9_frequency() -> None:
    """Excite the plant: steady at 5 V on both sides, then a small step to 5.25 V (both
    sides, so only the common mode moves). The motor speed's deviation from its final
    value rings at ω_d and decays at σ (eq. 9–10, K_ce = C_m + orifice slope at the final
    point x = 0.525: σ ≈ 40.4 1/s, ω_d ≈ 39.3 rad/s, half period π/ω_d ≈ 80 ms).

    Measured: half period from zero crossings 2–5 (the first is shaped by the valve's own
    transient), σ from the logarithmic decrement of successive extrema. Tolerance 3 %:
    the linearisation neglects the change of K_q and K_c along the response and the spool
    lag; the steering mode is not excited by a symmetric command."""
    p = PlantParams()
    plant = Plant(p, FLAT)
    _settle(plant, 5.0, 5.0, 1.5)
    h = 2.5e-4
    n = int(round(0.8 / h))
    t = np.arange(1, n + 1) * h
    w = np.empty(n)
    for i in range(n):
        plant.step(5.25, 5.25, h)
        w[i] = plant.state[WL]
    sigma, w_d = _common_mode_theory(p, plant.state[XL], plant.state[PL])
    assert plant.state[XL] == pytest.approx(0.525, abs=1e-9)
    dev = w - w[-1]
    zc = [t[i] - dev[i] * (t[i + 1] - t[i]) / (dev[i + 1] - dev[i])
          for i in range(n - 1) if dev[i] * dev[i + 1] < 0.0]
    assert len(zc) >= 6
    half_period = float(np.mean(np.diff(zc[1:6])))
    assert half_period == pytest.approx(math.pi / w_d, rel=0.03)
    # extrema of dev between crossings 1..5: |A_{k+1}/A_k| = exp(−σ·π/ω_d)
    amps = [np.max(np.abs(dev[(t > zc[k]) & (t < zc[k + 1])])) for k in range(1, 5)]
    ratios = np.array(amps[1:]) / np.array(amps[:-1])
    sigma_meas = -float(np.mean(np.log(ratios))) / half_period
    assert sigma_meas == pytest.approx(sigma, rel=0.03)


# --------------------------------------------------------------------------- steady state


@pytest.mark.parametrize("u_v", [3.0, 6.0])
def test_steady_speed_and_pressure(u_v: float) -> None:
    """Constant equal command, roughness 0, steady after 1.5 s (slowest common-mode pole
    σ ≈ 39 1/s, so the transient is down by e^-50):

    - continuity (eq. 6, ṗ = 0): D_m ω = q(x, p) − C_m p, with q the orifice law
      K_u·x·sqrt((P_s − p)/P_s) and x = u/10 V;
    - motor (eq. 6, ω̇ = 0) with the rolling resistance referred through the reducer:
      D_m p = f·(W/2)·r/(n_m η) + B_m ω. With the defaults the first term is
      0.06·73 575 N·0.056/0.9 = 274.7 N·m, so p ≈ 1.72 MPa.
    """
    p = PlantParams()
    plant = Plant(p, FLAT)
    _settle(plant, u_v, u_v, 1.5)
    s = plant.state
    x, pres, w = s[XL], s[PL], s[WL]
    assert x == pytest.approx(u_v / 10.0, rel=1e-9)
    q = p.rated_flow * x * math.sqrt((p.supply_pressure - pres) / p.supply_pressure)
    assert w == pytest.approx((q - p.leakage * pres) / p.motor_displacement, rel=1e-6)
    c = plant._c[0]
    flow = plant_kernel.orifice_flow(x, pres, c[plant_kernel.SUPPLY], c[plant_kernel.RATED_FLOW],
                                     c[plant_kernel.LINEAR_ROOT])
    assert flow == pytest.approx(q, rel=1e-12)
    roll_torque = p.rolling_coeff * 0.5 * p.weight * p.track_per_motor / p.reducer_efficiency
    assert roll_torque == pytest.approx(274.68, rel=1e-4)
    p_expected = (roll_torque + p.viscous_damping * w) / p.motor_displacement
    assert pres == pytest.approx(p_expected, rel=1e-6)
    assert 1.70e6 < pres < 1.75e6
    # both sides identical
    assert s[WR] == s[WL] and s[PR] == s[PL]


def test_equal_commands_drive_straight() -> None:
    """Equal commands on a flat floor: the two sides are the same ODE, so V_L = V_R,
    ω_z = (V_R − V_L)/(χB) = 0 and the chassis walks along +X with y = φ = 0; X is the
    integral of the forward speed."""
    plant = Plant(PlantParams(), FLAT)
    x_int = 0.0
    v_prev = 0.0
    for _ in range(10_000):
        plant.step(5.0, 5.0, DT)
        tr = plant.truth()
        x_int += 0.5 * (v_prev + tr.speed_mps) * DT
        v_prev = tr.speed_mps
        assert abs(tr.y_m) < 1e-12 and abs(tr.heading_rad) < 1e-12
    tr = plant.truth()
    assert tr.t == pytest.approx(10.0)
    assert tr.x_m == pytest.approx(x_int, rel=1e-4)
    assert tr.x_m > 1.5  # ≈ 0.16 m/s for ~10 s
    assert tr.yaw_rate_radps == 0.0


def _turn(p: PlantParams, u_left: float, u_right: float, settle_s: float,
          record_s: float) -> dict[str, np.ndarray]:
    plant = Plant(p, FLAT)
    _settle(plant, u_left, u_right, settle_s)
    n = int(round(record_s / DT))
    out = {k: np.empty(n) for k in ("X", "Y", "phi", "vl", "vr", "wz", "v")}
    k = p.track_per_motor
    for i in range(n):
        plant.step(u_left, u_right, DT)
        s = plant.state
        tr = plant.truth()
        out["X"][i], out["Y"][i], out["phi"][i] = s[X], s[Y], s[PHI]
        out["vl"][i], out["vr"][i] = k * s[WL], k * s[WR]
        out["wz"][i], out["v"][i] = tr.yaw_rate_radps, tr.speed_mps
    return out


def _circle_radius(x: np.ndarray, y: np.ndarray) -> float:
    """Algebraic (Kåsa) circle fit: x² + y² = 2ax + 2by + c, R² = c + a² + b²."""
    a_mat = np.c_[2 * x, 2 * y, np.ones_like(x)]
    sol = np.linalg.lstsq(a_mat, x**2 + y**2, rcond=None)[0]
    return float(math.sqrt(sol[2] + sol[0] ** 2 + sol[1] ** 2))


def test_speed_difference_gives_differential_drive_radius() -> None:
    """χ = 1, no slip: ω_z = (V_R − V_L)/B exactly (eq. 2–3 / docs/model.md, slip 3), and the
    centre path is a circle of radius |v|/ω_z ≈ v_x/ω_z = (B/2)(V_R + V_L)/(V_R − V_L)
    (the side slip v_y = −ω_z x₀ changes |v| by (v_y/v_x)²/2 ≈ 1e-8 here). With 4 V / 6 V the
    tracks settle at ≈ 0.152 / 0.163 m/s (the steering resistance couples them), R ≈ 23 m.
    ω_z is measured as the heading's rate, the radius by a circle fit of X, Y."""
    p = PlantParams(icr_expansion=1.0, slip_per_traction=0.0)
    r = _turn(p, 4.0, 6.0, settle_s=1.5, record_s=3.0)
    vl, vr = r["vl"][-1], r["vr"][-1]
    assert vr > vl > 0.1
    assert np.ptp(r["vl"]) < 1e-9 * vl and np.ptp(r["vr"]) < 1e-9 * vr  # steady
    wz_meas = (r["phi"][-1] - r["phi"][0]) / ((len(r["phi"]) - 1) * DT)
    assert wz_meas == pytest.approx((vr - vl) / p.track_gauge, rel=1e-6)
    radius_dd = 0.5 * p.track_gauge * (vr + vl) / (vr - vl)
    assert 10.0 < radius_dd < 50.0
    assert _circle_radius(r["X"], r["Y"]) == pytest.approx(radius_dd, rel=0.01)
    # the truth reports the same yaw rate and speed
    assert r["wz"][-1] == pytest.approx(wz_meas, rel=1e-6)
    assert r["v"][-1] == pytest.approx(0.5 * (vl + vr), rel=1e-9)


def test_icr_expansion_divides_the_yaw_rate_by_chi() -> None:
    """ω_z = (V_R − V_L)/(χB): for the same track speeds χ = 1.2 gives 1/1.2 of the
    differential-drive yaw rate. The steady track speeds differ slightly between the two
    runs (the steering resistance depends on the turn), so compare ω_z·B/(V_R − V_L)."""
    ratios = {}
    for chi in (1.0, 1.2):
        p = PlantParams(icr_expansion=chi, slip_per_traction=0.0)
        r = _turn(p, 4.0, 6.0, settle_s=1.5, record_s=1.0)
        wz = (r["phi"][-1] - r["phi"][0]) / ((len(r["phi"]) - 1) * DT)
        ratios[chi] = wz * p.track_gauge / (r["vr"][-1] - r["vl"][-1])
    assert ratios[1.0] == pytest.approx(1.0, rel=1e-6)
    assert ratios[1.2] == pytest.approx(1.0 / 1.2, rel=1e-6)


def test_truth_yaw_rate_and_speed_match_the_motion_with_slip() -> None:
    """With the default slip (χ = 1.2, k_s = 0.05) the truth's yaw rate must still be the
    heading's rate and its speed the centre's speed along the body x axis (what the gyro
    and the metrics read): φ̇ from the trajectory, v_x = Ẋ cos φ + Ẏ sin φ."""
    p = PlantParams()
    r = _turn(p, 4.0, 6.0, settle_s=1.5, record_s=0.5)
    wz_meas = (r["phi"][-1] - r["phi"][0]) / ((len(r["phi"]) - 1) * DT)
    assert r["wz"][-1] == pytest.approx(wz_meas, rel=1e-5)
    xd = np.gradient(r["X"], DT)
    yd = np.gradient(r["Y"], DT)
    vx = xd * np.cos(r["phi"]) + yd * np.sin(r["phi"])
    assert r["v"][-1] == pytest.approx(vx[-2], rel=1e-5)


# --------------------------------------------------------------------------- valve


def test_spool_second_order_overshoot() -> None:
    """ẍ = ω_v²(u − x) − 2ζ_vω_vẋ: a step of u = 0.1 (1 V) peaks at
    0.1·(1 + exp(−ζπ/sqrt(1 − ζ²))) = 0.1·(1 + e^(−0.8π/0.6)) = 0.1·1.01516 at
    t_p = π/(ω_v sqrt(1 − ζ²)) = π/(125.66·0.6) = 41.7 ms. Sampled every 0.25 ms (the RK4
    sub-step): the peak value's sampling error is (ω_d Δt)²/2 ≈ 3e-5 of the overshoot,
    tolerance 1 % on the overshoot, one sample on t_p. The spool has no flow forces, so
    the pressure does not enter."""
    p = PlantParams()
    plant = Plant(p, FLAT)
    h = 2.5e-4
    xs = []
    for _ in range(400):
        plant.step(1.0, 1.0, h)
        xs.append(plant.state[XL])
    arr = np.array(xs)
    zeta, wv = p.valve_damping, p.valve_natural_freq
    overshoot = math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta**2))
    assert overshoot == pytest.approx(0.015165, rel=1e-4)
    assert arr.max() / 0.1 - 1.0 == pytest.approx(overshoot, rel=0.01)
    t_peak = (int(np.argmax(arr)) + 1) * h
    assert t_peak == pytest.approx(math.pi / (wv * math.sqrt(1.0 - zeta**2)), abs=h)
    assert arr[-1] == pytest.approx(0.1, rel=1e-4)  # 100 ms: decayed by e^(−100.5·0.1)


# --------------------------------------------------------------------------- roadway


def test_roadway_is_deterministic_for_a_seed_and_differs_between_seeds() -> None:
    s = np.linspace(0.0, 50.0, 501)
    a = Roadway(1.0, 11)
    b = Roadway(1.0, 11)
    c = Roadway(1.0, 12)
    ha = [a.height(0, x) for x in s]
    assert ha == [b.height(0, x) for x in s]
    assert [a.slope(1, x) for x in s] == [b.slope(1, x) for x in s]
    hc = np.array([c.height(0, x) for x in s])
    assert np.max(np.abs(np.array(ha) - hc)) > 1e-3
    # the two lanes of one roadway differ too (independent draws)
    assert np.max(np.abs(np.array(ha) - np.array([a.height(1, x) for x in s]))) > 1e-3


@pytest.mark.parametrize("roughness", [1.0, 0.5, 2.0])
def test_roadway_slope_rms_and_band(roughness: float) -> None:
    """Slope RMS over the whole stored profile (at its grid points, 0.01 m) equals
    SLOPE_RMS·roughness (the generator normalises the slope to unit RMS, then scales);
    the heights have zero mean (DC removed) and no energy outside 0.3–4 m wavelengths."""
    road = Roadway(roughness, 5)
    step = 0.01
    s = np.arange(40_000) * step + 1e-9  # just past each grid point
    for side in (0, 1):
        slope = np.array([road.slope(side, x) for x in s])
        assert float(np.sqrt(np.mean(slope**2))) == pytest.approx(SLOPE_RMS * roughness,
                                                                 rel=0.01)
        h = np.array([road.height(side, x) for x in s])
        assert abs(float(np.mean(h))) < 1e-9
        spec = np.abs(np.fft.rfft(h)) ** 2
        k = np.fft.rfftfreq(len(h), step)
        band = (k >= 1.0 / WAVELENGTH_MAX_M) & (k <= 1.0 / WAVELENGTH_MIN_M)
        assert spec[~band].sum() < 1e-9 * spec.sum()


def test_roughness_zero_is_flat() -> None:
    road = Roadway(0.0, 3)
    for x in np.linspace(0.0, 399.0, 97):
        assert road.height(0, x) == 0.0 and road.slope(1, x) == 0.0
    plant = Plant(PlantParams(), FLAT)
    _settle(plant, 5.0, 3.0, 0.5)
    tr = plant.truth()
    assert tr.pitch_rad == 0.0 and tr.roll_rad == 0.0
    assert tr.load_torque_left == 0.0 and tr.load_torque_right == 0.0


def test_rough_roadway_loads_the_motors_by_the_grade() -> None:
    """On a rough floor the external torque on each motor is the grade force referred
    through the reducer: (W/2)·dh/ds(s_i)·r/(n_m η) at the track's distance s_i = r θ_i/n_m
    (held from the start of the period)."""
    p = PlantParams()
    plant = Plant(p, DisturbanceSpec(roughness=1.0), seed=4)
    _settle(plant, 5.0, 5.0, 0.5)
    s_l = p.track_per_motor * plant.state[TL]
    s_r = p.track_per_motor * plant.state[TR]
    plant.step(5.0, 5.0, DT)
    k = p.track_per_motor / p.reducer_efficiency
    tr = plant.truth()
    assert tr.load_torque_left == pytest.approx(0.5 * p.weight * plant.roadway.slope(0, s_l) * k,
                                                rel=1e-9)
    assert tr.load_torque_right == pytest.approx(
        0.5 * p.weight * plant.roadway.slope(1, s_r) * k, rel=1e-9)


# --------------------------------------------------------------------------- mass


def test_doubling_the_mass_slows_the_start() -> None:
    """From rest, 5 V on both sides: time to 63 % of the final motor speed. The common-mode
    inertia goes 27.41 → 53.55 kg·m² (×1.95). For an inertia-dominated oscillator the rise
    time scales with 1/ω_h ∝ sqrt(J) (×1.40, and the rising ζ_h only lengthens it); for the
    reduced first-order model τ = J K_ce/D_m² it scales with J (×1.95). So the ratio lies in
    about [1.3, 2.0] (1.3 leaves room for the spool lag, the same in both runs). Found with
    the defaults: 47 ms → 74 ms (×1.57)."""
    t63 = {}
    for mass in (15_000.0, 30_000.0):
        plant = Plant(PlantParams(mass=mass), FLAT)
        w = np.empty(800)
        for i in range(800):
            plant.step(5.0, 5.0, DT)
            w[i] = plant.state[WL]
        final = w[-1]
        assert abs(w[-1] - w[-50]) < 1e-6 * final  # settled
        t63[mass] = (int(np.argmax(w >= (1.0 - math.exp(-1.0)) * final)) + 1) * DT
    ratio = t63[30_000.0] / t63[15_000.0]
    assert 1.3 < ratio < 2.0



def test_roadway_lookup_just_behind_the_start_wraps_to_the_first_sample() -> None:
    """A track distance a hair below 0 (a machine rolling back a little at the start):
    (s/step) % n rounds to exactly n; the lookup wraps to sample 0 instead of indexing past
    the table (an IndexError before)."""
    road = Roadway(1.0, 7)
    n = road.slopes.shape[1]
    assert (-1e-20 / 0.01) % n == n  # the float rounding in question
    for side in (0, 1):
        assert road.height(side, -1e-20) == road.height(side, 0.0)
        assert road.slope(side, -1e-20) == road.slope(side, 0.0)


# --------------------------------------------------------------------------- compiled equations


def test_compiled_step_is_rk4_of_derivatives_on_python_floats() -> None:
    """Plant.step runs plant_kernel's compiled RK4 (one call per period). One sub-step of
    classic RK4 written here over ``derivatives`` (the same compiled right-hand side),
    s + h/6·(k1 + 2k2 + 2k3 + k4), gives its state bit for bit; ``derivatives_array``
    agrees; the state stays a list of Python floats whatever number types come in (an int
    command, a stuck spool given as an int)."""
    plant = Plant(PlantParams(), DisturbanceSpec(roughness=1.0), seed=4)
    _settle(plant, 6.0, 3.0, 0.2)
    plant.stuck[1] = 0
    s0 = list(plant.state)
    h = 5e-4
    plant.hold_inputs(7, 3.0)
    k1 = plant.derivatives(s0)
    k2 = plant.derivatives([a + 0.5 * h * b for a, b in zip(s0, k1, strict=True)])
    k3 = plant.derivatives([a + 0.5 * h * b for a, b in zip(s0, k2, strict=True)])
    k4 = plant.derivatives([a + h * b for a, b in zip(s0, k3, strict=True)])
    by_hand = [a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
               for a, b1, b2, b3, b4 in zip(s0, k1, k2, k3, k4, strict=True)]
    by_hand[XR], by_hand[VXR] = 0.0, 0.0  # the stuck spool: held, rate 0
    assert plant.derivatives_array(np.asarray(s0)).tolist() == k1
    plant.step(7, 3.0, h)
    assert plant.state == by_hand
    assert all(type(v) is float for v in plant.state)


def test_plant_is_one_column_of_the_batch_kernel() -> None:
    """The one plant kernel over columns: 64 robots (scaled parameters, their own
    roadways, a tilted uneven floor, a step load, a slip change, saturating and reversing
    commands, a stuck spool on some columns from 0.4 s) stepped as the 64 columns of
    ``plant_kernel.step_kernel`` give, column by column, bit for bit the state, position
    and body motion of 64 ``Plant`` (N = 1) runs."""
    from wecs_service.scenario import PlantScales

    n, periods = 64, 900
    dist = DisturbanceSpec(roughness=1.2, cross_slope_rad=0.08, resistance_asymmetry=0.1,
                           load_torque_Nm=350.0, load_time_s=0.3, load_side="both",
                           slip_change_time_s=0.5, slip_change_scale=1.5)
    rng = np.random.default_rng(64)
    nominal = PlantParams()
    scales = [PlantScales(*(float(v) for v in rng.uniform(0.7, 1.3, 5))) for _ in range(n)]
    plants = [Plant(nominal.scaled(sc), dist, seed=100 + j) for j, sc in enumerate(scales)]
    c = np.array([plant_kernel.constants(nominal.scaled(sc), dist) for sc in scales])
    s = np.zeros((plant_kernel.N_ROWS, n))
    s[plant_kernel.STUCK_L:plant_kernel.STUCK_R + 1] = math.nan
    pos, trig, truth = np.zeros((2, n)), np.vstack([np.ones(n), np.zeros(n)]), \
        np.zeros((plant_kernel.N_TRUTH, n))
    plant_kernel.truth_kernel(s, truth, c, 1.0)
    stuck = {j: (j % 2, float(rng.uniform(-1.0, 1.0))) for j in range(0, n, 5)}
    slope = np.zeros((2, n))
    t, slip_prev, stroke = 0.0, 1.0, 0.0
    for k in range(periods):
        u = np.vstack([12.0 * np.sin(k * 0.01 + np.arange(n)) + rng.normal(0, 2.0, n),
                       6.0 + 8.0 * np.cos(k * 0.007 + np.arange(n)) + rng.normal(0, 2.0, n)])
        if k == 400:
            for j, (side, x) in stuck.items():
                s[plant_kernel.STUCK_L + side, j] = x
                plants[j].stuck[side] = x
        for j, p in enumerate(plants):
            for side in range(2):
                slope[side, j] = plant_kernel.profile_lookup(
                    p.roadway.slopes, side, c[j, plant_kernel.K] * s[plant_kernel.TL + side, j])
            p.step(float(u[0, j]), float(u[1, j]), DT)
        step_l, step_r = step_load_torque(dist, t)
        slipf = slip_factor(dist, t)
        plant_kernel.step_kernel(s, pos, trig, truth, u, c, slipf, step_l, step_r,
                                 slipf == slip_prev, 2, DT / 2,
                                 (k + 1) % plant_kernel.TRIG_REFRESH == 0, slope)
        slip_prev, t = slipf, t + DT
        stroke = max(stroke, float(np.max(np.abs(s[plant_kernel.XL:plant_kernel.XR + 1]))))
    rows = [plant_kernel.XL, plant_kernel.XR, plant_kernel.VXL, plant_kernel.VXR,
            plant_kernel.PL, plant_kernel.PR, plant_kernel.WL, plant_kernel.WR,
            plant_kernel.TL, plant_kernel.TR]
    for j, p in enumerate(plants):
        st = p.state
        assert [st[i] for i in (XL, XR, VXL, VXR, PL, PR, WL, WR, TL, TR)] == \
            s[rows, j].tolist()
        assert (st[X], st[Y], st[PHI]) == (pos[0, j], pos[1, j], s[plant_kernel.PHI, j])
        assert p.body_velocity() == (truth[plant_kernel.T_VX, j], truth[plant_kernel.T_WZ, j])
    # the faults and the floor acted: stuck spools held, the columns differ
    for j, (side, x) in stuck.items():
        assert s[plant_kernel.XL + side, j] == x
    assert np.ptp(pos[0]) > 0.01 and np.ptp(pos[1]) > 1e-3
    assert stroke == 1.0  # the end stops were hit
