"""Python names for the value tables (``VAL_``) and the fault bits of ``wecs.dbc``.

The DBC is the contract; these enums mirror it so that code reads
``frame.signals["Mode"] == ValveMode.ACTIVE`` instead of a bare number. The tests check that
every enum here matches its ``VAL_`` table exactly, and :class:`Fault` the one-bit fault signals
of ``ServiceStatus`` (:data:`FAULT_SIGNALS`: bit, signal name, value table ``0 "OK" 1 NAME``).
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
    """Bits of the ``ServiceStatus`` Faults word (1 = active): bit k is the frame's bit 8 + k,
    the one-bit DBC signal :data:`FAULT_SIGNALS` ``[fault]``."""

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


def _signal_name(fault_name: str) -> str:
    return "".join(w if w == "E2E" else w.capitalize() for w in fault_name.split("_"))


FAULT_SIGNALS: dict[Fault, str] = {
    fault: _signal_name(fault.name or "") for fault in Fault if fault is not Fault.NONE}
"""The one-bit ``ServiceStatus`` signal of each fault bit (``SPEED_TIMEOUT`` →
``SpeedTimeout``, ``E2E_ERROR`` → ``E2EError``); its DBC value table is ``0 "OK"``,
``1 "<fault name>"``, so CAN tools show the fault by name."""


def fault_signals(faults: int) -> dict[str, int]:
    """The one-bit signal values (0/1) of the Faults word ``faults``, for encoding."""
    return {name: 1 if faults & fault else 0 for fault, name in FAULT_SIGNALS.items()}


def faults_of(signals: dict[str, int | float]) -> Fault:
    """The Faults word of a decoded ``ServiceStatus`` (its one-bit signals)."""
    word = Fault.NONE
    for fault, name in FAULT_SIGNALS.items():
        if signals[name]:
            word |= fault
    return word
