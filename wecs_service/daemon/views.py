"""Read-only views of a :class:`~wecs_service.daemon.core.ServiceCore` for telemetry
(``docs/telemetry.md``): the plain-data :func:`snapshot` and the per-cycle
:class:`~wecs_service.telemetry.schema.CycleSample` (:func:`cycle_sample`). They read the
core's public properties only and change nothing.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

from wecs_service.daemon.sensors import SENSOR_MESSAGES
from wecs_service.protocol import Fault, ServiceState
from wecs_service.telemetry.schema import CycleSample

if TYPE_CHECKING:
    from wecs_service.daemon.core import ServiceCore


def snapshot(core: ServiceCore, t: float | None = None) -> dict[str, Any]:
    """Plain-data view of the service (ages at ``t`` s, default the last cycle's time)."""
    t = core.last_t if t is None else t
    now, out, running = (t or 0.0), core.output, core.state is ServiceState.RUNNING
    faults, ref = core.faults, core.reference_sample
    return {
        "t": t, "robot_id": core.config.robot_id, "state": core.state.name,
        "controller": core.controller.name, "scenario": core.scenario.name,
        "faults": int(faults),
        "fault_names": [f.name for f in Fault if f and f in faults],
        "output": {"mode": out.mode.name, "left": out.left, "right": out.right},
        "sensors": {name: dict(v[1]) for name, v in core.sensors.latest.items()},
        "ages_s": {name: core.age(name, now) for name in SENSOR_MESSAGES},
        "reference": None if ref is None else asdict(ref),
        "run_time_s": now - core.run_start if running else None,
        "diag": asdict(core.controller.diag), "cycle": asdict(core.cycle_stats),
        "commands": asdict(core.command_stats),
        "rx": {name: s.as_dict() for name, s in core.stats.items()},
    }


def cycle_sample(core: ServiceCore) -> CycleSample:
    """The last cycle's telemetry sample (cheap: one tuple; NaN where undefined)."""
    nan = math.nan
    latest = core.sensors.latest
    speeds = latest.get("MotorSpeeds")
    attitude = latest.get("Attitude")
    d, out, t = core.controller.diag, core.output, core.last_t
    ref = core.reference_sample if core.state is ServiceState.RUNNING else None
    return CycleSample._make((  # _make: tuple.__new__, skips the per-field __new__
        nan if t is None else t,
        float(speeds[1]["LeftSpeed"]) if speeds else nan,
        float(speeds[1]["RightSpeed"]) if speeds else nan,
        d.omega_ref_left, d.omega_ref_right,
        float(attitude[1]["Heading"]) if attitude else nan,
        ref.heading_rad if ref else nan, out.left, out.right,
        d.s_left, d.s_right, d.s_heading, d.f_hat_left, d.f_hat_right, d.f_hat_heading,
        d.neurons_left, d.neurons_right, d.neurons_heading,
        ref.x_m if ref else nan, ref.y_m if ref else nan, ref.speed_mps if ref else nan,
        d.speed_scale))
