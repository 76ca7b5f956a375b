"""Scenario loading and validation (wecs_service.scenario)."""

from __future__ import annotations

import math
import pathlib
import string
import typing
from dataclasses import fields, is_dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wecs_service.scenario import (
    TABLES,
    ControlSpec,
    DisturbanceSpec,
    PlantScales,
    ReferenceSpec,
    Scenario,
    ScenarioError,
    SensorSpec,
    builtin_scenarios,
    load_scenario,
    parse_scenario,
)

FULL = """\
name = "s-curve"
duration_s = 30.0
seed = 7
[reference]
kind = "waypoints"
speed_mps = 0.25
start_time_s = 1.5
radius_m = -4.0
turn_angle_rad = 2.0
run_in_m = 0.3
waypoints = [[0.0, 0.0], [5, 0.0], [10.0, 3.0]]
[disturbance]
roughness = 0.5
load_torque_Nm = -120.0
load_time_s = 8.0
load_side = "left"
slip_change_time_s = 12.0
slip_change_scale = 1.5
[plant]
mass_scale = 1.2
bulk_modulus_scale = 0.8
leakage_scale = 2.0
viscous_damping_scale = 0.5
slip_scale = 1.1
[sensors]
speed_noise_std_radps = 0.03
heading_noise_std_rad = 0.002
[control]
path_following = false
"""

FULL_EXPECTED = Scenario(
    name="s-curve", duration_s=30.0, seed=7,
    reference=ReferenceSpec(kind="waypoints", speed_mps=0.25, start_time_s=1.5, radius_m=-4.0,
                            turn_angle_rad=2.0, run_in_m=0.3,
                            waypoints=((0.0, 0.0), (5.0, 0.0), (10.0, 3.0))),
    disturbance=DisturbanceSpec(roughness=0.5, load_torque_Nm=-120.0, load_time_s=8.0,
                                load_side="left", slip_change_time_s=12.0,
                                slip_change_scale=1.5),
    plant=PlantScales(mass_scale=1.2, bulk_modulus_scale=0.8, leakage_scale=2.0,
                      viscous_damping_scale=0.5, slip_scale=1.1),
    sensors=SensorSpec(speed_noise_std_radps=0.03, heading_noise_std_rad=0.002),
    control=ControlSpec(path_following=False),
)


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def dump_scenario(s: Scenario) -> str:
    """A minimal TOML writer for the round-trip test (None fields are left out)."""
    lines = [f"{f.name} = {_toml_value(getattr(s, f.name))}" for f in fields(s)
             if f.name not in TABLES]
    for table in TABLES:
        lines.append(f"[{table}]")
        sub = getattr(s, table)
        lines += [f"{f.name} = {_toml_value(getattr(sub, f.name))}" for f in fields(sub)
                  if getattr(sub, f.name) is not None]
    return "\n".join(lines) + "\n"


def _write(tmp_path: pathlib.Path, text: str, name: str = "x.toml") -> pathlib.Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _error(tmp_path: pathlib.Path, text: str) -> str:
    with pytest.raises(ScenarioError) as info:
        load_scenario(_write(tmp_path, text))
    msg = str(info.value)
    assert "\n" not in msg and "\r" not in msg
    assert msg.startswith(f"{tmp_path / 'x.toml'}: ")
    return msg


# --- built-ins -----------------------------------------------------------------------


def test_builtins_listed() -> None:
    assert builtin_scenarios() == ["curve", "step"]


def test_builtin_step() -> None:
    s = load_scenario("step")
    assert s == Scenario(
        name="step", duration_s=20.0, seed=1,
        reference=ReferenceSpec(kind="straight", speed_mps=0.2, start_time_s=0.5),
        disturbance=DisturbanceSpec(roughness=1.0, load_torque_Nm=300.0, load_time_s=10.0,
                                    load_side="left"),
        sensors=SensorSpec(speed_noise_std_radps=0.02, heading_noise_std_rad=0.001),
    )


def test_builtin_curve() -> None:
    s = load_scenario("curve")
    assert (s.name, s.duration_s, s.seed) == ("curve", 25.0, 2)
    r = s.reference
    assert (r.kind, r.speed_mps, r.start_time_s, r.run_in_m, r.radius_m, r.turn_angle_rad) == (
        "arc", 0.2, 0.5, 0.4, 12.0, 0.4)
    assert s.disturbance.roughness == 1.0
    assert s.sensors == SensorSpec(speed_noise_std_radps=0.02, heading_noise_std_rad=0.001)


def test_tables_match_scenario_fields() -> None:
    """The extension point stays consistent with the Scenario dataclass."""
    hints = typing.get_type_hints(Scenario)
    tables = {name: tp for name, tp in hints.items() if is_dataclass(tp)}
    assert tables == TABLES


# --- files and TOML ------------------------------------------------------------------


def test_full_file_parsed(tmp_path: pathlib.Path) -> None:
    s = load_scenario(_write(tmp_path, FULL))
    assert s == FULL_EXPECTED
    assert isinstance(s.reference.waypoints[1][0], float)  # int 5 converted


def test_round_trip_full(tmp_path: pathlib.Path) -> None:
    text = dump_scenario(FULL_EXPECTED)
    assert load_scenario(_write(tmp_path, text)) == FULL_EXPECTED
    assert load_scenario(str(_write(tmp_path, dump_scenario(load_scenario("curve")), "c.toml"))) \
        == load_scenario("curve")


def test_path_following_is_a_boolean(tmp_path: pathlib.Path) -> None:
    assert load_scenario(_write(tmp_path, "")).control.path_following is True
    msg = _error(tmp_path, "[control]\npath_following = 1\n")
    assert msg.endswith("control.path_following must be a boolean, got integer")


def test_empty_file_gives_defaults(tmp_path: pathlib.Path) -> None:
    assert load_scenario(_write(tmp_path, "")) == Scenario()


def test_file_not_found(tmp_path: pathlib.Path) -> None:
    with pytest.raises(ScenarioError, match=r"x\.toml: file not found$"):
        load_scenario(tmp_path / "x.toml")
    with pytest.raises(ScenarioError, match="not a built-in scenario: curve, step"):
        load_scenario("stepp")


def test_invalid_toml_one_line(tmp_path: pathlib.Path) -> None:
    msg = _error(tmp_path, "name = \n[reference\n")
    assert "invalid TOML: " in msg and "line 1" in msg


def test_not_utf8(tmp_path: pathlib.Path) -> None:
    p = tmp_path / "x.toml"
    p.write_bytes(b'name = "\xff"\n')
    with pytest.raises(ScenarioError, match="invalid TOML: not UTF-8"):
        load_scenario(p)


def test_parse_scenario_origin() -> None:
    with pytest.raises(ScenarioError, match=r"^inline: duration_s must be > 0, got -1\.0$"):
        parse_scenario({"duration_s": -1.0}, "inline")


# --- validation ----------------------------------------------------------------------

ERROR_CASES = [
    ("[reference]\nradus_m = 5.0", "unknown key 'reference.radus_m'"),
    ("nmae = 'a'", "unknown key 'nmae'"),
    ("[fautls]\nx = 1", "unknown table 'fautls'"),
    ("[reference.extra]\nx = 1", "unknown table 'reference.extra'"),
    ("reference = 3", "reference must be a table, got integer"),
    ("[name]\nx = 1", "name must be a string, got table"),
    ("duration_s = -1.0", "duration_s must be > 0, got -1.0"),
    ("duration_s = 0", "duration_s must be > 0, got 0.0"),
    ("duration_s = true", "duration_s must be a number, got boolean"),
    ("duration_s = '20'", "duration_s must be a number, got string"),
    ("duration_s = inf", "duration_s must be finite, got inf"),
    ("duration_s = nan", "duration_s must be finite, got nan"),
    ("seed = -3", "seed must be >= 0, got -3"),
    ("seed = 1.0", "seed must be an integer, got float"),
    ("seed = true", "seed must be an integer, got boolean"),
    ("name = ''", "name must be a non-empty string"),
    ("name = 3", "name must be a string, got integer"),
    ("[reference]\nkind = 'circle'", "reference.kind must be one of straight|arc|waypoints"),
    ("[reference]\nspeed_mps = 0.0", "reference.speed_mps must be in (0, 0.35], got 0.0"),
    ("[reference]\nspeed_mps = 0.36", "reference.speed_mps must be in (0, 0.35], got 0.36"),
    ("[reference]\nspeed_mps = -inf", "reference.speed_mps must be finite, got -inf"),
    ("[reference]\nstart_time_s = -0.1", "reference.start_time_s must be >= 0, got -0.1"),
    ("[reference]\nturn_angle_rad = 0.0", "reference.turn_angle_rad must be in (0, 6.28319]"),
    ("[reference]\nturn_angle_rad = 6.3", "reference.turn_angle_rad must be in (0, 6.28319]"),
    ("[reference]\nradius_m = 0.0", "reference.radius_m must satisfy |radius_m| >= 1"),
    ("[reference]\nradius_m = -0.5", "reference.radius_m must satisfy |radius_m| >= 1"),
    ("[reference]\nrun_in_m = -1", "reference.run_in_m must be >= 0, got -1.0"),
    ("[reference]\nkind = 'waypoints'", "reference.waypoints needs >= 2 points"),
    ("[reference]\nkind = 'waypoints'\nwaypoints = [[0, 0]]", "needs >= 2 points"),
    ("[reference]\nwaypoints = [[0, 0], [1, 2, 3]]",
     "reference.waypoints[1] must be an array of 2, got 3 items"),
    ("[reference]\nwaypoints = [[0, 0], [1, 'a']]",
     "reference.waypoints[1][1] must be a number, got string"),
    ("[reference]\nwaypoints = [[0, 0], [1, nan]]",
     "reference.waypoints[1][1] must be finite, got nan"),
    ("[reference]\nwaypoints = [[0, 0], 5]",
     "reference.waypoints[1] must be an array, got integer"),
    ("[reference]\nwaypoints = 5", "reference.waypoints must be an array, got integer"),
    ("[reference]\nwaypoints = [[0, 0], [1, 0], [1.0, 0.0]]",
     "reference.waypoints[2] repeats the previous point"),
    ("[reference]\nwaypoints = [[0, 0], [2, 0], [1, 0]]",
     "reference.waypoints[1] reverses the direction"),
    ("[disturbance]\nload_side = 'middle'", "disturbance.load_side must be one of left|right|both"),
    ("[disturbance]\nroughness = -0.1", "disturbance.roughness must be in [0, 5], got -0.1"),
    ("[disturbance]\nroughness = 5.5", "disturbance.roughness must be in [0, 5], got 5.5"),
    ("[disturbance]\nload_torque_Nm = nan", "disturbance.load_torque_Nm must be finite"),
    ("[disturbance]\nslip_change_time_s = -2", "disturbance.slip_change_time_s must be >= 0"),
    ("[disturbance]\nslip_change_scale = 0", "disturbance.slip_change_scale must be in (0, 10]"),
    ("[plant]\nmass_scale = 0.0", "plant.mass_scale must be in (0, 10], got 0.0"),
    ("[plant]\nleakage_scale = 10.5", "plant.leakage_scale must be in (0, 10], got 10.5"),
    ("[plant]\nslip_scale = false", "plant.slip_scale must be a number, got boolean"),
    ("[sensors]\nspeed_noise_std_radps = -0.01",
     "sensors.speed_noise_std_radps must be >= 0, got -0.01"),
    ("[sensors]\nheading_noise_std_rad = [1]", "sensors.heading_noise_std_rad must be a number"),
]


@pytest.mark.parametrize(("text", "problem"), ERROR_CASES)
def test_error_cases(tmp_path: pathlib.Path, text: str, problem: str) -> None:
    assert problem in _error(tmp_path, text)


def test_boundaries_accepted(tmp_path: pathlib.Path) -> None:
    s = load_scenario(_write(tmp_path, (
        "seed = 0\n[reference]\nspeed_mps = 0.35\nradius_m = -1\n"
        "turn_angle_rad = 6.283185307179586\n"
        "start_time_s = 0\n[disturbance]\nroughness = 5\n[plant]\nmass_scale = 10\n"
        "[sensors]\nspeed_noise_std_radps = 0\n")))
    assert s.reference.speed_mps == 0.35 and s.reference.radius_m == -1.0
    assert isinstance(s.reference.radius_m, float)
    assert s.reference.turn_angle_rad == 2 * math.pi
    assert s.plant.mass_scale == 10.0 and s.seed == 0


# --- property: unknown keys are always rejected, naming the key ------------------------

_KNOWN = {f.name for f in fields(Scenario)}
_KNOWN_SUB = {t: {f.name for f in fields(cls)} for t, cls in TABLES.items()}
_key = st.text(alphabet=string.ascii_lowercase + string.digits + "_", min_size=1, max_size=12)


@settings(max_examples=200, deadline=None)
@given(table=st.sampled_from([None, *TABLES]), key=_key,
       value=st.one_of(st.integers(), st.floats(allow_nan=False), st.text(max_size=5),
                       st.booleans()))
def test_unknown_keys_rejected(table: str | None, key: str, value: object) -> None:
    known = _KNOWN if table is None else _KNOWN_SUB[table]
    if key in known:
        return
    data: dict[str, object] = {key: value} if table is None else {table: {key: value}}
    dotted = key if table is None else f"{table}.{key}"
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, "prop.toml")
    assert str(info.value) == f"prop.toml: unknown key {dotted!r}"
