"""Fuzz the file loaders: a malformed scenario or service config is one line and exit 2.

Random files — arbitrary bytes, broken TOML, valid TOML with random keys, values of the
wrong type or out of range, in every table — go through the real command-line entry
points (``wecs-experiment``, ``wecs-service``). Each must end with exit status 2 and a
single ``PROG: error: …`` line on stderr, never a traceback, and write nothing; a file
the loader accepts must be one that really is valid (then the parser ran without error).
"""

from __future__ import annotations

import pathlib
import tempfile

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from wecs_experiments import cli as experiment_cli
from wecs_service.daemon import cli as service_cli
from wecs_service.scenario import ScenarioError, load_scenario

TABLES = ["", "reference", "disturbance", "plant", "sensors", "faults"]
KEYS = [
    "name", "duration_s", "seed", "kind", "speed_mps", "start_time_s", "radius_m",
    "turn_angle_rad", "run_in_m", "waypoints", "roughness", "load_torque_Nm", "load_time_s",
    "load_side", "mass_scale", "bulk_modulus_scale", "leakage_scale", "slip_scale",
    "speed_noise_std_radps", "heading_noise_std_rad", "bogus", "Duration_s",
]
SERVICE_KEYS = ["interface", "channel", "bitrate", "controller", "scenario", "autostart",
                "speed_timeout_s", "attitude_timeout_s", "robot_id", "bogus",
                "machine", "mass", "sprocket_radius", "torsional_stiffness"]
SERVICE_TABLES = ["", "machine"]

toml_values = st.one_of(
    st.integers(min_value=-10**12, max_value=10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda f: {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(f), repr(f))),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text(alphabet="abcxyz-_ .\\\"'", max_size=12).map(lambda s: '"' + s.replace('"', "") + '"'),
    st.just("[[0.0, 0.0], [0.0, 0.0]]"), st.just("[1, 2, 3]"), st.just("{a = 1}"),
    st.just(""), st.just("= ="),
)


@st.composite
def toml_files(draw: st.DrawFn, keys: list[str], tables: list[str]) -> bytes:
    lines = []
    for _ in range(draw(st.integers(1, 8))):
        table = draw(st.sampled_from(tables))
        if table:
            lines.append(f"[{table}]")
        lines.append(f"{draw(st.sampled_from(keys))} = {draw(toml_values)}")
    return "\n".join(lines).encode()


junk = st.one_of(st.binary(max_size=200), toml_files(KEYS, TABLES))


def _one_line_error(err: str, prog: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}: error: "), err
    assert "Traceback" not in err


def _scenario_is_valid(path: pathlib.Path) -> bool:
    try:
        load_scenario(path)
    except ScenarioError:
        return False
    return True


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=junk)
def test_scenario_files_never_traceback(data: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "fuzz.toml"
        path.write_bytes(data)
        if _scenario_is_valid(path):
            return  # a valid scenario is not this test's business (it would run)
        out = pathlib.Path(tmp) / "out"
        code = experiment_cli.main(["--scenario", str(path), "--out", str(out), "--quiet"])
        _, err = capsys.readouterr()
        assert code == 2
        _one_line_error(err, "wecs-experiment")
        assert not out.exists()


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.one_of(st.binary(max_size=200), toml_files(SERVICE_KEYS, SERVICE_TABLES)))
def test_service_config_files_never_traceback(data: bytes,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "service.toml"
        path.write_bytes(data)
        code = service_cli.main(["--config", str(path), "--interface", "virtual",
                                 "--channel", "fuzz", "--duration", "0.01"])
        _, err = capsys.readouterr()
        if code == 2:
            _one_line_error(err, "wecs-service")
        else:
            # accepted: then the file really was valid and the service ran and stopped
            assert code == 0, err
