"""``wecs-experiment --trace mcap|csv``: each controller's run as an MCAP or CSV file.

A :class:`~wecs_experiments.trace.Trace` (one row per control period) becomes the channel
``/trace/<controller>`` of an :class:`~wecs_service.records.messages.Export`, written by
the same writers as ``wecs-export`` (``wecs_service.records.writers``): one message per
row, its fields the trace's columns (units in the JSON Schema), at log time ``t`` of the
run — simulated time, so the files are the same for the same seed: ns since the run's
start (an MCAP viewer shows it as 1970-01-01 plus ``t``). Files in the scenario's output
directory: ``trace.<controller>.mcap`` or ``trace.<controller>.csv``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Final

from wecs_experiments.trace import Trace
from wecs_service.records.messages import ChannelSpec, Export, TimedMessage
from wecs_service.records.writers import write_csv, write_mcap

FORMATS: Final = ("mcap", "csv")
"""Values of ``--trace``."""
UNITS: Final = {
    "t": "s", "x": "m", "y": "m", "heading": "rad", "x_ref": "m", "y_ref": "m",
    "heading_ref": "rad", "speed": "m/s", "speed_ref": "m/s", "omega_left": "rad/s",
    "omega_right": "rad/s", "omega_ref_left": "rad/s", "omega_ref_right": "rad/s",
    "u_left": "V", "u_right": "V", "f_hat_left": "rad/s^2", "f_hat_right": "rad/s^2",
    "f_hat_heading": "rad/s^2", "neurons_left": "count", "neurons_right": "count",
    "neurons_heading": "count",
}
"""Units of the trace columns (``wecs_experiments.trace.Trace``)."""
_COUNTS: Final = ("neurons_left", "neurons_right", "neurons_heading")


def trace_export(trace: Trace, controller: str, scenario: str) -> Export:
    """The trace of ``controller`` as one channel ``/trace/<controller>``."""
    topic = f"/trace/{controller}"
    names = Trace.field_names()
    columns = [getattr(trace, name).tolist() for name in names]
    messages = []
    for values in zip(*columns, strict=True):
        row = {n: (int(v) if n in _COUNTS else (v if v == v else None))
               for n, v in zip(names, values, strict=True)}
        when = round(float(values[0]) * 1e9)  # t, s (the first field)
        messages.append(TimedMessage(topic, when, when, row))
    spec = ChannelSpec(topic, "wecs.experiment.trace",
                       f"wecs-experiment trace of {controller} on {scenario} "
                       "(true pose, reference, commands; wecs_experiments/trace.py)",
                       units=dict(UNITS))
    for m in messages:
        spec.observe(m.data)
    return Export({topic: spec}, messages)


def write_trace(trace: Trace, controller: str, scenario: str, out_dir: Path,
                fmt: str) -> Path:
    """Write ``trace`` as ``out_dir/trace.<controller>.<fmt>``; return the path."""
    export = trace_export(trace, controller, scenario)
    if fmt == "mcap":
        path = out_dir / f"trace.{controller}.mcap"
        write_mcap(export, path, metadata={"scenario": scenario, "controller": controller})
        return path
    if fmt == "csv":
        return write_csv(export, out_dir)[0]
    raise ValueError(f"unknown trace format {fmt!r}; choose from {', '.join(FORMATS)}")
