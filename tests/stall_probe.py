"""How long this host stalls a process: one sleeper per CPU, each sleeping to 1 ms slots.

Each sleeper (a process pinned to its CPU, under ``SCHED_FIFO`` when allowed, as the
demo's real-time children; ``--no-rt``: normal scheduling) sleeps to the next 1 ms slot
for ``--duration`` s and records every wake-up later than ``--threshold-ms``. The output
(one JSON object) gives, per CPU, the number of sleeps, how many overslept past 5, 10 and
20 ms, the longest, and how many of the stalls > 10 ms of one CPU overlapped one of
another CPU (a stall of the whole machine) rather than that CPU alone (e.g. one virtual
CPU descheduled by the hypervisor)::

    python tests/stall_probe.py --duration 60
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from typing import Any


def sleeper(cpu: int, duration_s: float, threshold_s: float, out: Any, rt: bool) -> None:
    """Sleep to 1 ms slots on ``cpu``; send (sleeps, [(t_wake, late_s), ...]) to ``out``."""
    os.sched_setaffinity(0, {cpu})
    if rt:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        except OSError:
            pass
    stalls: list[tuple[float, float]] = []
    t_end = time.monotonic() + duration_s
    due = time.monotonic()
    n = 0
    while due < t_end:
        due += 1e-3
        pause = due - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        now = time.monotonic()
        n += 1
        if now - due > threshold_s:
            stalls.append((now, now - due))
        if now - due > 1e-3:
            due = now  # re-base: count each stall once
    out.send((n, stalls))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--threshold-ms", type=float, default=5.0)
    parser.add_argument("--no-rt", dest="rt", action="store_false",
                        help="normal scheduling instead of SCHED_FIFO")
    args = parser.parse_args()
    cpus = sorted(os.sched_getaffinity(0))
    pipes, procs = [], []
    for cpu in cpus:
        recv, send = mp.Pipe(duplex=False)
        p = mp.Process(target=sleeper, args=(cpu, args.duration, args.threshold_ms / 1e3, send,
                                                     args.rt))
        p.start()
        pipes.append(recv)
        procs.append(p)
    results = [pipe.recv() for pipe in pipes]
    for p in procs:
        p.join()
    report: dict[str, Any] = {"duration_s": args.duration, "sched_fifo": args.rt, "cpus": {}}
    for cpu, (n, stalls) in zip(cpus, results, strict=True):
        others = [s for c, (_, ss) in zip(cpus, results, strict=True) if c != cpu for s in ss]
        big = [(t, d) for t, d in stalls if d > 0.010]
        shared = sum(1 for t, d in big if any(abs((t - d / 2) - (u - e / 2)) < (d + e) / 2
                                              for u, e in others))
        report["cpus"][str(cpu)] = {
            "sleeps": n, "over_5ms": sum(d > 0.005 for _, d in stalls),
            "over_10ms": len(big), "over_20ms": sum(d > 0.020 for _, d in stalls),
            "max_ms": round(max((d for _, d in stalls), default=0.0) * 1e3, 2),
            "over_10ms_shared_with_another_cpu": shared}
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
