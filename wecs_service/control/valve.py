"""The proportional valve's orifice law, once, for the monitors and the envelope (pure).

``q = Q_rated·x·sqrt((P_s − sgn(x)·p)/P_s)`` (docs/model.md, the plant table): the flow
through a spool open by the fraction ``x`` of its stroke against the load pressure ``p``,
Q_rated being the flow at full stroke with the whole supply pressure P_s across the
metering land (``MachineParams.rated_flow``, docs/model.md slip 2). No flow once the
pressure across the land is gone. The plant (``vehicle_sim.plant_kernel.orifice_flow``)
runs the same law compiled, with a linear branch below 0.2 MPa across the land that only
matters within 0.2 MPa of the supply.

Users: :func:`valve_speed_capacity`, the steady motor speed a valve gives at a measured
load pressure (leakage included), which is the plausibility monitor's
:func:`wecs_service.daemon.monitors.expected_speed` and the supervisor's capacity, and the
speed–curvature envelope (:mod:`wecs_service.control.envelope`).
"""

from __future__ import annotations

import math
from typing import Protocol

from numba import njit


class OrificeValve(Protocol):
    """What the orifice law reads of the machine (``wecs_service.machine.MachineParams``)."""

    @property
    def rated_flow(self) -> float: ...  # m³/s at full stroke, P_s across the land
    @property
    def supply_pressure(self) -> float: ...  # P_s, Pa


class ValveMotor(OrificeValve, Protocol):
    """The valve and the motor it feeds: the orifice law, displacement and leakage."""

    @property
    def motor_displacement(self) -> float: ...  # D_m, m³/rad
    @property
    def leakage(self) -> float: ...  # C_m, m³/(s·Pa)


def orifice_flow(valve: OrificeValve, spool: float, pressure_pa: float) -> float:
    """Valve flow to the motor, m³/s: ``Q_rated·x·sqrt((P_s − sgn(x)·p)/P_s)``, 0 where the
    load pressure has reached the supply in the spool's direction.

    ``spool``: x, fraction of full stroke (+ = forward); ``pressure_pa``: the motor's
    load pressure p, Pa (+ = loaded walking forward).
    """
    return valve.rated_flow * spool * orifice_root(valve.supply_pressure, pressure_pa, spool)


def orifice_root(supply_pa: float, pressure_pa: float, spool: float) -> float:
    """The orifice law's pressure factor ``sqrt((P_s − sgn(x)·p)/P_s)`` (0 once the load
    pressure has reached the supply in the spool's direction); compiled as
    :data:`orifice_root_kernel` for the control cycle's kernels."""
    dp = supply_pa - pressure_pa if spool >= 0.0 else supply_pa + pressure_pa
    return math.sqrt(dp / supply_pa) if dp > 0.0 else 0.0


orifice_root_kernel = njit(cache=True, inline="always")(orifice_root)
""":func:`orifice_root` compiled (numba), for the guidance's supervisor
(:func:`wecs_service.control.guidance.speed_capacity`): one law for both."""


def valve_speed_capacity(machine: ValveMotor, pressure_pa: float, spool: float = 1.0) -> float:
    """Steady motor speed the valve gives at ``spool`` (default: full stroke forward)
    against the load pressure ``pressure_pa`` (Pa), rad/s.

    Continuity in the steady state (eq. 6 with ṗ = 0): ``D_m ω = q − C_m p``, so
    ``ω = (orifice_flow(x, p) − C_m p)/D_m``. At full stroke this is the speed the
    valve's flow capacity allows at that load (100 % capacity); with the default machine
    at the rolling load (1.72 MPa) 5.87 rad/s, 0.33 m/s of track speed. With ``spool``
    = −1 it is the (negative) capacity in reverse.
    """
    q = orifice_flow(machine, spool, pressure_pa)
    return (q - machine.leakage * pressure_pa) / machine.motor_displacement
