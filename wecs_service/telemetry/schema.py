"""Telemetry schema, version 1: key expressions, payload layouts and a validator.

Pure (no zenoh, no I/O): the service's core imports :class:`CycleSample` and
:class:`ServiceEvent` from here, the publishers build payloads with these names, the
dashboard and the tests check payloads with :func:`validate`. ``docs/telemetry.md`` is the
prose version of this module.

Every payload is one JSON object (UTF-8, zenoh encoding ``application/json``) carrying its
``"schema"`` name (``wecs.<kind>/<version>``) and the ``"robot_id"``. Non-finite numbers
are sent as ``null`` (strict JSON has no NaN): e.g. the reference columns before the first
START. Consumers must ignore fields they do not know (fields may be *added* within a
version; renaming or removing one makes a new version).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from typing import Any, Final, NamedTuple

SCHEMA_VERSION: Final = 1
KEY_PREFIX: Final = "wecs"
STATE_SCHEMA: Final = "wecs.telemetry.state/1"
STATUS_SCHEMA: Final = "wecs.status/1"
EVENT_SCHEMA: Final = "wecs.event/1"
TRUTH_SCHEMA: Final = "wecs.sim.truth/1"
ENCODING: Final = "application/json"
"""Zenoh encoding set on every put and reply."""

STATES: Final = ("INIT", "READY", "RUNNING", "FAULT", "ESTOP")
EVENT_KINDS: Final = ("state", "fault", "command")
COMMANDS: Final = ("start", "stop", "reset", "estop", "controller", "scenario")
"""Operator commands (queryables ``wecs/<robot_id>/cmd/<command>``)."""
VALUE_COMMANDS: Final = ("controller", "scenario")
"""Commands whose query carries a ``"value"`` (controller or scenario name)."""

_ROBOT_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


class CycleSample(NamedTuple):
    """One 1 kHz control-cycle sample: the columns of ``telemetry/state`` (SI units).

    t: service run time, s. omega_*: measured motor speeds, rad/s. omega_ref_*: motor
    speed references, rad/s. heading: measured heading, rad; heading_ref: reference, rad.
    u_*: valve spool commands, fraction of stroke −1..1. s_*: sliding variables (rad/s for
    the speed loops, rad for the heading loop). f_hat_*: observer estimates F̂ (rad/s²
    speed loops; heading loop in its own units). neurons_*: observer neuron counts.
    x_ref, y_ref: reference position, m; speed_ref: reference walking speed, m/s.
    speed_scale: the supervisor's walking-speed scale λ (1: not limited, below 0.999:
    "speed limited (valve)", docs/guidance.md). NaN where not defined (no sensor frame
    yet, no reference before the first START).
    """

    t: float
    omega_left: float
    omega_right: float
    omega_ref_left: float
    omega_ref_right: float
    heading: float
    heading_ref: float
    u_left: float
    u_right: float
    s_left: float
    s_right: float
    s_heading: float
    f_hat_left: float
    f_hat_right: float
    f_hat_heading: float
    neurons_left: int
    neurons_right: int
    neurons_heading: int
    x_ref: float
    y_ref: float
    speed_ref: float
    speed_scale: float


STATE_COLUMNS: Final[tuple[str, ...]] = CycleSample._fields
"""Column names of ``telemetry/state`` ``samples``, in this order."""


class TruthSample(NamedTuple):
    """One simulator truth sample: the columns of ``sim/truth`` (SI units).

    t: simulator time, s. x, y: chassis centre in the world frame, m. heading: rad.
    speed: forward speed, m/s. track_speed_*: track speeds, m/s. disturbance_*: true lumped
    disturbance −T_ext/J, rad/s² (see ``docs/telemetry.md``).
    """

    t: float
    x: float
    y: float
    heading: float
    speed: float
    track_speed_left: float
    track_speed_right: float
    disturbance_left: float
    disturbance_right: float


TRUTH_COLUMNS: Final[tuple[str, ...]] = TruthSample._fields
"""Column names of ``sim/truth`` ``samples``, in this order."""


class ServiceEvent(NamedTuple):
    """A state change, a fault change or an operator command (payload of ``events``).

    t: service run time, s. kind: ``state`` | ``fault`` | ``command`` | ``limit``. old/new:
    the ``"from"``/``"to"`` fields (state names; fault names joined by ``|``; for commands
    the origin ``remote`` and the command text; for ``limit``: ``free`` and
    ``speed limited (valve)``, the supervisor holding the walking speed down or not).
    cause: why (free text, never a secret).
    """

    t: float
    kind: str
    old: str
    new: str
    cause: str


def valid_robot_id(robot_id: str) -> bool:
    """True if ``robot_id`` can be one chunk of a key expression (letters, digits, ``_.-``)."""
    return bool(_ROBOT_ID.match(robot_id))


def key(robot_id: str, topic: str) -> str:
    """The key expression ``wecs/<robot_id>/<topic>`` (topic e.g. ``telemetry/state``)."""
    if not valid_robot_id(robot_id):
        raise ValueError(f"robot id {robot_id!r} is not a valid key chunk "
                         "(1..64 of letters, digits, '_', '.', '-')")
    return f"{KEY_PREFIX}/{robot_id}/{topic}"


TOPICS: Final = {
    "state": "telemetry/state", "status": "status", "events": "events", "truth": "sim/truth",
    "alive_service": "alive/service", "alive_sim": "alive/sim",
}
"""Topic of each payload kind (``key(robot_id, TOPICS[kind])``)."""


def finite_or_none(value: float) -> float | None:
    """``value``, or None if it is NaN or infinite (JSON has no NaN)."""
    return value if math.isfinite(value) else None


def columns(rows: Sequence[tuple[Any, ...]], names: tuple[str, ...]) -> dict[str, list[Any]]:
    """Columnar ``{name: [values...]}`` of ``rows``; non-finite floats become None."""
    cols: dict[str, list[Any]] = {}
    for name, values in zip(names, zip(*rows, strict=True) if rows else [()] * len(names),
                            strict=True):
        col = list(values)
        if any(isinstance(v, float) and not math.isfinite(v) for v in col):
            col = [finite_or_none(v) if isinstance(v, float) else v for v in col]
        cols[name] = col
    return cols


# -- validation --------------------------------------------------------------------------

def _is_num(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _num_or_null(value: Any) -> bool:
    return value is None or (_is_num(value) and math.isfinite(value))


def _check_fields(payload: Mapping[str, Any], spec: Mapping[str, Any]) -> list[str]:
    problems = []
    for name, check in spec.items():
        if name not in payload:
            problems.append(f"missing field {name!r}")
        elif not check(payload[name]):
            problems.append(f"bad value of {name!r}: {payload[name]!r:.80}")
    return problems


def _check_columns(samples: Any, names: tuple[str, ...]) -> list[str]:
    if not isinstance(samples, Mapping):
        return ["'samples' is not an object"]
    problems = [f"missing column {n!r}" for n in names if n not in samples]
    lengths = {n: len(samples[n]) for n in names
               if n in samples and isinstance(samples[n], list)}
    problems += [f"column {n!r} is not a list" for n in names
                 if n in samples and n not in lengths]
    if len(set(lengths.values())) > 1:
        problems.append(f"columns of different lengths: {sorted(set(lengths.values()))}")
    for n in lengths:
        if not all(_num_or_null(v) for v in samples[n]):
            problems.append(f"column {n!r} holds a value that is not a number or null")
    if "t" in lengths and not all(_is_num(v) for v in samples["t"]):
        problems.append("column 't' must hold numbers only")
    return problems


def _str(value: Any) -> bool:
    return isinstance(value, str)


def _int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


E2E_STATES: Final = ("ok", "ok_some_lost", "repeated", "wrong_sequence", "error")
"""Keys of a ``frames`` entry's ``e2e`` counts (the E2E check states, docs/protocol.md)."""


def _e2e_counts(value: Any) -> bool:
    return isinstance(value, Mapping) and set(value) == set(E2E_STATES) and all(
        _int(v) for v in value.values())


def _frames(value: Any) -> bool:
    return isinstance(value, Mapping) and all(
        isinstance(v, Mapping) and _int(v.get("received")) and _int(v.get("invalid"))
        and ("e2e" not in v or _e2e_counts(v["e2e"]))
        for v in value.values())


_COMMON: Final = {"schema": _str, "robot_id": lambda v: _str(v) and valid_robot_id(v)}
_STATUS: Final = {
    "t": _is_num, "state": lambda v: v in STATES,
    "faults": lambda v: isinstance(v, list) and all(_str(f) for f in v),
    "controller": _str, "scenario": _str, "loop_rate_hz": _num_or_null,
    "cycle_time_us_p99": _num_or_null, "overruns": _int, "late_cycles": _int,
    "frames": _frames, "telemetry_drops": _int, "remote_control": lambda v: isinstance(v, bool),
}
_EVENT: Final = {"t": _is_num, "kind": lambda v: v in EVENT_KINDS, "from": _str, "to": _str,
                 "cause": _str}
_QUERY: Final = {"nonce": _str, "time": _is_num}
_REPLY: Final = {"accepted": lambda v: isinstance(v, bool), "reason": _str}
_SCHEMAS: Final = {"state": STATE_SCHEMA, "status": STATUS_SCHEMA, "events": EVENT_SCHEMA,
                   "event": EVENT_SCHEMA, "truth": TRUTH_SCHEMA}
KINDS: Final = ("state", "status", "events", "truth", "command", "reply")
"""Payload kinds :func:`validate` knows (``event`` is accepted for ``events``)."""


def validate(key_kind: str, payload: Any) -> list[str]:
    """Problems of ``payload`` (decoded JSON) as a ``key_kind`` payload; [] if it is valid.

    ``key_kind``: ``state``, ``status``, ``events`` (or ``event``), ``truth``, ``command``
    (an operator query) or ``reply`` (the answer to one). Extra fields are allowed.
    """
    if key_kind not in KINDS and key_kind != "event":
        raise ValueError(f"unknown payload kind {key_kind!r}; choose from {', '.join(KINDS)}")
    if not isinstance(payload, Mapping):
        return [f"payload is not a JSON object: {type(payload).__name__}"]
    if key_kind == "command":
        problems = _check_fields(payload, _QUERY)
        for name in ("token", "value"):
            if payload.get(name) is not None and not _str(payload[name]):
                problems.append(f"bad value of {name!r}: must be a string or null")
        return problems
    if key_kind == "reply":
        return _check_fields(payload, _REPLY)
    problems = _check_fields(payload, _COMMON)
    expected = _SCHEMAS[key_kind]
    if payload.get("schema") != expected:
        problems.append(f"schema is {payload.get('schema')!r}, expected {expected!r}")
    if key_kind == "state":
        problems += _check_fields(payload, {"seq": _int})
        problems += _check_columns(payload.get("samples"), STATE_COLUMNS)
    elif key_kind == "truth":
        problems += _check_columns(payload.get("samples"), TRUTH_COLUMNS)
    elif key_kind == "status":
        problems += _check_fields(payload, _STATUS)
    else:
        problems += _check_fields(payload, _EVENT)
    return problems
