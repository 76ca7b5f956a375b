"""Walking at the machine's limits (docs/guidance.md): the path loop, the steering-priority
supervisor, the path-parameter reference and the path metrics.

Reference values are closed forms: the orifice law at full stroke, the supervisor's
largest speed scale for given capacities, the look-ahead law's exponential decay
``e_y(x) = e_y(0)·exp(−x/L)`` (small offsets), and the distance to hand-made lines and
arcs.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
from collections.abc import Iterator

import numpy as np
import pytest

from vehicle_sim.params import PlantParams
from vehicle_sim.vehicle import Vehicle
from wecs_experiments.can_runner import run_via_can
from wecs_experiments.metrics import compute_metrics
from wecs_experiments.runner import run_direct
from wecs_service.control import guidance as gd
from wecs_service.control.nominal import NominalModel
from wecs_service.control.walking import CONTROLLERS, Measurement, WalkingController
from wecs_service.machine import MachineParams
from wecs_service.reference import Reference
from wecs_service.scenario import (
    ControlSpec,
    DisturbanceSpec,
    ReferenceSpec,
    Scenario,
    load_scenario,
    parse_scenario,
    suite_scenarios,
)
from wecs_service.telemetry.schema import ServiceEvent

MACHINE = MachineParams()
C = gd.machine_constants(MACHINE)
DT = 1e-3
SUITE = {pathlib.Path(p).stem: p for p in suite_scenarios()}


def _paper(sc: Scenario) -> Scenario:
    return dataclasses.replace(sc, control=ControlSpec(path_following=False))


# -- valve capacity and the supervisor ---------------------------------------------------


def test_speed_capacity_is_the_orifice_law_with_leakage() -> None:
    q, ps, cm, dm = (MACHINE.rated_flow, MACHINE.supply_pressure, MACHINE.leakage,
                     MACHINE.motor_displacement)
    assert gd.speed_capacity(C, 0.0, True) == pytest.approx(q / dm)  # 6.25 rad/s
    assert q / dm == pytest.approx(6.25)
    p = 10e6  # half the supply pressure against the motion
    assert gd.speed_capacity(C, p, True) == pytest.approx(
        (q * math.sqrt(0.5) - cm * p) / dm)  # 3.79 rad/s
    assert gd.speed_capacity(C, p, False) == pytest.approx((q * math.sqrt(1.5) + cm * p) / dm)
    assert gd.speed_capacity(C, ps, True) == 0.0


def _state(cap_l: float, cap_r: float, kappa: float, lam: float = 1.0) -> np.ndarray:
    g = np.zeros(gd.N_GUIDANCE_STATES)
    gd.reset_state(g, 0.0, 0.0)
    g[gd.G_CAP_L], g[gd.G_CAP_R], g[gd.G_KAPPA], g[gd.G_LAMBDA] = cap_l, cap_r, kappa, lam
    return g


STRAIGHT = gd.path_table(Reference.from_spec(ReferenceSpec(kind="straight")).segments)


def test_supervisor_scales_a_saturated_demand_and_keeps_the_curvature() -> None:
    """A right turn of 4 m at 0.3 m/s: the outer (left) track asks more than its valve
    gives; λ is the closed-form largest scale that fits, and both tracks' speeds keep the
    ratio of the path's curvature."""
    kappa, v = -0.25, 0.3
    k, icr, r = MACHINE.track_per_motor, MACHINE.icr_spacing, 1.0 - gd.SPEED_LOOP_RESERVE
    ff_l, ff_r = (v - 0.5 * v * kappa * icr) / k, (v + 0.5 * v * kappa * icr) / k
    cap_l = 0.8 * ff_l  # the outer valve gives 80 % of its demand at full stroke
    g = _state(cap_l, 10.0, kappa)
    g[gd.G_USE_L] = 1.0  # and is at full stroke: the whole reserve is kept
    w_l, w_r = gd.guide_speed(g, STRAIGHT, C, v, 0.0, DT)
    lam = r * cap_l / ff_l
    assert g[gd.G_LAMBDA] == pytest.approx(lam)
    assert w_l == pytest.approx(lam * ff_l) and w_r == pytest.approx(lam * ff_r)
    assert w_l / w_r == pytest.approx(ff_l / ff_r)  # the curvature is kept
    assert g[gd.G_V] == pytest.approx(lam * v)
    assert w_l <= r * cap_l + 1e-12


def test_supervisor_keeps_the_steering_correction_whole() -> None:
    """Δ is not scaled: the feed-forward yields room to it (steering priority)."""
    g = _state(6.0, 6.0, 0.0)
    g[gd.G_USE_R] = 1.0
    delta = 1.0
    g[gd.G_DELTA] = delta  # a steady correction (the supervisor sees Δ filtered)
    w_l, w_r = gd.guide_speed(g, STRAIGHT, C, 0.35, delta, DT)
    r = 1.0 - gd.SPEED_LOOP_RESERVE
    assert w_r + delta == pytest.approx(r * 6.0, rel=1e-3)  # the right side at its bound
    assert w_l == pytest.approx(w_r)


def test_supervisor_does_nothing_when_the_demand_fits() -> None:
    g = _state(6.25, 6.25, 1.0 / 12.0)
    w_l, w_r = gd.guide_speed(g, STRAIGHT, C, 0.2, 0.05, DT)
    assert g[gd.G_LAMBDA] == 1.0
    k, icr = MACHINE.track_per_motor, MACHINE.icr_spacing
    assert w_l == pytest.approx((0.2 - 0.1 / 12.0 * icr) / k)
    assert w_r == pytest.approx((0.2 + 0.1 / 12.0 * icr) / k)


def test_reserve_is_kept_on_a_valve_that_uses_it() -> None:
    """The speed loops' reserve ρ (the capacity estimate's error) is kept on a valve in
    the top ρ of its stroke, not on one with 2ρ or more left, linear between; the stroke
    in use rises at once and falls over the pressure filter's time constant."""
    rho = gd.SPEED_LOOP_RESERVE
    assert gd.reserve(0.0) == 0.0 and gd.reserve(1.0 - 2.0 * rho) == 0.0
    assert gd.reserve(1.0 - 1.5 * rho) == pytest.approx(0.5 * rho)
    assert gd.reserve(1.0 - rho) == pytest.approx(rho) and gd.reserve(1.0) == rho
    g = _state(6.0, 6.0, 0.0)
    gd.note_valves(g, -9.0, 3.0, 10.0, 10.0, DT)
    assert (g[gd.G_USE_L], g[gd.G_USE_R]) == pytest.approx((0.9, 0.3))
    a = DT / (gd.PRESSURE_FILTER_S + DT)
    for _ in range(500):
        gd.note_valves(g, 0.0, 3.0, 10.0, 10.0, DT)
    assert g[gd.G_USE_L] == pytest.approx(0.9 * (1.0 - a) ** 500)  # e^-1 after T
    assert g[gd.G_USE_R] == pytest.approx(0.3)


def test_demand_may_take_the_whole_capacity_of_a_valve_with_room() -> None:
    """A controller whose speed loop lags its demand (SMC at the curve's entry: demand 97 %
    of the capacity, valve at 86 % of its stroke) is not slowed; the same demand on a
    valve at full stroke is."""
    cap, kappa, v = 4.5, 0.0, 0.2
    ff = v / MACHINE.track_per_motor
    delta = 0.97 * cap - ff
    for use, limited in ((0.86, False), (1.0, True)):
        g = _state(cap, cap, kappa)
        g[gd.G_USE_L] = g[gd.G_USE_R] = use
        g[gd.G_DELTA] = delta
        gd.guide_speed(g, STRAIGHT, C, v, delta, DT)
        if limited:
            r = 1.0 - gd.SPEED_LOOP_RESERVE
            assert g[gd.G_LAMBDA] == pytest.approx((r * cap - delta) / ff)
        else:
            assert g[gd.G_LAMBDA] == 1.0


def test_speed_scale_recovers_at_its_rate() -> None:
    g = _state(6.25, 6.25, 0.0, lam=0.5)
    for i in range(1, 101):
        gd.guide_speed(g, STRAIGHT, C, 0.2, 0.0, DT)
        assert g[gd.G_LAMBDA] == pytest.approx(0.5 + i * gd.RECOVERY_PER_S * DT)


# -- the path-parameter reference --------------------------------------------------------


def test_reference_advances_at_the_commanded_speed() -> None:
    path = gd.path_table(Reference.from_spec(
        ReferenceSpec(kind="waypoints", waypoints=((0.0, 0.0), (1.0, 0.0)))).segments)
    g = _state(6.25, 6.25, 0.0, lam=1.0)
    g[gd.G_CAP_L] = 0.6 * 0.2 / MACHINE.track_per_motor  # λ settles below 1
    g[gd.G_USE_L] = 1.0
    for _ in range(1000):
        gd.guide_speed(g, path, C, 0.2, 0.0, DT)
    lam = (1.0 - gd.SPEED_LOOP_RESERVE) * 0.6
    assert g[gd.G_LAMBDA] == pytest.approx(lam)
    assert g[gd.G_S] == pytest.approx(1000 * DT * lam * 0.2)  # not 0.2 m/s × 1 s
    for _ in range(20000):
        gd.guide_speed(g, path, C, 0.2, 0.0, DT)
    assert g[gd.G_S] == 1.0  # the parameter stops at the end of the path


@pytest.mark.parametrize("lag_m", [0.0, 0.4])
def test_machine_stops_at_the_end_by_its_own_position(lag_m: float) -> None:
    """A machine whose speed follows the commanded speed with the speed loops' time
    constant τ = 0.2 s (STOP_TIME_S = 4τ: critical damping), starting ``lag_m`` behind
    the path parameter (a speed loop that lagged in a corner): it arrives at the end of
    the path without passing it, however far the parameter ran ahead."""
    length = 3.0
    path = gd.path_table(Reference.from_spec(
        ReferenceSpec(kind="waypoints", waypoints=((0.0, 0.0), (length, 0.0)))).segments)
    g = _state(6.25, 6.25, 0.0, lam=1.0)
    g[gd.G_S] = lag_m
    pos, speed, tau = 0.0, 0.0, gd.STOP_TIME_S / 4.0
    farthest = 0.0
    for _ in range(40_000):  # 40 s
        g[gd.G_SP] = pos  # the closest point of the (exact) dead-reckoned position
        gd.guide_speed(g, path, C, 0.2, 0.0, DT)
        speed += DT / tau * (g[gd.G_V] - speed)
        pos += speed * DT
        farthest = max(farthest, pos)
    assert g[gd.G_S] == pytest.approx(length, abs=1e-3)
    assert pos == pytest.approx(length, abs=1e-3) and abs(speed) < 1e-4
    assert farthest <= length + 1e-6  # critically damped: no overshoot past the end
    # the approach: at full speed until v·T before the end
    g[gd.G_SP] = length - 2.0 * 0.2 * gd.STOP_TIME_S
    gd.guide_speed(g, path, C, 0.2, 0.0, DT)
    assert g[gd.G_V] == pytest.approx(0.2)
    g[gd.G_SP] = length - 0.5 * 0.2 * gd.STOP_TIME_S
    gd.guide_speed(g, path, C, 0.2, 0.0, DT)
    assert g[gd.G_V] == pytest.approx(0.1)


def test_path_pose_matches_the_reference_geometry() -> None:
    ref = Reference.from_spec(ReferenceSpec(kind="waypoints", radius_m=2.0,
                                            waypoints=((0.0, 0.0), (4.0, 0.0), (4.0, 5.0))))
    table = gd.path_table(ref.segments)
    for s in np.linspace(0.0, ref.path_length_m, 37):
        want = ref.sample(ref.start_time_s + s / ref.speed_mps)
        x, y, h, _ = gd.path_pose(table, s)
        assert (x, y, h) == pytest.approx((want.x_m, want.y_m, want.heading_rad), abs=1e-12)


# -- the path loop -------------------------------------------------------------------------


def _closed_loop(vehicle: Vehicle, ctrl: WalkingController, n: int) -> Iterator[Measurement]:
    """n periods of path following on the simulated vehicle: each period runs the
    controller on the latest samples, yields them (the caller looks at the controller's
    state), then steps the vehicle with its commands."""
    meas, heading, yaw, roll = Measurement(0.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0
    pressures = (0.0, 0.0)
    for k in range(n):
        u = ctrl.step_path(meas, k * DT, DT)
        yield meas
        s = vehicle.step(*u, DT)
        if s.attitude is not None:
            heading, yaw, roll = s.attitude.heading, s.attitude.yaw_rate, s.attitude.roll
        if s.pressures_mpa is not None:
            pressures = s.pressures_mpa
        assert s.motor_speeds is not None
        meas = Measurement(s.motor_speeds[0], s.motor_speeds[1], heading, yaw, *pressures,
                           roll)


@pytest.mark.parametrize("controller", ["smc-so", "pid-tuned"])
def test_path_loop_drives_a_lateral_offset_back_over_the_look_ahead(controller: str) -> None:
    """The dead-reckoned position starts 0.2 m left of a straight path: the cross-track
    error decays as 0.2·exp(−x/L) over the distance x walked (L the contact length), and
    the true machine moves right by as much."""
    sc = Scenario(duration_s=30.0, disturbance=DisturbanceSpec(roughness=0.0),
                  reference=ReferenceSpec(kind="straight", speed_mps=0.3, start_time_s=0.5))
    vehicle, params = Vehicle(sc), PlantParams()
    ctrl = WalkingController(controller, NominalModel.from_params(params), machine=params)
    ctrl.follow(Reference.from_spec(sc.reference))
    ctrl.guidance[gd.G_Y] = 0.2
    look_ahead = MACHINE.contact_length
    checked = []
    for _ in _closed_loop(vehicle, ctrl, 30_000):
        x, ey = ctrl.guidance[gd.G_X], ctrl.guidance[gd.G_EY]
        for n in (1, 3):
            if n not in checked and x >= n * look_ahead:
                checked.append(n)
                assert ey == pytest.approx(0.2 * math.exp(-n), rel=0.15, abs=1e-3), n
    assert checked == [1, 3]
    x, ey = ctrl.guidance[gd.G_X], ctrl.guidance[gd.G_EY]
    assert ey == pytest.approx(0.2 * math.exp(-x / look_ahead), rel=0.15, abs=1e-3)
    # the true machine moved right by what the dead-reckoned one was corrected
    assert vehicle.pose().y_m == pytest.approx(ey - 0.2, abs=3e-3)


def test_ground_speed_is_the_track_speed_less_the_slip_of_the_track_force() -> None:
    """Closed form: at 10 MPa and 3 rad/s the track force is (D_m·p − B_m·ω)·η/k, the slip
    k_s·F/(W/2); no pressure and no speed, no slip; the slip is bounded like the plant's."""
    k, eta = MACHINE.track_per_motor, MACHINE.reducer_efficiency
    force = (MACHINE.motor_displacement * 10e6 - MACHINE.viscous_damping * 3.0) * eta / k
    slip = MACHINE.slip_per_traction * force / (0.5 * MACHINE.weight)
    assert slip == pytest.approx(0.00699, rel=1e-3)  # 0.7 % at 10 MPa
    assert gd.ground_speed(C, 3.0, 10e6) == pytest.approx(k * 3.0 * (1.0 - slip), rel=1e-12)
    assert gd.ground_speed(C, 3.0, MACHINE.viscous_damping * 3.0
                           / MACHINE.motor_displacement) == pytest.approx(k * 3.0)
    # braking (the motor pumps: pressure against the motion) slips the other way
    assert gd.ground_speed(C, 3.0, -10e6) > k * 3.0
    huge = 1e4 * MACHINE.weight  # beyond any relief valve: the bound holds
    c = C.copy()
    c[gd.M_SLIP_PER_FORCE] = huge
    assert gd.ground_speed(c, 3.0, 10e6) == pytest.approx(k * 3.0 * (1.0 - gd.SLIP_BOUND))


def test_slip_compensated_dead_reckoning_on_a_tight_corner() -> None:
    """The first 40 s of the junction corner (2 m radius) with SMC: the dead-reckoned
    position stays within a quarter of the error that plain track odometry (k·ω, no slip)
    accumulates from the same measurements, and within 5 mm of the truth."""
    sc = dataclasses.replace(load_scenario(SUITE["junction-90"]), duration_s=40.0)
    vehicle, params = Vehicle(sc), PlantParams()
    ctrl = WalkingController("smc", NominalModel.from_params(params), machine=params)
    ctrl.follow(Reference.from_spec(sc.reference))
    plain_x = plain_y = 0.0
    for meas in _closed_loop(vehicle, ctrl, 40_000):
        v = 0.5 * MACHINE.track_per_motor * (meas.omega_left + meas.omega_right)
        h = ctrl.heading_filter.value or 0.0
        plain_x += v * math.cos(h) * DT
        plain_y += v * math.sin(h) * DT
    truth = vehicle.pose()
    assert truth.y_m > 1.0  # well into the corner
    err = math.hypot(ctrl.guidance[gd.G_X] - truth.x_m, ctrl.guidance[gd.G_Y] - truth.y_m)
    plain = math.hypot(plain_x - truth.x_m, plain_y - truth.y_m)
    assert plain > 0.01  # the slip is there: 1–2 cm over the corner
    assert err < 0.25 * plain and err < 5e-3


# -- the distance to the path ------------------------------------------------------------


def test_distance_to_hand_made_geometry() -> None:
    # 2 m along +X, then a left arc of radius 1 through 90°, then an endless line along +Y
    ref = Reference.from_spec(ReferenceSpec(kind="arc", run_in_m=2.0, radius_m=1.0,
                                            turn_angle_rad=math.pi / 2))
    t = gd.path_table(ref.segments)
    assert gd.path_distance(t, 1.0, 0.3) == pytest.approx((0.3, 1.0))  # left of the line
    assert gd.path_distance(t, 1.0, -0.4) == pytest.approx((-0.4, 1.0))
    # the arc's centre is (2, 1): a point at radius 0.5 inside the turn is 0.5 m left
    d, s = gd.path_distance(t, 2.0 + 0.5 * math.sin(0.3), 1.0 - 0.5 * math.cos(0.3))
    assert (d, s) == pytest.approx((0.5, 2.0 + 0.3))
    d, s = gd.path_distance(t, 2.0 + 1.5 * math.sin(1.2), 1.0 - 1.5 * math.cos(1.2))
    assert (d, s) == pytest.approx((-0.5, 2.0 + 1.2))
    # on the final line (x = 3, from y = 1 on), 0.25 m right of it
    assert gd.path_distance(t, 3.25, 4.0) == pytest.approx((-0.25, 2.0 + math.pi / 2 + 3.0))
    # before the start: the distance to the start point
    d, s = gd.path_distance(t, -3.0, -4.0)
    assert (abs(d), s) == pytest.approx((5.0, 0.0))


def test_path_metrics_on_a_hand_made_trace() -> None:
    """A machine that walks the path 0.1 m to its right all along: path distance 100 mm
    whatever it lags, the time-based Y error counts the lag too."""
    sc = load_scenario(SUITE["junction-90"])
    ref = Reference.from_spec(sc.reference)
    trace = run_direct(sc, "pid-tuned", duration_s=2.0)
    table = gd.path_table(ref.segments)
    n = len(trace)
    s = np.linspace(0.0, 0.3, n)  # walks 0.3 m in 2 s, far behind the schedule
    pts = np.array([gd.path_pose(table, v)[:3] for v in s])
    trace.x = pts[:, 0] + 0.1 * np.sin(pts[:, 2])
    trace.y = pts[:, 1] - 0.1 * np.cos(pts[:, 2])
    trace.speed_scale = np.where(trace.t > 1.5, 0.5, 1.0)
    m = compute_metrics(trace, sc.reference.start_time_s, ref)
    assert m["mae_path_distance_mm"] == pytest.approx(100.0)
    assert m["max_path_distance_mm"] == pytest.approx(100.0)
    assert m["path_completed"] is False and math.isnan(float(m["completion_lag_s"]))
    assert m["speed_limited_share"] == pytest.approx(np.mean(trace.t[trace.t >= 0.5] > 1.5))


# -- the structure switch, through CAN, and the suite ---------------------------------------


def test_saturating_arc_leaves_the_path_in_the_paper_structure_only() -> None:
    """An 8 m right arc at 0.35 m/s: the outer valve cannot give the speed. Heading-only
    loops with the reference running away leave the path; with the supervisor and the
    path loop the machine stays on it, slowed."""
    sc = load_scenario(SUITE["arc-right-8m-fast"])
    sc = dataclasses.replace(sc, duration_s=20.0)
    ref = Reference.from_spec(sc.reference)
    for controller in CONTROLLERS:
        paper = compute_metrics(run_direct(_paper(sc), controller), 0.5, ref)
        follow = compute_metrics(run_direct(sc, controller), 0.5, ref)
        assert paper["max_path_distance_mm"] > 300.0, controller
        assert follow["max_path_distance_mm"] < 100.0 and follow["stable"], controller
        assert 0.5 < follow["speed_limited_share"] <= 1.0, controller
        assert paper["speed_limited_share"] == 0.0


@pytest.mark.parametrize("name", ["step", "curve"])
@pytest.mark.parametrize("controller", CONTROLLERS)
def test_builtin_scenarios_are_not_limited(name: str, controller: str) -> None:
    """The paper's scenarios are drivable: the supervisor never slows any controller on
    them (SMC at the curve's entry asks 97 % of the outer valve's capacity estimate with
    the valve at 86 % of its stroke)."""
    sc = load_scenario(name)
    m = compute_metrics(run_direct(sc, controller), sc.reference.start_time_s,
                        Reference.from_spec(sc.reference))
    assert m["speed_limited_share"] == 0.0
    if controller == "smc-so":
        assert m["max_path_distance_mm"] < 5.0


def test_service_reports_the_limit_through_can() -> None:
    """Through the service core and the bus: the followed reference slows, the
    ``limit`` event says ``speed limited (valve)`` and the telemetry carries λ."""
    sc = dataclasses.replace(load_scenario(SUITE["arc-right-8m-fast"]), duration_s=8.0)
    events: list[ServiceEvent] = []
    trace = run_via_can(sc, "smc-so", on_event=events.append)
    limits = [e for e in events if e.kind == "limit"]
    assert limits and limits[0].new == "speed limited (valve)" and limits[0].old == "free"
    assert float(np.min(trace.speed_scale)) < 0.9
    direct = run_direct(sc, "smc-so")
    assert float(np.max(np.hypot(trace.x - direct.x, trace.y - direct.y))) < 1e-3


#: Shortened suite (CI): each scenario's first seconds with every controller.
SHORT_S = 15.0


@pytest.mark.parametrize("name", sorted(SUITE))
def test_suite_shortened(name: str) -> None:
    """Every controller stable and within 0.5 m of the path, SMC-SO within 100 mm (max)
    and 20 mm (mean): the bounds of docs/guidance.md, on the first 15 s of each suite
    scenario."""
    sc = dataclasses.replace(load_scenario(SUITE[name]), duration_s=SHORT_S)
    ref = Reference.from_spec(sc.reference)
    for controller in CONTROLLERS:
        m = compute_metrics(run_direct(sc, controller), sc.reference.start_time_s, ref)
        assert m["stable"] and m["max_path_distance_mm"] < 500.0, (controller, m)
        if controller == "smc-so":
            assert m["max_path_distance_mm"] <= 100.0, m
            assert m["mae_path_distance_mm"] <= 20.0, m


#: A U-turn no scenario file holds: two 4 m legs joined by a half circle of 2 m radius
#: (the fillets of both corners meet), at 0.25 m/s — more than the outer valve gives
#: there, so the supervisor slows the walk to about half and the inner track crawls.
U_TURN = {"name": "u-turn-2m", "duration_s": 70.0, "seed": 7,
          "reference": {"kind": "waypoints", "speed_mps": 0.25, "start_time_s": 0.5,
                        "radius_m": 2.0,
                        "waypoints": [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]}}


@pytest.mark.parametrize("name", ["junction-90", "drill-site-lane-change", "u-turn-2m"])
def test_smc_so_keeps_up_with_the_tuned_pid_in_slow_tight_corners(name: str) -> None:
    """Where the inner track nearly stops, SMC-SO's inner speed loop limit-cycled (3–5 Hz,
    the inner valve between −10 and +4 V, F̂ swinging by ±30 rad/s²) while its observers
    took the load pressure as an input: in the junction corner 6.0 mm mean path distance
    (pressure weighed by 10 MPa) against 1.6 mm for the tuned PID, in the U-turn 10.2 mm
    (by 20 MPa) against 1.1 mm, and the U-turn not completed (docs/guidance.md, "SMC-SO
    near inner-track standstill"). With the observers on the reduced model's state and
    reference and the path's yaw rate only, SMC-SO completes what the tuned PID
    completes, within the issue's 10 % of its mean path distance."""
    from wecs_service.control.walking import SPEED_INPUT_SCALE

    assert len(SPEED_INPUT_SCALE) == 3  # (ω, ω_ref, ω_z,ref): no pressure input
    sc = parse_scenario(U_TURN, "test") if name == "u-turn-2m" else load_scenario(SUITE[name])
    ref = Reference.from_spec(sc.reference)
    m = {c: compute_metrics(run_direct(sc, c), sc.reference.start_time_s, ref)
         for c in ("smc-so", "pid-tuned")}
    assert m["smc-so"]["mae_path_distance_mm"] <= 1.1 * m["pid-tuned"]["mae_path_distance_mm"], m
    assert m["smc-so"]["path_completed"] or not m["pid-tuned"]["path_completed"], m


def test_reset_gives_the_heading_law_back_the_paper_bound() -> None:
    """A controller that walked in path following (Δ bound from the valves) and is then
    run in the paper's structure (e.g. the service selects such a scenario) gets the
    paper's fixed bound back on reset."""
    from wecs_service.control.walking import DELTA_LIMIT

    for name in ("pid", "smc-so"):
        ctrl = WalkingController(name, NominalModel.from_params(MACHINE), machine=MACHINE)
        ctrl.follow(Reference.from_spec(ReferenceSpec(kind="straight")))
        ctrl.step_path(Measurement(0.0, 0.0, 0.0, 0.0), 1.0, DT)
        assert ctrl._heading_law.limit != DELTA_LIMIT
        ctrl.reset()
        assert ctrl._heading_law.limit == DELTA_LIMIT
