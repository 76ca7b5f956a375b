"""The vehicle as its controller sees it: plant + sensors at their sample periods (pure).

Both the lockstep experiment and the CAN vehicle node drive this class: apply the valve
commands for one period, then read whatever sensor samples fell due in it.
"""

from __future__ import annotations

from typing import NamedTuple

from vehicle_sim.params import PlantParams
from vehicle_sim.plant import PHI, PL, PR, TL, TR, Plant, Pose, Truth
from vehicle_sim.sensors import AttitudeReading, SensorSuite
from wecs_service.reference import Reference
from wecs_service.scenario import Scenario

#: Sample periods of the sensor messages, s (they set the CAN cycle times too).
SPEED_PERIOD_S = 1e-3
ATTITUDE_PERIOD_S = 5e-3
PRESSURE_PERIOD_S = 10e-3


class SensorSample(NamedTuple):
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
        # the machine stands where its path begins, heading along it (a waypoint path
        # may start anywhere); the built-ins start at the origin, heading 0
        self.plant.place(*Reference.from_spec(scenario.reference).start_pose)
        self.sensors = SensorSuite(
            seed=scenario.seed + 7919,
            speed_noise=scenario.sensors.speed_noise_std_radps,
            heading_noise=scenario.sensors.heading_noise_std_rad,
            yaw_rate_bias=scenario.sensors.yaw_rate_bias_radps,
        )
        self._tick = 0
        self._theta = (0.0, 0.0)
        self._truth: Truth | None = None
        self._every = (0.0, 1, 1)  # (dt, attitude every n periods, pressures every n)

    @property
    def t(self) -> float:
        return self.plant.t

    def truth(self) -> Truth:
        """The true state now (computed at most once per step)."""
        if self._truth is None or self._truth.t != self.plant.t:
            self._truth = self.plant.truth()
        return self._truth

    def pose(self) -> Pose:
        """Where the chassis is and how it moves now (the light part of :meth:`truth`)."""
        return self.plant.pose()

    def step(self, u_left: float, u_right: float, dt: float = SPEED_PERIOD_S) -> SensorSample:
        """Hold the valve commands (V) for dt, then sample the sensors that are due.

        Only what a sample needs is computed: the encoder angles every period, the yaw
        rate and the floor's tilt only when the attitude sample is due.
        """
        plant = self.plant
        t_prev = plant.t
        plant.step(u_left, u_right, dt)
        self._tick += 1
        t = plant.t
        s = plant.state
        theta = (s[TL], s[TR])
        speeds = self.sensors.motor_speeds(t_prev, self._theta, t, theta)
        self._theta = theta
        if self._every[0] != dt:
            self._every = (dt, max(1, round(ATTITUDE_PERIOD_S / dt)),
                           max(1, round(PRESSURE_PERIOD_S / dt)))
        _, att_every, pres_every = self._every
        att = None
        if self._tick % att_every == 0:
            _, yaw_rate = plant.body_velocity()
            pitch, roll = plant.tilt()
            att = self.sensors.attitude(s[PHI], yaw_rate, pitch, roll)
        pres = None
        if self._tick % pres_every == 0:
            pres = self.sensors.pressures(s[PL], s[PR])
        return SensorSample(t, speeds, att, pres)
