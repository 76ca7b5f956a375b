"""The time-parameterised reference (wecs_service.reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wecs_service.reference import Reference, ReferenceSample, expected_track_speeds
from wecs_service.scenario import ReferenceSpec


def _grid(ref: Reference, t_end: float, dt: float) -> list[ReferenceSample]:
    return [ref.sample(k * dt) for k in range(int(round(t_end / dt)) + 1)]


def _assert_continuous(samples: list[ReferenceSample], v: float, dt: float) -> None:
    """No position jump larger than v·dt, no heading jump larger than the yaw rate allows."""
    x = np.array([s.x_m for s in samples])
    y = np.array([s.y_m for s in samples])
    h = np.array([s.heading_rad for s in samples])
    k = np.array([abs(s.yaw_rate_radps) for s in samples])
    step = np.hypot(np.diff(x), np.diff(y))
    assert np.max(step) <= v * dt * (1 + 1e-9) + 1e-12
    assert np.all(np.abs(np.diff(h)) <= np.maximum(k[:-1], k[1:]) * dt * (1 + 1e-9) + 1e-12)


def test_straight() -> None:
    ref = Reference.from_spec(ReferenceSpec(kind="straight", speed_mps=0.2, start_time_s=0.5))
    before = ref.sample(0.3)
    assert (before.x_m, before.y_m, before.heading_rad, before.speed_mps) == (0, 0, 0, 0)
    for t in (0.5, 0.501, 3.0, 17.25):
        s = ref.sample(t)
        assert s.x_m == pytest.approx(0.2 * (t - 0.5), abs=1e-12)
        assert (s.y_m, s.heading_rad, s.yaw_rate_radps) == (0.0, 0.0, 0.0)
        assert s.speed_mps == 0.2 and s.accel_mps2 == 0.0 and s.yaw_accel_radps2 == 0.0
        assert s.t == t
    assert math.isinf(ref.path_length_m) and math.isinf(ref.end_time_s)


@pytest.mark.parametrize("radius", [6.0, -3.0])
def test_arc(radius: float) -> None:
    v, t0, run_in, angle = 0.2, 0.5, 0.4, 0.75
    ref = Reference.from_spec(ReferenceSpec(kind="arc", speed_mps=v, start_time_s=t0,
                                            run_in_m=run_in, radius_m=radius,
                                            turn_angle_rad=angle))
    sign, r = math.copysign(1.0, radius), abs(radius)
    t_turn = t0 + run_in / v
    t_end = t_turn + r * angle / v
    # run-in: straight along +X
    s = ref.sample(t0 + 0.5 * run_in / v)
    assert (s.x_m, s.y_m, s.heading_rad, s.yaw_rate_radps) == pytest.approx((run_in / 2, 0, 0, 0))
    # during the arc: yaw rate v/R, pose on the circle centred at (run_in, R)
    for frac in (0.1, 0.5, 0.9):
        s = ref.sample(t_turn + frac * (t_end - t_turn))
        assert s.yaw_rate_radps == pytest.approx(v / radius, rel=1e-12)
        phi = sign * frac * angle
        assert s.heading_rad == pytest.approx(phi, abs=1e-12)
        assert s.x_m == pytest.approx(run_in + r * math.sin(abs(phi)), abs=1e-9)
        assert s.y_m == pytest.approx(sign * r * (1 - math.cos(phi)), abs=1e-9)
    # end of the turn: heading = turn angle, closed-form circle point
    s = ref.sample(t_end)
    assert s.heading_rad == pytest.approx(sign * angle, abs=1e-12)
    assert s.x_m == pytest.approx(run_in + r * math.sin(angle), abs=1e-9)
    assert s.y_m == pytest.approx(sign * r * (1 - math.cos(angle)), abs=1e-9)
    # then straight on with the final heading
    s2 = ref.sample(t_end + 5.0)
    assert s2.yaw_rate_radps == 0.0 and s2.heading_rad == pytest.approx(sign * angle)
    assert s2.x_m - s.x_m == pytest.approx(v * 5.0 * math.cos(angle), abs=1e-9)
    assert s2.y_m - s.y_m == pytest.approx(sign * v * 5.0 * math.sin(angle), abs=1e-9)
    _assert_continuous(_grid(ref, t_end + 2.0, 1e-3), v, 1e-3)


def test_arc_full_circle_heading_unwrapped() -> None:
    ref = Reference.from_spec(ReferenceSpec(kind="arc", speed_mps=0.25, start_time_s=0.0,
                                            radius_m=1.0, turn_angle_rad=2 * math.pi))
    end = ref.sample(2 * math.pi / 0.25 + 1e-9)
    assert end.heading_rad == pytest.approx(2 * math.pi, abs=1e-6)
    assert (end.x_m, end.y_m) == pytest.approx((0.0, 0.0), abs=1e-6)


WAYPOINTS = ((1.0, 2.0), (6.0, 2.0), (9.0, 6.0), (9.0, 6.6), (4.0, 6.6), (4.0, 3.0))


def test_waypoints() -> None:
    v, t0, radius = 0.3, 1.0, 2.0
    ref = Reference.from_spec(ReferenceSpec(kind="waypoints", speed_mps=v, start_time_s=t0,
                                            radius_m=-radius, waypoints=WAYPOINTS))
    start = ref.sample(0.0)
    assert (start.x_m, start.y_m, start.heading_rad, start.speed_mps) == (1.0, 2.0, 0.0, 0.0)
    dt = 2e-3
    samples = _grid(ref, ref.end_time_s + 1.0, dt)
    _assert_continuous(samples, v, dt)
    xy = np.array([(s.x_m, s.y_m) for s in samples])
    pts = np.array(WAYPOINTS)
    legs = np.diff(pts, axis=0)
    lengths = np.hypot(legs[:, 0], legs[:, 1])
    angles = np.arctan2(legs[:, 1], legs[:, 0])
    turns = np.angle(np.exp(1j * np.diff(angles)))
    # interior corners: closest approach = the fillet's corner gap r(1/cos(α/2) − 1), with
    # the radius shrunk where the legs are short (half a shared leg, all of an end leg)
    for i in range(1, len(pts) - 1):
        half = abs(turns[i - 1]) / 2
        avail_in = lengths[i - 1] if i == 1 else lengths[i - 1] / 2
        avail_out = lengths[i] if i == len(pts) - 2 else lengths[i] / 2
        r = min(radius * math.tan(half), avail_in, avail_out) / math.tan(half)
        gap = r * (1 / math.cos(half) - 1)
        closest = np.min(np.hypot(*(xy - pts[i]).T))
        assert closest == pytest.approx(gap, abs=v * dt)
    # ends at the last waypoint, standing still, heading of the last leg (unwrapped)
    end = samples[-1]
    assert (end.x_m, end.y_m) == pytest.approx(WAYPOINTS[-1], abs=1e-9)
    assert end.speed_mps == 0.0 and end.yaw_rate_radps == 0.0
    assert end.heading_rad == pytest.approx(angles[0] + np.sum(turns), abs=1e-12)
    assert end.heading_rad == pytest.approx(1.5 * math.pi)  # unwrapped, not -π/2
    # path length: legs minus the cut corners plus the fillet arcs
    assert ref.path_length_m < float(np.sum(lengths))
    assert ref.end_time_s == pytest.approx(t0 + ref.path_length_m / v)


def test_waypoints_no_corner() -> None:
    ref = Reference.from_spec(ReferenceSpec(kind="waypoints", speed_mps=0.2, start_time_s=0.0,
                                            waypoints=((0.0, 0.0), (3.0, 4.0), (6.0, 8.0))))
    assert ref.path_length_m == pytest.approx(10.0)
    s = ref.sample(25.0)
    assert (s.x_m, s.y_m) == pytest.approx((3.0, 4.0))
    assert s.heading_rad == pytest.approx(math.atan2(4, 3))


def test_waypoints_reversal_rejected() -> None:
    with pytest.raises(ValueError, match="reverses"):
        Reference.from_spec(ReferenceSpec(kind="waypoints",
                                          waypoints=((0.0, 0.0), (2.0, 0.0), (1.0, 0.0))))


def test_expected_track_speeds_differential_drive() -> None:
    v, omega, s = 0.2, 0.05, 1.6
    v_left, v_right = expected_track_speeds(v, omega, s)
    assert (v_left, v_right) == pytest.approx((0.2 - 0.04, 0.2 + 0.04))
    # χ = 1: differential drive, turn radius R = s/2·(V_R + V_L)/(V_R − V_L) = v/ω
    assert s / 2 * (v_right + v_left) / (v_right - v_left) == pytest.approx(v / omega)
    # docs/model.md slip 3's forward map recovers the inputs (y_L = +s/2, y_R = −s/2)
    y_l, y_r = s / 2, -s / 2
    assert (v_right - v_left) / (y_l - y_r) == pytest.approx(omega)
    assert (v_right * y_l - v_left * y_r) / (y_l - y_r) == pytest.approx(v)
    # a right turn slows the right track
    v_left, v_right = expected_track_speeds(0.2, -0.1, 1.92)
    assert v_right < v_left and (v_left - v_right) == pytest.approx(0.192)


@pytest.mark.parametrize("kind", ["straight", "arc", "waypoints"])
def test_anchored_is_the_rigid_motion_of_the_path(kind: str) -> None:
    """Every sample of the anchored reference is the original sample moved by the rigid
    motion that takes the path's start pose to the anchor; speeds and timing unchanged."""
    spec = ReferenceSpec(kind=kind, speed_mps=0.2, start_time_s=0.5, radius_m=4.0,
                         turn_angle_rad=1.0, run_in_m=0.3,
                         waypoints=((1.0, 2.0), (4.0, 2.0), (6.0, 5.0)))
    ref = Reference.from_spec(spec)
    anchor = (5.7, -1.3, 2.4)
    moved = ref.anchored(anchor)
    assert moved.start_pose == pytest.approx(anchor, abs=1e-12)
    x0, y0, h0 = ref.start_pose
    turn = anchor[2] - h0
    for t in (0.0, 0.5, 3.0, 12.0, 30.0, 80.0):
        a, b = ref.sample(t), moved.sample(t)
        dx, dy = a.x_m - x0, a.y_m - y0
        assert b.x_m == pytest.approx(anchor[0] + math.cos(turn) * dx - math.sin(turn) * dy,
                                      abs=1e-9)
        assert b.y_m == pytest.approx(anchor[1] + math.sin(turn) * dx + math.cos(turn) * dy,
                                      abs=1e-9)
        assert b.heading_rad == pytest.approx(a.heading_rad + turn, abs=1e-12)
        assert (b.speed_mps, b.yaw_rate_radps) == (a.speed_mps, a.yaw_rate_radps)
    assert moved.end_time_s == ref.end_time_s
    # anchored where it starts: the same path
    same = ref.anchored(ref.start_pose)
    for t in (0.0, 4.0, 40.0):
        a, b = ref.sample(t), same.sample(t)
        assert (b.x_m, b.y_m, b.heading_rad) == pytest.approx((a.x_m, a.y_m, a.heading_rad),
                                                              abs=1e-12)
