"""The transport's own round trip, measured alone, and the demo's loop latency from a capture.

Round trip: two processes on one bus of the kind ``wecs-demo`` uses (python-can-remote's
server on 127.0.0.1 over a ``virtual`` channel, started here by the demo's launcher; or
``--interface socketcan --channel vcan0``): this one sends a frame every 1 ms, an echo
process answers each with another id, and the time from send to the echo's arrival is
taken here (one clock)::

    python tests/bus_roundtrip.py roundtrip --frames 10000

Loop latency: from a capture of ``tests/crossprocess_sniffer.py`` on the demo's bus, for
each ValveCommand the time since the latest MotorSpeeds before it (the sensor frame it can
answer at the earliest), on the frames' bus timestamps and on the sniffer's receive times::

    python tests/bus_roundtrip.py latency frames.jsonl

Both print one JSON object: p50, p99 and max in ms, and the count.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

PING, PONG = 0x7F0, 0x7F1
MOTOR_SPEEDS, VALVE_COMMAND = "MotorSpeeds", "ValveCommand"


def quantiles(values: list[float]) -> dict[str, float | int]:
    """p50/p99/max of ``values`` (s) in ms, nearest rank, and the count."""
    ordered = sorted(values)
    n = len(ordered)
    if not n:
        return {"n": 0}

    def q(p: float) -> float:
        return round(ordered[min(n - 1, max(0, math.ceil(p * n) - 1))] * 1e3, 3)

    return {"n": n, "p50_ms": q(0.5), "p99_ms": q(0.99), "max_ms": round(ordered[-1] * 1e3, 3)}


def echo(interface: str, channel: str) -> int:
    """Answer every PING with a PONG carrying the same data, until the bus closes."""
    with can.Bus(interface=interface, channel=channel) as bus:
        print("ready", flush=True)
        while True:
            msg = bus.recv(timeout=5.0)
            if msg is None:
                return 0
            if msg.arbitration_id == PING:
                bus.send(can.Message(arbitration_id=PONG, data=msg.data, is_extended_id=False))


def roundtrip(interface: str | None, channel: str | None, frames: int) -> dict[str, object]:
    """Ping-pong ``frames`` frames at 1 kHz (see the module docstring)."""
    from dashboard.launcher import Child, choose_transport

    server = None
    if interface is None:
        transport = choose_transport("remote")
        server = Child("can-server", transport.server_argv)
        server.start()
        interface, channel = transport.interface, transport.channel
        deadline = time.monotonic() + 20
        while True:
            try:
                can.Bus(interface=interface, channel=channel).shutdown()
                break
            except Exception:  # noqa: BLE001 - not listening yet
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
    assert channel is not None
    peer = subprocess.Popen([sys.executable, __file__, "echo", "--interface", interface,
                             "--channel", channel], stdout=subprocess.PIPE, text=True)
    try:
        assert peer.stdout is not None and peer.stdout.readline().strip() == "ready"
        rtt: list[float] = []
        lost = 0
        with can.Bus(interface=interface, channel=channel) as bus:
            t_next = time.perf_counter()
            for k in range(frames):
                t_next += 1e-3
                data = k.to_bytes(4, "little")
                t0 = time.perf_counter()
                bus.send(can.Message(arbitration_id=PING, data=data, is_extended_id=False))
                while True:
                    msg = bus.recv(timeout=0.1)
                    if msg is None:
                        lost += 1
                        break
                    if msg.arbitration_id == PONG and bytes(msg.data) == data:
                        rtt.append(time.perf_counter() - t0)
                        break
                pause = t_next - time.perf_counter()
                if pause > 0:
                    time.sleep(pause)
                else:
                    t_next = time.perf_counter()
        return {"transport": f"{interface} {channel}", "lost": lost, **quantiles(rtt)}
    finally:
        peer.terminate()
        peer.wait(timeout=10)
        if server is not None:
            server.stop(signal.SIGINT)


def latency(path: str) -> dict[str, object]:
    """Sensor frame → valve command, from a sniffer capture (see the module docstring)."""
    records = [json.loads(line) for line in Path(path).read_text().splitlines()]
    out: dict[str, object] = {}
    for clock in ("t", "rx"):
        last: float | None = None
        values = []
        for r in sorted(records, key=lambda r: r[clock]):
            if r.get("name") == MOTOR_SPEEDS:
                last = r[clock]
            elif r.get("name") == VALVE_COMMAND and last is not None:
                values.append(r[clock] - last)
        out["bus_timestamps" if clock == "t" else "sniffer_receive"] = quantiles(values)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("roundtrip")
    r.add_argument("--interface")
    r.add_argument("--channel")
    r.add_argument("--frames", type=int, default=10_000)
    e = sub.add_parser("echo")
    e.add_argument("--interface", required=True)
    e.add_argument("--channel", required=True)
    lat = sub.add_parser("latency")
    lat.add_argument("capture")
    args = parser.parse_args()
    if args.mode == "echo":
        return echo(args.interface, args.channel)
    result = roundtrip(args.interface, args.channel, args.frames) if args.mode == "roundtrip" \
        else latency(args.capture)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
