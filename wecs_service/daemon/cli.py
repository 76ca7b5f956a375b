"""``wecs-service``: run the WECS walking controller on a CAN bus.

Examples (see ``docs/service.md``)::

    wecs-service --interface socketcan --channel vcan0 --controller smc-so \\
        --scenario curve --autostart
    wecs-service --interface virtual --channel test --duration 2 --log-can run.blf
    wecs-service --interface socketcan --channel can0 --autostart --record /var/log/wecs/run1
    wecs-service --interface socketcan --channel can0 --zenoh-connect tcp/127.0.0.1:7447 \\
        --allow-remote-control --remote-token-file /etc/wecs/token

Telemetry (``docs/telemetry.md``) is on by default: a zenoh client of tcp/127.0.0.1:7447
(the session is retried in the background while nobody listens; control never waits).
``--record DIR`` (or ``record_dir``) writes each run into a new directory ``DIR/<start time,
UTC>/``: the CAN log and the telemetry in rotating parts, readable after a crash, never
overwritten by a restart (``docs/recording.md``; it does not need zenoh).

Exit status: 0 after a clean stop (SIGINT/SIGTERM or ``--duration``), 2 for a bad argument
or configuration (one line on stderr, nothing started), 1 if the bus cannot be opened or
the control thread failed.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from collections.abc import Sequence
from types import FrameType
from typing import Any

import can

from wecs_service.cliargs import OneLineParser, handled_signals
from wecs_service.control.walking import CONTROLLERS
from wecs_service.daemon.config import (
    CYCLE_TRIGGERS,
    ConfigError,
    ServiceConfig,
    load_config,
    parse_machine_assignment,
)
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.record import RecordError, Recording
from wecs_service.daemon.runtime import ServiceRuntime
from wecs_service.logsetup import LogLevelError, add_log_level_arg, log_level, setup_logging
from wecs_service.scenario import ScenarioError
from wecs_service.telemetry.zconfig import (
    ZenohConfigError,
    add_zenoh_args,
    make_config,
    split_endpoints,
)

PROG = "wecs-service"
log = logging.getLogger("wecs_service.daemon")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def _machine_assignment(text: str) -> tuple[str, float]:
    try:
        return parse_machine_assignment(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser (flags left out fall back to env, config file, defaults)."""
    p = OneLineParser(
        prog=PROG, description="WECS walking-control service: reads speed, attitude "
        "and pressure frames from a CAN bus, writes valve commands at 1 kHz.")
    bus = p.add_argument_group("CAN bus (unset: python-can's config, CAN_INTERFACE, ...)")
    bus.add_argument("-i", "--interface",
                     help="python-can interface (socketcan, pcan, virtual, ...)")
    bus.add_argument("-c", "--channel", help="CAN channel (can0, vcan0, ...)")
    bus.add_argument("-b", "--bitrate", type=int,
                     help="bit rate, bit/s (the WECS bus: 1000000)")
    ctl = p.add_argument_group("control")
    ctl.add_argument("--controller", choices=CONTROLLERS, help="walking controller")
    ctl.add_argument("--scenario", metavar="step|curve|PATH.toml",
                     help="scenario whose reference is followed")
    ctl.add_argument("--autostart", action=argparse.BooleanOptionalAction, default=None,
                     help="START by itself the first time READY is reached")
    ctl.add_argument("--robot-id", help="robot name for telemetry")
    ctl.add_argument("--machine", action="append", type=_machine_assignment, default=[],
                     metavar="KEY=VALUE", help="a machine parameter (repeatable), e.g. "
                     "mass=12000; overrides WECS_MACHINE_<KEY> and the [machine] table "
                     "(docs/service.md)")
    run = p.add_argument_group("run")
    run.add_argument("--log-can", metavar="FILE",
                     help="record all frames received and sent (.asc, .blf, .log, .csv, ...)")
    run.add_argument("--record", metavar="DIR", dest="record_dir",
                     help="flight recorder: each start records CAN traffic and telemetry "
                     "into a new DIR/<UTC start time>/ (rotating parts, flushed every 0.5 s, "
                     "readable after a crash); config key record_dir")
    run.add_argument("--config", metavar="FILE.toml", help="TOML file of service settings")
    run.add_argument("--duration", type=_positive_float, metavar="S",
                     help="stop after S seconds (default: run until SIGINT/SIGTERM)")
    run.add_argument("--rt-priority", type=int, metavar="1..99",
                     help="run the control thread under SCHED_FIFO (Linux, root/CAP_SYS_NICE)")
    run.add_argument("--cycle-trigger", choices=CYCLE_TRIGGERS,
                     help="start each control cycle on a fixed clock grid (default) or on "
                          "the arrival of each MotorSpeeds frame")
    add_log_level_arg(run)
    tel = add_zenoh_args(p)
    tel.add_argument("--no-telemetry", dest="telemetry", action="store_false", default=None,
                     help="no zenoh at all: no telemetry, no remote commands (not even E-stop)")
    tel.add_argument("--allow-remote-control", action="store_true", default=None,
                     help="accept start/stop/reset/controller/scenario queries carrying the "
                     "token (E-stop is always accepted)")
    tel.add_argument("--remote-token-file", metavar="FILE",
                     help="file whose first line is the remote-control token "
                     "(default: $WECS_REMOTE_TOKEN)")
    return p


def _cli_values(args: argparse.Namespace) -> dict[str, Any]:
    keys = ("interface", "channel", "bitrate", "controller", "scenario", "autostart",
            "robot_id", "log_can", "record_dir", "rt_priority", "cycle_trigger", "telemetry",
            "zenoh_config",
            "allow_remote_control", "remote_token_file")
    values: dict[str, Any] = {key: getattr(args, key) for key in keys}
    values["machine"] = dict(args.machine)
    for key in ("zenoh_connect", "zenoh_listen"):
        given = split_endpoints(getattr(args, key))
        values[key] = ",".join(given) if given else None
    return values


def main(argv: Sequence[str] | None = None) -> int:
    """Run the service; return the exit status (see the module docstring)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a bad flag (2, message printed)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2

    def fail(message: str, status: int = 2) -> int:
        sys.stderr.write(f"{PROG}: error: {' '.join(message.split())}\n")
        return status

    try:
        setup_logging(log_level(args.log_level))
    except LogLevelError as exc:
        return fail(str(exc))

    try:
        config = load_config(_cli_values(args), config_file=args.config)
        core = ServiceCore(config)
        telemetry = _telemetry_setup(config)
    except (ConfigError, ScenarioError, ZenohConfigError, ValueError) as exc:
        return fail(str(exc))
    writers: list[can.Listener] = []
    if config.log_can is not None:
        try:
            writers.append(can.Logger(config.log_can))
        except (ValueError, OSError) as exc:
            return fail(f"log_can: {exc}")
    recording = None
    if config.record_dir is not None:
        try:
            recording = Recording.create(config.record_dir, config.robot_id, config.channel,
                                         file_mb=config.record_file_mb,
                                         total_mb=config.record_total_mb)
        except RecordError as exc:
            for writer in writers:
                writer.stop()
            return fail(str(exc))
        writers.append(recording.can_writer)
        log.info("recording to %s", recording.directory)
    try:
        bus = can.Bus(**config.bus_kwargs())
    except Exception as exc:  # noqa: BLE001 - any backend failure is "cannot open"
        if recording is not None:
            recording.discard()
            writers.remove(recording.can_writer)
        for writer in writers:
            writer.stop()
        return fail(f"cannot open CAN bus {config.bus_kwargs()}: {exc}", 1)
    with bus:
        runtime = ServiceRuntime(bus, core, log_writers=writers, rt_priority=config.rt_priority,
                                 reopen=lambda: can.Bus(**config.bus_kwargs()))
        publisher = None
        servers: list[Any] = []
        if telemetry is not None:
            from wecs_service.telemetry.commands import wire_service

            publisher, server = wire_service(runtime, *telemetry, core=core)
            servers.append(server)
            publisher.start()
        if recording is not None:
            recording.attach(runtime, *servers)
            recording.start()
        def on_signal(signum: int, _frame: FrameType | None) -> None:
            log.info("%s received, stopping", signal.Signals(signum).name)
            runtime.request_stop()

        try:
            with handled_signals(on_signal):  # SIGINT/SIGTERM → clean stop
                runtime.run(duration_s=args.duration)
        finally:
            if publisher is not None:
                publisher.stop()
            if recording is not None:
                recording.stop()
    return 1 if runtime.error is not None else 0


def _telemetry_setup(config: ServiceConfig) -> tuple[Any, Any] | None:
    """(zenoh config, remote policy) from ``config``, or None with ``--no-telemetry``.

    Raises ``ValueError`` subclasses (one line, never containing the token).
    """
    if not config.telemetry:
        if config.allow_remote_control:
            raise ConfigError("--allow-remote-control needs zenoh (drop --no-telemetry)")
        return None
    from wecs_service.telemetry.commands import RemotePolicy, load_token

    token = load_token(config.remote_token_file) if config.allow_remote_control else None
    policy = RemotePolicy(config.allow_remote_control, token)
    conf = make_config(split_endpoints(config.zenoh_connect),
                       split_endpoints(config.zenoh_listen), config.zenoh_config)
    return conf, policy


if __name__ == "__main__":
    sys.exit(main())
