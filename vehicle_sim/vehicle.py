"""The vehicle as its controller sees it: plant + sensors at their sample periods (pure).

Both the lockstep experiment and the CAN vehicle node drive this class: apply the valve
commands for one period, then read whatever sensor samples fell due in it.
"""

from __future__ import annotations

from dataclasses import dataclass

from vehicle_sim.params import PlantParams
from vehicle_sim.plant import Plant, Truth
from vehicle_sim.sensors import AttitudeReading, SensorSuite
from wecs_service.scenario import Scenario

#: Sample periods of the sensor messages, s (they set the CAN cycle times too).
SPEED_PERIOD_S = 1e-3
ATTITUDE_PERIOD_S = 5e-3
PRESSURE_PERIOD_S = 10e-3


@dataclass(frozen=True)
class SensorSample:
    """The samples that fell due in the last period (None: not due)."""

    t: float
    motor_speeds: tuple[float, float] | None
    attitude: AttitudeReading | None
    pressures_mpa: tuple[float, float] | None


class Vehicle:
    """Plant and sensors of one simulated robot, stepped at a fixed period."""

    def __init__(self, scenario: Scenario, params: PlantParams | None = None) -> None:
        nominal = params if params is not None else PlantParams()
        self.params = nominal.scaled(scenario.plant)
        self.plant = Plant(self.params, scenario.disturbance, seed=scenario.seed)
        self.sensors = SensorSuite(
            seed=scenario.seed + 7919,
            speed_noise=scenario.sensors.speed_noise_std_radps,
            heading_noise=scenario.sensors.heading_noise_std_rad,
        )
        self._tick = 0
        self._theta = (0.0, 0.0)
        self._truth: Truth | None = None

    @property
    def t(self) -> float:
        return self.plant.t

    def truth(self) -> Truth:
        """The true state now (computed once per step)."""
        if self._truth is None or self._truth.t != self.plant.t:
            self._truth = self.plant.truth()
        return self._truth

    def step(self, u_left: float, u_right: float, dt: float = SPEED_PERIOD_S) -> SensorSample:
        """Hold the valve commands (V) for dt, then sample the sensors that are due."""
        t_prev = self.plant.t
        self.plant.step(u_left, u_right, dt)
        self._tick += 1
        tr = self.truth()
        theta = (tr.theta_left, tr.theta_right)
        speeds = self.sensors.motor_speeds(t_prev, self._theta, tr.t, theta)
        self._theta = theta
        ticks_per = round(ATTITUDE_PERIOD_S / dt)
        att = None
        if self._tick % max(1, ticks_per) == 0:
            att = self.sensors.attitude(tr.heading_rad, tr.yaw_rate_radps, tr.pitch_rad,
                                        tr.roll_rad)
        pres = None
        if self._tick % max(1, round(PRESSURE_PERIOD_S / dt)) == 0:
            pres = self.sensors.pressures(tr.pressure_left_pa, tr.pressure_right_pa)
        return SensorSample(t=tr.t, motor_speeds=speeds, attitude=att, pressures_mpa=pres)
