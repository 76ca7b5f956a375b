"""The time-parameterised walking reference (X_ref(t), Y_ref(t), φ_ref(t)) (docs/model.md,
"The controllers": Reference).

Pure geometry and timing, no I/O. A :class:`Reference` is a path made of segments (straight
lines and circular arcs) walked at a constant speed after an ideal speed step:

* before ``start_time_s`` the reference stands still at the start pose (speed 0);
* at ``start_time_s`` the speed steps to ``speed_mps`` and the position starts moving, so
  the arc length walked is ``s(t) = speed_mps · (t − start_time_s)``. The step is ideal:
  ``accel_mps2`` and ``yaw_accel_radps2`` are 0 everywhere (the jump in speed and the
  jumps in yaw rate at the ends of an arc are not reported as impulses);
* after the end of a finite path it stands still at the end pose (speed 0, yaw rate 0).

Paths (``ReferenceSpec.kind``):

* ``straight``: an infinite line from the origin along +X (heading 0).
* ``arc``: ``run_in_m`` straight along +X, then an arc of radius ``|radius_m|`` turning
  left if ``radius_m > 0`` (heading increases, yaw rate = speed/radius_m) through
  ``turn_angle_rad``, then straight forever.
* ``waypoints``: the polyline through the waypoints in world coordinates; the robot is
  assumed to start at ``waypoints[0]`` with the heading of the first leg. Corners are
  rounded with circular fillets of radius ``|radius_m|``, shrunk where a leg is too short
  (see :meth:`Reference.from_spec`). The path ends at the last waypoint.

Signs follow docs/model.md (Conventions): x forward, y left, heading counter-clockwise.
The heading is unwrapped (continuous, not wrapped to ±π).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

from wecs_service.angles import wrap_angle
from wecs_service.scenario import ReferenceSpec

_EPS_M = 1e-12
"""Segments shorter than this (m) are dropped; corners turning less than this (rad) are
not filleted."""


@dataclass(frozen=True, init=False)
class ReferenceSample:
    """The reference at one instant.

    t: time, s. x_m, y_m: position of the chassis centre in the world frame, m.
    heading_rad: heading, rad (unwrapped). speed_mps: forward speed, m/s.
    yaw_rate_radps: heading rate, rad/s (+ left). accel_mps2: forward acceleration, m/s²
    (always 0: ideal speed step). yaw_accel_radps2: yaw acceleration, rad/s² (always 0).
    """

    t: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    yaw_rate_radps: float
    accel_mps2: float
    yaw_accel_radps2: float

    def __init__(self, t: float, x_m: float, y_m: float, heading_rad: float, speed_mps: float,
                 yaw_rate_radps: float, accel_mps2: float, yaw_accel_radps2: float) -> None:
        # The frozen dataclass's generated __init__ sets each field with
        # object.__setattr__ (≈ 1.8 µs for eight fields); filling the instance dict at
        # once is the same object (frozen, eq, hash, repr, asdict) at 0.7 µs, and a
        # sample is made every control period.
        self.__dict__.update(t=t, x_m=x_m, y_m=y_m, heading_rad=heading_rad,
                             speed_mps=speed_mps, yaw_rate_radps=yaw_rate_radps,
                             accel_mps2=accel_mps2, yaw_accel_radps2=yaw_accel_radps2)


Pose = tuple[float, float, float]
"""A pose (x m, y m, heading rad)."""


@dataclass(frozen=True)
class Segment:
    """One piece of the path: a line (``curvature == 0``) or a circular arc.

    s0_m: arc length at the segment's start, m. length_m: its length, m (may be ``inf``
    for the last segment). x0_m, y0_m, heading0_rad: start pose, m, m, rad.
    curvature_1pm: 1/radius, 1/m (+ left turn, 0 for a line).
    """

    s0_m: float
    length_m: float
    x0_m: float
    y0_m: float
    heading0_rad: float
    curvature_1pm: float

    def pose_at(self, d: float) -> Pose:
        """Pose (x m, y m, heading rad) at distance ``d`` (m) from the segment's start."""
        k = self.curvature_1pm
        if k == 0.0:
            return (
                self.x0_m + d * math.cos(self.heading0_rad),
                self.y0_m + d * math.sin(self.heading0_rad),
                self.heading0_rad,
            )
        half = 0.5 * k * d
        # chord of length 2 sin(kd/2)/k in the direction of the mean heading: exact for a
        # circle and well conditioned for small curvature
        chord = 2.0 * math.sin(half) / k
        mid = self.heading0_rad + half
        return (self.x0_m + chord * math.cos(mid), self.y0_m + chord * math.sin(mid),
                self.heading0_rad + 2.0 * half)

    @property
    def end_pose(self) -> Pose:
        """Pose at the segment's end (x m, y m, heading rad); only for a finite segment."""
        return self.pose_at(self.length_m)


def _append(segments: list[Segment], length: float, curvature: float,
            pose: Pose, s0: float) -> tuple[Pose, float]:
    """Append a segment starting at ``pose`` if it is not negligible; return the end pose
    and the arc length at the end."""
    if length <= _EPS_M:
        return pose, s0
    seg = Segment(s0, length, pose[0], pose[1], pose[2], curvature)
    segments.append(seg)
    if math.isinf(length):
        return pose, math.inf
    return seg.end_pose, s0 + length


def _waypoint_segments(points: tuple[tuple[float, float], ...],
                       fillet_radius: float) -> list[Segment]:
    """Lines and corner fillets of the waypoint polyline (see :meth:`Reference.from_spec`)."""
    if len(points) < 2:
        raise ValueError(f"waypoints needs >= 2 points, got {len(points)}")
    n = len(points)
    legs = [(points[j + 1][0] - points[j][0], points[j + 1][1] - points[j][1])
            for j in range(n - 1)]
    lengths = [math.hypot(dx, dy) for dx, dy in legs]
    if min(lengths) <= _EPS_M:
        raise ValueError("consecutive waypoints must be distinct")
    directions = [math.atan2(dy, dx) for dx, dy in legs]
    # unwrapped leg headings and the signed turn at each interior vertex
    turns = [0.0] + [wrap_angle(directions[j] - directions[j - 1]) for j in range(1, n - 1)] + [0.0]
    headings = [directions[0]]
    for j in range(1, n - 1):
        headings.append(headings[-1] + turns[j])
    # tangent length of each fillet, limited by the legs it shares with its neighbours
    tangent = [0.0] * n
    for i in range(1, n - 1):
        a = abs(turns[i])
        if a <= _EPS_M:
            continue
        if a >= math.pi - 1e-9:
            raise ValueError(f"waypoint {i} reverses the direction; no fillet possible")
        avail_in = lengths[i - 1] if i - 1 == 0 else 0.5 * lengths[i - 1]
        avail_out = lengths[i] if i + 1 == n - 1 else 0.5 * lengths[i]
        tangent[i] = min(fillet_radius * math.tan(0.5 * a), avail_in, avail_out)

    # every segment starts at its exact anchor point (no accumulated rounding)
    segments: list[Segment] = []
    s = 0.0
    for j in range(n - 1):
        ux, uy = legs[j][0] / lengths[j], legs[j][1] / lengths[j]
        (xa, ya), (xb, yb) = points[j], points[j + 1]
        start = (xa + tangent[j] * ux, ya + tangent[j] * uy, headings[j])
        _, s = _append(segments, lengths[j] - tangent[j] - tangent[j + 1], 0.0, start, s)
        if tangent[j + 1] > 0.0:
            a = abs(turns[j + 1])
            radius = tangent[j + 1] / math.tan(0.5 * a)
            corner = (xb - tangent[j + 1] * ux, yb - tangent[j + 1] * uy, headings[j])
            _, s = _append(segments, radius * a, math.copysign(1.0 / radius, turns[j + 1]),
                           corner, s)
    return segments


@dataclass(frozen=True)
class _Tail:
    """Standing still at the end of a finite path."""

    x_m: float
    y_m: float
    heading_rad: float


class Reference:
    """A walking reference: path segments walked at ``speed_mps`` from ``start_time_s``.

    Build it with :meth:`from_spec`; query it with :meth:`sample`.
    """

    def __init__(self, segments: list[Segment], speed_mps: float, start_time_s: float) -> None:
        """``segments`` must be contiguous (each starts where the previous ends, ``s0_m``
        increasing from 0); speed in m/s (> 0), start time in s."""
        if not segments:
            raise ValueError("a reference needs at least one segment")
        if not speed_mps > 0.0:
            raise ValueError(f"speed_mps must be > 0, got {speed_mps!r}")
        self.segments: tuple[Segment, ...] = tuple(segments)
        self.speed_mps = float(speed_mps)
        self.start_time_s = float(start_time_s)
        self._starts = [seg.s0_m for seg in self.segments]
        last = self.segments[-1]
        self._length = last.s0_m + last.length_m
        first = self.segments[0]
        self._start_pose = (first.x0_m, first.y0_m, first.heading0_rad)
        self._tail = None if math.isinf(self._length) else _Tail(*last.end_pose)

    @classmethod
    def from_spec(cls, spec: ReferenceSpec) -> Reference:
        """Build the reference of a (validated) :class:`ReferenceSpec`.

        For ``waypoints`` the fillet at a corner turning by α has tangent length
        ``T = |radius_m|·tan(|α|/2)``, capped so that neighbouring fillets never overlap:
        a fillet may use at most half of a leg it shares with another corner, and all of
        a leg whose other end is the first or last waypoint. A capped fillet gets the
        smaller radius ``T / tan(|α|/2)``. Raises ``ValueError`` on an unusable spec.
        """
        if spec.kind == "straight":
            segments = [Segment(0.0, math.inf, 0.0, 0.0, 0.0, 0.0)]
        elif spec.kind == "arc":
            if spec.radius_m == 0.0 or not spec.turn_angle_rad > 0.0:
                raise ValueError("arc needs radius_m != 0 and turn_angle_rad > 0")
            segments = []
            pose, s = _append(segments, spec.run_in_m, 0.0, (0.0, 0.0, 0.0), 0.0)
            pose, s = _append(segments, abs(spec.radius_m) * spec.turn_angle_rad,
                              1.0 / spec.radius_m, pose, s)
            _append(segments, math.inf, 0.0, pose, s)
        elif spec.kind == "waypoints":
            segments = _waypoint_segments(spec.waypoints, abs(spec.radius_m))
        else:
            raise ValueError(f"unknown reference kind {spec.kind!r}")
        return cls(segments, spec.speed_mps, spec.start_time_s)

    @property
    def start_pose(self) -> Pose:
        """Where the path begins (x m, y m, heading rad)."""
        return self._start_pose

    def anchored(self, pose: Pose) -> Reference:
        """The same path and timing, moved rigidly so that it begins at ``pose`` (x m,
        y m, heading rad) instead of :attr:`start_pose`.

        The service anchors the reference at the robot's estimated pose whenever a run
        starts, so a START after a stop mid-path walks the scenario's path from where the
        robot stands instead of steering back to the path's original origin. Anchoring at
        :attr:`start_pose` gives the same path (to rounding).
        """
        x0, y0, h0 = self._start_pose
        xa, ya, ha = pose
        turn = ha - h0
        c, s = math.cos(turn), math.sin(turn)

        def move(seg: Segment) -> Segment:
            dx, dy = seg.x0_m - x0, seg.y0_m - y0
            return Segment(seg.s0_m, seg.length_m, xa + c * dx - s * dy, ya + s * dx + c * dy,
                           seg.heading0_rad + turn, seg.curvature_1pm)

        return Reference([move(seg) for seg in self.segments], self.speed_mps,
                         self.start_time_s)

    @property
    def path_length_m(self) -> float:
        """Total path length, m (``inf`` for ``straight`` and ``arc``, which end in an
        endless straight)."""
        return self._length

    @property
    def end_time_s(self) -> float:
        """Time at which the reference reaches the end of the path and stops, s (``inf``
        for an endless path)."""
        return self.start_time_s + self._length / self.speed_mps

    def sample(self, t: float) -> ReferenceSample:
        """The reference at time ``t`` (s); see the module docstring for the semantics."""
        if t < self.start_time_s:
            x, y, h = self._start_pose
            return ReferenceSample(t, x, y, h, 0.0, 0.0, 0.0, 0.0)
        s = self.speed_mps * (t - self.start_time_s)
        tail = self._tail
        if tail is not None and s >= self._length:
            return ReferenceSample(t, tail.x_m, tail.y_m, tail.heading_rad, 0.0, 0.0, 0.0, 0.0)
        seg = self.segments[bisect_right(self._starts, s) - 1]
        x, y, h = seg.pose_at(s - seg.s0_m)
        return ReferenceSample(t, x, y, h, self.speed_mps,
                               self.speed_mps * seg.curvature_1pm, 0.0, 0.0)


def expected_track_speeds(speed_mps: float, yaw_rate_radps: float,
                          icr_spacing_m: float) -> tuple[float, float]:
    """Track speeds (V_left, V_right), m/s, that give forward speed ``speed_mps`` (m/s) and
    yaw rate ``yaw_rate_radps`` (rad/s, + left) with the track ICRs ``icr_spacing_m`` (m)
    apart.

    docs/model.md, slip 3 (ICR kinematics, Martínez et al. 2005): with y_L = +χB/2,
    y_R = −χB/2 (so ``icr_spacing_m`` = y_L − y_R = χB), ω_z = (V_R − V_L)/(y_L − y_R) and
    v_x = (V_R·y_L − V_L·y_R)/(y_L − y_R) = (V_L + V_R)/2. Inverting gives
    V_L = v − ω·χB/2, V_R = v + ω·χB/2. With χ = 1 this is the differential drive.
    """
    half = 0.5 * yaw_rate_radps * icr_spacing_m
    return speed_mps - half, speed_mps + half
