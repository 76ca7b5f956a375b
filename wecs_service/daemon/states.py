"""The service's state machine as one table: (state, event) → (next state, action).

:data:`TRANSITIONS` holds every pair of a :class:`~wecs_service.protocol.ServiceState` and an
:class:`Event`; :class:`~wecs_service.daemon.core.ServiceCore` looks each event up here and
does what the :class:`Action` says (the core holds no ``if state is ...`` chain of its own
for commands, faults and E-stops). ``docs/service.md`` ("Every transition in one table") is
generated from it by :func:`markdown_table`, and a test checks that the two agree.

Events are what the core observes: a command (``ServiceControl`` on the bus or an operator
command over telemetry), an EStop frame, a fault detector tripping, the sensors being fresh
(checked each cycle in INIT), autostart (checked each cycle until it has fired once) and
the service's own shutdown. Which faults exist and when each detector runs (watchdogs,
limits, E2E, late cycles, failed sends, tracking, plausibility, a non-finite controller
output) is in ``docs/faults.md``; here they are one event, :attr:`Event.FAULT`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final

from wecs_service.protocol import Fault, ServiceCommand, ServiceState


class Event(enum.Enum):
    """What can move the state machine (the value is its name in the docs)."""

    SENSORS_FRESH = "MotorSpeeds and Attitude fresh"
    AUTOSTART = "autostart"
    START = "`START`"
    STOP = "`STOP`"
    RESET = "`RESET`"
    SELECT_CONTROLLER = "`SELECT_CONTROLLER`"
    SELECT_SCENARIO = "scenario selected (operator)"
    FAULT = "fault detected"
    ESTOP = "`EStop` with `Active = 1`"
    SHUTDOWN = "service shutdown"


class Action(enum.Enum):
    """What the core does with an event (besides entering the next state)."""

    NONE = "nothing (accepted)"
    """Nothing to do; a command is counted as accepted."""
    REFUSE = "refused"
    """A command is refused: counted in ``command_stats``, logged, the reason returned."""
    ENTER = "enter"
    """Enter the next state (its entry and exit rules: see :data:`ENTRY`)."""
    LATCH = "latch fault bit"
    """Latch the event's fault bits, then enter the next state."""
    CLEAR = "clear faults if the cause is gone"
    """RESET: if the cause is gone (``ServiceCore`` checks it when the command arrives), clear
    every fault bit and EStop source, resynchronise the E2E counters, enter the next state;
    otherwise refused like :attr:`REFUSE` with the reason."""
    SELECT = "select"
    """Build and switch to the requested controller (or scenario)."""


@dataclass(frozen=True)
class Transition:
    """One entry of the table: where ``(state, event)`` leads and what is done."""

    target: ServiceState | None
    """The next state; None: the state stays."""
    action: Action
    note: str = ""
    """What the docs say about it; for :attr:`Action.REFUSE`, the reason given
    (``{state}`` is replaced by the current state's name)."""

    def reason(self, state: ServiceState) -> str:
        """The refusal reason in ``state`` ("" unless the action is REFUSE)."""
        return self.note.format(state=state.name) if self.action is Action.REFUSE else ""


S = ServiceState
E = Event
A = Action
ALL: Final = tuple(ServiceState)
SUPERVISED: Final = frozenset({S.READY, S.RUNNING})
"""The states in which the watchdogs and fault detectors run (elsewhere a detector only
counts: its event is :attr:`Action.NONE` there)."""

_STAY = Transition(None, A.NONE)
_NOOP = Transition(None, A.NONE, "a no-op")
_ESTOP = Transition(S.ESTOP, A.LATCH, "`ESTOP_<SOURCE>` bit latched; neutral from the very "
                    "next cycle")
_NOT_SUPERVISED = Transition(None, A.NONE, "detectors run in READY and RUNNING only")
_TRIP = Transition(S.FAULT, A.LATCH, "its fault bit latched; neutral in that same cycle")
_SELECT = Transition(None, A.SELECT, "the controller is built and used from then on (one that "
                     "cannot be built is refused)")
_SCENARIO = Transition(None, A.SELECT, "the next START walks its path as written")
_SHUTDOWN = Transition(S.INIT, A.ENTER, "a neutral command and a last status are sent")
_RESET = Transition(S.INIT, A.CLEAR, "if the cause is gone: every fault bit cleared, E2E "
                    "counters resynchronised (READY follows when the sensors are fresh); "
                    "otherwise refused, counted, logged")

TRANSITIONS: Final[dict[tuple[ServiceState, Event], Transition]] = {
    (S.INIT, E.SENSORS_FRESH): Transition(
        S.READY, A.ENTER, "LoadPressures not required here (its watchdog starts at READY)"),
    (S.READY, E.SENSORS_FRESH): _STAY,
    (S.RUNNING, E.SENSORS_FRESH): _STAY,
    (S.FAULT, E.SENSORS_FRESH): _STAY,
    (S.ESTOP, E.SENSORS_FRESH): _STAY,

    (S.INIT, E.AUTOSTART): _STAY,
    (S.READY, E.AUTOSTART): Transition(
        S.RUNNING, A.ENTER, "only the first time READY is reached: not after `STOP` or "
        "`RESET`"),
    (S.RUNNING, E.AUTOSTART): _STAY,
    (S.FAULT, E.AUTOSTART): _STAY,
    (S.ESTOP, E.AUTOSTART): _STAY,

    (S.INIT, E.START): Transition(None, A.REFUSE, "START refused in {state}"),
    (S.READY, E.START): Transition(
        S.RUNNING, A.ENTER, "reference time restarts at 0; the controller starts from reset"),
    (S.RUNNING, E.START): Transition(None, A.NONE, "a no-op"),
    (S.FAULT, E.START): Transition(None, A.REFUSE, "START refused in {state}"),
    (S.ESTOP, E.START): Transition(None, A.REFUSE, "START refused in {state}"),

    (S.INIT, E.STOP): Transition(None, A.REFUSE, "STOP ignored in {state}"),
    (S.READY, E.STOP): Transition(None, A.NONE, "a no-op"),
    (S.RUNNING, E.STOP): Transition(S.READY, A.ENTER, "spools to 0 at once; controller reset"),
    (S.FAULT, E.STOP): Transition(None, A.REFUSE, "STOP ignored in {state}"),
    (S.ESTOP, E.STOP): Transition(None, A.REFUSE, "STOP ignored in {state}"),

    (S.INIT, E.RESET): _NOOP,
    (S.READY, E.RESET): _NOOP,
    (S.RUNNING, E.RESET): _NOOP,
    (S.FAULT, E.RESET): _RESET,
    (S.ESTOP, E.RESET): _RESET,

    (S.INIT, E.SELECT_CONTROLLER): _SELECT,
    (S.READY, E.SELECT_CONTROLLER): _SELECT,
    (S.RUNNING, E.SELECT_CONTROLLER): Transition(
        None, A.REFUSE, "SELECT_CONTROLLER refused while RUNNING"),
    (S.FAULT, E.SELECT_CONTROLLER): _SELECT,
    (S.ESTOP, E.SELECT_CONTROLLER): _SELECT,

    (S.INIT, E.SELECT_SCENARIO): _SCENARIO,
    (S.READY, E.SELECT_SCENARIO): _SCENARIO,
    (S.RUNNING, E.SELECT_SCENARIO): Transition(
        None, A.REFUSE, "scenario change refused while RUNNING"),
    (S.FAULT, E.SELECT_SCENARIO): _SCENARIO,
    (S.ESTOP, E.SELECT_SCENARIO): _SCENARIO,

    (S.INIT, E.FAULT): _NOT_SUPERVISED,
    (S.READY, E.FAULT): _TRIP,
    (S.RUNNING, E.FAULT): _TRIP,
    (S.FAULT, E.FAULT): _NOT_SUPERVISED,
    (S.ESTOP, E.FAULT): _NOT_SUPERVISED,

    (S.INIT, E.ESTOP): _ESTOP,
    (S.READY, E.ESTOP): _ESTOP,
    (S.RUNNING, E.ESTOP): _ESTOP,
    (S.FAULT, E.ESTOP): _ESTOP,
    (S.ESTOP, E.ESTOP): Transition(None, A.LATCH, "another source's bit latched too"),

    (S.INIT, E.SHUTDOWN): _STAY,
    (S.READY, E.SHUTDOWN): _SHUTDOWN,
    (S.RUNNING, E.SHUTDOWN): _SHUTDOWN,
    (S.FAULT, E.SHUTDOWN): _SHUTDOWN,
    (S.ESTOP, E.SHUTDOWN): _SHUTDOWN,
}
"""Every (state, event) pair → :class:`Transition` (a test checks it is complete)."""

ENTRY: Final = (
    "Entering RUNNING starts a run: the reference time is `t − t_start`, the path is anchored "
    "(first START on a scenario: as written; later: at the machine's pose), the tracking and "
    "plausibility monitors restart, the controller starts from reset. Leaving RUNNING resets "
    "the controller; outside RUNNING the valve command is NEUTRAL with both spools 0, from "
    "the cycle the state is entered. Entering READY starts the LoadPressures watchdog."
)
"""The rules of entering and leaving a state, whatever the event (docs/service.md)."""

COMMAND_EVENTS: Final = {
    ServiceCommand.START: Event.START,
    ServiceCommand.STOP: Event.STOP,
    ServiceCommand.RESET: Event.RESET,
    ServiceCommand.SELECT_CONTROLLER: Event.SELECT_CONTROLLER,
}
"""``ServiceControl.Command`` → its event."""


def transition(state: ServiceState, event: Event) -> Transition:
    """The table's entry for ``event`` in ``state``."""
    return TRANSITIONS[(state, event)]


def fault_names(faults: Fault) -> str:
    """Names of the bits set in ``faults``, joined by ``|`` ("" for none)."""
    return "|".join(bit.name or "" for bit in Fault if bit in faults)


def markdown_table() -> str:
    """The transition table in Markdown, one row per event and outcome (the states with
    the same outcome joined), state-changing rows first; what ``docs/service.md`` holds."""
    rows: dict[tuple[Event, Transition], list[ServiceState]] = {}
    for (state, event), tr in TRANSITIONS.items():
        if tr.action is Action.NONE and tr.target is None and not tr.note:
            continue  # no-op without a note: left out of the docs
        rows.setdefault((event, tr), []).append(state)
    lines = ["| from | event | to | action | notes |", "|---|---|---|---|---|"]
    order = sorted(rows, key=lambda k: (k[1].target is None, list(Event).index(k[0])))
    for event, tr in order:
        states = rows[(event, tr)]
        src = "any" if len(states) == len(ALL) else ", ".join(s.name for s in states)
        dst = "(stays)" if tr.target is None else tr.target.name
        note = tr.note.replace("{state}", "<state>")
        lines.append(f"| {src} | {event.value} | {dst} | {tr.action.value} | {note} |")
    return "\n".join(lines) + "\n"



def states_where(event: Event) -> frozenset[ServiceState]:
    """The states in which ``event`` does something (changes the state or latches a bit);
    the core checks the per-cycle events only there."""
    return frozenset(state for state in ALL
                     if (tr := TRANSITIONS[(state, event)]).target is not None
                     or tr.action is not Action.NONE)
