"""The dashboard as a tool, in a real browser, on a replay (``wecs-replay`` → ``wecs-dashboard``).

A record of 8 s of the lockstep service + vehicle (``record_via_can``) is played in a loop
by ``wecs-replay --as replay-1`` (the zenoh router here, on a free loopback port);
``wecs-dashboard`` connects to it; Debian's headless Chromium (Playwright,
``executable_path=/usr/bin/chromium``, a fresh profile) opens the page. Checked: the robot
is tagged "replay", the plots have data and labelled axes, "Pause plots" freezes the
charts while the sample counter goes on, "Export visible window (CSV)" downloads the frozen
window (header with units, the rows of the window at full rate, t increasing within the
window; the same file twice while paused), and the plots move again after resuming.
Screenshot (paused, 5 s or more into the run): ``test-artifacts/dashboard-replay.png``
(the README's ``docs/after-run.png``).
"""

from __future__ import annotations

import csv
import io
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from test_browser import ARTIFACTS, CHROMIUM, CHROMIUM_FLAGS, _text, _wait  # shared

from dashboard.launcher import free_port
from wecs_experiments.recorded_run import record_via_can
from wecs_service.scenario import load_scenario

BIN = Path(sys.executable).parent
ROBOT = "replay-1"
WINDOW_S = 30.0
"""The dashboard's default plot window, s."""


class Proc:
    """A child process whose output lines are collected by a thread."""

    def __init__(self, argv: list[str]) -> None:
        self.lines: list[str] = []
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1)
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def wait_for(self, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if text in line:
                    return line
            assert self.proc.poll() is None, "\n".join(self.lines[-20:])
            time.sleep(0.1)
        raise AssertionError(f"no {text!r} within {timeout} s: " + "\n".join(self.lines[-20:]))

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


@pytest.fixture()
def replay_page(tmp_path: Path) -> Iterator[str]:
    """``wecs-replay --loop`` of an 8 s record and ``wecs-dashboard`` on it: the page URL."""
    record = tmp_path / "rec"
    record_via_can(record, load_scenario("curve"), "smc-so", duration_s=8.0)
    zport, web = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    replay = Proc([str(BIN / "wecs-replay"), str(record), "--as", ROBOT, "--loop",
                   "--zenoh-listen", endpoint])
    dashboard: Proc | None = None
    try:
        replay.wait_for("wecs-replay:", 20)
        dashboard = Proc(["nice", "-n", "5", str(BIN / "wecs-dashboard"), "--port", str(web),
                          "--zenoh-connect", endpoint])
        line = dashboard.wait_for("wecs-dashboard: http://", 30)
        yield line.split()[1]
    finally:
        codes = [dashboard.stop() if dashboard is not None else 0, replay.stop()]
        print("wecs-replay:", *replay.lines[-10:], sep="\n  ")  # shown on failure
        if dashboard is not None:
            print("wecs-dashboard:", *dashboard.lines[-20:], sep="\n  ")
    assert codes[1] == 0, replay.lines[-5:]  # the dashboard's own exit: see the report


CHART_X = """() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(u => {
    const x = u.chart.data[0]; return x.length > 2 && Number.isFinite(u.chart.scales.x.min)
    ? [x.length, x[x.length - 1]] : null; })"""
"""Per uPlot chart: [points, last x] (null while empty)."""
STATE_CHARTS = (0, 1, 3, 4)
"""The charts of the state samples (speeds, heading, valves, observer; the tracking-error
chart, index 2, needs sim truth, which a service record does not hold)."""
AXIS_LABELS = """() => Object.values(window.__viserTestpoints?.uplots ?? {}).map(
    u => u.chart.axes.map(a => a.label ?? null))"""


def _download(page: Any) -> bytes:
    with page.expect_download(timeout=20_000) as info:
        page.get_by_role("button", name="Export visible window (CSV)").click()
    path = info.value.path()
    return Path(path).read_bytes()


def _last_x(charts: list[Any]) -> float:
    return max(c[1] for c in charts if c)


def _pause_past(page: Any, t_s: float, attempts: int = 3) -> list[Any]:
    """Pause the plots with more than ``t_s`` of the run on them: the frozen charts.

    The record plays in a loop, so the run may start again between the wait and the pause
    taking effect (a slow host lags the page by seconds); then resume and wait again."""
    for _ in range(attempts):
        _wait(f"{t_s:g} s of the run on the charts",
              lambda: _last_x(page.evaluate(CHART_X)) > t_s, 60)
        page.get_by_label("Pause plots").check(force=True)
        time.sleep(1.0)
        frozen: list[Any] = page.evaluate(CHART_X)
        if _last_x(frozen) > t_s:
            return frozen
        page.get_by_label("Pause plots").uncheck(force=True)
    raise AssertionError(f"the replay started again before each of {attempts} pauses")


def test_dashboard_on_a_replay_pause_and_export_csv(replay_page: str) -> None:
    if not CHROMIUM.exists():
        pytest.fail("/usr/bin/chromium is missing: run `make browser` "
                    "(apt-get install -y chromium) before the tests")
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_FLAGS,
                                     headless=True)
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 960},
                                    accept_downloads=True)
            page.set_default_timeout(15_000)
            page.goto(replay_page, wait_until="domcontentloaded", timeout=60_000)
            _wait("the replayed robot in the selector", lambda: page.evaluate(
                "id => [...document.querySelectorAll('input')].some(e => e.value === id)",
                ROBOT), 90)
            tag = _wait("the replay tag", lambda: _text(page, "wecs-replay"), 45)
            assert tag.startswith("replay")
            charts = _wait("data in every chart fed by the state samples", lambda: (
                lambda c: c if len(c) == 5 and all(c[i] for i in STATE_CHARTS) else None)(
                page.evaluate(CHART_X)), 60)
            assert charts[2] is None  # tracking errors need sim truth: not in a service record
            labels = page.evaluate(AXIS_LABELS)
            assert all(ax[0] == "service run time t, s" for ax in labels), labels
            assert ["ω, rad/s" in ax for ax in labels].count(True) == 1, labels
            # pause: the charts freeze while the samples keep arriving
            frozen = _pause_past(page, 5.0)
            n0 = int(_text(page, "wecs-samples-state") or 0)
            _wait("new samples while paused",
                  lambda: int(_text(page, "wecs-samples-state") or 0) > n0 + 500, 45)
            assert page.evaluate(CHART_X) == frozen
            page.evaluate("""() => document.querySelectorAll('.mantine-Notification-root')
                .forEach(n => n.remove())""")  # viser's "software WebGL" notice
            page.mouse.move(760, 700)  # no tooltip over the panel
            time.sleep(0.5)
            page.screenshot(path=str(ARTIFACTS / "dashboard-replay.png"), timeout=60_000)

            # export the visible (frozen) window
            first = _download(page)
            again = _download(page)
            assert first == again  # still paused: the same window
            rows = list(csv.reader(io.StringIO(first.decode())))
            header, body = rows[0], rows[1:]
            assert header[:3] == ["t [s]", "omega_left [rad/s]", "omega_ref_left [rad/s]"]
            assert "u_left [1]" in header and "along_track_error [mm]" not in header[:3]
            t = [float(r[0]) for r in body]
            # the window at full rate (1 kHz; a loaded host drops some), not the ≤ 600 points
            assert len(body) > 2500 and len(body) > 500 * (t[-1] - t[0]), (len(body), t[0], t[-1])
            assert all(b > a for a, b in zip(t, t[1:], strict=False))
            assert t[-1] - t[0] <= WINDOW_S + 1e-6
            assert abs(t[-1] - _last_x(frozen)) < 0.2  # the window that is on the page
            omega = [float(r[1]) for r in body if r[1]]
            assert len(omega) == len(body) and max(abs(w) for w in omega) > 0.1

            # resume: the charts move again
            page.get_by_label("Pause plots").uncheck(force=True)
            _wait("the charts moving again", lambda: page.evaluate(CHART_X) != frozen, 45)
        finally:
            browser.close()
