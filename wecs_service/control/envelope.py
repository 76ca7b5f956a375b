"""The speed–curvature envelope: how fast the machine can walk a curve (pure, no I/O).

For a path curvature κ (1/m, + = left) the machine walks in the steady state at a speed v
only if both tracks' valves can pass the oil their motors need at the load pressure of
that turn. The derivation is docs/model.md "Speed–curvature envelope"; in short, per side
i ∈ {L, R}:

1. track speeds over the ground from the ICR kinematics
   (:func:`wecs_service.reference.expected_track_speeds`): V_gL,R = v ∓ vκ·χB/2;
2. the tracks' forces from the plant's own Wong model (rolling resistance f_i N_i and the
   steering resistance moment M_r = μ_t (N L/4)(1 − (2x_0/L)²), μ_t = μ_max/(0.925 +
   0.15 R/B), x_0 the turning-centre shift under the centrifugal force — the relation of
   ``vehicle_sim.plant_kernel.track_motion``, term for term, so that the envelope and
   the simulated machine agree): F_L = R_L − M_r/B, F_R = R_R + M_r/B;
3. the track speed the motor must run at for that ground speed under the longitudinal
   slip k_s F_i/N_i (the plant's slip law): V_i = V_gi/(1 − k_s F_i/N_i);
4. steady motor: load pressure p_i = (B_m ω_i + F_i r/(n_m η))/D_m with ω_i = V_i n_m/r
   (eq. 6, 13–14);
5. the valve: the flow the motor needs, D_m ω_i + C_m p_i, against the orifice law at
   full stroke (:func:`wecs_service.control.valve.valve_speed_capacity`).

v_max(κ) is the speed at which the more demanding side needs exactly full stroke
(:func:`max_speed`); :func:`min_radius` inverts it. :func:`segment_warnings` checks a
reference path segment by segment. The machine is the nominal one the controller knows
(``MachineParams``); the floor's cross slope and resistance asymmetry
(``[disturbance]``) can be given, with the same normal loads and rolling resistances as
the plant (``wecs_service.machine.track_normal_loads``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from wecs_service.control.valve import orifice_flow, valve_speed_capacity
from wecs_service.machine import MachineParams, track_normal_loads, track_rolling_resistances
from wecs_service.reference import Reference, Segment, expected_track_speeds

if TYPE_CHECKING:
    from wecs_service.scenario import Scenario

__all__ = ["SideDemand", "SteadyTurn", "SegmentLimit", "steady_turn", "max_speed",
           "min_radius", "segment_limits", "segment_warnings", "scenario_warnings",
           "orifice_flow", "valve_speed_capacity"]

#: Fixed-point iterations of the slip (step 3); the slip is ≤ 1 %, so each iteration
#: gains ≈ 2 digits and 8 leave the track speeds exact to rounding.
SLIP_ITERATIONS = 8
#: Bisection steps of :func:`max_speed` and :func:`min_radius` (2⁻⁴⁰ of the bracket).
BISECTION_STEPS = 40
#: Relative speed margin below which a segment counts as drivable (rounding, not physics).
SPEED_TOLERANCE = 1e-6


@dataclass(frozen=True)
class SideDemand:
    """What one side needs in a steady turn (SI units)."""

    track_speed_mps: float  #: V_i, the track (sprocket) speed, m/s
    motor_speed_radps: float  #: ω_i = V_i n_m/r, rad/s
    force_n: float  #: F_i, the track's thrust against its resistances, N
    pressure_pa: float  #: p_i, the motor's load pressure, Pa
    flow_m3ps: float  #: D_m ω_i + C_m p_i, the oil the motor needs, m³/s
    capacity_radps: float  #: the valve's speed capacity at p_i in ω_i's direction, rad/s
    spool: float  #: the stroke fraction that passes that flow at p_i (|x| > 1: impossible)


@dataclass(frozen=True)
class SteadyTurn:
    """The steady state of walking at ``speed_mps`` on curvature ``curvature_1pm``."""

    speed_mps: float
    curvature_1pm: float
    left: SideDemand
    right: SideDemand

    @property
    def stroke(self) -> float:
        """The larger |spool| of the two sides (≤ 1: the valves can drive it)."""
        return max(abs(self.left.spool), abs(self.right.spool))


@dataclass(frozen=True)
class SegmentLimit:
    """A path segment the machine cannot walk at the reference's speed."""

    index: int  #: position in ``Reference.segments``
    segment: Segment
    speed_mps: float  #: the reference's speed, m/s
    max_speed_mps: float  #: v_max at the segment's curvature, m/s (0: not even creeping)


def _track_forces(m: MachineParams, vl: float, vr: float, roll: tuple[float, float],
                  loads: tuple[float, float]) -> tuple[float, float]:
    """F_res_L, F_res_R (N) at track speeds V_L, V_R (m/s): the relation of
    ``vehicle_sim.plant_kernel.track_motion``, term for term (Wong, docs/model.md)."""
    eps = m.smoothing_speed
    gauge = m.track_gauge
    length = m.contact_length
    half_l = 0.5 * length
    w = loads[0] + loads[1]  # W cos θ
    vx = 0.5 * (vl + vr)
    wz = (vr - vl) / m.icr_spacing
    roll_l = roll[0] * math.tanh(vl / eps)
    roll_r = roll[1] * math.tanh(vr / eps)
    # μ_t = μ_max/(0.925 + 0.15 R/B), R = |v_x/ω_z|, finite going straight
    awz = abs(wz)
    mu_t = m.lateral_coeff_max * awz / (0.925 * awz + 0.15 * abs(vx) / gauge + 1e-9)
    # turning-centre shift x_0 = F_c L/(2 μ_t W) ≤ L/2 under F_c = M v_x ω_z
    x0 = min(abs(m.mass * vx * wz) * length / (2.0 * mu_t * w + 1e-9), half_l)
    m_r = mu_t * w * length / 4.0 * (1.0 - (x0 / half_l) ** 2)
    m_r *= math.tanh(wz * gauge / (2.0 * eps))
    steer = m_r / gauge
    return roll_l - steer, roll_r + steer


def _side(m: MachineParams, track_speed: float, force: float) -> SideDemand:
    """Steps 4–5 for one side at its track speed and force."""
    omega = track_speed / m.track_per_motor
    pressure = (m.viscous_damping * omega
                + force * m.track_per_motor / m.reducer_efficiency) / m.motor_displacement
    flow = m.motor_displacement * omega + m.leakage * pressure
    direction = 1.0 if omega >= 0.0 else -1.0
    full = orifice_flow(m, direction, pressure)  # flow at full stroke, signed
    spool = flow / full * direction if full != 0.0 else math.copysign(math.inf, flow)
    return SideDemand(track_speed, omega, force, pressure, flow,
                      valve_speed_capacity(m, pressure, direction), spool)


def steady_turn(machine: MachineParams, speed_mps: float, curvature_1pm: float,
                cross_slope_rad: float = 0.0, resistance_asymmetry: float = 0.0) -> SteadyTurn:
    """The steady state of walking at ``speed_mps`` (m/s, ≥ 0) on a path of curvature
    ``curvature_1pm`` (1/m, + = left; module docstring, steps 1–5), on a floor with the
    given cross slope (rad, + = left side higher) and left/right resistance asymmetry."""
    m = machine
    loads = track_normal_loads(m, cross_slope_rad)
    roll = track_rolling_resistances(m, cross_slope_rad, resistance_asymmetry)
    vgl, vgr = expected_track_speeds(speed_mps, speed_mps * curvature_1pm, m.icr_spacing)
    vl, vr = vgl, vgr
    fl = fr = 0.0
    for _ in range(SLIP_ITERATIONS):
        fl, fr = _track_forces(m, vl, vr, roll, loads)
        slip_l = max(-0.3, min(0.3, m.slip_per_traction * fl / loads[0]))
        slip_r = max(-0.3, min(0.3, m.slip_per_traction * fr / loads[1]))
        vl, vr = vgl / (1.0 - slip_l), vgr / (1.0 - slip_r)
    fl, fr = _track_forces(m, vl, vr, roll, loads)
    return SteadyTurn(speed_mps, curvature_1pm, _side(m, vl, fl), _side(m, vr, fr))


def _no_load_speed(m: MachineParams) -> float:
    """Track speed at full stroke with no load, m/s (0.35 m/s for the default machine)."""
    return m.rated_flow / m.motor_displacement * m.track_per_motor


def max_speed(machine: MachineParams, curvature_1pm: float, cross_slope_rad: float = 0.0,
              resistance_asymmetry: float = 0.0) -> float:
    """v_max(κ): the highest steady walking speed on curvature ``curvature_1pm`` (1/m) at
    which both valves suffice, m/s (0 if even creeping needs more than full stroke).

    Bisection on v for :attr:`SteadyTurn.stroke` = 1 (the stroke grows with v: the flow
    is ∝ v, the loads change little with it).
    """
    def stroke(v: float) -> float:
        return steady_turn(machine, v, curvature_1pm, cross_slope_rad,
                           resistance_asymmetry).stroke

    lo, hi = 0.0, 2.0 * _no_load_speed(machine)
    if stroke(1e-6) > 1.0:
        return 0.0
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if stroke(mid) <= 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def tightest_curvature(machine: MachineParams) -> float:
    """Largest |κ| the envelope covers, 1/m: 2/(χB), where the inner track stands still
    (a tighter turn reverses it; ``MIN_TURN_RADIUS_M`` of the scenarios is above it)."""
    return 2.0 / machine.icr_spacing


def min_radius(machine: MachineParams, speed_mps: float, cross_slope_rad: float = 0.0,
               resistance_asymmetry: float = 0.0, left: bool = True) -> float:
    """The tightest turn radius (m, > 0) the machine can walk at ``speed_mps`` (m/s)
    turning left (or right with ``left=False``): the R = 1/κ with v_max(κ) = speed.

    ``inf`` if not even a straight line is drivable at that speed; χB/2 (the inner track
    at standstill, :func:`tightest_curvature`) if every covered radius is.
    """
    sign = 1.0 if left else -1.0

    def fits(kappa: float) -> bool:
        return max_speed(machine, sign * kappa, cross_slope_rad,
                         resistance_asymmetry) >= speed_mps

    top = tightest_curvature(machine)
    if not fits(0.0):
        return math.inf
    if fits(top):
        return 1.0 / top
    lo, hi = 0.0, top
    for _ in range(BISECTION_STEPS):
        mid = 0.5 * (lo + hi)
        if fits(mid):
            lo = mid
        else:
            hi = mid
    return 1.0 / lo if lo > 0.0 else math.inf


def segment_limits(machine: MachineParams, segments: Sequence[Segment], speed_mps: float,
                   cross_slope_rad: float = 0.0,
                   resistance_asymmetry: float = 0.0) -> list[SegmentLimit]:
    """The segments of a path (``Reference.segments``) that cannot be walked at
    ``speed_mps``, each with its v_max; v_max is computed once per distinct curvature."""
    cache: dict[float, float] = {}
    out = []
    for i, seg in enumerate(segments):
        kappa = seg.curvature_1pm
        if kappa not in cache:
            cache[kappa] = max_speed(machine, kappa, cross_slope_rad, resistance_asymmetry)
        v_max = cache[kappa]
        if speed_mps > v_max * (1.0 + SPEED_TOLERANCE):
            out.append(SegmentLimit(i, seg, speed_mps, v_max))
    return out


def describe(limit: SegmentLimit) -> str:
    """One line for a segment the machine cannot drive, with the drivable speed."""
    seg = limit.segment
    end = seg.s0_m + seg.length_m
    span = f"s = {seg.s0_m:.2f}–{end:.2f} m" if math.isfinite(end) else \
        f"s ≥ {seg.s0_m:.2f} m"
    kappa = seg.curvature_1pm
    if kappa == 0.0:
        what = "straight"
    else:
        what = f"arc R = {1.0 / abs(kappa):.2f} m {'left' if kappa > 0 else 'right'}"
    if limit.max_speed_mps > 0.0:
        can = f"drivable at most {limit.max_speed_mps:.3f} m/s"
    else:
        can = "not drivable at any speed"
    return (f"segment {limit.index} ({what}, {span}): {limit.speed_mps:.3f} m/s is beyond "
            f"the valves' flow at that load; {can}")


def segment_warnings(machine: MachineParams, reference: Reference,
                     cross_slope_rad: float = 0.0,
                     resistance_asymmetry: float = 0.0) -> list[str]:
    """One line per segment of ``reference`` the machine cannot walk at its speed
    (:func:`describe`); empty if the whole path is drivable."""
    limits = segment_limits(machine, reference.segments, reference.speed_mps,
                            cross_slope_rad, resistance_asymmetry)
    return [describe(limit) for limit in limits]


def scenario_warnings(machine: MachineParams, scenario: Scenario) -> list[str]:
    """:func:`segment_warnings` of a (validated) scenario's reference on its floor (cross
    slope, resistance asymmetry), each line prefixed with the scenario's name: what
    ``wecs-experiment`` and ``wecs-service`` print when a scenario is loaded."""
    dist = scenario.disturbance
    lines = segment_warnings(machine, Reference.from_spec(scenario.reference),
                             dist.cross_slope_rad, dist.resistance_asymmetry)
    return [f"scenario {scenario.name!r}: {line}" for line in lines]
