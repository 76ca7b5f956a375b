"""One browser tab's controls and plots (viser per-client GUI).

Every client gets its own panel, so the operator token typed on one page is never sent
to another page, and each page picks its own robot and camera. The control panel (docked
right) holds, top to bottom: the E-stop button (big, red, sticky at the top), the
stale/unreachable banner, the robot selector, the state badge and pose readout, the
controls (token, start/stop/reset, controller and scenario), the metrics and the latest
events. The plots live in a second panel docked left.

The panel never reads the model: :meth:`ClientPanel.show` is handed a
:class:`~dashboard.views.RobotView` built once per tick by the app.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any, Final, cast

import numpy as np
import viser

from dashboard.views import (
    NO_ROBOT,
    PLOTS,
    WINDOW_S,
    RobotView,
    banner_html,
    placeholder,
    window_csv,
)
from dashboard.zenoh_io import CommandResult

log = logging.getLogger(__name__)

CAMERA_OFFSET: Final = np.array([-9.0, -7.0, 7.0])
"""Initial camera position relative to the followed robot, m."""
MIN_WINDOW_S: Final = 2.0
"""Shortest plot window a page can choose, s."""
MAX_WINDOW_S: Final = 60.0
"""Longest plot window, s (the model's rings hold 65 536 samples: 65 s at 1 kHz)."""
Sender = Callable[[str, str, str, Any], CommandResult]
"""``send(robot_id, command, token, value)`` → the service's reply."""


def _style(estop_uuid: str, token_uuid: str) -> str:
    """CSS: a big sticky E-stop; the token input masked like a password field."""
    return (
        "<style>"
        # sticky needs every ancestor up to the panel's scroll area to not clip-scroll:
        # `overflow: clip` clips like `hidden` without being a scroll container
        f'div:has(> div > div > div > [id="{estop_uuid}"]) {{ overflow: clip !important; }}'
        f'div:has(> [id="{estop_uuid}"]) {{ position: sticky; top: 0; z-index: 50; '
        "background: var(--mantine-color-body); padding-top: 0.4em; }"
        f'[id="{estop_uuid}"] {{ height: 3.4rem !important; font-size: 1.3rem; font-weight: 800; '
        "letter-spacing: 0.04em; }"
        f'div:has(> div > p > label[for="{token_uuid}"]) input, '
        f'div:has(> div > div > label[for="{token_uuid}"]) input '
        "{ -webkit-text-security: disc; text-security: disc; }"
        "</style>"
    )


class ClientPanel:
    """The GUI of one connected client (see module docstring)."""

    def __init__(self, client: viser.ClientHandle, send: Sender, controllers: Sequence[str],
                 scenarios: Sequence[str], window_s: float = WINDOW_S) -> None:
        """Build the GUI of ``client``; commands go through ``send`` (blocking, ≤ timeout).
        ``window_s``: the plot window to start with, s."""
        self.client = client
        self.plotted: RobotView | None = None
        """The view whose plots are on the page (frozen while paused; what is exported)."""
        self.exports = 0
        """CSV files sent to this client."""
        self._send = send
        self.selected: str | None = None
        self._robot_ids: tuple[str, ...] = ()
        self._shown: dict[str, Any] = {}
        self._camera_ready = False
        self._synced: str | None = None  # robot whose controller/scenario the dropdowns show
        gui = client.gui
        self.style = gui.add_html("")
        self.estop = gui.add_button("EMERGENCY STOP", color="red",
                                    icon=viser.Icon.ALERT_OCTAGON_FILLED,
                                    hint="Stops the selected robot at once (always accepted)")
        self.banner = gui.add_html(banner_html("Waiting for robots on zenoh ..."))
        self.robot = gui.add_dropdown("Robot", options=(NO_ROBOT,))
        self.state_html = gui.add_html("")
        self.pose_html = gui.add_html("")
        with gui.add_folder("Controls"):
            self.token = gui.add_text("Token", "", hint="Operator token for remote control")
            self.start_btn = gui.add_button("Start", icon=viser.Icon.PLAYER_PLAY, color="green")
            self.stop_btn = gui.add_button("Stop", icon=viser.Icon.PLAYER_STOP)
            self.reset_btn = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.controller = gui.add_dropdown("Controller", options=tuple(controllers))
            self.controller_btn = gui.add_button("Select controller")
            self.scenario = gui.add_dropdown("Scenario", options=tuple(scenarios))
            self.scenario_btn = gui.add_button("Select scenario")
            self.result_html = gui.add_html("")
            self.follow = gui.add_checkbox("Follow robot", True,
                                           hint="Camera follows the selected robot")
        with gui.add_folder("Metrics"):
            self.metrics_html = gui.add_html("")
        with gui.add_folder("Events", expand_by_default=False):
            self.events_md = gui.add_markdown("")
        self.style.content = _style(self.estop._impl.uuid, self.token._impl.uuid)
        gui.main_panel.dock_right()
        gui.main_panel.set_width(380)
        self.plot_panel = gui.add_panel()
        self.plots: dict[str, viser.GuiUplotHandle] = {}
        with self.plot_panel.add_tab("Live plots", viser.Icon.CHART_LINE):
            self.samples_html = gui.add_html("")
            self.pause = gui.add_checkbox(
                "Pause plots", False, hint="Freeze the plots (data keeps arriving); untick "
                "to follow the robot again")
            start = float(min(MAX_WINDOW_S, max(MIN_WINDOW_S, window_s)))
            self.window = gui.add_slider("Window, s", min=MIN_WINDOW_S, max=MAX_WINDOW_S,
                                         step=1.0, initial_value=start,
                                         hint="Time span of the plots, s")
            self.export_btn = gui.add_button(
                "Export visible window (CSV)", icon=viser.Icon.DOWNLOAD,
                hint="Download the plotted window at full rate (not decimated) as CSV")
            for spec in PLOTS:
                empty = tuple(np.ascontiguousarray(c) for c in placeholder(len(spec.series)).T)
                self.plots[spec.key] = gui.add_uplot(
                    empty, cast(Any, spec.series), title=spec.title, scales=spec.scales,
                    axes=cast(Any, spec.axes),
                    legend={"show": True}, aspect=2.2, cursor={"drag": {"x": False}})
        self.plot_panel.dock_left()
        self.plot_panel.set_width(520)
        self._wire()

    # -- commands ----------------------------------------------------------------------

    def _wire(self) -> None:
        self.estop.on_click(lambda _: self._command("estop"))
        self.start_btn.on_click(lambda _: self._command("start"))
        self.stop_btn.on_click(lambda _: self._command("stop"))
        self.reset_btn.on_click(lambda _: self._command("reset"))
        self.controller_btn.on_click(lambda _: self._command("controller",
                                                             self.controller.value))
        self.scenario_btn.on_click(lambda _: self._command("scenario", self.scenario.value))

        @self.export_btn.on_click
        def _(_: Any) -> None:
            self.export_csv()

        @self.robot.on_update
        def _(_: Any) -> None:
            value = self.robot.value
            self.selected = value if value in self._robot_ids else None
            self._shown.clear()
            self._camera_ready = False

    def _command(self, command: str, value: Any = None) -> None:
        """Send ``command`` to the selected robot (E-stop: to every robot if none is)."""
        targets = [self.selected] if self.selected else []
        if command == "estop" and not targets:
            targets = list(self._robot_ids)
        if not targets:
            self._report(command, CommandResult(False, "no robot selected"))
            return
        for robot_id in targets:
            try:
                result = self._send(robot_id, command, self.token.value, value)
            except Exception as exc:  # noqa: BLE001 - reported on the page
                result = CommandResult(False, f"failed: {exc}")
            self._report(command if len(targets) == 1 else f"{command} {robot_id}", result)

    def _report(self, what: str, result: CommandResult) -> None:
        verdict = "accepted" if result.accepted else "refused"
        colour = "#2f9e44" if result.accepted else "#e03131"
        reason = f": {result.reason}" if result.reason else ""
        self.result_html.content = (
            f'<div id="wecs-command-result" style="color:{colour};font-size:0.85em;'
            f'padding:0 0.8em">{what} {verdict}{_escape(reason)}</div>')
        try:
            self.client.add_notification(f"{what} {verdict}", result.reason or verdict,
                                         auto_close_seconds=6.0,
                                         color="green" if result.accepted else "red")
        except Exception:  # noqa: BLE001 - the client may have gone
            log.debug("notification not shown", exc_info=True)

    @property
    def window_s(self) -> float:
        """The plot window this page asks for, s."""
        return float(self.window.value)

    @property
    def paused(self) -> bool:
        """True while the plots are frozen."""
        return bool(self.pause.value)

    def export_csv(self) -> str | None:
        """Send the plotted window (:attr:`plotted`) to the browser as a CSV download;
        return the file name (None, with a notification, if nothing is plotted)."""
        view = self.plotted
        if view is None or not view.raw:
            self._notify("Nothing to export", "no plotted data yet", "yellow")
            return None
        text = window_csv(view.raw)
        t0, t1 = view.t_end - view.window_s, view.t_end
        name = f"wecs-{view.robot_id}-{max(t0, 0.0):.1f}-{t1:.1f}s.csv"
        self.client.send_file_download(name, text.encode(), save_immediately=True)
        self.exports += 1
        return name

    def _notify(self, title: str, body: str, color: str) -> None:
        try:
            self.client.add_notification(title, body, auto_close_seconds=6.0,
                                         color=cast(Any, color))
        except Exception:  # noqa: BLE001 - the client may have gone
            log.debug("notification not shown", exc_info=True)

    # -- updates from the GUI thread ---------------------------------------------------

    def set_robots(self, robot_ids: Sequence[str]) -> None:
        """Offer ``robot_ids`` in the selector; select the first one if none is."""
        ids = tuple(robot_ids)
        if ids == self._robot_ids:
            return
        self._robot_ids = ids
        self.robot.options = ids if ids else (NO_ROBOT,)
        if self.selected not in ids:
            self.selected = ids[0] if ids else None
            self._shown.clear()
            self._camera_ready = False
        cast(Any, self.robot).value = self.selected or NO_ROBOT

    def show(self, view: RobotView | None, banner: str, *, follow: bool = True) -> None:
        """Show ``view`` (the selected robot's) and the ``banner`` HTML ("" hides it);
        with ``follow``, also move the camera after the robot (if the box is ticked)."""
        self._set("banner", self.banner, banner)
        if view is None:
            return
        if self._synced != view.robot_id and view.controller and view.scenario:
            # show the robot's current controller and scenario once (then the user's choice)
            self._synced = view.robot_id
            if view.controller in self.controller.options:
                cast(Any, self.controller).value = view.controller
            if view.scenario in self.scenario.options:
                cast(Any, self.scenario).value = view.scenario
        self._set("state", self.state_html, view.state_html)
        self._set("pose", self.pose_html, view.pose_html)
        self._set("metrics", self.metrics_html, view.metrics_html)
        self._set("samples", self.samples_html, view.samples_html)
        if self._shown.get("events") != view.events_md:
            self._shown["events"] = view.events_md
            self.events_md.content = view.events_md
        if not self.paused and self._shown.get("plot_version") != (view.plot_version,
                                                                    view.window_s):
            self._shown["plot_version"] = (view.plot_version, view.window_s)
            self.plotted = view
            for key, data in view.plots.items():
                self.plots[key].data = data
        if follow and view.pose is not None and self.follow.value:
            self._follow(view.pose)

    def _set(self, key: str, handle: viser.GuiHtmlHandle, content: str) -> None:
        if self._shown.get(key) == content:
            return
        self._shown[key] = content
        handle.content = content
        handle.visible = bool(content)

    def _follow(self, pose: tuple[float, float, float]) -> None:
        """Keep the camera's look-at on the robot, keeping the user's view offset."""
        camera = self.client.camera
        if camera.update_timestamp == 0.0:  # the client has not reported its camera yet
            return
        target = np.array([pose[0], pose[1], 0.8])
        with self.client.atomic():
            if not self._camera_ready:
                self._camera_ready = True
                camera.look_at = target
                camera.position = target + CAMERA_OFFSET
                camera.look_at = target
                return
            delta = target - camera.look_at
            if float(np.linalg.norm(delta)) > 0.005:
                camera.position = camera.position + delta  # moves look_at along


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
