"""Service configuration: :class:`ServiceConfig` and its loading with precedence.

Sources, highest first (see ``docs/service.md``):

1. command-line flags (``wecs-service --controller smc ...``);
2. environment variables ``WECS_<KEY>`` (``WECS_CONTROLLER=smc``, ``WECS_INTERFACE=...``;
   booleans as ``1/0/true/false/yes/no/on/off``; an empty value unsets an optional key);
3. a TOML file given by ``--config FILE`` (or ``WECS_CONFIG``), flat ``key = value`` pairs
   with the field names of :class:`ServiceConfig`, read by the project's one TOML loader
   (:mod:`wecs_service.typed_toml`);
4. the defaults below.

The machine's parameters (:class:`~wecs_service.machine.MachineParams`: mass, track gauge,
sprocket radius, motor displacement, valve rating, supply pressure, …; units in
``docs/service.md``) are :attr:`ServiceConfig.machine`, with the same precedence per
parameter: ``--machine KEY=VALUE`` > ``WECS_MACHINE_<KEY>`` > the file's ``[machine]`` table >
today's values. The controller's nominal model and monitors are built from them; the
simulator (``wecs-sim --config``) reads the same table.

Every error is a :class:`ConfigError` with a one-line message naming where the value came
from and the field, e.g. ``WECS_CONTROLLER: controller: unknown controller 'x' (...)``.

The CAN bus is opened only from :meth:`ServiceConfig.bus_kwargs`, which passes on only what
is set, so python-can's own configuration (``~/.canrc``, ``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE``; see ``can.util.load_config``) fills in whatever is left unset here.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Final, get_type_hints

from wecs_service.control.walking import CONTROLLERS
from wecs_service.errors import WecsError
from wecs_service.machine import MachineParams
from wecs_service.scenario import ScenarioError, load_scenario
from wecs_service.typed_toml import TomlValueError, build, convert, read_toml, sub_table

CYCLE_TRIGGERS: Final = ("clock", "frame")
"""The values of ``cycle_trigger``."""
ENV_PREFIX: Final = "WECS_"
"""Environment variables ``WECS_<FIELD IN CAPITALS>`` set fields of :class:`ServiceConfig`."""
ENV_CONFIG_FILE: Final = "WECS_CONFIG"
"""Environment variable naming the TOML config file when ``--config`` is not given."""


class ConfigError(WecsError, ValueError):
    """An invalid configuration value. The message is one line naming origin and field."""


@dataclass(frozen=True)
class ServiceConfig:
    """Everything the service needs to run (times in s, rates in 1/s)."""

    interface: str | None = None
    """python-can interface (``socketcan``, ``pcan``, ``virtual``, ...); None: python-can's."""
    channel: str | None = None
    """python-can channel (``can0``, ``vcan0``, ...); None: python-can's config."""
    bitrate: int | None = None
    """Bit rate, bit/s (the WECS bus runs at 1 Mbit/s); None: the interface's default."""
    controller: str = "smc-so"
    """Walking controller: ``pid``, ``pid-tuned``, ``smc`` or ``smc-so``."""
    scenario: str = "step"
    """Scenario whose reference the service follows: a built-in name or a TOML path."""
    autostart: bool = False
    """START by itself the first time READY is reached (not again after STOP or RESET)."""
    log_can: str | None = None
    """Record every frame received and sent to this file (.asc, .blf, .log, .csv, ...);
    one file, overwritten at each start: for development (the robot uses ``record_dir``)."""
    record_dir: str | None = None
    """Flight recorder (``--record``): each start writes a new run directory here, named by
    its start time (UTC), CAN and telemetry in rotating parts (``docs/recording.md``)."""
    record_file_mb: float = 64.0
    """A record part is closed and the next one begun once it holds this much, MB."""
    record_total_mb: float = 4096.0
    """All record parts under ``record_dir`` together are kept within this, MB (oldest
    parts deleted first; at least 2 × ``record_file_mb``)."""
    robot_id: str = "wecs-1"
    """Name of this robot, for telemetry."""
    machine: MachineParams = field(default_factory=MachineParams)
    """The machine's physical parameters (the ``[machine]`` table): the controller's nominal
    model and the tracking and plausibility monitors are built from them."""
    cycle_period_s: float = 0.001
    """Control cycle period, s (1 kHz)."""
    status_period_s: float = 0.1
    """ServiceStatus period, s."""
    speed_timeout_s: float = 0.020
    """MotorSpeeds watchdog, s: FAULT when the last valid frame is older than this."""
    attitude_timeout_s: float = 0.050
    """Attitude watchdog, s."""
    pressure_timeout_s: float = 0.100
    """LoadPressures watchdog, s (counted from READY entry if none has arrived yet)."""
    estop_release_s: float = 0.100
    """An EStop source counts as released after this long without an Active=1 frame, s."""
    spool_rate_per_s: float = 50.0
    """Largest spool change, full strokes per second (50/s = 0.05 per 1 ms cycle)."""
    cycle_trigger: str = "clock"
    """What starts a control cycle: ``"clock"`` — a fixed grid of ``cycle_period_s`` slots;
    ``"frame"`` — the arrival of each MotorSpeeds frame (the slot is its arrival), with the
    grid as fallback when none comes (see :mod:`wecs_service.daemon.runtime`)."""
    late_threshold_s: float = 0.0005
    """A cycle starting later than this after its slot counts as late, s."""
    late_cycles_fault: int = 20
    """This many late cycles in a row → CYCLE_OVERRUN (latched FAULT); fewer are counted
    (20 = the speed watchdog's 20 ms)."""
    send_fail_cycles_fault: int = 50
    """This many cycles in a row with a failed ``bus.send`` → BUS_ERROR latched, FAULT."""
    bus_reopen_first_s: float = 0.1
    """After that fault, first attempt to reopen the bus this long after it, s."""
    bus_reopen_max_s: float = 5.0
    """Reopen attempts back off (doubling) up to this interval, s."""
    e2e_error_count: int = 5
    """More than this many rejected protected frames (CRC, counter, DLC) of one message
    within ``e2e_window_s`` → E2E_ERROR (latched FAULT); single bad frames are dropped."""
    e2e_window_s: float = 0.1
    """Sliding window of the E2E error count, s."""
    max_delta_counter: int = 2
    """Largest accepted E2E counter step, 1..14 (``docs/protocol.md``): 2 accepts a frame
    after one lost frame (OK_SOME_LOST); a larger step is WRONG_SEQUENCE (rejected)."""
    speed_limit_radps: float = 10.0
    """|motor speed| above this → SPEED_LIMIT, rad/s (the valve's flow allows ≈ 6.3 rad/s
    unloaded and 8.8 rad/s overrun at full stroke)."""
    pressure_limit_mpa: float = 30.0
    """|load pressure| above this → PRESSURE_LIMIT, MPa (relief valves crack at 25 MPa)."""
    tilt_limit_rad: float = 0.35
    """|pitch| or |roll| above this → TILT_LIMIT, rad (20°)."""
    cross_track_limit_m: float = 1.0
    """Dead-reckoned cross-track error above this → TRACKING_LIMIT, m."""
    heading_error_limit_rad: float = 0.5
    """Heading error above this → TRACKING_LIMIT, rad."""
    plausibility_spool_min: float = 0.1
    """The plausibility checks need |spool command| above this, fraction of full stroke."""
    plausibility_speed_ratio: float = 0.25
    """Speed (in the spool's direction) below this × the speed the valve flow implies
    counts as no response (stuck valve / dead sensor), 1."""
    plausibility_time_s: float = 0.3
    """No response, or motion without command, for longer than this → SENSOR_PLAUSIBILITY, s."""
    frozen_time_s: float = 0.25
    """A motor speed reading unchanged for longer than this under command → frozen, s."""
    rt_priority: int | None = None
    """SCHED_FIFO priority 1..99 of the control thread (Linux, root/CAP_SYS_NICE); None: off."""
    telemetry: bool = True
    """Publish zenoh telemetry and serve the command queryables (docs/telemetry.md)."""
    zenoh_connect: str | None = None
    """Zenoh endpoints to connect to, comma-separated; None: tcp/127.0.0.1:7447."""
    zenoh_listen: str | None = None
    """Zenoh endpoints to listen on, comma-separated (makes this process the router)."""
    zenoh_config: str | None = None
    """Zenoh JSON5 config file (scouting is forced off whatever it says)."""
    allow_remote_control: bool = False
    """Accept start/stop/reset/controller/scenario over zenoh (with the token)."""
    remote_token_file: str | None = None
    """File holding the remote-control token; None: ``$WECS_REMOTE_TOKEN``."""

    def __post_init__(self) -> None:
        for f in fields(self):
            problem = check_field(f.name, getattr(self, f.name))
            if problem is not None:
                raise ConfigError(f"{f.name}: {problem}")

    def bus_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``can.Bus``: only ``interface``/``channel``/``bitrate`` set."""
        pairs = (("interface", self.interface), ("channel", self.channel),
                 ("bitrate", self.bitrate))
        return {key: value for key, value in pairs if value is not None}

    def replace(self, **changes: Any) -> ServiceConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


FIELD_TYPES: Final[dict[str, type]] = {
    "interface": str, "channel": str, "bitrate": int, "controller": str, "scenario": str,
    "autostart": bool, "log_can": str, "record_dir": str, "robot_id": str, "rt_priority": int,
    "cycle_trigger": str,
    "telemetry": bool, "zenoh_connect": str, "zenoh_listen": str, "zenoh_config": str,
    "allow_remote_control": bool, "remote_token_file": str,
    "late_cycles_fault": int, "send_fail_cycles_fault": int, "e2e_error_count": int,
    "max_delta_counter": int,
}
"""Type of each non-float field; every other field is a float (times and rates)."""
OPTIONAL_FIELDS: Final = frozenset({"interface", "channel", "bitrate", "log_can", "record_dir",
                                    "rt_priority",
                                    "zenoh_connect", "zenoh_listen", "zenoh_config",
                                    "remote_token_file"})
COUNT_FIELDS: Final = {"late_cycles_fault": 1, "send_fail_cycles_fault": 1,
                       "e2e_error_count": 0, "max_delta_counter": 1}
"""Integer count fields → their smallest allowed value."""
FIELD_NAMES: Final = tuple(f.name for f in fields(ServiceConfig))
MACHINE: Final = "machine"
"""The table (and field) of the machine's parameters."""
MACHINE_FIELDS: Final = tuple(f.name for f in fields(MachineParams))
ENV_MACHINE_PREFIX: Final = "WECS_MACHINE_"
"""Environment variables ``WECS_MACHINE_<PARAMETER IN CAPITALS>`` set machine parameters."""
_NON_NEGATIVE: Final = frozenset({"torsional_stiffness"})
"""Machine parameters that may be 0 (the travel motor has no torsional spring,
docs/model.md); every other one must be > 0."""
_AT_MOST_ONE: Final = frozenset({"reducer_efficiency"})
"""Machine parameters that are fractions: ≤ 1."""


def check_machine(name: str, value: Any) -> str | None:
    """The problem with ``value`` for machine parameter ``name``, or None: a finite number,
    > 0 (≥ 0 for :data:`_NON_NEGATIVE`, ≤ 1 for :data:`_AT_MOST_ONE`)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"must be a number, got {type(value).__name__}"
    if not math.isfinite(value):
        return f"must be finite, got {value!r}"
    if name in _NON_NEGATIVE:
        return None if value >= 0 else f"must be >= 0, got {value!r}"
    if not value > 0:
        return f"must be > 0, got {value!r}"
    if name in _AT_MOST_ONE and value > 1:
        return f"must be <= 1, got {value!r}"
    return None


def machine_from(values: Mapping[str, tuple[Any, str]]) -> MachineParams:
    """:class:`MachineParams` from ``values`` (parameter → (value, origin)), today's values
    for the rest; raises :class:`ConfigError` naming the origin of a bad value."""
    for key, (value, origin) in values.items():
        if key not in MACHINE_FIELDS:
            raise ConfigError(f"{origin}: unknown machine parameter {key!r} "
                              f"(known: {', '.join(MACHINE_FIELDS)})")
        problem = check_machine(key, value)
        if problem is not None:
            raise ConfigError(f"{origin}: {problem}")
    return MachineParams(**{key: float(value) for key, (value, _) in values.items()})


def parse_machine_assignment(text: str) -> tuple[str, float]:
    """``KEY=VALUE`` of ``--machine`` → (parameter, value); raises ValueError."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    if key not in MACHINE_FIELDS:
        raise ValueError(f"unknown machine parameter {key!r} (known: {', '.join(MACHINE_FIELDS)})")
    try:
        return key, float(value)
    except ValueError:
        raise ValueError(f"{key}: must be a number, got {value.strip()!r}") from None


def field_type(name: str) -> type:
    """Python type of field ``name``."""
    return FIELD_TYPES.get(name, float)


def check_field(name: str, value: Any) -> str | None:
    """Return the problem with ``value`` for field ``name`` (type and range), or None."""
    if name == MACHINE:
        if not isinstance(value, MachineParams):
            return f"must be a [{MACHINE}] table, got {type(value).__name__}"
        return next((f"{key}: {problem}" for key in MACHINE_FIELDS
                     if (problem := check_machine(key, getattr(value, key))) is not None), None)
    if value is None:
        return None if name in OPTIONAL_FIELDS else "must be set"
    tp = field_type(name)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"must be a number, got {type(value).__name__}"
        if not math.isfinite(value) or value <= 0:
            return f"must be > 0, got {value!r}"
        return None
    if tp is int and (isinstance(value, bool) or not isinstance(value, int)):
        return f"must be an integer, got {type(value).__name__}"
    if not isinstance(value, tp):
        return f"must be a {'boolean' if tp is bool else 'string'}, got {type(value).__name__}"
    if name == "bitrate" and isinstance(value, int) and value <= 0:
        return f"must be > 0, got {value!r}"
    if name in COUNT_FIELDS and isinstance(value, int) and value < COUNT_FIELDS[name]:
        return f"must be >= {COUNT_FIELDS[name]}, got {value!r}"
    if name == "rt_priority" and isinstance(value, int) and not 1 <= value <= 99:
        return f"must be 1..99, got {value!r}"
    if name == "max_delta_counter" and isinstance(value, int) and value > 14:
        return f"must be 1..14 (the E2E counter counts 0..14), got {value!r}"
    if name == "cycle_trigger" and value not in CYCLE_TRIGGERS:
        return f"unknown cycle trigger {value!r} (choose from {', '.join(CYCLE_TRIGGERS)})"
    if name == "controller" and value not in CONTROLLERS:
        return f"unknown controller {value!r} (choose from {', '.join(CONTROLLERS)})"
    if name == "interface":
        import can

        valid = sorted(can.VALID_INTERFACES)
        if value not in valid:
            return f"unknown python-can interface {value!r} (choose from {', '.join(valid)})"
    if name in ("channel", "scenario", "robot_id", "log_can", "record_dir", "interface",
                "zenoh_config", "remote_token_file") and not value:
        return "must not be empty"
    if name == "robot_id":
        from wecs_service.telemetry.schema import valid_robot_id

        if not valid_robot_id(value):
            return f"{value!r} is not 1..64 of letters, digits, '_', '.', '-'"
    return None


_TRUE: Final = frozenset({"1", "true", "yes", "on"})
_FALSE: Final = frozenset({"0", "false", "no", "off"})


def parse_env_value(name: str, text: str) -> Any:
    """Turn the environment string ``text`` into a value of field ``name``; raises ValueError."""
    text = text.strip()
    tp = field_type(name)
    if text == "" and name in OPTIONAL_FIELDS:
        return None
    if tp is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise ValueError(f"must be a boolean (1/0/true/false/yes/no/on/off), got {text!r}")
    if tp is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"must be an integer, got {text!r}") from None
    if tp is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"must be a number, got {text!r}") from None
    return text


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Read a TOML config file: flat ``key = value`` pairs and the ``[machine]`` table, each
    value type-checked against its field (``machine`` → a dict of parameter values); raises
    :class:`ConfigError`."""
    origin = str(path)
    hints = get_type_hints(ServiceConfig)
    try:
        data = read_toml(path)
        out: dict[str, Any] = {}
        for key, value in data.items():
            if key not in FIELD_NAMES:
                raise ConfigError(
                    f"{origin}: unknown key {key!r} (known: {', '.join(FIELD_NAMES)})")
            if key == MACHINE:
                out[key] = build(MachineParams, sub_table(data, MACHINE), f"{MACHINE}.")
            else:
                out[key] = convert(value, hints[key], key)
    except TomlValueError as exc:
        key = f"{exc.key}: " if exc.key else ""
        raise ConfigError(f"{origin}: {key}{exc.problem}") from None
    return out


def _environment_values(env: Mapping[str, str]) -> dict[str, tuple[Any, str]]:
    out: dict[str, tuple[Any, str]] = {}
    for name in FIELD_NAMES:
        if name == MACHINE:
            continue  # one variable per parameter: _machine_environment
        var = ENV_PREFIX + name.upper()
        if var not in env:
            continue
        try:
            out[name] = (parse_env_value(name, env[var]), var)
        except ValueError as exc:
            raise ConfigError(f"{var}: {exc}") from None
    return out


def _machine_environment(env: Mapping[str, str]) -> dict[str, tuple[Any, str]]:
    out: dict[str, tuple[Any, str]] = {}
    for var, text in env.items():
        if not var.startswith(ENV_MACHINE_PREFIX):
            continue
        key = var.removeprefix(ENV_MACHINE_PREFIX).lower()
        try:
            out[key] = (float(text), var)
        except ValueError:
            out[key] = (text.strip(), var)  # machine_from names the problem
    return out


def load_config(
    cli: Mapping[str, Any] | None = None,
    env: Mapping[str, str] | None = None,
    config_file: str | Path | None = None,
    *,
    check_scenario: bool = True,
) -> ServiceConfig:
    """Merge the sources (CLI > environment > config file > defaults) and validate.

    ``cli`` maps field names to values; None values count as "not given"; ``cli["machine"]``
    maps machine parameters to values (``--machine KEY=VALUE``). ``env`` defaults to
    :data:`os.environ`. ``config_file`` defaults to ``$WECS_CONFIG`` if set. With
    ``check_scenario`` the scenario is loaded once, so that a bad one fails here
    (``ScenarioError`` message, one line). Raises :class:`ConfigError`.
    """
    env = os.environ if env is None else env
    if config_file is None and env.get(ENV_CONFIG_FILE):
        config_file = env[ENV_CONFIG_FILE]
    merged: dict[str, tuple[Any, str]] = {}
    machine: dict[str, tuple[Any, str]] = {}
    if config_file is not None:
        for key, value in read_config_file(config_file).items():
            if key == MACHINE:
                machine.update({k: (v, f"{config_file}: machine.{k}") for k, v in value.items()})
            else:
                merged[key] = (value, f"{config_file}: {key}")
    merged.update(_environment_values(env))
    machine.update(_machine_environment(env))
    for key, value in (cli or {}).items():
        if key not in FIELD_NAMES:
            raise ConfigError(f"unknown setting {key!r}")
        if key == MACHINE:
            machine.update({k: (v, f"--machine {k}") for k, v in (value or {}).items()})
        elif value is not None:
            merged[key] = (value, "--" + key.replace("_", "-"))
    values: dict[str, Any] = {}
    for key, (value, origin) in merged.items():
        problem = check_field(key, value)
        if problem is not None:
            raise ConfigError(f"{origin}: {problem}")
        values[key] = float(value) if field_type(key) is float else value
    config = ServiceConfig(**values, machine=machine_from(machine))
    if check_scenario:
        try:
            load_scenario(config.scenario)
        except ScenarioError as exc:
            raise ConfigError(f"scenario: {exc}") from None
    return config
