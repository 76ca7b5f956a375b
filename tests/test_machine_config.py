"""The machine's parameters in the configuration: ``[machine]`` in ``--config FILE.toml``,
``WECS_MACHINE_<KEY>``, ``--machine KEY=VALUE``; they reach the controller's nominal model and
the monitors of the service, and the simulator's nominal plant (scaled by ``[plant]`` for
the true plant only)."""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest

from vehicle_sim.node_cli import build_parser as sim_parser
from vehicle_sim.node_cli import sim_config
from vehicle_sim.params import PlantParams
from vehicle_sim.vehicle import Vehicle
from wecs_service.control.nominal import NominalModel
from wecs_service.daemon import ServiceCore, load_config
from wecs_service.daemon import cli as service_cli
from wecs_service.daemon.monitors import expected_speed
from wecs_service.machine import MachineParams
from wecs_service.scenario import PlantScales, Scenario, load_scenario

TWELVE_T = """
controller = "smc"
[machine]
mass = 12000
sprocket_radius = 0.3
reduction_ratio = 6
rated_flow = 0.0012
motor_displacement = 2.0e-4
"""


def _file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "service.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_defaults_are_todays_machine() -> None:
    assert load_config(env={}, check_scenario=False).machine == MachineParams()


def test_a_12_t_machine_reaches_the_nominal_model_and_the_monitors(tmp_path: Path) -> None:
    config = load_config(env={}, config_file=_file(tmp_path, TWELVE_T))
    m = config.machine
    assert (m.mass, m.sprocket_radius, m.reduction_ratio) == (12000.0, 0.3, 6.0)
    assert m.yaw_inertia == MachineParams().yaw_inertia  # the rest: today's values
    core = ServiceCore(config)
    # the reduced model of docs/model.md, by hand: J = J_m + (M/2)(r/n_m)²/η,
    # a = (D_m²/K_ce + B_m)/J, g = D_m·Q_rated/(K_ce·J·U_fs), K_ce = K_c + C_m (eq. 11)
    k = 0.3 / 6.0
    inertia = 1.28 + 0.5 * 12000.0 * k * k / 0.9
    k_ce = 4.6e-11 + 1e-11
    assert core.nominal.a == pytest.approx(((2.0e-4) ** 2 / k_ce + 0.353) / inertia, rel=1e-12)
    assert core.nominal.g == pytest.approx(2.0e-4 * 0.0012 / (k_ce * inertia * 10.0), rel=1e-12)
    assert core.nominal.track_per_motor == pytest.approx(k)
    assert core.nominal != NominalModel.from_params(MachineParams())
    assert core.controller.nominal is core.nominal
    # the monitors: dead reckoning with r/n_m, plausibility with the valve's rated flow
    assert core.tracking.k == pytest.approx(k)
    assert expected_speed(core.plausibility.params, 1.0, 0.0) == pytest.approx(0.0012 / 2.0e-4)


def test_precedence_flag_over_environment_over_file(tmp_path: Path) -> None:
    path = _file(tmp_path, "[machine]\nmass = 12000\ntrack_gauge = 1.7\n")
    env = {"WECS_MACHINE_MASS": "13000"}
    config = load_config(env=env, config_file=path, check_scenario=False)
    assert (config.machine.mass, config.machine.track_gauge) == (13000.0, 1.7)
    config = load_config({"machine": {"mass": 14000.0}}, env=env, config_file=path,
                         check_scenario=False)
    assert (config.machine.mass, config.machine.track_gauge) == (14000.0, 1.7)
    argv = ["--machine", "mass=15500", "--machine", "supply_pressure=2.1e7"]
    values = service_cli._cli_values(service_cli.build_parser().parse_args(argv))
    config = load_config(values, env=env, config_file=path, check_scenario=False)
    assert (config.machine.mass, config.machine.supply_pressure) == (15500.0, 2.1e7)


def test_zero_torsional_stiffness_is_allowed() -> None:
    assert MachineParams().torsional_stiffness == 0.0
    config = load_config({"machine": {"torsional_stiffness": 0.0}}, env={},
                         check_scenario=False)
    assert config.machine.torsional_stiffness == 0.0


@pytest.mark.parametrize(
    ("text", "env", "argv", "needle"),
    [
        ("[machine]\nmasss = 12000\n", {}, [], "service.toml: unknown key 'machine.masss'"),
        ("[machine]\nmass = 'heavy'\n", {}, [],
         "service.toml: machine.mass: must be a number, got string"),
        ("[machine]\nmass = true\n", {}, [], "machine.mass: must be a number, got boolean"),
        ("[machine]\nmass = -12000\n", {}, [], "service.toml: machine.mass: must be > 0"),
        ("[machine]\nsprocket_radius = 0\n", {}, [], "machine.sprocket_radius: must be > 0"),
        ("[machine]\ntorsional_stiffness = -1\n", {}, [],
         "machine.torsional_stiffness: must be >= 0"),
        ("[machine]\nreducer_efficiency = 1.5\n", {}, [], "must be <= 1"),
        ("[machine]\nmass = inf\n", {}, [], "machine.mass: must be finite"),
        ("machine = 3\n", {}, [], "machine must be a table, got integer"),
        ("", {"WECS_MACHINE_MASS": "heavy"}, [], "WECS_MACHINE_MASS: must be a number"),
        ("", {"WECS_MACHINE_MASS": "-1"}, [], "WECS_MACHINE_MASS: must be > 0"),
        ("", {"WECS_MACHINE_WHEELS": "4"}, [], "unknown machine parameter 'wheels'"),
        ("", {}, ["--machine", "mass"], "--machine: expected KEY=VALUE"),
        ("", {}, ["--machine", "mass=x"], "--machine: mass: must be a number"),
        ("", {}, ["--machine", "wheels=4"], "unknown machine parameter 'wheels'"),
        ("", {}, ["--machine", "mass=0"], "--machine mass: must be > 0"),
    ],
)
def test_bad_machine_values_one_line_exit_2(
    text: str, env: dict[str, str], argv: list[str], needle: str, tmp_path: Path,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    opened: list[Any] = []
    monkeypatch.setattr(service_cli.can, "Bus", lambda **kw: opened.append(kw))
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    path = _file(tmp_path, text)
    assert service_cli.main(["--config", str(path), "--no-telemetry", *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("wecs-service: error: "), err
    assert needle in err, err
    assert opened == []


def test_simulator_takes_the_same_machine_and_scales_only_the_true_plant(
        tmp_path: Path) -> None:
    path = _file(tmp_path, TWELVE_T)
    args = sim_parser().parse_args(["--config", str(path), "--machine", "yaw_inertia=4e4"])
    config = sim_config(args, env={})
    assert config.machine.mass == 12000.0 and config.machine.yaw_inertia == 4e4
    nominal = PlantParams.from_machine(config.machine)
    assert {f.name: getattr(nominal, f.name) for f in fields(MachineParams)} == {
        f.name: getattr(config.machine, f.name) for f in fields(MachineParams)}
    base = load_scenario("step")
    scenario = Scenario(**{**{f.name: getattr(base, f.name) for f in fields(Scenario)},
                           "plant": PlantScales(mass_scale=1.25)})
    vehicle = Vehicle(scenario, nominal)
    assert vehicle.params.mass == pytest.approx(15000.0)  # 12 t × 1.25: the true plant
    assert vehicle.params.yaw_inertia == pytest.approx(5e4)
    # ... while the controller of the same configuration keeps the nominal 12 t
    core = ServiceCore(config, scenario=scenario)
    assert core.nominal == NominalModel.from_params(config.machine)
    assert math.isclose(core.nominal.track_per_motor, 0.05)


def test_docs_list_every_machine_parameter_with_its_default() -> None:
    text = (Path(__file__).resolve().parent.parent / "docs" / "service.md").read_text("utf-8")
    block = text.split("<!-- machine:", 1)[1].split("<!-- /machine -->", 1)[0]
    rows = {}
    for line in block.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0].startswith("`"):
            rows[cells[0].strip("`")] = float(cells[2])
    defaults = MachineParams()
    assert set(rows) == {f.name for f in fields(MachineParams)}
    for name, value in rows.items():
        assert value == pytest.approx(getattr(defaults, name), rel=1e-4), name
