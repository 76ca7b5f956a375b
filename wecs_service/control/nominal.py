"""The controllers' nominal model of the machine (docs/model.md, "The controllers": Nominal
model).

The control laws are derived on the reduced model of one valve-controlled motor,

    ω̇ = f₀(ω) + g·u,   f₀(ω) = −(D_m²/(K_ce·J) + B_m/J)·ω,   g = D_m·K_q/(K_ce·J·U_fs),

obtained from eq. 6 with the pressure dynamics taken as fast (ṗ ≈ 0, so
p = (K_q·x − D_m·ω)/K_ce) and x = u/U_fs (eq. 7). The load torque is *not* in the nominal
model: it is what the observer has to learn. J is the common-mode inertia of one motor
with half the vehicle referred through the reducer (docs/model.md, slip 4); K_q is the valve
flow gain at zero load, sized from the rated flow (docs/model.md, slip 2); K_ce = K_c + C_m
(eq. 11) with Table 1's K_c. The heading is driven through the differential motor speed
Δ (ω_R = ω̄ + Δ, ω_L = ω̄ − Δ): φ̇ = g_φ·Δ with g_φ = 2·(r/n_m)/(χ·B) (eq. 2, 13–14).

The controller sees only this model; the simulated vehicle runs the full one.
"""

from __future__ import annotations

from dataclasses import dataclass

from wecs_service.machine import MachineParams


@dataclass(frozen=True)
class NominalModel:
    """Reduced model constants used by the control laws (SI units, volts)."""

    #: −∂ω̇/∂ω of the reduced model, 1/s (so f₀ = −a·ω)
    a: float
    #: input gain g, rad/s² per V
    g: float
    #: heading gain g_φ: yaw rate per differential motor speed, (rad/s)/(rad/s)
    g_heading: float
    #: track speed per motor speed r/n_m, m/rad
    track_per_motor: float
    #: distance of the tracks' instantaneous centres χ·B, m
    icr_spacing: float
    #: full-scale valve command, V
    u_max: float

    @classmethod
    def from_params(cls, p: MachineParams) -> NominalModel:
        """Build the nominal model from the machine's nominal parameter set."""
        k = p.track_per_motor
        inertia = p.motor_inertia + 0.5 * p.mass * k * k / p.reducer_efficiency
        k_ce = p.flow_pressure_gain + p.leakage  # eq. 11
        d = p.motor_displacement
        k_q = p.rated_flow  # m³/s at full stroke, zero load
        return cls(
            a=(d * d / k_ce + p.viscous_damping) / inertia,
            g=d * k_q / (k_ce * inertia * p.command_full_scale_v),
            g_heading=2.0 * k / p.icr_spacing,
            track_per_motor=k,
            icr_spacing=p.icr_spacing,
            u_max=p.command_full_scale_v,
        )

    def f0(self, omega: float) -> float:
        """Known drift of the reduced motor model f₀(ω), rad/s²."""
        return -self.a * omega

    def motor_speed(self, track_speed: float) -> float:
        """Motor speed for a track speed, rad/s (eq. 13–14 inverted)."""
        return track_speed / self.track_per_motor
