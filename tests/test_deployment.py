"""The deployment examples in deploy/ load with the code that will read them on a robot.

Nothing here opens a socket: the zenoh files are parsed by zenoh's own config loader
(which rejects unknown or ill-typed keys), the service settings by the service's config
loader, the path by the scenario loader, and the systemd unit by a strict INI parser.
"""

from __future__ import annotations

import configparser
import pathlib

import zenoh

from wecs_service.daemon.config import load_config
from wecs_service.scenario import load_scenario

DEPLOY = pathlib.Path(__file__).resolve().parent.parent / "deploy"


def test_zenoh_router_and_robot_configs_load() -> None:
    for name in ("zenoh-router.json5", "zenoh-robot.json5"):
        conf = zenoh.Config.from_file(str(DEPLOY / name))
        assert conf.get_json("scouting/multicast/enabled") == "false"
        assert conf.get_json("transport/link/protocols") == '["tls"]'
        assert conf.get_json("transport/link/tls/enable_mtls") == "true"
    router = zenoh.Config.from_file(str(DEPLOY / "zenoh-router.json5"))
    assert router.get_json("access_control/enabled") == "true"
    assert router.get_json("access_control/default_permission") == '"deny"'


def test_service_settings_and_path_load(tmp_path: pathlib.Path) -> None:
    path = load_scenario(DEPLOY / "path.toml")
    assert path.reference.kind == "waypoints"
    text = (DEPLOY / "service.toml").read_text().replace(
        "/etc/wecs/path.toml", str(DEPLOY / "path.toml"))
    settings = tmp_path / "service.toml"
    settings.write_text(text)
    cfg = load_config(env={}, config_file=settings)
    assert (cfg.interface, cfg.channel, cfg.bitrate) == ("socketcan", "can0", 1_000_000)
    assert cfg.controller == "smc-so" and cfg.speed_timeout_s == 0.02


def test_deployed_recording_survives_crashes_and_restarts(tmp_path: pathlib.Path) -> None:
    """The robot records with the flight recorder, under the unit's writable directory,
    rotating and capped; no CAN log anywhere in deploy/ is BLF (unreadable once killed):
    a CAN log there is candump .log or .asc only."""
    settings = tmp_path / "service.toml"
    settings.write_text((DEPLOY / "service.toml").read_text().replace(
        "/etc/wecs/path.toml", str(DEPLOY / "path.toml")))
    cfg = load_config(env={}, config_file=settings)
    unit = configparser.ConfigParser(strict=True, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(DEPLOY / "wecs-service.service")
    assert cfg.record_dir is not None
    assert cfg.record_dir.startswith(unit["Service"]["ReadWritePaths"] + "/")
    assert cfg.record_file_mb <= cfg.record_total_mb / 2
    assert cfg.log_can is None or pathlib.Path(cfg.log_can).suffix in (".log", ".asc")
    for path in DEPLOY.iterdir():
        assert ".blf" not in path.read_text().lower(), path


def test_systemd_unit_restarts_and_stops_cleanly() -> None:
    unit = configparser.ConfigParser(strict=True, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(DEPLOY / "wecs-service.service")
    service = unit["Service"]
    assert service["Restart"] == "on-failure"
    assert service["KillSignal"] == "SIGTERM"
    assert service["ExecStart"].startswith("/opt/wecs/.venv/bin/wecs-service ")
    # numba needs a writable cache directory or it refuses to import a cached kernel
    env = dict(item.split("=", 1) for item in service["Environment"].split())
    assert env["NUMBA_CACHE_DIR"].startswith(service["ReadWritePaths"] + "/")
    assert unit["Install"]["WantedBy"] == "multi-user.target"
