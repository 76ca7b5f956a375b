"""``wecs-replay``: a record's telemetry played back onto zenoh.

Usage (``docs/recording.md``, "After the run")::

    wecs-replay DIR                          # real speed, under the recorded robot id
    wecs-replay DIR --as replay-42 --speed 4 --from 30 --loop
    wecs-dashboard                           # shows it, tagged "replay"

Payloads, pace and the ``replay`` tag: :mod:`wecs_service.records.replay`. zenoh: a client
of ``tcp/127.0.0.1:7447`` by default (``--zenoh-connect``/``--zenoh-listen``; multicast
scouting always off, ``wecs_service.telemetry.zconfig``).

Exit status: 0 played to the end or stopped by SIGINT/SIGTERM (a record cut short by a kill
is played up to its last whole line, with one ``warning:`` line saying where it stopped);
2 bad input (not a record, a bad flag), one line; 1 zenoh cannot be opened.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from wecs_service.cliargs import OneLineParser, handled_signals, sets_event
from wecs_service.records.reader import NotARecord, load_record
from wecs_service.records.replay import Replayer, replay_plan
from wecs_service.telemetry.schema import valid_robot_id
from wecs_service.telemetry.zconfig import (
    ZenohConfigError,
    add_zenoh_args,
    config_from_args,
    describe,
)

PROG = "wecs-replay"


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def _robot_id(text: str) -> str:
    if not valid_robot_id(text):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a robot id (1..64 of letters, digits, '_', '.', '-')")
    return text


def build_parser() -> argparse.ArgumentParser:
    """The ``wecs-replay`` argument parser."""
    p = OneLineParser(
        prog=PROG, description="Play a WECS record's telemetry (--record DIR) back "
        "onto zenoh, at its recorded pace; the dashboard shows it tagged 'replay'.",
        epilog="Exit status: 0 done or stopped, 1 zenoh unavailable, 2 bad input.")
    p.add_argument("record", type=Path, metavar="DIR", help="a record directory")
    p.add_argument("--as", dest="robot_id", type=_robot_id, metavar="ID",
                   help="publish under this robot id (default: the recorded one)")
    p.add_argument("--speed", type=_positive, default=1.0, metavar="X",
                   help="playback speed, × real time (default 1)")
    p.add_argument("--from", dest="from_s", type=_non_negative, default=0.0, metavar="S",
                   help="start S seconds into the record (default 0)")
    p.add_argument("--loop", action="store_true", help="start again at the end, forever")
    add_zenoh_args(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``wecs-replay``; return the exit status."""
    args = build_parser().parse_args(argv)
    try:
        conf = config_from_args(args)
    except ZenohConfigError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    try:
        record = load_record(args.record)
    except NotARecord as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 2
    if not record.telemetry:
        sys.stderr.write(f"{PROG}: error: {args.record}: no telemetry to replay "
                         "(telemetry.jsonl is missing or empty)\n")
        return 2
    plan = replay_plan(record.telemetry, robot_id=args.robot_id, from_s=args.from_s,
                       source=str(args.record), speed=args.speed)
    if not plan:
        sys.stderr.write(f"{PROG}: error: --from {args.from_s:g}: the record is shorter\n")
        return 2
    warning = record.warning()
    if warning:
        sys.stderr.write(f"{PROG}: warning: {args.record}: {warning}\n")
    import zenoh

    try:
        session = zenoh.open(conf)
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
        sys.stderr.write(f"{PROG}: error: cannot open zenoh ({describe(conf)}): "
                         f"{str(exc).splitlines()[0] if str(exc) else exc}\n")
        return 1
    stop = threading.Event()
    def put(key: str, payload: bytes) -> None:
        # BLOCK, not zenoh's default DROP: a replay is not the control loop, and a message
        # dropped under load would show a record other than the one played
        session.put(key, payload, encoding=zenoh.Encoding.APPLICATION_JSON,
                    congestion_control=zenoh.CongestionControl.BLOCK)

    ids = sorted({item.key.split("/")[1] for item in plan})
    try:
        with handled_signals(sets_event(stop)):
            sys.stdout.write(f"{PROG}: {args.record} as {', '.join(ids)}: {len(plan)} "
                             f"messages over {plan[-1].offset_s:.1f} s at ×{args.speed:g}"
                             f"{' (loop)' if args.loop else ''} ({describe(conf)})\n")
            sys.stdout.flush()
            stats = Replayer(plan, put, speed=args.speed, loop=args.loop,
                             clock=time.monotonic, wait=stop.wait).run()
    finally:
        session.close()
    sys.stdout.write(f"{PROG}: {stats.puts} messages put, {stats.loops} pass(es)"
                     f"{' (stopped)' if stop.is_set() else ''}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
