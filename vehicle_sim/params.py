"""Parameters of the simulated vehicle: the machine's (``wecs_service.machine``) and the
scenario's scaling of them into the true plant.

The derived quantities below (modal inertias, hydraulic natural frequency and damping)
are the simulator's and the analysis' (docs/model.md); the controller needs none of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from wecs_service.machine import G, MachineParams
from wecs_service.scenario import PlantScales

__all__ = ["G", "PlantParams", "common_mode_inertia", "steering_mode_inertia",
           "hydraulic_natural_frequency", "hydraulic_damping_ratio"]


@dataclass(frozen=True)
class PlantParams(MachineParams):
    """The simulated vehicle's parameters: a :class:`MachineParams` that can be scaled."""

    @classmethod
    def from_machine(cls, machine: MachineParams) -> PlantParams:
        """The simulated vehicle of ``machine`` (the service's ``[machine]`` table)."""
        return cls(**{f.name: getattr(machine, f.name) for f in fields(MachineParams)})

    def scaled(self, scales: PlantScales) -> PlantParams:
        """The true plant: nominal × the scenario's scales (controllers keep nominal)."""
        return replace(
            self,
            mass=self.mass * scales.mass_scale,
            yaw_inertia=self.yaw_inertia * scales.mass_scale,
            bulk_modulus=self.bulk_modulus * scales.bulk_modulus_scale,
            leakage=self.leakage * scales.leakage_scale,
            viscous_damping=self.viscous_damping * scales.viscous_damping_scale,
            icr_expansion=1.0 + (self.icr_expansion - 1.0) * scales.slip_scale,
            slip_per_traction=self.slip_per_traction * scales.slip_scale,
        )


def common_mode_inertia(p: PlantParams) -> float:
    """Inertia one motor sees when both tracks drive alike, kg·m² (DESIGN §4 item 4).

    J_m + (M/2)·(r/n_m)²/η: half the vehicle mass referred through reducer and track.
    """
    return p.motor_inertia + 0.5 * p.mass * p.track_per_motor**2 / p.reducer_efficiency


def steering_mode_inertia(p: PlantParams) -> float:
    """Inertia one motor sees when the tracks drive opposite, kg·m² (DESIGN §4 item 4).

    J_m + 2·I_z/(χ·B²)·(r/n_m)²/η: the yaw inertia, with the force acting at ±B/2 and
    the track speeds at the instantaneous centres ±χB/2.
    """
    return (
        p.motor_inertia
        + 2.0 * p.yaw_inertia / (p.icr_expansion * p.track_gauge**2)
        * p.track_per_motor**2
        / p.reducer_efficiency
    )


def hydraulic_natural_frequency(p: PlantParams, inertia: float) -> float:
    """ω_h = sqrt(4 β_e D_m² / (V_t J)), rad/s — eq. 9 corrected (DESIGN §4 item 1).

    The paper writes J² under the root, which breaks the units; J appears to the first
    power in the standard valve-controlled-motor result.
    """
    return math.sqrt(4.0 * p.bulk_modulus * p.motor_displacement**2 / (p.total_volume * inertia))


def hydraulic_damping_ratio(p: PlantParams, inertia: float, k_ce: float) -> float:
    """ζ_h of eq. 10: (K_ce/D_m)·sqrt(β_e J/V_t) + (B_m/(4 D_m))·sqrt(V_t/(β_e J))."""
    d = p.motor_displacement
    return (k_ce / d) * math.sqrt(p.bulk_modulus * inertia / p.total_volume) + (
        p.viscous_damping / (4.0 * d)
    ) * math.sqrt(p.total_volume / (p.bulk_modulus * inertia))
