"""Zenoh telemetry and remote control of the WECS service (see ``docs/telemetry.md``).

- :mod:`~wecs_service.telemetry.schema` (pure): key expressions, payload layouts version 1,
  :class:`CycleSample`, :class:`ServiceEvent`, :func:`validate`;
- :mod:`~wecs_service.telemetry.zconfig`: :func:`make_config`, :func:`add_zenoh_args`
  (the zenoh configuration rules every tool shares: loopback endpoints, no scouting);
- :mod:`~wecs_service.telemetry.publisher`: :class:`TelemetryPublisher` (never blocks
  control) and its base :class:`SessionWorker`;
- :mod:`~wecs_service.telemetry.commands`: :class:`CommandServer` (operator queryables,
  token and replay checks).

Only the schema is imported eagerly (the core imports it); the zenoh modules load on
first use of their names.
"""

from __future__ import annotations

import importlib
from typing import Any

from wecs_service.telemetry.schema import (
    COMMANDS,
    STATE_COLUMNS,
    TRUTH_COLUMNS,
    CycleSample,
    ServiceEvent,
    TruthSample,
    key,
    validate,
)

_LAZY = {
    "make_config": "zconfig", "add_zenoh_args": "zconfig", "config_from_args": "zconfig",
    "ZenohConfigError": "zconfig", "TelemetryPublisher": "publisher",
    "SessionWorker": "publisher", "DropQueue": "publisher", "CommandServer": "commands",
    "RemotePolicy": "commands", "load_token": "commands",
}

__all__ = ["COMMANDS", "STATE_COLUMNS", "TRUTH_COLUMNS", "CycleSample", "ServiceEvent",
           "TruthSample", "key", "validate", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module = importlib.import_module(f"wecs_service.telemetry.{_LAZY[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
