"""Python names for the value tables (``VAL_``) and the fault bits of ``wecs.dbc``.

The DBC is the contract; these enums mirror it so that code reads
``frame.signals["Mode"] == ValveMode.ACTIVE`` instead of a bare number. The tests check that
every enum here matches its ``VAL_`` table (and :class:`Fault` the ``Faults`` comment) exactly.
Decoded enum signals are plain ``int``: an ``IntEnum`` compares equal to them.
"""

from __future__ import annotations

import enum


class EStopSource(enum.IntEnum):
    """``EStop.Source``: who raised the emergency stop."""

    HOST = 0
    SERVICE = 1
    VEHICLE = 2
    OPERATOR = 3


class ValveMode(enum.IntEnum):
    """``ValveCommand.Mode``: NEUTRAL centres both spools, ACTIVE follows the commands."""

    NEUTRAL = 0
    ACTIVE = 1


class ServiceState(enum.IntEnum):
    """``ServiceStatus.State``: the service state machine."""

    INIT = 0
    READY = 1
    RUNNING = 2
    FAULT = 3
    ESTOP = 4


class ControllerId(enum.IntEnum):
    """``ServiceStatus.Controller`` / ``ServiceControl.Controller``: the walking controller."""

    PID = 0
    PID_TUNED = 1
    SMC = 2
    SMC_SO = 3


class ServiceCommand(enum.IntEnum):
    """``ServiceControl.Command``: what the host asks of the service."""

    START = 1
    STOP = 2
    RESET = 3
    SELECT_CONTROLLER = 4


class Fault(enum.IntFlag):
    """Bits of ``ServiceStatus.Faults`` (1 = active); documented in the DBC comment."""

    NONE = 0
    SPEED_TIMEOUT = 1 << 0
    """No valid MotorSpeeds within the watchdog time."""
    ATTITUDE_TIMEOUT = 1 << 1
    """No valid Attitude within the watchdog time."""
    PRESSURE_TIMEOUT = 1 << 2
    """No valid LoadPressures within the watchdog time."""
    E2E_ERROR = 1 << 3
    """CRC / counter error rate above its threshold."""
    SPEED_LIMIT = 1 << 4
    """Motor speed above its limit."""
    PRESSURE_LIMIT = 1 << 5
    """Load pressure above its limit."""
    TILT_LIMIT = 1 << 6
    """Pitch or roll above its limit."""
    TRACKING_LIMIT = 1 << 7
    """Path or heading error above its limit."""
    CONTROL_NONFINITE = 1 << 8
    """The controller produced a non-finite output."""
    CYCLE_OVERRUN = 1 << 9
    """The control cycle missed its deadline."""
    ESTOP_HOST = 1 << 10
    """Emergency stop active from the host."""
    ESTOP_SERVICE = 1 << 11
    """Emergency stop active from the service itself."""
    ESTOP_VEHICLE = 1 << 12
    """Emergency stop active from the vehicle."""
    ESTOP_OPERATOR = 1 << 13
    """Emergency stop active from an operator input (mushroom button, remote)."""
    BUS_ERROR = 1 << 14
    """CAN controller error passive / bus-off, or a send failed."""
    SENSOR_PLAUSIBILITY = 1 << 15
    """A motor speed reading frozen, or disagreeing with the flow the spool command implies
    (stuck valve, dead or swapped sensor)."""


ESTOP_FAULT: dict[EStopSource, Fault] = {
    EStopSource.HOST: Fault.ESTOP_HOST,
    EStopSource.SERVICE: Fault.ESTOP_SERVICE,
    EStopSource.VEHICLE: Fault.ESTOP_VEHICLE,
    EStopSource.OPERATOR: Fault.ESTOP_OPERATOR,
}
"""The fault bit that reports an emergency stop from each source."""
