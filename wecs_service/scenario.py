"""Scenario description: what the robot should do and what the world does to it.

A scenario is a TOML file (see ``wecs_service/scenarios/*.toml`` and the README). The
same file drives ``wecs-experiment`` (lockstep, simulated time), ``wecs-service`` (the
reference it follows) and ``wecs-sim`` (disturbances, plant mismatch, sensor noise).

This module holds the typed, validated description only; it does no simulation.
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from importlib import resources
from importlib.resources.abc import Traversable
from typing import Any, Literal

from wecs_service.errors import WecsError, one_line
from wecs_service.typed_toml import (
    TomlValueError,
    build,
    parse_toml,
    read_toml,
    sub_table,
    toml_type,
)

ReferenceKind = Literal["straight", "arc", "waypoints"]
Side = Literal["left", "right", "both"]


@dataclass(frozen=True)
class ReferenceSpec:
    """The walking task.

    kind: ``straight`` (speed step on a straight line), ``arc`` (straight run-in, a
        constant-radius turn through ``turn_angle_rad``, then straight), ``waypoints``
        (a polyline through ``waypoints`` with circular fillets of ``radius_m`` at the
        corners).
    speed_mps: walking speed after the step, m/s (> 0).
    start_time_s: time of the speed step, s (>= 0).
    radius_m: arc radius, m; sign gives the direction (+ left, - right). For
        ``waypoints`` its magnitude is the corner fillet radius.
    turn_angle_rad: how far the arc turns, rad (> 0).
    run_in_m: straight length before the arc starts, m (>= 0).
    waypoints: polyline vertices (X, Y), m, for ``waypoints``.
    """

    kind: ReferenceKind = "straight"
    speed_mps: float = 0.2
    start_time_s: float = 0.5
    radius_m: float = 5.0
    turn_angle_rad: float = 1.57
    run_in_m: float = 0.0
    waypoints: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class DisturbanceSpec:
    """What the roadway and the load do.

    roughness: scale of the built-in band-limited random roadway load (0 = flat floor).
    load_torque_Nm: extra step load torque at the motor shaft, N·m.
    load_time_s: when the step load is applied, s.
    load_side: which motor(s) the step load acts on.
    slip_change_time_s: when the track slip changes (``None``: never), s.
    slip_change_scale: factor on the slip parameters from that time on.
    cross_slope_rad: the roadway's cross slope under the machine, rad (+ = the left side
        higher: the right track is downhill; |θ| <= ``MAX_CROSS_SLOPE_RAD``). It moves
        normal load to the downhill track and pushes the machine downhill
        (docs/model.md "Cross slope").
    resistance_asymmetry: a, the left/right difference of the tracks' rolling
        resistance: f_L = f·(1 + a), f_R = f·(1 − a) (+ = the left track is the more
        resisted; −1 < a < 1; 0 = equal).
    """

    roughness: float = 1.0
    load_torque_Nm: float = 0.0
    load_time_s: float = 10.0
    load_side: Side = "both"
    slip_change_time_s: float | None = None
    slip_change_scale: float = 1.0
    cross_slope_rad: float = 0.0
    resistance_asymmetry: float = 0.0


@dataclass(frozen=True)
class PlantScales:
    """Factors of the true plant against the nominal parameters.

    The controllers keep the nominal model; the simulated vehicle uses
    ``nominal × scale``. All factors are > 0.
    """

    mass_scale: float = 1.0
    bulk_modulus_scale: float = 1.0
    leakage_scale: float = 1.0
    viscous_damping_scale: float = 1.0
    slip_scale: float = 1.0


@dataclass(frozen=True)
class SensorSpec:
    """Sensor noise on top of the sensor models' quantisation.

    speed_noise_std_radps: white noise on each motor speed, rad/s (>= 0).
    heading_noise_std_rad: white noise on the heading, rad (>= 0).
    yaw_rate_bias_radps: constant bias of the gyro, added to every yaw-rate sample, rad/s
        (|b| <= ``MAX_YAW_RATE_BIAS_RADPS``; the heading channel stays unbiased).
    """

    speed_noise_std_radps: float = 0.0
    heading_noise_std_rad: float = 0.0
    yaw_rate_bias_radps: float = 0.0


SensorMessage = Literal["MotorSpeeds", "Attitude", "LoadPressures"]
"""The sensor messages the vehicle sends (names in ``wecs.dbc``)."""
ValveSide = Literal["left", "right"]


@dataclass(frozen=True)
class FaultSpec:
    """Faults the simulated vehicle injects (``vehicle_sim.faults``), at most one per kind.

    A kind is off while its ``*_message`` (``stick_side``) is unset; ``wecs-sim --fault``
    adds more (see ``docs/vehicle_sim.md``). Times are simulated seconds from the start.

    stop_message, stop_time_s: stop sending this message from that time on.
    crc_message, crc_time_s, crc_every: from that time, send the first frame and every
        ``crc_every``-th after it with a wrong E2E CRC (``crc_every`` >= 1).
    freeze_message, freeze_time_s: from that time the message repeats its last values
        (counter and CRC stay valid: a stuck sensor, not a bus fault).
    delay_message, delay_time_s, delay_ms: from that time each frame of the message is
        sent ``delay_ms`` ms late (0..1000 ms).
    stick_side, stick_time_s, stick_position: from that time this valve's spool sticks
        at ``stick_position`` (fraction of full stroke, -1..1).
    """

    stop_message: SensorMessage | None = None
    stop_time_s: float = 0.0
    crc_message: SensorMessage | None = None
    crc_time_s: float = 0.0
    crc_every: int = 1
    freeze_message: SensorMessage | None = None
    freeze_time_s: float = 0.0
    delay_message: SensorMessage | None = None
    delay_time_s: float = 0.0
    delay_ms: float = 0.0
    stick_side: ValveSide | None = None
    stick_time_s: float = 0.0
    stick_position: float = 0.0


@dataclass(frozen=True)
class MonteCarloSpec:
    """Sampling ranges of ``wecs-experiment --monte-carlo`` (ignored by everything else).

    spread: half-width of the default range of each plant scale, relative to its
        ``[plant]`` value: the scale is drawn uniformly from value × [1 − spread,
        1 + spread] (0.3: ±30 %; 0 <= spread < 1).
    mass_scale, bulk_modulus_scale, leakage_scale, viscous_damping_scale, slip_scale:
        ``[low, high]``, the range of that scale (absolute factors, 0 < low <= high);
        unset: the default range above.
    """

    spread: float = 0.3
    mass_scale: tuple[float, float] | None = None
    bulk_modulus_scale: tuple[float, float] | None = None
    leakage_scale: tuple[float, float] | None = None
    viscous_damping_scale: tuple[float, float] | None = None
    slip_scale: tuple[float, float] | None = None


@dataclass(frozen=True)
class ControlSpec:
    """How the controller walks the reference (docs/guidance.md).

    path_following: True (default): the path loop on the dead-reckoned pose and the
        steering-priority supervisor, the reference advancing along the path at the
        speed actually commanded; False: the paper's structure (heading loop only, the
        reference sampled in time, no supervisor).
    """

    path_following: bool = True


@dataclass(frozen=True)
class Scenario:
    """A complete scenario (see module docstring)."""

    name: str = "unnamed"
    duration_s: float = 20.0
    seed: int = 0
    reference: ReferenceSpec = field(default_factory=ReferenceSpec)
    disturbance: DisturbanceSpec = field(default_factory=DisturbanceSpec)
    plant: PlantScales = field(default_factory=PlantScales)
    sensors: SensorSpec = field(default_factory=SensorSpec)
    faults: FaultSpec = field(default_factory=FaultSpec)
    montecarlo: MonteCarloSpec = field(default_factory=MonteCarloSpec)
    control: ControlSpec = field(default_factory=ControlSpec)


# ---------------------------------------------------------------------------------------
# Loading and validation
# ---------------------------------------------------------------------------------------

#: TOML table name -> dataclass of that table; the table's keys are the dataclass's
#: fields, and ``Scenario`` has a field of the same name holding it. To add a table
#: (e.g. ``[faults]``): define its frozen dataclass with defaults, add the field to
#: ``Scenario`` and one line here (and, optionally, value rules to ``RULES``).
TABLES: dict[str, type[Any]] = {
    "reference": ReferenceSpec,
    "disturbance": DisturbanceSpec,
    "plant": PlantScales,
    "sensors": SensorSpec,
    "faults": FaultSpec,
    "montecarlo": MonteCarloSpec,
    "control": ControlSpec,
}

MAX_SPEED_MPS = 0.35
"""No-load maximum walking speed, m/s (DESIGN.md §4): the upper bound of ``speed_mps``."""

MIN_TURN_RADIUS_M = 1.0
"""Smallest |turn radius| the model supports, m (track gauge 1.6 m, ICR χ ≈ 1.2)."""

MAX_SCALE = 10.0
"""Largest plant-mismatch factor accepted (scales are in (0, MAX_SCALE])."""

MAX_ROUGHNESS = 5.0
"""Largest roadway roughness scale accepted."""

MAX_CROSS_SLOPE_RAD = 0.25
"""Largest |cross slope| accepted, rad (14°): the lateral creep law of docs/model.md is
linear in tan θ and holds while tan θ stays well below μ_max = 0.5."""

MAX_YAW_RATE_BIAS_RADPS = 0.1
"""Largest |gyro bias| accepted, rad/s (a broken gyro, far above any real one's)."""

_REVERSAL_TOL_RAD = 1e-6
"""A waypoint corner turning by more than π − this is a reversal (no fillet possible)."""


class ScenarioError(WecsError, ValueError):
    """A scenario file or table is invalid. The message is one line: ``origin: problem``."""


def _fail(origin: str, problem: str) -> ScenarioError:
    return ScenarioError(one_line(f"{origin}: {problem}"))


Rule = Callable[[Any], str | None]
"""A value rule: returns ``None`` if the (type-checked) value is fine, else the problem
("must be > 0, got -1.0"); the loader prefixes the origin and the dotted key."""


def _interval(lo: float | None, hi: float | None, *, lo_open: bool, hi_open: bool = False) -> Rule:
    """Rule for ``lo <(=) value <(=) hi`` (``None`` = unbounded on that side)."""

    def check(value: Any) -> str | None:
        ok_lo = lo is None or (value > lo if lo_open else value >= lo)
        ok_hi = hi is None or (value < hi if hi_open else value <= hi)
        if ok_lo and ok_hi:
            return None
        if hi is None:
            return f"must be {'>' if lo_open else '>='} {lo:g}, got {value!r}"
        if lo is None:
            return f"must be {'<' if hi_open else '<='} {hi:g}, got {value!r}"
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        return f"must be in {left}{lo:g}, {hi:g}{right}, got {value!r}"

    return check


def _non_empty(value: Any) -> str | None:
    return None if value.strip() else f"must be a non-empty string, got {value!r}"


def _turn_radius(value: Any) -> str | None:
    if abs(value) >= MIN_TURN_RADIUS_M:
        return None
    return f"must satisfy |radius_m| >= {MIN_TURN_RADIUS_M:g} (non-zero), got {value!r}"


def _optional(rule: Rule) -> Rule:
    return lambda value: None if value is None else rule(value)


def _scale_range(value: Any) -> str | None:
    lo, hi = value
    if 0.0 < lo <= hi <= MAX_SCALE:
        return None
    return f"must be [low, high] with 0 < low <= high <= {MAX_SCALE:g}, got [{lo!r}, {hi!r}]"


_positive_scale = _interval(0.0, MAX_SCALE, lo_open=True)
_non_negative = _interval(0.0, None, lo_open=False)

#: Dotted key -> value rule, applied after the type checks (every number is already
#: known to be finite). Keys without a rule only get the type check.
RULES: dict[str, Rule] = {
    "name": _non_empty,
    "duration_s": _interval(0.0, None, lo_open=True),
    "seed": _non_negative,
    "reference.speed_mps": _interval(0.0, MAX_SPEED_MPS, lo_open=True),
    "reference.start_time_s": _non_negative,
    "reference.radius_m": _turn_radius,
    "reference.turn_angle_rad": _interval(0.0, 2.0 * math.pi, lo_open=True),
    "reference.run_in_m": _non_negative,
    "disturbance.roughness": _interval(0.0, MAX_ROUGHNESS, lo_open=False),
    "disturbance.load_time_s": _non_negative,
    "disturbance.slip_change_time_s": _optional(_non_negative),
    "disturbance.slip_change_scale": _positive_scale,
    "disturbance.cross_slope_rad": _interval(-MAX_CROSS_SLOPE_RAD, MAX_CROSS_SLOPE_RAD,
                                             lo_open=False),
    "disturbance.resistance_asymmetry": _interval(-1.0, 1.0, lo_open=True, hi_open=True),
    "plant.mass_scale": _positive_scale,
    "plant.bulk_modulus_scale": _positive_scale,
    "plant.leakage_scale": _positive_scale,
    "plant.viscous_damping_scale": _positive_scale,
    "plant.slip_scale": _positive_scale,
    "sensors.speed_noise_std_radps": _non_negative,
    "sensors.heading_noise_std_rad": _non_negative,
    "sensors.yaw_rate_bias_radps": _interval(-MAX_YAW_RATE_BIAS_RADPS, MAX_YAW_RATE_BIAS_RADPS,
                                             lo_open=False),
    "faults.stop_time_s": _non_negative,
    "faults.crc_time_s": _non_negative,
    "faults.crc_every": _interval(1.0, None, lo_open=False),
    "faults.freeze_time_s": _non_negative,
    "faults.delay_time_s": _non_negative,
    "faults.delay_ms": _interval(0.0, 1000.0, lo_open=False),
    "faults.stick_time_s": _non_negative,
    "faults.stick_position": _interval(-1.0, 1.0, lo_open=False),
    "montecarlo.spread": _interval(0.0, 1.0, lo_open=False, hi_open=True),
    **{f"montecarlo.{name}": _optional(_scale_range)
       for name in ("mass_scale", "bulk_modulus_scale", "leakage_scale",
                    "viscous_damping_scale", "slip_scale")},
}


def _check_rules(obj: Any, prefix: str, origin: str) -> None:
    for f in fields(obj):
        dotted = f"{prefix}{f.name}"
        rule = RULES.get(dotted)
        problem = rule(getattr(obj, f.name)) if rule is not None else None
        if problem is not None:
            raise _fail(origin, f"{dotted} {problem}")


def _check_waypoints(spec: ReferenceSpec, origin: str) -> None:
    """Cross-field checks of the waypoint polyline."""
    points = spec.waypoints
    if spec.kind == "waypoints" and len(points) < 2:
        raise _fail(origin, f"reference.waypoints needs >= 2 points for kind='waypoints', "
                            f"got {len(points)}")
    for i in range(1, len(points)):
        (x0, y0), (x1, y1) = points[i - 1], points[i]
        if (x0, y0) == (x1, y1):
            raise _fail(origin, f"reference.waypoints[{i}] repeats the previous point "
                                f"({x1:g}, {y1:g})")
    for i in range(1, len(points) - 1):
        (x0, y0), (x1, y1), (x2, y2) = points[i - 1], points[i], points[i + 1]
        ax, ay, bx, by = x1 - x0, y1 - y0, x2 - x1, y2 - y1
        turn = math.atan2(ax * by - ay * bx, ax * bx + ay * by)
        if abs(turn) > math.pi - _REVERSAL_TOL_RAD:
            raise _fail(origin, f"reference.waypoints[{i}] reverses the direction (a 180° "
                                f"corner cannot be filleted); add an intermediate point")


def parse_scenario(data: dict[str, Any], origin: str) -> Scenario:
    """Validate parsed TOML ``data`` and build the :class:`Scenario`.

    ``origin`` names the source in error messages (e.g. the file name). Missing keys take
    the dataclass defaults. Raises :class:`ScenarioError` (one-line message) on an unknown
    table or key, a value of the wrong type (booleans are not numbers; integers are
    accepted where floats are expected), a non-finite number, or a value outside its
    range (see ``RULES``), and on an invalid waypoint polyline.
    """
    if not isinstance(data, dict):
        raise _fail(origin, f"scenario must be a table, got {toml_type(data)}")
    try:
        top = build(Scenario, data, "", skip=set(TABLES))
        for name, cls in TABLES.items():
            if name in data:
                top[name] = cls(**build(cls, sub_table(data, name), f"{name}."))
    except TomlValueError as exc:
        raise _fail(origin, str(exc)) from None
    scenario = Scenario(**top)
    _check_rules(scenario, "", origin)
    for name in TABLES:
        _check_rules(getattr(scenario, name), f"{name}.", origin)
    _check_waypoints(scenario.reference, origin)
    return scenario


def _scenario_dir() -> Traversable:
    return resources.files("wecs_service") / "scenarios"


def builtin_scenarios() -> list[str]:
    """Names of the built-in scenarios (``wecs_service/scenarios/NAME.toml``), sorted."""
    return sorted(
        p.name.removesuffix(".toml") for p in _scenario_dir().iterdir() if p.name.endswith(".toml")
    )


def suite_scenarios() -> list[str]:
    """Paths of the roadway suite's scenarios (``wecs_service/scenarios/suite/*.toml``),
    sorted by file name."""
    suite = _scenario_dir() / "suite"
    return sorted(str(p) for p in suite.iterdir() if p.name.endswith(".toml"))


def _parse_bytes(raw: bytes, origin: str) -> Scenario:
    try:
        data = parse_toml(raw)
    except TomlValueError as exc:
        raise _fail(origin, str(exc)) from exc
    return parse_scenario(data, origin)


def load_scenario(source: str | pathlib.Path) -> Scenario:
    """Load a scenario from a built-in name (see :func:`builtin_scenarios`) or a TOML path.

    A ``str`` equal to a built-in name selects the built-in (origin ``NAME.toml``); any
    other ``str`` and every ``Path`` is a file path (origin: the path as given). Raises
    :class:`ScenarioError` if the file is missing or unreadable, is not valid TOML, or
    fails validation (see :func:`parse_scenario`).
    """
    if isinstance(source, str) and source in builtin_scenarios():
        return _parse_bytes((_scenario_dir() / f"{source}.toml").read_bytes(), f"{source}.toml")
    path = pathlib.Path(source)
    hint = ""
    if isinstance(source, str) and path.suffix == "" and len(path.parts) == 1:
        hint = f" (and not a built-in scenario: {', '.join(builtin_scenarios())})"
    try:
        data = read_toml(path, not_found_hint=hint)
    except TomlValueError as exc:
        raise _fail(str(source), str(exc)) from exc
    return parse_scenario(data, str(source))
