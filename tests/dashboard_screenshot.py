"""The README's screenshot: ``wecs-demo`` (the process demo) in Debian's headless Chromium.

Starts ``wecs-demo`` on free loopback ports, opens the page with Playwright in
``/usr/bin/chromium`` (never a downloaded browser) with software WebGL enabled on purpose
(SwiftShader through ANGLE: ``--use-angle=swiftshader --enable-unsafe-swiftshader``;
without it Chromium refuses WebGL), waits ``--wait`` s into the ``curve`` scenario, closes
the notice viser itself shows over the scene when it finds a software renderer ("Software
WebGL rendering detected"), and saves the page::

    python tests/dashboard_screenshot.py --out docs/dashboard.png --wait 20
"""

from __future__ import annotations

import argparse
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dashboard.launcher import free_port  # noqa: E402

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]


CLOSE_NOTICE = """() => {
    const hit = [...document.querySelectorAll('*')].find(
        e => e.childElementCount === 0 && e.textContent.includes('Software WebGL'));
    for (let n = hit; n; n = n.parentElement) {
        const button = n.querySelector('button');
        if (button) { button.click(); return true; }
    }
    return false; }"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="docs/dashboard.png")
    parser.add_argument("--wait", type=float, default=20.0, help="s after the page loads")
    parser.add_argument("--size", default="1600x960")
    parser.add_argument("demo_args", nargs="*", help="more wecs-demo flags (after --)")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    script = Path(sys.executable).with_name("wecs-demo")
    demo = subprocess.Popen([str(script), "--port", str(free_port()), "--zenoh-listen",
                             f"tcp/127.0.0.1:{free_port()}", "--duration", "300",
                             *args.demo_args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert demo.stdout is not None
        url = None
        for line in demo.stdout:
            sys.stderr.write(line)
            if (m := re.search(r"dashboard (http://\S+)", line)) is not None:
                url = m.group(1)
            if "Ctrl-C to stop" in line:
                break
        assert url is not None, "wecs-demo printed no URL"
        out = demo.stdout
        threading.Thread(target=lambda: [sys.stderr.write(x) for x in out], daemon=True).start()
        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=FLAGS)
            page = browser.new_page(viewport={"width": width, "height": height})
            page.goto(url, wait_until="domcontentloaded")
            time.sleep(args.wait)
            # viser's own notice about software WebGL (it reads the renderer's name) covers
            # the scene: close it, as a user would
            closed = page.evaluate(CLOSE_NOTICE)
            sys.stderr.write(f"software-WebGL notice closed: {closed}\n")
            time.sleep(2.0)
            page.screenshot(path=args.out, timeout=180_000)
            browser.close()
        print(f"saved {args.out}")
    finally:
        demo.send_signal(signal.SIGINT)
        demo.wait(timeout=30)
    return 0


if __name__ == "__main__":
    sys.exit(main())
