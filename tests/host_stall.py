"""Make this host behave like a loaded VM: on every CPU, a ``SCHED_FIFO`` busy loop takes
the CPU for ``--busy-ms`` out of every ``--period-ms`` (the CPUs in turn, half a period
apart), so every process there stalls that long, real-time ones too, for ``--duration`` s.

CI's loaded VM paused the demo's streams for 85–165 ms and ran its 1 kHz loop at
550–720 Hz (docs/dashboard.md, "Real time"); ``--busy-ms 90 --period-ms 300`` gives such
stalls. Run it beside the real-time tests to check that they do not need the host to keep
time (needs root or CAP_SYS_NICE for SCHED_FIFO)::

    python tests/host_stall.py --busy-ms 40 --period-ms 200 --duration 900 &
    .venv/bin/pytest tests/test_soak.py tests/test_crossprocess.py tests/test_browser.py
"""

from __future__ import annotations

import argparse
import os
import time


def hog(cpu: int, busy_s: float, period_s: float, phase_s: float, duration_s: float) -> None:
    """On ``cpu`` under SCHED_FIFO 90: spin ``busy_s`` every ``period_s`` from ``phase_s``."""
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(90))
    end = time.monotonic() + duration_s
    t = time.monotonic() + phase_s
    while t < end:
        now = time.monotonic()
        if now < t:
            time.sleep(t - now)
        stop = t + busy_s
        while time.monotonic() < stop:
            pass
        t += period_s


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--busy-ms", type=float, default=40.0, help="stall length, ms")
    p.add_argument("--period-ms", type=float, default=200.0, help="one stall per period, ms")
    p.add_argument("--duration", type=float, default=60.0, help="how long, s")
    args = p.parse_args()
    if not 0 < args.busy_ms < args.period_ms:
        p.error("need 0 < --busy-ms < --period-ms")
    busy, period = args.busy_ms / 1e3, args.period_ms / 1e3
    children = []
    for i, cpu in enumerate(sorted(os.sched_getaffinity(0))):
        pid = os.fork()
        if pid == 0:
            try:
                hog(cpu, busy, period, i * period / 2, args.duration)
            except OSError as exc:  # SCHED_FIFO refused (not root)
                print(f"host_stall.py: error: CPU {cpu}: {exc}", flush=True)
                os._exit(1)
            os._exit(0)
        children.append(pid)
    for pid in children:
        os.waitpid(pid, 0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
