"""The tools' command lines agree: ``--log-level`` (any case) and ``WECS_LOG_LEVEL`` on every
one, python-can's ``-i/-c/-b`` on the service and the simulator, and ``wecs-sim`` reading
``WECS_*`` and ``--config`` as ``wecs-service`` does; the demo hands its level on; bad
arguments are one line and exit 2 on every console script (``wecs_service.cliargs``)."""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from dashboard import cli as dashboard_cli
from dashboard import demo, inprocess_demo
from vehicle_sim import node_cli
from wecs_experiments import bench, soak
from wecs_experiments import cli as experiment_cli
from wecs_service.cliargs import EXIT_USAGE, OneLineParser, one_line
from wecs_service.daemon import cli as service_cli
from wecs_service.logsetup import LogLevelError, log_level
from wecs_service.records import export_cli, foxglove_cli, replay_cli

PARSERS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    "wecs-service": service_cli.build_parser, "wecs-sim": node_cli.build_parser,
    "wecs-dashboard": dashboard_cli.build_parser, "wecs-demo": demo.build_parser,
    "wecs-soak": soak.build_parser, "wecs-experiment": experiment_cli.build_parser,
    "wecs-bench": bench.build_parser,
}
ALL_PARSERS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    **PARSERS, "wecs-export": export_cli.build_parser, "wecs-replay": replay_cli.build_parser,
    "wecs-foxglove": foxglove_cli.build_parser,
}
"""Every console script's parser (pyproject's [project.scripts])."""


@pytest.mark.parametrize("tool", sorted(ALL_PARSERS))
@pytest.mark.parametrize("argv", [["--no-such-flag"], ["--no-such-flag", "x\ny"]])
def test_bad_arguments_are_one_line_and_exit_2(tool: str, argv: list[str],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    parser = ALL_PARSERS[tool]()
    assert isinstance(parser, OneLineParser) and parser.prog == tool
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(argv)
    assert exc.value.code == EXIT_USAGE
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"{tool}: error: ") and "usage" not in err


def test_one_line_joins_every_whitespace_run() -> None:
    assert one_line("a\n  b\tc\r\n") == "a b c"
    assert one_line(ValueError("x\ny")) == "x y"


@pytest.mark.parametrize("tool", sorted(PARSERS))
def test_every_tool_takes_log_level_in_any_case(tool: str,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    parser = PARSERS[tool]()
    assert parser.parse_args(["--log-level", "debug"]).log_level == "DEBUG"
    assert parser.parse_args(["--log-level", "Warning"]).log_level == "WARNING"
    assert parser.parse_args([]).log_level is None  # not given: WECS_LOG_LEVEL, default
    with pytest.raises(SystemExit) as info:
        parser.parse_args(["--log-level", "loud"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "unknown log level 'loud'" in err and err.strip().splitlines()[-1].startswith(
        f"{parser.prog}: error: ")


def test_log_level_precedence_flag_environment_default() -> None:
    assert log_level("ERROR", "INFO", env={"WECS_LOG_LEVEL": "debug"}) == "ERROR"
    assert log_level(None, "INFO", env={"WECS_LOG_LEVEL": " debug "}) == "DEBUG"
    assert log_level(None, "INFO", env={"WECS_LOG_LEVEL": ""}) == "INFO"
    assert log_level(None, "WARNING", env={}) == "WARNING"
    with pytest.raises(LogLevelError, match="^WECS_LOG_LEVEL: unknown log level 'loud'"):
        log_level(None, "INFO", env={"WECS_LOG_LEVEL": "loud"})


@pytest.mark.parametrize("main", [service_cli.main, node_cli.main, dashboard_cli.main])
def test_bad_wecs_log_level_is_one_line_exit_2(
        main: Callable[[list[str]], int], monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("WECS_LOG_LEVEL", "loud")
    assert main(["--no-telemetry"] if main is not dashboard_cli.main else []) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "WECS_LOG_LEVEL: unknown log level 'loud'" in err, err


@pytest.mark.parametrize("tool", ["wecs-service", "wecs-sim"])
def test_python_can_short_bus_flags(tool: str) -> None:
    parser = PARSERS[tool]()
    short = parser.parse_args(["-i", "virtual", "-c", "wecs-x", "-b", "500000"])
    long = parser.parse_args(["--interface", "virtual", "--channel", "wecs-x",
                              "--bitrate", "500000"])
    assert (short.interface, short.channel, short.bitrate) == ("virtual", "wecs-x", 500000)
    assert (short.interface, short.channel, short.bitrate) == (
        long.interface, long.channel, long.bitrate)


def test_sim_reads_environment_and_config_file_like_the_service(tmp_path: Path) -> None:
    path = tmp_path / "service.toml"
    path.write_text('interface = "virtual"\nchannel = "from-file"\nrobot_id = "r-file"\n'
                    'scenario = "curve"\ncontroller = "pid"\n', encoding="utf-8")
    env = {"WECS_CHANNEL": "from-env", "WECS_BITRATE": "500000"}

    def both(argv: list[str]) -> tuple[Any, Any]:
        argv = [*argv, "--config", str(path)]
        sim = node_cli.sim_config(node_cli.build_parser().parse_args(argv), env)
        args = service_cli.build_parser().parse_args(argv)
        service = service_cli.load_config(service_cli._cli_values(args), env, args.config)
        return sim, service

    sim, service = both([])
    assert sim.bus_kwargs() == service.bus_kwargs() == {
        "interface": "virtual", "channel": "from-env", "bitrate": 500000}
    assert (sim.robot_id, sim.scenario) == (service.robot_id, service.scenario) == (
        "r-file", "curve")
    sim, service = both(["-c", "from-flag"])
    assert sim.channel == service.channel == "from-flag"
    args = node_cli.build_parser().parse_args(["--config", str(path)])
    assert node_cli.sim_config(args, {}).channel == "from-file"
    assert node_cli.sim_config(node_cli.build_parser().parse_args([]),
                               {"WECS_CONFIG": str(path)}).channel == "from-file"


def test_sim_bad_environment_is_one_line_exit_2(monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("WECS_BITRATE", "fast")
    assert node_cli.main(["--no-telemetry", "-i", "virtual", "-c", "x"]) == 2
    err = capsys.readouterr().err
    assert err == "wecs-sim: error: WECS_BITRATE: must be an integer, got 'fast'\n", err


def test_demo_hands_its_log_level_to_the_dashboard() -> None:
    args = demo.build_parser().parse_args(["--log-level", "debug"])
    child = inprocess_demo.DashboardProcess(args, "tcp/127.0.0.1:7447")
    i = child.argv.index("--log-level")
    assert child.argv[i + 1] == "DEBUG"


def test_handled_signals_installs_for_the_block_and_restores() -> None:
    """The handler holds SIGINT and SIGTERM inside the block, the previous ones after it;
    from a thread other than the main one nothing is installed (Python refuses)."""
    import signal
    import threading

    from wecs_service.cliargs import handled_signals

    def mine(_signum: int, _frame: object) -> None:
        pass

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with handled_signals(mine):
        assert signal.getsignal(signal.SIGINT) is mine
        assert signal.getsignal(signal.SIGTERM) is mine
    assert {s: signal.getsignal(s) for s in before} == before
    seen: list[object] = []

    def in_thread() -> None:
        with handled_signals(mine):
            seen.append(signal.getsignal(signal.SIGINT))

    worker = threading.Thread(target=in_thread)
    worker.start()
    worker.join()
    assert seen == [before[signal.SIGINT]]


def test_stop_handlers_do_not_take_the_events_lock() -> None:
    """A stop handler runs in the main thread between two bytecodes, maybe while that
    thread holds the lock of the event it sets (inside ``stop.wait``). It must return with
    that lock held, and the event is set once the lock is let go. Before, ``Event.set``
    in the handler waited for the lock for good (wecs-service hung so in its stop).
    ``sets_event`` is the handler of wecs-dashboard, wecs-demo, wecs-sim, wecs-replay and
    wecs-foxglove."""
    import logging
    import signal
    import threading

    from wecs_service.cliargs import sets_event

    stop = threading.Event()
    call = sets_event(stop, logging.getLogger("test"))
    caller = threading.Thread(target=call, args=(signal.SIGTERM, None))
    with stop._cond:  # type: ignore[attr-defined]  # the lock the main thread may hold
        caller.start()
        caller.join(2.0)
        returned = not caller.is_alive()
        assert not stop.is_set()
    caller.join()
    assert returned
    assert stop.wait(2.0)


def test_log_level_holds_for_libraries_that_set_their_own_loggers_lower() -> None:
    """``--log-level WARNING`` prints no INFO, also from a library logger set to INFO
    (dask.distributed's scheduler and workers log their start so: a Monte Carlo run
    printed 34 such lines)."""
    code = ("import logging; from wecs_service.logsetup import setup_logging; "
            "setup_logging('WARNING'); lib = logging.getLogger('lib'); "
            "lib.setLevel(logging.INFO); lib.info('chatter'); lib.warning('kept')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=60, check=True)
    assert "WARNING lib: kept" in done.stderr and "chatter" not in done.stderr, done.stderr
