"""The record of one closed-loop run, sampled at the control rate.

Every array has the same length (one entry per control cycle). Units are SI: m, rad,
m/s, rad/s, s; valve commands in V (±10 V = full spool stroke).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from vehicle_sim.plant import Pose
from wecs_service.control.walking import Diagnostics
from wecs_service.reference import ReferenceSample

Array = NDArray[np.float64]


@dataclass
class Trace:
    """Time series of one run (true plant state, reference, commands)."""

    t: Array
    #: true pose of the chassis centre in the roadway frame (m, m, rad)
    x: Array
    y: Array
    heading: Array
    #: time-parameterised reference pose (m, m, rad)
    x_ref: Array
    y_ref: Array
    heading_ref: Array
    #: true walking speed (body-frame forward speed) and its reference, m/s
    speed: Array
    speed_ref: Array
    #: true motor speeds and the references the speed loops were given, rad/s
    omega_left: Array
    omega_right: Array
    omega_ref_left: Array
    omega_ref_right: Array
    #: valve commands, V
    u_left: Array
    u_right: Array
    #: observer estimates (0 for controllers without observer), rad/s² (speed loops)
    #: and rad/s² (heading loop)
    f_hat_left: Array
    f_hat_right: Array
    f_hat_heading: Array
    #: observer neuron counts (0 without observer)
    neurons_left: Array
    neurons_right: Array
    neurons_heading: Array
    #: the supervisor's walking-speed scale λ (1: not limited; docs/guidance.md)
    speed_scale: Array

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def from_columns(cls, columns: dict[str, list[float]]) -> Trace:
        """Build a trace from equally long per-field lists."""
        return cls(**{name: np.asarray(columns[name], dtype=float) for name in cls.field_names()})

    @classmethod
    def from_rows(cls, rows: list[tuple[float, ...]]) -> Trace:
        """Build a trace from one tuple per sample, the values in :meth:`field_names` order.

        This is what the runners record: one tuple per control period costs less than an
        append to every column.
        """
        names = cls.field_names()
        table = np.asarray(rows, dtype=float).reshape(len(rows), len(names))
        return cls(**{name: np.ascontiguousarray(table[:, i]) for i, name in enumerate(names)})


def trace_row(t: float, pose: Pose, ref: ReferenceSample, diag: Diagnostics,
              u_left: float, u_right: float) -> tuple[float, ...]:
    """One :class:`Trace` sample (:meth:`Trace.field_names` order) at time ``t`` (s): the
    true ``pose``, the reference, the controller's diagnostics and the valve commands (V).
    Both runners (direct and through CAN) record with this."""
    return (
        t, pose.x_m, pose.y_m, pose.heading_rad, ref.x_m, ref.y_m, ref.heading_rad,
        pose.speed_mps, ref.speed_mps, pose.omega_left, pose.omega_right,
        diag.omega_ref_left, diag.omega_ref_right, u_left, u_right,
        diag.f_hat_left, diag.f_hat_right, diag.f_hat_heading,
        diag.neurons_left, diag.neurons_right, diag.neurons_heading, diag.speed_scale,
    )
