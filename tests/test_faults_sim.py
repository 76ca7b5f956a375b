"""Fault detection against the simulated vehicle: ServiceCore ↔ VehicleNode in lockstep.

The real core and the real vehicle node (plant, sensors, fault injection of
``vehicle_sim/faults.py``) exchange encoded frames every 1 ms of simulated time, as in
``wecs_experiments/can_runner.py`` (without the virtual bus). Checked:

- the built-in scenarios (shortened as in tests/test_builtin_scenarios.py) with all four
  controllers and the service's own defaults trip no detector;
- a stuck valve (closed, reversed, fully open), a frozen speed sensor, a dead sensor
  message and a corrupted stream are detected within the time docs/faults.md states, with
  state FAULT, the ValveCommand NEUTRAL and a fault event.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest

from vehicle_sim.node import VehicleNode
from wecs_service.control.walking import CONTROLLERS
from wecs_service.daemon import ServiceConfig, ServiceCore
from wecs_service.protocol import DecodedFrame, Fault, ServiceState, ValveMode, default_codec
from wecs_service.scenario import FaultSpec, Scenario, load_scenario
from wecs_service.telemetry.schema import ServiceEvent

CODEC = default_codec()
DT = 1e-3


class Closed:
    """Core + node in lockstep; ``run`` stops at the first FAULT (or the end)."""

    def __init__(self, scenario: Scenario, controller: str = "smc-so", **config: Any) -> None:
        self.core = ServiceCore(ServiceConfig(controller=controller, autostart=True, **config),
                                scenario=scenario)
        self.node = VehicleNode(scenario, period_s=DT)
        self.events: list[ServiceEvent] = []
        self.core.on_event = self.events.append
        self.last_valve: dict[str, float] = {}
        self.worst_cross_track_m = 0.0
        self._out = self.node.power_on(0.0)
        self.k = 0

    def run(self, duration_s: float, stop_on_fault: bool = True) -> float | None:
        """Run up to ``duration_s``; return the time of the FAULT cycle, or None."""
        for _ in range(round(duration_s / DT)):
            t = self.k * DT
            for msg in self._out:
                self.core.on_message(msg, t)
            for msg in self.core.cycle(t):
                decoded = CODEC.decode_message(msg)
                if isinstance(decoded, DecodedFrame) and decoded.name == "ValveCommand":
                    self.last_valve = decoded.signals
                self.node.on_message(msg, t)
            self.worst_cross_track_m = max(self.worst_cross_track_m,
                                           abs(self.core.tracking.last.cross_track_m))
            self._out = self.node.step(t)
            self.k += 1
            if stop_on_fault and self.core.state is ServiceState.FAULT:
                return t
        return None


def assert_reaction(loop: Closed, bit: Fault) -> None:
    assert loop.core.state is ServiceState.FAULT
    assert bit in loop.core.faults
    assert loop.last_valve == {"Mode": ValveMode.NEUTRAL, "LeftSpool": 0.0, "RightSpool": 0.0}
    assert any(e.kind == "fault" and bit.name in e.new.split("|") for e in loop.events)


#: as tests/test_builtin_scenarios.py: the step run still sees its step load at 10 s
DURATIONS = {"step": 12.0, "curve": 10.0}


@pytest.mark.parametrize("controller", CONTROLLERS)
@pytest.mark.parametrize("scenario_name", sorted(DURATIONS))
def test_builtin_scenarios_trip_no_detector(scenario_name: str, controller: str) -> None:
    """Measured with the defaults (docs/faults.md): the no-response condition lasts at
    most 45 ms (limit 0.3 s), a reading never stays frozen for 2 ms under command (limit
    0.25 s), the dead-reckoned cross-track error stays below 0.04 m (limit 1 m)."""
    loop = Closed(load_scenario(scenario_name), controller)
    assert loop.run(DURATIONS[scenario_name]) is None, loop.events
    assert loop.core.state is ServiceState.RUNNING and loop.core.faults == Fault.NONE
    assert loop.worst_cross_track_m < 0.1


def _stick(side: str, position: float, at_s: float = 2.0) -> Scenario:
    base = load_scenario("step")
    return replace(base, faults=FaultSpec(stick_side=side, stick_time_s=at_s,  # type: ignore[arg-type]
                                          stick_position=position))


@pytest.mark.parametrize(("side", "position", "within_s"), [
    ("left", 0.0, 0.5),    # stuck closed: ~0.34 s measured
    ("left", -0.3, 0.5),   # stuck reversed: ~0.33 s
    ("right", 1.0, 1.2),   # stuck fully open: the controller first has to reverse, ~0.92 s
])
def test_stuck_valve_is_a_plausibility_fault(side: str, position: float,
                                             within_s: float) -> None:
    loop = Closed(_stick(side, position))
    t = loop.run(4.0)
    assert t is not None, "stuck valve not detected"
    assert 2.0 + loop.core.config.plausibility_time_s < t <= 2.0 + within_s
    assert_reaction(loop, Fault.SENSOR_PLAUSIBILITY)
    assert loop.core.faults == Fault.SENSOR_PLAUSIBILITY
    assert side in loop.core.plausibility.reason


def test_frozen_speed_sensor_is_a_plausibility_fault() -> None:
    """The sim repeats the MotorSpeeds values of t = 2 s (counter and CRC valid)."""
    sc = replace(load_scenario("step"),
                 faults=FaultSpec(freeze_message="MotorSpeeds", freeze_time_s=2.0))
    loop = Closed(sc)
    t = loop.run(3.0)
    assert t is not None
    assert 2.25 < t <= 2.27  # frozen_time_s = 0.25 s after the last changing reading
    assert_reaction(loop, Fault.SENSOR_PLAUSIBILITY)
    assert "frozen" in loop.core.plausibility.reason


@pytest.mark.parametrize(("message", "timeout_s", "period_s", "bit"), [
    ("MotorSpeeds", 0.020, 0.001, Fault.SPEED_TIMEOUT),
    ("Attitude", 0.050, 0.005, Fault.ATTITUDE_TIMEOUT),
    ("LoadPressures", 0.100, 0.010, Fault.PRESSURE_TIMEOUT),
])
def test_sensor_message_stops(message: str, timeout_s: float, period_s: float,
                              bit: Fault) -> None:
    sc = replace(load_scenario("step"),
                 faults=FaultSpec(stop_message=message, stop_time_s=2.0))  # type: ignore[arg-type]
    loop = Closed(sc)
    t = loop.run(3.0)
    assert t is not None
    # the last frame left at most one period before 2.0 s; FAULT when its age > timeout
    assert 2.0 + timeout_s - period_s < t <= 2.0 + timeout_s + 2e-3
    assert_reaction(loop, bit)
    assert loop.core.faults == bit


@pytest.mark.parametrize(("every", "tripped"), [(1, True), (10, True), (20, False)])
def test_crc_corruption_rate(every: int, tripped: bool) -> None:
    """Every ``every``-th MotorSpeeds frame from 2 s with a wrong CRC: all (1) or 1 in 10
    (10 per 100 ms) is E2E_ERROR before the watchdog; 1 in 20 (5 per 100 ms, the
    threshold) is dropped and counted only."""
    sc = replace(load_scenario("step"), faults=FaultSpec(crc_message="MotorSpeeds",
                                                         crc_time_s=2.0, crc_every=every))
    loop = Closed(sc)
    t = loop.run(2.5)
    if tripped:
        assert t is not None
        assert t <= 2.0 + 6 * every * 1e-3 + 1e-3  # the 6th bad frame
        assert_reaction(loop, Fault.E2E_ERROR)
        assert loop.core.faults == Fault.E2E_ERROR
    else:
        assert t is None and loop.core.state is ServiceState.RUNNING
        assert loop.core.stats["MotorSpeeds"].rejected_total >= 25


def test_restart_mid_path_carries_on_from_where_the_machine_stands() -> None:
    """STOP mid-arc, START again: the first run walks the path as written (from the
    origin); the restart walks it anchored at the dead-reckoned position and the measured
    heading, so the machine carries on from where it stands — no tracking fault, and it
    follows the anchored path as closely as the first run followed the original."""
    scenario = replace(load_scenario("curve"), faults=FaultSpec())
    loop = Closed(scenario)
    assert loop.run(9.0) is None and loop.core.state is ServiceState.RUNNING
    assert loop.core.run_reference.start_pose == (0.0, 0.0, 0.0)
    assert loop.core.operator_command("stop", None, loop.k * DT) == ""
    assert loop.run(2.0) is None and loop.core.state is ServiceState.READY
    before = loop.node.pose()
    assert before.heading_rad > 0.1  # well into the arc, standing
    t_start = loop.k * DT
    assert loop.core.operator_command("start", None, t_start) == ""
    assert loop.run(0.002) is None and loop.core.state is ServiceState.RUNNING
    x0, y0, h0 = loop.core.run_reference.start_pose
    # dead reckoning over 11 s of walking: within a few cm of the truth; heading measured
    assert abs(x0 - before.x_m) < 0.05 and abs(y0 - before.y_m) < 0.05
    assert abs(h0 - before.heading_rad) < 0.005
    loop.worst_cross_track_m = 0.0
    assert loop.run(6.0) is None and loop.core.state is ServiceState.RUNNING
    assert loop.worst_cross_track_m < 0.05
    now = loop.node.pose()
    ref = loop.core.run_reference.sample(loop.k * DT - t_start)
    assert abs(now.x_m - ref.x_m) < 0.05 and abs(now.y_m - ref.y_m) < 0.05
    assert now.x_m - before.x_m > 0.8  # it walked on (0.2 m/s for 5.5 s)
    # selecting a scenario again means the machine stands at the path's start
    assert loop.core.operator_command("stop", None, loop.k * DT) == ""
    assert loop.core.operator_command("scenario", "curve", loop.k * DT) == ""
    assert loop.core.operator_command("start", None, loop.k * DT) == ""
    assert loop.run(0.002) is None
    assert loop.core.run_reference.start_pose == (0.0, 0.0, 0.0)
