"""The WECS service daemon: pure core, clocks, real-time runtime, config and CLI.

- :class:`ServiceCore` (``core.py``): state machine, watchdogs, limits, controller; driven by
  ``on_frame(arbitration_id, data, t)`` and ``cycle(t) -> list[can.Message]``.
- :class:`MonotonicClock`, :class:`ManualClock` (``clock.py``).
- :class:`ServiceRuntime` (``runtime.py``): the 1 kHz control thread (reads the bus, runs
  the core, writes).
- :class:`ServiceConfig`, :func:`load_config` (``config.py``); ``wecs-service`` (``cli.py``).

See ``docs/service.md``.
"""

from wecs_service.daemon.clock import Clock, ManualClock, MonotonicClock
from wecs_service.daemon.config import ConfigError, ServiceConfig, load_config
from wecs_service.daemon.core import ServiceCore
from wecs_service.daemon.output import CommandStats, CycleStats, ValveOutput
from wecs_service.daemon.runtime import FrameRecorder, ServiceRuntime

__all__ = [
    "Clock",
    "CommandStats",
    "ConfigError",
    "CycleStats",
    "FrameRecorder",
    "ManualClock",
    "MonotonicClock",
    "ServiceConfig",
    "ServiceCore",
    "ServiceRuntime",
    "ValveOutput",
    "load_config",
]
