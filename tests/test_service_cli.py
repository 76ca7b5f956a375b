"""wecs-service command line and configuration: parser, errors, precedence."""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Any

import can
import pytest

from wecs_service.daemon import ConfigError, ServiceConfig, ServiceCore, load_config
from wecs_service.daemon import cli as cli_module
from wecs_service.daemon.cli import build_parser, main
from wecs_service.daemon.config import parse_env_value


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """No WECS_* or CAN_* variable from the outside leaks into these tests."""
    import os

    for var in list(os.environ):
        if var.startswith(("WECS_", "CAN_")):
            monkeypatch.delenv(var)


@pytest.fixture
def no_bus(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Record any attempt to open a bus (and refuse it)."""
    opened: list[Any] = []

    def refuse(**kwargs: Any) -> None:
        opened.append(kwargs)
        raise AssertionError("a bus was opened")

    monkeypatch.setattr(can, "Bus", refuse)
    return opened


class FakeRuntime:
    """Stands in for ServiceRuntime: records the core it would run."""

    cores: list[Any] = []

    def __init__(self, bus: can.BusABC, core: Any, log_writers: Any = (),
                 rt_priority: int | None = None, reopen: Any = None) -> None:
        FakeRuntime.cores.append(core)
        self.error = None
        for writer in log_writers:
            writer.stop()

    def run(self, duration_s: float | None = None) -> None:
        pass

    def request_stop(self) -> None:
        pass


def effective_config(monkeypatch: pytest.MonkeyPatch, argv: list[str]) -> ServiceConfig:
    """Run ``main(argv)`` up to the runtime and return the config the core got."""
    FakeRuntime.cores.clear()
    monkeypatch.setattr(cli_module, "ServiceRuntime", FakeRuntime)
    assert main(["--interface", "virtual", "--channel", f"t-{uuid.uuid4()}", *argv]) == 0
    (core,) = FakeRuntime.cores
    config: ServiceConfig = core.config
    return config


# -- parser ----------------------------------------------------------------------------


def test_parser_alone() -> None:
    args = build_parser().parse_args([
        "--interface", "socketcan", "--channel", "vcan0", "--bitrate", "1000000",
        "--controller", "smc-so", "--scenario", "curve", "--autostart",
        "--log-can", "run.blf", "--config", "wecs.toml", "--duration", "2.5",
    ])
    assert (args.interface, args.channel, args.bitrate) == ("socketcan", "vcan0", 1_000_000)
    assert (args.controller, args.scenario, args.autostart) == ("smc-so", "curve", True)
    assert (args.log_can, args.config, args.duration) == ("run.blf", "wecs.toml", 2.5)


def test_parser_leaves_unset_flags_none() -> None:
    args = build_parser().parse_args([])
    assert args.interface is args.controller is args.autostart is args.duration is None
    assert build_parser().parse_args(["--no-autostart"]).autostart is False


def test_help_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    assert "--controller" in capsys.readouterr().out


# -- bad values: one line, exit 2, nothing started -------------------------------------


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--controller", "lqr"], "--controller"),
        (["--bitrate", "fast"], "--bitrate"),
        (["--bitrate", "-5"], "--bitrate"),
        (["--duration", "0"], "--duration"),
        (["--scenario", "nowhere"], "nowhere"),
        (["--interface", "bogus"], "--interface"),
        (["--config", "/nonexistent/wecs.toml"], "/nonexistent/wecs.toml: file not found"),
        (["--log-can", "run.unknownformat"], "log_can"),
        (["--channel", ""], "--channel"),
        (["--rt-priority", "0"], "--rt-priority: must be 1..99"),
        (["--frobnicate"], "unrecognized"),
    ],
)
def test_bad_value_one_line_exit_2(
    argv: list[str], needle: str, capsys: pytest.CaptureFixture[str], no_bus: list[Any],
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wecs-service: error: "), err
    assert needle in err
    assert no_bus == []


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("controler = 'pid'\n", "unknown key 'controler'"),
        ("bitrate = '1M'\n", "bitrate: must be an integer"),
        ("speed_timeout_s = -0.02\n", "speed_timeout_s: must be > 0"),
        ("autostart = 'yes'\n", "autostart: must be a boolean"),
        ("controller = 'mpc'\n", "controller: unknown controller 'mpc'"),
        ("scenario = 'missing.toml'\n", "scenario: missing.toml: file not found"),
        ("this is = not toml\n", "invalid TOML"),
        ("max_delta_counter = 15\n", "max_delta_counter: must be 1..14"),
        ("record_dir = ''\n", "record_dir: must not be empty"),
        ("record_file_mb = 0\n", "record_file_mb: must be > 0"),
        ("max_delta_counter = 1.5\n", "max_delta_counter: must be an integer"),
    ],
)
def test_bad_config_file_one_line_exit_2(
    text: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
    no_bus: list[Any], monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "wecs.toml"
    path.write_text(text)
    assert main(["--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wecs-service: error: "), err
    assert needle in err
    assert no_bus == []


@pytest.mark.parametrize(
    ("var", "value", "needle"),
    [
        ("WECS_CONTROLLER", "mpc", "WECS_CONTROLLER: unknown controller"),
        ("WECS_BITRATE", "1M", "WECS_BITRATE: must be an integer"),
        ("WECS_AUTOSTART", "maybe", "WECS_AUTOSTART: must be a boolean"),
        ("WECS_ATTITUDE_TIMEOUT_S", "0", "WECS_ATTITUDE_TIMEOUT_S: must be > 0"),
        ("WECS_MAX_DELTA_COUNTER", "0", "WECS_MAX_DELTA_COUNTER: must be >= 1"),
    ],
)
def test_bad_environment_one_line_exit_2(
    var: str, value: str, needle: str, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str], no_bus: list[Any],
) -> None:
    monkeypatch.setenv(var, value)
    assert main([]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert no_bus == []


def test_unopenable_bus_exits_1(capsys: pytest.CaptureFixture[str],
                                monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(**kwargs: Any) -> None:
        raise can.CanInitializationError("no such device")

    monkeypatch.setattr(can, "Bus", fail)
    assert main(["--interface", "socketcan", "--channel", "can9"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot open CAN bus" in err and "no such device" in err


# -- precedence ------------------------------------------------------------------------


def test_precedence_cli_over_env_over_file_over_defaults(tmp_path: Path) -> None:
    path = tmp_path / "wecs.toml"
    path.write_text("controller = 'pid'\nscenario = 'curve'\nrobot_id = 'file'\n"
                    "speed_timeout_s = 0.03\nautostart = true\n")
    env = {"WECS_CONTROLLER": "smc", "WECS_ROBOT_ID": "env", "WECS_AUTOSTART": "0"}
    config = load_config({"controller": "pid-tuned", "scenario": None}, env, path)
    assert config.controller == "pid-tuned"  # CLI
    assert config.robot_id == "env" and config.autostart is False  # env over file
    assert config.scenario == "curve" and config.speed_timeout_s == 0.03  # file
    assert config.attitude_timeout_s == 0.05 and config.bitrate is None  # defaults


def test_max_delta_counter_reaches_the_validator(tmp_path: Path) -> None:
    """Default 2; the file's value, overridden by the environment, is the core's."""
    assert ServiceCore(ServiceConfig()).validator.max_delta_counter == 2
    path = tmp_path / "wecs.toml"
    path.write_text("max_delta_counter = 4\n")
    assert ServiceCore(load_config({}, {}, path)).validator.max_delta_counter == 4
    config = load_config({}, {"WECS_MAX_DELTA_COUNTER": "1"}, path)
    assert ServiceCore(config).validator.max_delta_counter == 1


def test_config_file_from_environment(tmp_path: Path) -> None:
    path = tmp_path / "wecs.toml"
    path.write_text("controller = 'smc'\n")
    assert load_config({}, {"WECS_CONFIG": str(path)}).controller == "smc"


def test_env_and_file_through_main(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "wecs.toml"
    path.write_text("controller = 'pid'\nrobot_id = 'from-file'\nspool_rate_per_s = 20\n")
    monkeypatch.setenv("WECS_CONTROLLER", "smc")
    config = effective_config(monkeypatch, ["--config", str(path)])
    assert config.controller == "smc" and config.robot_id == "from-file"
    assert config.spool_rate_per_s == 20.0 and isinstance(config.spool_rate_per_s, float)
    config = effective_config(monkeypatch, ["--config", str(path), "--controller", "pid-tuned"])
    assert config.controller == "pid-tuned"


def test_bus_kwargs_only_what_is_set() -> None:
    assert ServiceConfig().bus_kwargs() == {}
    assert ServiceConfig(interface="socketcan", channel="can0").bus_kwargs() == {
        "interface": "socketcan", "channel": "can0"}
    assert ServiceConfig(bitrate=1_000_000).bus_kwargs() == {"bitrate": 1_000_000}


def test_python_can_environment_opens_the_bus(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", f"t-{uuid.uuid4()}")
    assert main(["--duration", "0.2", "--log-level", "WARNING"]) == 0


def test_env_value_parsing() -> None:
    assert parse_env_value("autostart", "Yes") is True
    assert parse_env_value("autostart", "off") is False
    assert parse_env_value("bitrate", "500000") == 500_000
    assert parse_env_value("log_can", "") is None
    assert parse_env_value("speed_timeout_s", "0.5") == 0.5
    with pytest.raises(ValueError, match="number"):
        parse_env_value("speed_timeout_s", "soon")


def test_config_dataclass_validates() -> None:
    with pytest.raises(ConfigError, match="^controller: unknown controller"):
        ServiceConfig(controller="lqr")
    with pytest.raises(ConfigError, match="^cycle_period_s: must be > 0"):
        ServiceConfig(cycle_period_s=0.0)
    with pytest.raises(ConfigError, match="^autostart: must be a boolean"):
        ServiceConfig(autostart=1)  # type: ignore[arg-type]
