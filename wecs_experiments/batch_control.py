"""The walking controller of ``wecs_service.control`` over N robots: the arrays.

The laws and the cascade are the service's own compiled kernels
(:mod:`wecs_service.control.law_kernels`: PID, SMC, SMC-SO with the observer kernel,
the heading filter and :func:`~wecs_service.control.law_kernels.walking_kernel`), built by
:func:`wecs_service.control.walking.controller_arrays` with one column per robot (the
left and right speed loops as one law over 2N columns, left first); this module holds
them for :mod:`wecs_experiments.batch_loop`, which steps them every period.
"""

from __future__ import annotations

from wecs_service.control import walking as wk
from wecs_service.control.law_kernels import Setpoint
from wecs_service.control.laws import PIDGains
from wecs_service.control.nominal import NominalModel
from wecs_service.machine import MachineParams
from wecs_service.reference import Reference


class BatchWalking:
    """One controller (``pid``, ``pid-tuned``, ``smc``, ``smc-so``) on r robots: the
    arrays (:attr:`arrays`) that :func:`~wecs_service.control.law_kernels.walking_kernel`
    steps."""

    def __init__(self, name: str, nominal: NominalModel, n: int,
                 tuned: dict[str, PIDGains] | None = None,
                 path: Reference | None = None, machine: MachineParams | None = None) -> None:
        """``path``: follow it (path-following mode, ``WalkingController.step_path``)
        with the guidance of ``machine`` (default ``MachineParams()``); None: the paper's
        structure."""
        self.name = name
        self.nominal = nominal
        self.n = n
        self.arrays = wk.controller_arrays(name, nominal, n, tuned, path, machine)

    def setpoint(self, ref: wk.ReferenceLike, v_des: float = 0.0) -> Setpoint:
        """The reference sample as the cascade uses it (``WalkingController.step``), with
        the desired walking speed of path following v_des (m/s)."""
        ff_l, ff_r, acc = wk.feed_forward(self.nominal, ref.speed_mps, ref.yaw_rate_radps,
                                          ref.accel_mps2)
        return Setpoint(ff_l, ff_r, acc, ref.heading_rad, ref.yaw_rate_radps, v_des)
