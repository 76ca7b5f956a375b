"""The dead reckoning's cross-slope creep (docs/guidance.md "Dead reckoning").

On a cross slope θ the plant creeps sideways, ``v_y = −k_s·tan θ·|v_x|``
(``vehicle_sim.plant_kernel.ground_motion``); the attitude sensor reads
``roll = atan((h_L − h_R)/B + tan θ)`` (+ = the right side down, the Attitude frame's
convention) and the dead reckoning adds ``v_y = −k_s·tan(roll)·|v|`` with the nominal
k_s; the path loop's heading reference takes off the crab angle atan(v_y/v). Reference
values are closed forms: the creep over a distance, and the look-ahead law's steady
offset under a constant lateral velocity, which the crab angle removes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_sim import plant_kernel as pk
from vehicle_sim.params import PlantParams
from wecs_experiments.metrics import compute_metrics
from wecs_experiments.runner import run_direct
from wecs_service.control import guidance as gd
from wecs_service.machine import MachineParams
from wecs_service.reference import Reference
from wecs_service.scenario import DisturbanceSpec, parse_scenario

MACHINE = MachineParams()
C = gd.machine_constants(MACHINE)
K_S = MACHINE.slip_per_traction
DT = 1e-3


def _straight(heading: float) -> np.ndarray:
    """An endless straight path from the origin at ``heading`` (rad)."""
    path = np.zeros((1, gd.N_PATH_COLUMNS))
    path[0, gd.P_LEN] = math.inf
    path[0, gd.P_H0] = heading
    return path


def _dead_reckon(path: np.ndarray, heading: float, roll: float, periods: int,
                 omega: float) -> np.ndarray:
    """``periods`` of guide_heading at motor speed ω (rad/s) on both tracks, the heading
    and roll held; the load pressure that makes the track force, and so the longitudinal
    slip, zero (D_m·p = B_m·ω): the ground speed is k·ω."""
    g = np.zeros(gd.N_GUIDANCE_STATES)
    gd.reset_state(g, 0.0, 0.0)
    p_mpa = MACHINE.viscous_damping * omega / MACHINE.motor_displacement * 1e-6
    for _ in range(periods):
        gd.guide_heading(g, path, C, omega, omega, heading, roll, p_mpa, p_mpa, DT)
    return g


def test_machine_constant_is_the_nominal_slip_per_traction() -> None:
    assert C[gd.M_SLIP_PER_TRACTION] == K_S
    assert C[gd.M_SLIP_PER_FORCE] == K_S / (0.5 * MACHINE.weight)


@pytest.mark.parametrize("heading", [0.0, 0.7])
@pytest.mark.parametrize("roll", [0.0, 0.15, -0.12])
def test_dead_reckoned_creep_is_k_s_tan_roll_v_t(heading: float, roll: float) -> None:
    """Constant speed and roll on a straight path: after N periods the dead-reckoned
    position is v·t along the path and −k_s·tan(roll)·v·t across it (+ left: the right
    side down creeps right); a zero roll gives no lateral motion at all."""
    omega, n = 4.0, 20_000  # 20 s
    v = MACHINE.track_per_motor * omega
    g = _dead_reckon(_straight(heading), heading, roll, n, omega)
    t = n * DT
    along = math.cos(heading) * g[gd.G_X] + math.sin(heading) * g[gd.G_Y]
    across = -math.sin(heading) * g[gd.G_X] + math.cos(heading) * g[gd.G_Y]
    assert along == pytest.approx(v * t, rel=1e-9)
    if roll == 0.0:
        assert across == pytest.approx(0.0, abs=1e-12)
        assert g[gd.G_EY] == pytest.approx(0.0, abs=1e-12)
    else:
        want = -K_S * math.tan(roll) * v * t
        assert across == pytest.approx(want, rel=1e-6)
        assert g[gd.G_EY] == pytest.approx(want, rel=1e-6)  # the cross-track error sees it


def test_creep_walking_backwards_is_still_downhill() -> None:
    """Walking backwards the creep is still downhill (|v|), as the plant's."""
    g = _dead_reckon(_straight(0.0), 0.0, 0.1, 5_000, -3.0)
    assert g[gd.G_X] < 0.0
    want = -K_S * math.tan(0.1) * MACHINE.track_per_motor * 3.0 * 5.0
    assert g[gd.G_Y] == pytest.approx(want, rel=1e-6)


@pytest.mark.parametrize("theta", [0.15, -0.18])
def test_creep_from_the_measured_roll_is_the_plants_nominal_creep(theta: float) -> None:
    """The sign chain: on a flat floor with a cross slope θ the plant's roll
    (plant_kernel.tilt) fed to the dead reckoning's creep gives exactly the lateral
    velocity of the plant's ground motion with the nominal k_s (plant_kernel.ground_motion
    walking straight)."""
    params = PlantParams()
    c = pk.constants(params, DisturbanceSpec(cross_slope_rad=theta, roughness=0.0), 0.0)
    c = np.ascontiguousarray(c.reshape(1, -1))
    height = np.zeros((2, 1000))
    _, roll = pk.tilt(height, c, 0, 3.0, 3.0)
    assert roll == pytest.approx(theta, rel=1e-12)
    for v in (0.2, -0.3):
        k_s = params.slip_per_traction
        half_w = 0.5 * params.weight
        _, vy_plant, _ = pk.ground_motion(v, v, 0.0, 0.0, 0.0, k_s, half_w, half_w,
                                          params.track_gauge, k_s * math.tan(theta))
        assert gd.slope_creep(C, v, roll) == pytest.approx(vy_plant, rel=1e-12)
        assert vy_plant == pytest.approx(-k_s * math.tan(theta) * abs(v), rel=1e-12)


# -- closed loop ---------------------------------------------------------------------------

THETA = 0.15
LENGTH_M = 30.0
SLOPE = {"name": "slope-straight", "duration_s": 110.0, "seed": 3,
         "reference": {"kind": "waypoints", "speed_mps": 0.3, "start_time_s": 0.5,
                       "waypoints": [[0.0, 0.0], [LENGTH_M, 0.0]]},
         "disturbance": {"cross_slope_rad": THETA}}


@pytest.mark.parametrize("controller", ["pid-tuned", "smc-so"])
def test_path_following_on_a_cross_slope_holds_the_path(controller: str) -> None:
    """A 30 m straight on a 0.15 rad cross slope (the built-in rough roadway). A dead
    reckoning blind to the creep keeps its own cross-track error at zero while the
    machine drifts downhill by k_s·tan θ·D over the distance D walked (91 mm here). With
    the creep dead-reckoned, the true position follows the dead-reckoned one; a look-ahead
    law on the heading alone would hold it where its correction cancels the creep,
    ė_y = −v·e_y/L + v_y = 0 at e_y = L·v_y/v = −L·k_s·tan θ (7.3 mm downhill), and the
    crab angle in the heading reference takes that offset off. So the largest true
    distance stays below a quarter of that offset and the machine ends on the path
    (within 5 % of it)."""
    sc = parse_scenario(SLOPE, "slope-straight")
    ref = Reference.from_spec(sc.reference)
    tr = run_direct(sc, controller)
    m = compute_metrics(tr, sc.reference.start_time_s, ref)
    assert m["path_completed"]
    creep = K_S * math.tan(THETA) * LENGTH_M
    steady = MACHINE.contact_length * K_S * math.tan(THETA)
    assert steady < creep / 10.0  # the path is long enough to tell them apart
    assert m["max_path_distance_mm"] * 1e-3 < 0.25 * steady, (m, steady, creep)
    assert abs(tr.y[-1]) < 0.05 * steady, (tr.y[-1], steady)
