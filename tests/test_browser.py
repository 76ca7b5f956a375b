"""End to end in a real browser: ``wecs-demo`` + headless Chromium (Playwright).

Starts ``wecs-demo`` on free ports (viser and zenoh, loopback only), opens the page in
Debian's chromium (``/usr/bin/chromium``, installed by ``make browser``; Playwright never
downloads a browser), and checks what an operator would: the robot appears in the
selector with state RUNNING, the plots and the sample counters receive data, the pose
readout ("X = … m") advances between two screenshots, the token field is masked, and the
E-stop button (which stays at the top when the panel scrolls) takes the service to ESTOP,
seen on the page and by a zenoh subscriber of this test. Screenshots go to
``test-artifacts/``.

The page is slow in a browser without a GPU (software WebGL) on a loaded 2-core machine:
every wait polls with bounds, the browser runs nicer than the demo, a watchdog FAULT of
the demo (CPU starvation) is reset and restarted from the page with the token, and the
browser is killed at :data:`HARD_LIMIT_S` so the test stays under 140 s whatever happens.
The limits are generous: on an idle machine the checks take 25–35 s, and CI's loaded VM,
running the demo's 1 kHz loop at 550–720 Hz, did not load the page within 50 s.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from dashboard.launcher import free_port

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                  "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
ROBOT = "wecs-browser"
TOKEN = "browser-test-token"
BUDGET_S = 110.0
"""From the demo's start to the end of the checks, s (teardown adds a few: ≤ 140 s)."""
HARD_LIMIT_S = 125.0
"""From the demo's start: the browser is killed if the checks are still running (a page
starved of CPU can block Playwright calls that have no timeout, e.g. evaluate)."""
URL_WAIT_S = 60.0
"""How long the demo may take to print its dashboard's URL, s."""


def _demo_command() -> list[str]:
    script = Path(sys.executable).with_name("wecs-demo")
    return [str(script)] if script.exists() else [sys.executable, "-m", "dashboard.demo"]


@pytest.fixture()
def demo() -> Iterator[tuple[str, int, float]]:
    """A running ``wecs-demo``: (page URL, zenoh port, start time (monotonic))."""
    t_start = time.monotonic()
    web, zport = free_port(), free_port()
    # `nice -n -5` (effective when root, as in CI; a no-op otherwise): the demo's 1 kHz
    # threads should not lose the CPU to the browser's software rendering
    proc = subprocess.Popen(
        ["nice", "-n", "-5", *_demo_command(), "--port", str(web),
         "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
         "--robot-id", ROBOT, "--token", TOKEN, "--duration", str(BUDGET_S + 30),
         "--report-every", "5",
         # the watchdogs these VMs need (tests/vm_watchdogs.toml says why)
         "--service-config", str(Path(__file__).with_name("vm_watchdogs.toml"))],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
    lines: list[str] = []
    url: list[str] = []
    ready = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip())
            if "dashboard http://" in line:
                url.append(line.split("dashboard ", 1)[1].strip())
                ready.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        if not ready.wait(URL_WAIT_S):
            pytest.fail(f"wecs-demo printed no URL within {URL_WAIT_S:g} s:\n"
                        + "\n".join(lines[-30:]))
        assert url[0] == f"http://127.0.0.1:{web}"
        yield url[0], zport, t_start
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=12.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
        reader.join(timeout=5.0)
        print("\n".join(line for line in lines if "loop" in line or "error" in line.lower()))
        assert code == 0, "wecs-demo did not exit cleanly:\n" + "\n".join(lines[-30:])


class StatusWatcher:
    """A zenoh client of the demo that records every status state of the robot."""

    def __init__(self, zport: int) -> None:
        import zenoh

        from wecs_service.telemetry.zconfig import make_config

        self.states: list[str] = []
        self.session = zenoh.open(make_config([f"tcp/127.0.0.1:{zport}"], []))
        self.sub = self.session.declare_subscriber(f"wecs/{ROBOT}/status", self._on)

    def _on(self, sample: Any) -> None:
        self.states.append(json.loads(sample.payload.to_bytes())["state"])

    def seen_since(self, index: int, state: str) -> bool:
        """True if ``state`` was reported after the first ``index`` reports."""
        return state in self.states[index:]

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _browser_pids(profile: Path) -> set[int]:
    """This test's chromium: the process started with ``profile`` and its descendants."""
    parents: dict[int, int] = {}
    roots: set[int] = set()
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            stat = (proc / "stat").read_text()
            parents[int(proc.name)] = int(stat.rsplit(")", 1)[1].split()[1])
            if str(profile).encode() in (proc / "cmdline").read_bytes():
                roots.add(int(proc.name))
        except (OSError, ValueError, IndexError):
            continue
    ours = set(roots)
    for pid in parents:
        chain: list[int] = []
        p = pid
        while p in parents and p not in ours and p > 1 and len(chain) < 64:
            chain.append(p)
            p = parents[p]
        if p in ours:
            ours.update(chain)
    return ours


def _kill_browser(profile: Path) -> None:
    """SIGKILL this test's chromium processes (by id; see :func:`_browser_pids`)."""
    for pid in _browser_pids(profile):
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass


def _renice_browser(profile: Path, niceness: int = 0) -> None:
    """Set the priority of this test's chromium (the process started with ``profile``
    and all its descendants, every thread of each) to ``niceness``.

    Chromium raises some of its own processes' priority (nice −8 here); its software WebGL
    would then take the CPU from the demo's real-time threads (nice −5).
    """
    ours = _browser_pids(profile)
    for pid in ours:
        try:
            for task in Path(f"/proc/{pid}/task").iterdir():
                os.setpriority(os.PRIO_PROCESS, int(task.name), niceness)
        except (OSError, ValueError):
            continue


def _wait(what: str, check: Callable[[], Any], timeout: float,
          t_end: float = math.inf) -> Any:
    """Poll ``check`` until it returns a truthy value; fail after ``timeout`` s (or at
    ``t_end``, monotonic, if sooner)."""
    deadline = min(time.monotonic() + timeout, t_end)
    last: Any = None
    while time.monotonic() < deadline:
        try:
            last = check()
        except Exception as exc:  # noqa: BLE001 - the page may be re-rendering
            last = exc
        if last:
            return last
        time.sleep(0.5)
    pytest.fail(f"timed out waiting for {what} (last: {last!r})")


def _diagnose(page: Any, watcher: StatusWatcher) -> str:
    """What the page and zenoh showed, for a failure message."""
    try:
        shown = {i: _text(page, i) for i in ("wecs-state", "wecs-faults", "wecs-command-result",
                                             "wecs-banner", "wecs-pose-x", "wecs-loop-rate")}
    except Exception as exc:  # noqa: BLE001
        shown = {"error": repr(exc)}
    states = [s for i, s in enumerate(watcher.states) if i == 0 or watcher.states[i - 1] != s]
    return f"page: {shown}; zenoh status states: {states}"


@pytest.mark.usefixtures("compiled_kernels")
def test_dashboard_in_chromium(demo: tuple[str, int, float], tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.fail("/usr/bin/chromium is missing: run `make browser` "
                    "(apt-get install -y chromium) before the tests")
    from playwright.sync_api import sync_playwright

    url, zport, t_start = demo
    t_end = t_start + BUDGET_S
    ARTIFACTS.mkdir(exist_ok=True)
    watcher = StatusWatcher(zport)
    try:
        with sync_playwright() as pw:
            profile = tmp_path / "chromium-profile"
            fired = threading.Event()

            def kill() -> None:
                fired.set()
                _kill_browser(profile)

            killer = threading.Timer(max(1.0, t_start + HARD_LIMIT_S - time.monotonic()), kill)
            killer.daemon = True
            killer.start()
            context = pw.chromium.launch_persistent_context(
                str(profile), executable_path=str(CHROMIUM),
                args=CHROMIUM_FLAGS, headless=True, viewport={"width": 1280, "height": 800})
            try:
                page = context.pages[0] if context.pages else context.new_page()
                page.set_default_timeout(10_000)
                try:
                    _run_checks(page, url, watcher, t_end, lambda: _renice_browser(profile))
                except (Exception, pytest.fail.Exception) as exc:
                    if not fired.is_set():
                        try:
                            page.screenshot(path=str(ARTIFACTS / "dashboard-failure.png"),
                                            timeout=3000)
                        except Exception:  # noqa: BLE001 - the failure matters, not this
                            pass
                        raise AssertionError(f"{exc}\n{_diagnose(page, watcher)}") from exc
                    raise AssertionError(f"over the time limit ({HARD_LIMIT_S:g} s from the "
                                         f"demo's start): browser killed; {exc}") from exc
            finally:
                killer.cancel()
                context.close()
    finally:
        watcher.close()


def _text(page: Any, element_id: str) -> str | None:
    """textContent of the element with ``element_id`` (one atomic read in the page)."""
    result = page.evaluate("id => document.getElementById(id)?.textContent ?? null",
                           element_id)
    return None if result is None else str(result)


def _number(page: Any, element_id: str) -> float | None:
    text = _text(page, element_id)
    try:
        return None if text is None else float(text)
    except ValueError:
        return None


def _token_input(page: Any) -> Any:
    """The token field: the input masked like a password (see dashboard.panel)."""
    index = page.evaluate("() => [...document.querySelectorAll('input')].findIndex(e => "
                          "getComputedStyle(e).webkitTextSecurity === 'disc')")
    assert index >= 0, "the token input is not masked"
    return page.locator("input").nth(index)


def _ensure_running(page: Any, watcher: StatusWatcher, t_end: float) -> None:
    """Wait for RUNNING; after a watchdog FAULT (CPU starvation on a loaded machine) reset
    and start it from the page, with the token, as an operator would (a few attempts)."""
    for _attempt in range(3):
        state = _wait("a state on the page", lambda: _text(page, "wecs-state") in
                      ("RUNNING", "FAULT", "READY") and _text(page, "wecs-state"), 30.0, t_end)
        if state == "RUNNING":
            return
        _token_input(page).fill(TOKEN, force=True)
        if state == "FAULT":
            seen = len(watcher.states)
            page.get_by_role("button", name="Reset", exact=True).click()
            _wait("READY after Reset", functools.partial(watcher.seen_since, seen, "READY"),
                  10.0, t_end)
        seen = len(watcher.states)
        page.get_by_role("button", name="Start", exact=True).click()
        if _wait_quietly(functools.partial(watcher.seen_since, seen, "RUNNING"), 10.0):
            _wait("state RUNNING on the page", lambda: _text(page, "wecs-state") in
                  ("RUNNING", "FAULT"), 15.0, t_end)
            if _text(page, "wecs-state") == "RUNNING":
                return
    pytest.fail("the robot could not be brought to RUNNING")


def _wait_quietly(check: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(0.2)
    return False


def _moved_or_restarted(page: Any, x0: float, by_m: float) -> bool:
    """True once the pose readout X exceeds ``x0`` by ``by_m`` m, or has fallen below it by
    as much (the demo began its next scenario: the robot is back at its start)."""
    x = _number(page, "wecs-pose-x")
    return x is not None and abs(x - x0) > by_m


def _run_checks(page: Any, url: str, watcher: StatusWatcher, t_end: float,
                renice: Callable[[], None]) -> None:
    t0 = time.monotonic()

    def phase(name: str) -> None:  # shown with -s or on failure
        print(f"[{time.monotonic() - t0:5.1f} s] {name}", flush=True)

    renice()
    page.goto(url, wait_until="domcontentloaded")
    renice()
    phase("page loaded")
    # connected: the robot is in the selector and its state RUNNING is shown
    _wait("the robot in the selector", lambda: page.evaluate(
        "id => [...document.querySelectorAll('input')].some(e => e.value === id)", ROBOT),
        40.0, t_end)
    renice()
    _ensure_running(page, watcher, t_end)
    phase("robot in the selector")
    # plots and counters receive data
    n0 = _wait("state samples", lambda: _number(page, "wecs-samples-state"), 10.0, t_end)
    # every chart has data and a finite x range (viser keeps the x range relative to the
    # previous data: one empty update would leave the chart blank for good)
    lengths = _wait("data and a finite x range in every uPlot chart", lambda: page.evaluate(
        """() => { const charts = Object.values(window.__viserTestpoints?.uplots ?? {});
        const ok = charts.length > 0 && charts.every(u => u.chart.data[0].length > 2
            && Number.isFinite(u.chart.scales.x.min) && Number.isFinite(u.chart.scales.x.max));
        return ok ? charts.map(u => u.chart.data[0].length) : null; }"""), 20.0, t_end)
    assert len(lengths) == 5
    phase("plots have data")
    # the token field is masked like a password field
    _token_input(page)
    _ensure_running(page, watcher, t_end)
    phase("RUNNING")
    # the robot moves: two screenshots a few seconds apart, pose readout X advances
    # a second time only if a watchdog FAULT stopped the robot, or the demo began its next
    # scenario in between (the robot back at its start: X went backwards). A restart ends
    # the wait at once, so the second attempt starts at the beginning of a run (≥ 20 s) and
    # cannot straddle the next one (CI: a 15 s first attempt over the curve→step change
    # left the second over step→curve)
    for attempt in range(2):
        x1 = _wait("pose X", lambda: _number(page, "wecs-pose-x"), 10.0, t_end)
        page.screenshot(path=str(ARTIFACTS / "dashboard-1.png"))
        time.sleep(3.0)
        # at 0.2 m/s the robot covers 0.6 m in 3 s; a page starved of CPU may show it late
        _wait_quietly(functools.partial(_moved_or_restarted, page, x1, 0.1), 12.0)
        x2 = _number(page, "wecs-pose-x")
        page.screenshot(path=str(ARTIFACTS / "dashboard-2.png"))
        restarted = x2 is not None and x2 < x1
        if (x2 or x1) - x1 > 0.1 or attempt == 1 or (
                not restarted and _text(page, "wecs-state") != "FAULT"):
            break
        _ensure_running(page, watcher, t_end)
    assert x2 is not None and x2 - x1 > 0.1, f"robot did not move: X {x1} m → {x2} m"
    n1 = _wait("state samples", lambda: _number(page, "wecs-samples-state"), 10.0, t_end)
    assert n1 > n0, "no new telemetry samples"
    _wait("the loop rate in the metrics", lambda: _number(page, "wecs-loop-rate"), 10.0, t_end)
    phase("robot moved")
    # the E-stop stays in view when the control panel is scrolled down
    estop = page.get_by_role("button", name="EMERGENCY STOP")
    page.evaluate("""() => { const b = [...document.querySelectorAll('button')]
        .find(x => x.textContent.includes('EMERGENCY STOP'));
        for (let n = b.parentElement; n; n = n.parentElement)
            if (getComputedStyle(n).overflowY === 'scroll') n.scrollTop = 1e6; }""")
    box = _wait("the E-stop's position", estop.bounding_box, 10.0, t_end)
    assert 0 <= box["y"] < 200 and box["height"] >= 45, f"E-stop not at the top: {box}"
    phase("E-stop sticky")
    # E-stop on the page → the service goes to ESTOP
    estop.click()
    _wait("ESTOP in zenoh status", lambda: "ESTOP" in watcher.states, 15.0, t_end)
    _wait("state ESTOP on the page", lambda: _text(page, "wecs-state") == "ESTOP", 15.0, t_end)
    page.screenshot(path=str(ARTIFACTS / "dashboard-estop.png"))
    phase("ESTOP")
    assert "RUNNING" in watcher.states
