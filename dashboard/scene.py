"""The 3D scene: roadway, robots, reference paths, trails (viser scene API).

World frame = the roadway frame of the telemetry: x forward at the start, y left, z up,
metres; heading φ counter-clockwise about z. Per robot ``<id>`` the scene holds:

- ``/robots/<id>``: a frame posed (x, y, φ) from sim truth when present, else from the
  reference; under it the chassis (box), the two tracks (boxes at y = ±B/2), the drill
  mast, a heading arrow, the robot id as a label and a green plate under the tracks,
  shown while the robot is selected on a page (every robot is drawn, the fleet at once);
- ``/paths/<id>``: the reference path (polyline of x_ref, y_ref), blue;
- ``/trails/<id>``: the driven trail (polyline of the true x, y), orange, bounded;
- ``/roadway/<id>``: the roadway along the reference path, :data:`ROADWAY_WIDTH_M` wide:
  two walls and a floor strip, extended :data:`LOOKAHEAD_M` ahead of the reference.

A floor grid lies under everything. Geometry is sent again only when it changed.
"""

from __future__ import annotations

import math
import re
from typing import Any, Final

import numpy as np
import viser
from numpy.typing import NDArray

from dashboard.buffers import PATH_SPACING_M, FloatArray

ROADWAY_WIDTH_M: Final = 4.0
"""Width of the roadway between the walls, m."""
WALL_HEIGHT_M: Final = 2.6
"""Height of the roadway walls, m."""
LOOKAHEAD_M: Final = 6.0
"""The roadway is drawn this far ahead of the reference (along its heading), m."""
BEHIND_M: Final = 4.0
"""... and this far behind the start of the path, m."""
REDRAW_PERIOD_S: Final = 1.0
"""The reference path and the trail are sent again at most this often, s."""
ROAD_REBUILD_M: Final = 1.0
"""The roadway mesh is rebuilt when the path has grown by this much, m."""
WALL_SPACING_M: Final = 0.25
"""Wall vertices are at least this far apart along the path, m."""
TRACK_GAUGE_M: Final = 1.6
"""Track centre distance B, m (``MachineParams.track_gauge``; docs/model.md, Parameters)."""
TRACK_LENGTH_M: Final = 2.9
"""Overall track length (contact length 2.4 m plus sprocket and idler), m."""
TRACK_WIDTH_M: Final = 0.45
TRACK_HEIGHT_M: Final = 0.55
BODY_DIMS_M: Final = (3.2, 1.3, 0.7)
"""Chassis box (length, width, height), m."""
MAST_DIMS_M: Final = (0.35, 0.35, 2.2)
"""Drill mast box, m (stands at the front of the chassis)."""

PATH_COLOR: Final = (40, 110, 230)
TRAIL_COLOR: Final = (240, 130, 20)
BODY_COLOR: Final = (230, 190, 40)
TRACK_COLOR: Final = (50, 50, 55)
WALL_COLOR: Final = (120, 105, 90)
FLOOR_COLOR: Final = (70, 70, 75)
HIGHLIGHT_COLOR: Final = (47, 158, 68)
"""The plate under the selected robot(s)."""


def node_name(robot_id: str) -> str:
    """A scene-tree-safe form of ``robot_id`` (letters, digits, ``-``, ``_``)."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", robot_id) or "_"


def heading_wxyz(heading: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``heading`` rad about +z."""
    return (math.cos(heading / 2.0), 0.0, 0.0, math.sin(heading / 2.0))


def polyline_segments(points: FloatArray, z: float) -> NDArray[np.float32]:
    """Line segments ``(n − 1, 2, 3)`` joining consecutive (x, y) ``points`` at height z."""
    p3 = np.column_stack((points, np.full(points.shape[0], z)))
    return np.stack((p3[:-1], p3[1:]), axis=1).astype(np.float32)


def thin(points: FloatArray, spacing: float) -> FloatArray:
    """``points`` resampled along their arc length every ``spacing`` (first and last kept)."""
    if points.shape[0] < 3:
        return points
    arc = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))))
    idx = np.unique(np.searchsorted(arc, np.arange(0.0, arc[-1], spacing)))
    idx = np.unique(np.append(idx[idx < points.shape[0]], points.shape[0] - 1))
    return points[idx]


def roadway_centreline(path: FloatArray, pose: tuple[float, float, float]) -> FloatArray:
    """The roadway's centre line: the path, extended behind its start and ahead of its end.

    ``pose`` (x, y, heading) gives the direction where the path has fewer than 2 points.
    """
    if path.shape[0] < 2:
        x, y, h = pose
        d = np.array([math.cos(h), math.sin(h)])
        start = path[0] if path.shape[0] else np.array([x, y])
        return np.array([start - BEHIND_M * d, start + LOOKAHEAD_M * d])
    pts = thin(path, WALL_SPACING_M)
    d0 = pts[1] - pts[0]
    d1 = pts[-1] - pts[-2]
    d0 = d0 / (np.linalg.norm(d0) or 1.0)
    d1 = d1 / (np.linalg.norm(d1) or 1.0)
    return np.vstack((pts[0] - BEHIND_M * d0, pts, pts[-1] + LOOKAHEAD_M * d1))


def roadway_mesh(centre: FloatArray) -> tuple[NDArray[Any], ...]:
    """Wall and floor meshes along ``centre``: (wall vertices, wall faces, floor v, floor f).

    Walls are vertical strips at ±``ROADWAY_WIDTH_M``/2 from the centre line, from z = 0 to
    :data:`WALL_HEIGHT_M`; the floor is the strip between them at z = 0.005.
    """
    n = centre.shape[0]
    tangent = np.gradient(centre, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
    normal = np.column_stack((-tangent[:, 1], tangent[:, 0]))
    half = ROADWAY_WIDTH_M / 2.0
    left, right = centre + half * normal, centre - half * normal
    verts = []
    for side in (left, right):
        verts.append(np.column_stack((side, np.zeros(n))))
        verts.append(np.column_stack((side, np.full(n, WALL_HEIGHT_M))))
    wall_v = np.vstack(verts)
    i = np.arange(n - 1)
    faces = []
    for w in range(2):
        base, top = 2 * w * n, (2 * w + 1) * n
        faces.append(np.column_stack((base + i, base + i + 1, top + i + 1)))
        faces.append(np.column_stack((base + i, top + i + 1, top + i)))
    floor_v = np.vstack((np.column_stack((left, np.full(n, 0.005))),
                         np.column_stack((right, np.full(n, 0.005)))))
    floor_f = np.vstack((np.column_stack((i, n + i, n + i + 1)),
                         np.column_stack((i, n + i + 1, i + 1))))
    return (wall_v.astype(np.float32), np.vstack(faces).astype(np.uint32),
            floor_v.astype(np.float32), np.asarray(floor_f, dtype=np.uint32))


def add_floor(scene: viser.SceneApi) -> None:
    """Up direction, cheap lighting (no shadows, no environment map) and the floor grid.

    Shadows and image-based lighting multiply the cost of every frame; in a browser
    without a GPU (software WebGL) they would take the page down to a few frames per
    second, so the scene uses one hemisphere and one directional light without shadows.
    """
    scene.set_up_direction("+z")
    scene.configure_default_lights(enabled=False, cast_shadow=False)
    scene.configure_environment_map(None)
    scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255),
                               ground_color=(90, 90, 100), intensity=2.0)
    scene.add_light_directional("/lights/sun", color=(255, 255, 255), intensity=1.5,
                                cast_shadow=False, position=(-20.0, -30.0, 40.0))
    scene.add_grid("/floor", width=120.0, height=120.0, plane="xy", cell_size=0.5,
                   section_size=5.0, infinite_grid=False, shadow_opacity=0.0,
                   cell_color=(190, 190, 190), section_color=(110, 110, 110))


class RobotScene:
    """The scene nodes of one robot (see module docstring)."""

    def __init__(self, scene: viser.SceneApi, robot_id: str) -> None:
        """Create the robot's nodes in ``scene`` (at the origin until :meth:`set_pose`)."""
        self.scene = scene
        self.robot_id = robot_id
        name = node_name(robot_id)
        self.root = f"/robots/{name}"
        self._path_name = f"/paths/{name}"
        self._trail_name = f"/trails/{name}"
        self._road_name = f"/roadway/{name}"
        self.frame = scene.add_frame(self.root, show_axes=False)
        h = TRACK_HEIGHT_M
        for side, y in (("left", TRACK_GAUGE_M / 2), ("right", -TRACK_GAUGE_M / 2)):
            scene.add_box(f"{self.root}/track_{side}", color=TRACK_COLOR,
                          dimensions=(TRACK_LENGTH_M, TRACK_WIDTH_M, h), position=(0, y, h / 2),
                          cast_shadow=False, receive_shadow=False)
        bl, bw, bh = BODY_DIMS_M
        scene.add_box(f"{self.root}/body", color=BODY_COLOR, dimensions=BODY_DIMS_M,
                      position=(-0.1, 0.0, h + bh / 2 - 0.1), cast_shadow=False,
                      receive_shadow=False)
        mx, my, mz = MAST_DIMS_M
        scene.add_box(f"{self.root}/mast", color=(200, 60, 40), dimensions=MAST_DIMS_M,
                      position=(bl / 2 - mx, 0.0, h + bh - 0.1 + mz / 2), cast_shadow=False,
                      receive_shadow=False)
        top = h + bh + 0.05
        scene.add_arrows(f"{self.root}/heading", points=np.array([[[0, 0, top], [2.6, 0, top]]]),
                         colors=(220, 30, 30), shaft_radius=0.05, head_radius=0.14,
                         head_length=0.35)
        self.label = scene.add_label(f"{self.root}/label", robot_id,
                                     position=(0.0, 0.0, top + 2.4))
        self.highlight = scene.add_box(  # a plate under the robot, shown while selected
            f"{self.root}/highlight", color=HIGHLIGHT_COLOR,
            dimensions=(TRACK_LENGTH_M + 0.8, TRACK_GAUGE_M + TRACK_WIDTH_M + 0.8, 0.03),
            position=(0.0, 0.0, 0.015), cast_shadow=False, receive_shadow=False,
            visible=False)
        self.highlighted = False
        self._path_version = self._trail_version = -1
        self._path_count = self._trail_count = self._road_count = -1
        self._path_drawn = self._trail_drawn = -math.inf
        self._path_handle: viser.LineSegmentsHandle | None = None
        self._trail_handle: viser.LineSegmentsHandle | None = None

    def set_highlight(self, on: bool) -> None:
        """Show the highlight plate (the robot is selected on some page) or hide it."""
        if on != self.highlighted:
            self.highlighted = on
            self.highlight.visible = on

    def set_pose(self, x: float, y: float, heading: float) -> None:
        """Place the robot at (x, y) m with heading ``heading`` rad."""
        if not all(math.isfinite(v) for v in (x, y, heading)):
            return
        self.frame.position = (x, y, 0.0)
        self.frame.wxyz = heading_wxyz(heading)

    def set_path(self, points: FloatArray, version: int,
                 pose: tuple[float, float, float], now: float) -> None:
        """Redraw the reference path (at most every :data:`REDRAW_PERIOD_S`, or at once
        when it was cleared) and the roadway (when the path grew by :data:`ROAD_REBUILD_M`
        or was cleared). ``now``: monotonic time, s."""
        n = points.shape[0]
        if version == self._path_version:
            return
        cleared = n < self._path_count
        if not cleared and now - self._path_drawn < REDRAW_PERIOD_S:
            return
        self._path_version, self._path_count, self._path_drawn = version, n, now
        self._path_handle = self._polyline(self._path_name, self._path_handle, points,
                                           PATH_COLOR, 0.02, 0.03)
        grown = (n - self._road_count) * PATH_SPACING_M >= ROAD_REBUILD_M
        if cleared or grown or self._road_count < 0 or n < 2:
            self._road_count = n
            wall_v, wall_f, floor_v, floor_f = roadway_mesh(roadway_centreline(points, pose))
            self.scene.add_mesh_simple(f"{self._road_name}/walls", wall_v, wall_f,
                                       color=WALL_COLOR, opacity=0.45, side="double",
                                       flat_shading=True, cast_shadow=False,
                                       receive_shadow=False)
            self.scene.add_mesh_simple(f"{self._road_name}/floor", floor_v, floor_f,
                                       color=FLOOR_COLOR, opacity=0.35, side="double",
                                       cast_shadow=False, receive_shadow=False)

    def set_trail(self, points: FloatArray, version: int, now: float) -> None:
        """Redraw the driven trail (at most every :data:`REDRAW_PERIOD_S`, or at once when
        it was cleared). ``now``: monotonic time, s."""
        n = points.shape[0]
        if version == self._trail_version:
            return
        if n >= self._trail_count and now - self._trail_drawn < REDRAW_PERIOD_S:
            return
        self._trail_version, self._trail_count, self._trail_drawn = version, n, now
        self._trail_handle = self._polyline(self._trail_name, self._trail_handle, points,
                                            TRAIL_COLOR, 0.04, 0.05)

    def _polyline(self, name: str, handle: viser.LineSegmentsHandle | None, points: FloatArray,
                  color: tuple[int, int, int], z: float,
                  thickness: float) -> viser.LineSegmentsHandle | None:
        if points.shape[0] < 2:
            if handle is not None:
                handle.visible = False
            return handle
        segments = polyline_segments(points, z)
        if handle is None:
            return self.scene.add_line_segments(name, segments, colors=color,
                                                thickness=thickness)
        handle.points = segments
        handle.visible = True
        return handle

    def remove(self) -> None:
        """Remove every node of this robot."""
        for name in (self.root, self._path_name, self._trail_name, f"{self._road_name}/walls",
                     f"{self._road_name}/floor"):
            try:
                self.scene.remove_by_name(name)
            except Exception:  # noqa: BLE001 - already gone
                pass

