"""``wecs-sim``: the simulated vehicle on a CAN bus, in real time.

Examples (see ``docs/vehicle_sim.md``)::

    wecs-sim --interface socketcan --channel vcan0 --scenario step
    wecs-sim --interface udp_multicast --channel 239.74.163.2 --scenario curve \\
        --fault stop:MotorSpeeds@5 --duration 10

Ground truth goes to zenoh (``wecs/<robot-id>/sim/truth``, ``docs/telemetry.md``) unless
``--no-telemetry``: by default as a client of tcp/127.0.0.1:7447, retried in the background
while nobody listens (the vehicle never waits for it).

Settings come as the service's do (``docs/service.md``, "Configuration"): flags >
``WECS_<KEY>`` environment variables > ``--config FILE.toml`` (or ``WECS_CONFIG``) > defaults,
read by the service's own loader, so one file describes the machine for both: the
simulator takes the bus (``interface``, ``channel``, ``bitrate``), ``scenario``,
``robot_id``, ``telemetry``, the ``zenoh_*`` keys and the ``[machine]`` table (the
vehicle's nominal parameters; a scenario's ``[plant]`` scales make the true plant of them)
and ignores the service-only keys.

``SIGUSR1`` resets the vehicle: a fresh one of the next scenario of ``--reset-cycle``
(comma-separated names or files, in turn; default: ``--scenario`` again), at rest where its
path begins, swapped in between two ticks (the node, its E2E counters and the bus stay); it
prints ``wecs-sim: reset: scenario NAME`` on stdout when done. ``wecs-demo`` uses it
between two scenarios while the service is READY (valves neutral). Injected faults are
not carried over to the fresh vehicle.

Only the bus options set are passed to ``can.Bus``, so
python-can's configuration file and ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``
environment variables fill in the rest.
Exit status: 0 on the end of ``--duration``, SIGINT or SIGTERM; 2 on a bad argument (a
one-line message on stderr); 1 if the bus cannot be opened or the tick loop fails.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import logging
import signal
import sys
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import can

from vehicle_sim.faults import GRAMMAR, FaultSpecError, InjectedFault, parse_fault
from vehicle_sim.node import VehicleNode
from vehicle_sim.node_runtime import NodeRuntime
from vehicle_sim.params import PlantParams
from vehicle_sim.vehicle import Vehicle
from wecs_service.cliargs import OneLineParser, handled_signals, sets_event
from wecs_service.daemon.config import (
    ConfigError,
    ServiceConfig,
    load_config,
    parse_machine_assignment,
)
from wecs_service.logsetup import LogLevelError, add_log_level_arg, log_level, setup_logging
from wecs_service.scenario import ScenarioError, builtin_scenarios, load_scenario
from wecs_service.telemetry.zconfig import (
    ZenohConfigError,
    add_zenoh_args,
    make_config,
    split_endpoints,
)

log = logging.getLogger("wecs-sim")


def build_parser() -> argparse.ArgumentParser:
    """The ``wecs-sim`` argument parser."""
    parser = OneLineParser(
        prog="wecs-sim",
        description="Simulated tracked drilling robot on a CAN bus: reads ValveCommand, "
        "sends MotorSpeeds (1 ms), Attitude (5 ms) and LoadPressures (10 ms).",
    )
    bus = parser.add_argument_group("CAN bus (python-can; unset options come from its config)")
    bus.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan, "
                     "pcan, kvaser, vector, slcan, virtual, udp_multicast")
    bus.add_argument("-c", "--channel", help="channel, e.g. can0, vcan0, 239.74.163.2")
    bus.add_argument("-b", "--bitrate", type=int, help="bit rate, bit/s (e.g. 1000000)")
    parser.add_argument(
        "--scenario",
        help=f"built-in scenario ({'|'.join(builtin_scenarios())}) or a TOML file "
        "(default: step)",
    )
    parser.add_argument("--config", metavar="FILE.toml",
                        help="TOML settings file, the service's format (its [machine] table "
                        "is the vehicle's; default: $WECS_CONFIG)")
    parser.add_argument("--machine", action="append", type=_machine_assignment, default=[],
                        metavar="KEY=VALUE",
                        help="a machine parameter (repeatable), e.g. mass=12000")
    parser.add_argument(
        "--fault", action="append", default=[], metavar="SPEC",
        help=f"inject a fault (repeatable): {GRAMMAR}; e.g. stop:MotorSpeeds@2.0, "
        "crc:Attitude@1.0=4, freeze:MotorSpeeds@2, delay:LoadPressures@0=20ms, "
        "stick:left@3.0=0.4",
    )
    parser.add_argument(
        "--reset-cycle", metavar="NAMES",
        help="scenarios a SIGUSR1 resets the vehicle to, in turn (comma-separated; "
        "default: --scenario again)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after S seconds (default: run until SIGINT/SIGTERM)")
    parser.add_argument("--rt-priority", type=int, metavar="1..99",
                        help="run the tick thread under SCHED_FIFO (Linux, root/CAP_SYS_NICE), "
                        "as wecs-service --rt-priority")
    add_log_level_arg(parser)
    parser.add_argument("--robot-id", help="robot name in the zenoh keys (default: wecs-1)")
    tel = add_zenoh_args(parser)
    tel.add_argument("--no-telemetry", dest="telemetry", action="store_false", default=None,
                     help="do not publish the ground truth on zenoh")
    return parser


def _machine_assignment(text: str) -> tuple[str, float]:
    try:
        return parse_machine_assignment(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def sim_config(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> ServiceConfig:
    """The settings of this run: the flags over ``WECS_*`` over ``--config`` over defaults
    (the service's loader; raises :class:`ConfigError`)."""
    cli: dict[str, Any] = {key: getattr(args, key) for key in (
        "interface", "channel", "bitrate", "scenario", "robot_id", "telemetry", "zenoh_config")}
    for key in ("zenoh_connect", "zenoh_listen"):
        given = split_endpoints(getattr(args, key))
        cli[key] = ",".join(given) if given else None
    cli["machine"] = dict(args.machine)
    return load_config(cli, env, args.config, check_scenario=False)


def bus_kwargs(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The ``can.Bus`` keyword arguments that are set (flags, ``WECS_*``, ``--config``)."""
    return sim_config(args, env).bus_kwargs()


def _error(message: str, status: int) -> int:
    sys.stderr.write(f"wecs-sim: error: {message}\n")
    return status


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``wecs-sim``; return the exit status."""
    args = build_parser().parse_args(argv)
    try:
        setup_logging(log_level(args.log_level))
        config = sim_config(args)
        faults: list[InjectedFault] = [parse_fault(spec) for spec in args.fault]
        scenario = load_scenario(config.scenario)
        reset_names = [n.strip() for n in (args.reset_cycle or "").split(",") if n.strip()]
        resets = [load_scenario(n) for n in reset_names] or [scenario]
    except (LogLevelError, ConfigError, FaultSpecError, ScenarioError) as exc:
        return _error(str(exc), 2)
    if args.duration is not None and not args.duration > 0:
        return _error(f"--duration must be > 0, got {args.duration!r}", 2)
    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        return _error(f"--rt-priority must be 1..99, got {args.rt_priority}", 2)
    params = PlantParams.from_machine(config.machine)
    truth = None
    if config.telemetry:
        from vehicle_sim.truth_publisher import TruthPublisher

        try:
            conf = make_config(split_endpoints(config.zenoh_connect),
                               split_endpoints(config.zenoh_listen), config.zenoh_config)
            truth = TruthPublisher(config.robot_id, conf, params=params)
        except ZenohConfigError as exc:
            return _error(str(exc), 2)
    node = VehicleNode(scenario, faults, params=params)
    try:
        bus = can.Bus(**config.bus_kwargs())
    except Exception as exc:  # noqa: BLE001 -- any backend failure is a one-line error
        return _error(f"cannot open CAN bus {config.bus_kwargs()}: {exc}", 1)
    stop = threading.Event()
    reset_asked = threading.Event()

    with handled_signals(sets_event(stop, log)), \
            handled_signals(sets_event(reset_asked), (signal.SIGUSR1,)):
        next_reset = itertools.cycle(resets)
        runtime = NodeRuntime(node, bus, duration_s=args.duration,
                              rt_priority=args.rt_priority,
                              on_step=truth.on_step if truth is not None else None)
        if truth is not None:
            truth.start()
        try:
            log.info("scenario %s on %s, faults: %s", scenario.name, bus.channel_info,
                     ", ".join(args.fault) or "none")
            gc.collect()
            # setup objects out of the collector's way: shorter GC pauses in the loop
            gc.freeze()
            runtime.start()
            while not stop.is_set() and not runtime.wait(0.1):
                if reset_asked.is_set():
                    reset_asked.clear()
                    fresh = next(next_reset)
                    # the tick thread reads node.vehicle afresh every step; the configured
                    # machine scaled by the fresh scenario (as VehicleNode builds it)
                    node.vehicle = Vehicle(fresh, params)
                    sys.stdout.write(f"wecs-sim: reset: scenario {fresh.name}\n")
                    sys.stdout.flush()
            runtime.join(2.0)
        finally:
            if truth is not None:
                truth.stop()
            bus.shutdown()
    s = runtime.stats
    log.info("ticks %d, late %d (max %.1f ms), resynced %d, received %d, send errors %d, "
             "sent %s", s.ticks, s.late_ticks, s.max_lateness_s * 1e3, s.resyncs, s.received,
             s.send_errors, node.stats.sent)
    if runtime.error is not None:
        return _error(f"tick loop failed: {runtime.error!r}", 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
