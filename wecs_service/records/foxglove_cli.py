"""``wecs-foxglove``: the robots on zenoh, live in Foxglove (WebSocket server, loopback).

Usage (``docs/recording.md``, "After the run")::

    wecs-foxglove                        # ws://127.0.0.1:8765, client of tcp/127.0.0.1:7447
    wecs-foxglove --port 8766 --zenoh-connect tcp/127.0.0.1:7450 --decimate 5

In Foxglove: "Open connection" → "Foxglove WebSocket" → ``ws://127.0.0.1:8765``. Channels:
:mod:`wecs_service.records.foxglove_bridge`. The server (``foxglove-sdk``'s
``start_server``) listens on loopback only: ``--host`` must be a loopback address. The
zenoh session is retried every 2 s while its router is not up.

Exit status: 0 on SIGINT/SIGTERM or the end of ``--duration``; 2 bad input (a host that is
not loopback, a bad flag or zenoh setting); 1 the server cannot listen (port taken).
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import math
import sys
import threading
from collections.abc import Sequence

from wecs_service.cliargs import OneLineParser, handled_signals, sets_event
from wecs_service.telemetry.zconfig import (
    ZenohConfigError,
    add_zenoh_args,
    config_from_args,
    describe,
)

PROG = "wecs-foxglove"
DEFAULT_PORT = 8765
log = logging.getLogger("wecs-foxglove")


def _loopback(text: str) -> str:
    try:
        ok = text == "localhost" or ipaddress.ip_address(text).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a loopback address (127.0.0.0/8, ::1): the Foxglove server "
            "is served on loopback only")
    return text


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535 (0: any free), got {value}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _duration(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``wecs-foxglove`` argument parser."""
    p = OneLineParser(
        prog=PROG, description="Bridge WECS telemetry on zenoh to a Foxglove "
        "WebSocket server on loopback: the robots' poses as 3D transforms, the plot "
        "series, status and events as channels.",
        epilog="Exit status: 0 stopped, 1 cannot listen, 2 bad input.")
    p.add_argument("--host", type=_loopback, default="127.0.0.1",
                   help="loopback address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT,
                   help=f"WebSocket port (default {DEFAULT_PORT}; 0: any free port)")
    p.add_argument("--decimate", type=_positive_int, default=10, metavar="N",
                   help="one plot message every N samples (default 10: 100 Hz of 1 kHz)")
    p.add_argument("--duration", type=_duration, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--log-level", default="INFO",
                   choices=("DEBUG", "INFO", "WARNING", "ERROR"), help="default: INFO")
    add_zenoh_args(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``wecs-foxglove``; return the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        conf = config_from_args(args)
    except ZenohConfigError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    import foxglove

    from wecs_service.records.foxglove_bridge import FoxgloveBridge, ZenohFeed

    context = foxglove.Context()
    try:
        server = foxglove.start_server(name="WECS", host=args.host, port=args.port,
                                       context=context)
    except Exception as exc:  # noqa: BLE001 - the SDK raises its own errors
        sys.stderr.write(f"{PROG}: error: cannot listen on {args.host}:{args.port}: "
                         f"{exc}\n")
        return 1
    stop = threading.Event()
    bridge = FoxgloveBridge(context, decimate=args.decimate)
    feed = ZenohFeed(conf, bridge)
    host = f"[{args.host}]" if ":" in args.host else args.host
    with handled_signals(sets_event(stop, log)):
        try:
            feed.start()
            sys.stdout.write(f"{PROG}: ws://{host}:{server.port}  ({describe(conf)})\n")
            sys.stdout.flush()
            stop.wait(args.duration)
        finally:
            feed.stop()
            server.stop()
    log.info("stopped: %d payloads received, %d messages logged on %d channels",
             feed.received, sum(bridge.logged.values()), len(bridge.logged))
    return 0


if __name__ == "__main__":
    sys.exit(main())
