"""The WECS dashboard: a viser web page fed only by zenoh telemetry.

:class:`Dashboard` owns the viser server and one GUI thread. Data flow::

    zenoh callbacks ──ingest──▶ FleetModel (bounded buffers, one lock)
                                     │ GUI thread, every 1/rate_hz s:
                                     ├─ fold new samples into the running metrics
                                     ├─ build one RobotView per robot (under the lock)
                                     └─ update the shared 3D scene and every page's panel

zenoh callbacks never touch viser; viser callbacks (buttons) run in viser's thread pool and
send their zenoh queries from there (blocking ≤ the command timeout), never in the GUI
thread. The server listens on ``127.0.0.1`` unless told otherwise (a non-loopback host is
logged as a warning); the share-URL tunnel is never requested.

Usage (``wecs-dashboard`` does this, see ``docs/dashboard.md``)::

    with zenoh.open(conf) as session:
        model = FleetModel()
        feed = ZenohFeed(session, model)
        app = Dashboard(model, Commander(session), peers=feed.peers, port=8080)
        app.start(); ...; app.stop()
"""

from __future__ import annotations

import ipaddress
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Final

import viser

from dashboard.model import STALE_AFTER_S, FleetModel
from dashboard.panel import CAMERA_OFFSET, ClientPanel
from dashboard.scene import RobotScene, add_floor
from dashboard.views import MAX_POINTS, WINDOW_S, RobotView, banner_html, build_view
from dashboard.zenoh_io import Commander, CommandResult
from wecs_service.control.walking import CONTROLLERS
from wecs_service.scenario import builtin_scenarios

log = logging.getLogger(__name__)

RATE_HZ: Final = 10.0
"""GUI update rate, Hz (plots, panels)."""
SCENE_RATE_HZ: Final = 5.0
"""3D scene update rate, Hz (robot poses, paths, camera follow). Each update makes every
browser render a frame: kept lower than the plots' rate for browsers without a GPU."""
PEER_CHECK_PERIOD_S: Final = 1.0
"""How often the zenoh connection is checked, s."""


def is_loopback(host: str) -> bool:
    """True if ``host`` names the loopback interface only (``127.0.0.0/8``, ``::1``)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class Dashboard:
    """The viser app (see module docstring)."""

    def __init__(
        self,
        model: FleetModel,
        commander: Commander | None,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        rate_hz: float = RATE_HZ,
        scene_rate_hz: float = SCENE_RATE_HZ,
        window_s: float = WINDOW_S,
        max_points: int = MAX_POINTS,
        stale_after_s: float = STALE_AFTER_S,
        peers: Callable[[], int] | None = None,
        controllers: Sequence[str] = CONTROLLERS,
        scenarios: Sequence[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Start the viser server on ``host:port`` (the GUI thread starts in :meth:`start`).

        ``peers`` returns the number of zenoh peers/routers connected; 0 shows the
        "zenoh unreachable" banner (None: not checked, e.g. when the dashboard shares
        its session with the publishers in one process). viser moves to the next free port
        if ``port`` is taken: read :attr:`port`.
        """
        if not is_loopback(host):
            log.warning("dashboard listening on %s: reachable from other machines, "
                        "and its controls can command the robot", host)
        self.model = model
        self.commander = commander
        self.rate_hz = rate_hz
        self.scene_period_s = 1.0 / scene_rate_hz
        self._next_scene = 0.0
        self.window_s = window_s
        self.max_points = max_points
        self.stale_after_s = stale_after_s
        self.peers = peers
        self.clock = clock
        self.controllers = tuple(controllers)
        self.scenarios = tuple(scenarios if scenarios is not None else builtin_scenarios())
        self.server = viser.ViserServer(host=host, port=port, label="WECS dashboard",
                                        verbose=False)
        self.host = host
        self.port = self.server.get_port()
        self.server.gui.configure_theme(show_share_button=False, control_width="large")
        self.server.initial_camera.position = tuple(CAMERA_OFFSET + (0.0, 0.0, 0.8))
        self.server.initial_camera.look_at = (0.0, 0.0, 0.8)
        add_floor(self.server.scene)
        self.ticks = 0
        """GUI updates done."""
        self.tick_time_s = 0.0
        """Duration of the latest GUI update, s."""
        self._scenes: dict[str, RobotScene] = {}
        self._panels: dict[int, ClientPanel] = {}
        self._panels_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._peer_count: int | None = None
        self._next_peer_check = 0.0
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    @property
    def url(self) -> str:
        """The page's address, e.g. ``http://127.0.0.1:8080``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    # -- lifecycle ---------------------------------------------------------------------

    def start(self) -> None:
        """Start the GUI update thread."""
        if self._thread is not None:
            raise RuntimeError("dashboard already started")
        self._thread = threading.Thread(target=self._loop, name="wecs-dashboard-gui",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the GUI thread and the viser server."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.server.stop()

    def __enter__(self) -> Dashboard:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- clients -----------------------------------------------------------------------

    def _send(self, robot_id: str, command: str, token: str, value: Any) -> CommandResult:
        if self.commander is None:
            return CommandResult(False, "no zenoh session: commands unavailable")
        log.info("command %s%s to %s", command, "" if value is None else f"={value}", robot_id)
        return self.commander.send(robot_id, command, token, value)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        panel = ClientPanel(client, self._send, self.controllers, self.scenarios,
                            window_s=self.window_s)
        with self._panels_lock:
            self._panels[client.client_id] = panel
        log.info("client %d connected", client.client_id)

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._panels_lock:
            self._panels.pop(client.client_id, None)

    # -- the GUI thread ----------------------------------------------------------------

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_tick = time.monotonic()
        while not self._stop.is_set():
            started = time.monotonic()
            try:
                self.tick()
            except Exception:  # noqa: BLE001 - keep the page alive; log and go on
                log.exception("dashboard update failed")
            self.tick_time_s = time.monotonic() - started
            # never more than a third of the time (of the GIL the 1 kHz threads need too)
            next_tick = max(next_tick + period, time.monotonic() + 2.0 * self.tick_time_s)
            self._stop.wait(max(0.0, next_tick - time.monotonic()))

    def _banner(self, robot_ids: list[str], views: dict[str, RobotView],
                selected: str | None) -> str:
        if self.peers is not None and self._peer_count == 0:
            return "zenoh unreachable: no peer or router connected"
        if not robot_ids:
            return "Waiting for robots on zenoh ..."
        view = views.get(selected) if selected is not None else None
        if view is not None and view.stale:
            age = "never" if view.age_s == float("inf") else f"{view.age_s:.1f} s ago"
            return f"Telemetry of {view.robot_id} is stale (last message {age})"
        return ""

    def tick(self) -> None:
        """One GUI update: metrics, views, scene, panels (the GUI thread calls this)."""
        now = self.clock()
        if self.peers is not None and now >= self._next_peer_check:
            self._next_peer_check = now + PEER_CHECK_PERIOD_S
            try:
                self._peer_count = self.peers()
            except Exception:  # noqa: BLE001 - session closed
                self._peer_count = 0
        self.model.update()
        robot_ids = self.model.robot_ids()
        with self._panels_lock:
            panels = list(self._panels.values())
        for panel in panels:
            panel.set_robots(robot_ids)
        wanted = {(p.selected, p.window_s) for p in panels if p.selected is not None}
        selected = {robot_id for robot_id, _ in wanted}
        views: dict[tuple[str, float], RobotView] = {}
        scene_data = {}
        with self.model.lock:
            for robot_id in robot_ids:
                robot = self.model.robot(robot_id)
                if robot is None:
                    continue
                for want, window_s in wanted:
                    if want == robot_id:
                        views[(robot_id, window_s)] = build_view(
                            robot, now, window_s=window_s, stale_after_s=self.stale_after_s)
                if now >= self._next_scene:
                    scene_data[robot_id] = (robot.pose(), robot.path.points(),
                                            robot.path.version, robot.trail.points(),
                                            robot.trail.version)
        for robot_view in views.values():  # decimation outside the lock
            robot_view.finish(self.max_points)
        scene_due = now >= self._next_scene
        if scene_due:
            self._next_scene = max(self._next_scene + self.scene_period_s, now)
        for robot_id, (pose, path, path_v, trail, trail_v) in scene_data.items():
            if not scene_due:
                break
            scene = self._scenes.get(robot_id)
            if scene is None:
                scene = self._scenes[robot_id] = RobotScene(self.server.scene, robot_id)
            xyh = (0.0, 0.0, 0.0) if pose is None else pose[:3]
            scene.set_pose(*xyh)
            scene.set_highlight(robot_id in selected)
            scene.set_path(path, path_v, xyh, now)
            scene.set_trail(trail, trail_v, now)
        by_robot = {robot_id: view for (robot_id, _), view in views.items()}
        for panel in panels:
            try:
                view = views.get((panel.selected, panel.window_s)) if panel.selected else None
                panel.show(view, banner_html(self._banner(robot_ids, by_robot,
                                                          panel.selected)),
                           follow=scene_due)
            except Exception:  # noqa: BLE001 - a closing page must not stop the others
                log.debug("panel update failed", exc_info=True)
        self.ticks += 1
