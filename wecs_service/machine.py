"""The machine's physical parameters: what the controller's model and monitors assume.

Defaults are the paper's Table 1 where it gives a value and the completions of
docs/model.md where it does not; every assumption is stated next to its field. SI units
throughout (m, kg, s, Pa, rad), except where a name says otherwise.

The service reads them from its configuration (``[machine]``); the simulated vehicle
(``vehicle_sim.params``) takes the same set, so one machine description serves both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Standard gravity, m/s².
G = 9.81


@dataclass(frozen=True)
class MachineParams:
    """Physical parameters of the machine (one set for both sides).

    The controller's nominal model and monitors are built from these; the simulated
    vehicle runs the same set, scaled by a scenario's ``[plant]`` table (the true plant).
    """

    # --- hydraulic motor (paper Table 1) -----------------------------------------------
    #: motor displacement D_m, m³/rad (Table 1)
    motor_displacement: float = 1.6e-4
    #: motor + reducer inertia J_m, kg·m² (Table 1; the vehicle's inertia is added
    #: separately through the reducer and track, DESIGN §4 item 4)
    motor_inertia: float = 1.28
    #: viscous damping B_m, N·m·s/rad (Table 1)
    viscous_damping: float = 0.353
    #: torsional stiffness G_m, N·m/rad. Table 1 gives 1.2, but a travel motor turns
    #: without bound, so G_m·θ would grow without limit: the plant uses 0 (DESIGN §4).
    torsional_stiffness: float = 0.0
    #: effective bulk modulus β_e, Pa (Table 1)
    bulk_modulus: float = 1.7e9
    #: oil density ρ, kg/m³ (Table 1; enters only through the rated-flow sizing)
    oil_density: float = 900.0
    #: total (motor) volume V_t, m³ — assumption (DESIGN §4)
    total_volume: float = 2e-3
    #: total leakage coefficient C_m, m³/(s·Pa) — assumption (DESIGN §4)
    leakage: float = 1e-11
    #: flow-pressure gain K_c of the linearised valve, m³/(s·Pa). Table 1 writes
    #: 4.6e-5 m³/(s·MPa) = 4.6e-11 m³/(s·Pa) (DESIGN §4 item 2). Used only by the
    #: controllers' nominal model: the nonlinear orifice law already contains it.
    flow_pressure_gain: float = 4.6e-11

    # --- proportional valve -------------------------------------------------------------
    #: rated flow at full spool stroke with the whole supply pressure across the valve
    #: (no load), m³/s. Table 1's K_q carries a pressure-coefficient unit (DESIGN §4
    #: item 2), so the flow gain is sized from a rated flow instead: 60 L/min, which
    #: gives the no-load top speed of ≈ 0.35 m/s.
    rated_flow: float = 60.0 / 60_000.0
    #: supply pressure P_s, Pa (assumption)
    supply_pressure: float = 20e6
    #: spool natural frequency ω_v, rad/s (assumption: 20 Hz)
    valve_natural_freq: float = 2.0 * math.pi * 20.0
    #: spool damping ratio ζ_v (assumption)
    valve_damping: float = 0.8
    #: full-scale valve command, V (±10 V = full stroke; DESIGN §4 item 7)
    command_full_scale_v: float = 10.0

    # --- reducer and track ---------------------------------------------------------------
    #: reduction ratio n_m (eq. 13) — assumption
    reduction_ratio: float = 5.0
    #: reducer efficiency η — assumption
    reducer_efficiency: float = 0.9
    #: sprocket pitch radius r, m (eq. 14) — assumption
    sprocket_radius: float = 0.28

    # --- chassis --------------------------------------------------------------------------
    #: mass M, kg — assumption (15 t)
    mass: float = 15_000.0
    #: yaw inertia I_z, kg·m² — assumption
    yaw_inertia: float = 5e4
    #: track gauge B (centre to centre), m — assumption
    track_gauge: float = 1.6
    #: track contact length L, m — assumption
    contact_length: float = 2.4
    #: rolling resistance coefficient f (Wong) — assumption
    rolling_coeff: float = 0.06
    #: peak lateral resistance coefficient μ_max (Wong) — assumption
    lateral_coeff_max: float = 0.5
    #: height of the centre of gravity above the ground, m — assumption: the chassis and
    #: the tracks (≈ 0.7 m high) carry the drill boom, mast and power pack, so for a 15 t
    #: drilling robot the CoG sits ≈ 1.0 m up, above the centre of the contact patches.
    #: It sets the lateral load transfer on a cross slope (:func:`track_normal_loads`);
    #: the machine would tip at tan θ = B/(2h) = 0.8 (38°), far beyond a walkable slope.
    cg_height: float = 1.0
    #: ICR expansion factor χ (Martínez et al. 2005): y_L,R = ±χB/2 — assumption
    icr_expansion: float = 1.2
    #: longitudinal track slip per unit traction, slip = k·F/(W/2). The Janosi–Hanamoto
    #: shear law τ/τ_max = 1 − (K/(iL))(1 − e^(−iL/K)) is ≈ iL/(2K) at small slip i, so
    #: i = (2K/L)·F/(μ·W/2); with a shear-deformation modulus K ≈ 1.2 cm (hard rock floor),
    #: L = 2.4 m and μ = 0.5 that is k = 2K/(μL) = 0.02 — assumption
    slip_per_traction: float = 0.02

    # --- numerics -------------------------------------------------------------------------
    #: speed below which the Coulomb-like resistances are smoothed (tanh), m/s
    smoothing_speed: float = 2e-3

    @property
    def weight(self) -> float:
        """Vehicle weight W = M·g, N."""
        return self.mass * G

    @property
    def icr_spacing(self) -> float:
        """Distance between the tracks' instantaneous centres, y_L − y_R = χ·B, m."""
        return self.icr_expansion * self.track_gauge

    @property
    def track_per_motor(self) -> float:
        """Track speed per motor speed r/n_m, m/rad (eq. 13–14)."""
        return self.sprocket_radius / self.reduction_ratio

    @property
    def hydraulic_gain(self) -> float:
        """Pressure stiffness 4β_e/V_t of eq. 6, Pa/m³."""
        return 4.0 * self.bulk_modulus / self.total_volume


def track_normal_loads(m: MachineParams, cross_slope_rad: float = 0.0) -> tuple[float, float]:
    """Normal loads N_L, N_R on the left and right track, N (docs/model.md "Cross slope").

    The floor is tilted across the machine by θ = ``cross_slope_rad`` (+ = the left side
    higher, so the right track is downhill). Moments about the downhill track's contact
    line (the tracks' lateral forces act at the ground and have no arm):
    N_up·B = W cos θ·B/2 − W sin θ·h, so N_L,R = W cos θ/2 ∓ W sin θ·h/B, with the
    CoG ``cg_height`` h above the centre of the contact patches. On a level floor both
    are W/2 exactly.
    """
    w = m.weight
    half = 0.5 * w * math.cos(cross_slope_rad)
    shift = w * math.sin(cross_slope_rad) * m.cg_height / m.track_gauge
    return half - shift, half + shift


def track_rolling_resistances(m: MachineParams, cross_slope_rad: float = 0.0,
                              asymmetry: float = 0.0) -> tuple[float, float]:
    """Rolling resistances R_L, R_R of the tracks walking forward, N (Wong: R_i = f_i N_i).

    f_L = f·(1 + a), f_R = f·(1 − a) with a = ``asymmetry`` (|a| < 1; + = the left track
    is the more resisted), on the normal loads of :func:`track_normal_loads`. With a = 0
    and a level floor both are f·W/2 exactly (the plant's former constant).
    """
    n_l, n_r = track_normal_loads(m, cross_slope_rad)
    f = m.rolling_coeff
    return f * (1.0 + asymmetry) * n_l, f * (1.0 - asymmetry) * n_r
