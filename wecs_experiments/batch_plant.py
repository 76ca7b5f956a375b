"""The simulated vehicle of ``vehicle_sim.plant`` for N robots: the plant kernel's columns.

Every robot (column) has its own true parameters (the nominal set × its ``PlantScales``,
:class:`~wecs_experiments.batch_params.RobotParams`: one row of
:func:`vehicle_sim.plant_kernel.constants` each) and its own roadway
(:class:`~wecs_experiments.batch_params.BatchRoadway`); all share the scenario's
disturbance timing. :class:`BatchPlant` holds the arrays and the time; the physics is
the one plant kernel of :mod:`vehicle_sim.plant_kernel`
(:func:`~vehicle_sim.plant_kernel.step_kernel`: one control period of every column, the
same :func:`~vehicle_sim.plant_kernel.period` as ``vehicle_sim.plant.Plant`` runs for
one robot, so a column is that robot bit for bit).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from vehicle_sim import plant_kernel as pk
from vehicle_sim import roadway as rw
from vehicle_sim.params import PlantParams
from wecs_experiments.batch_params import BatchRoadway, RobotParams
from wecs_service.scenario import DisturbanceSpec

Array = NDArray[np.float64]


class PlantSchedule(NamedTuple):
    """The inputs of consecutive control periods that depend on time alone (arrays over
    the periods), as ``Plant.step`` derives them from the disturbance at the period's
    start."""

    t: Array  #: plant time at the period's end, s (accumulated ``t += dt``, as ``Plant``)
    step_l: Array  #: step load torque, left motor, N·m
    step_r: Array  #: step load torque, right motor, N·m
    slipf: Array  #: factor on the slip parameters
    reuse: NDArray[np.bool_]  #: slip factor as in the period before: the truth is reusable
    refresh: NDArray[np.bool_]  #: recompute cos φ, sin φ exactly after this period


class BatchPlant:
    """N vehicles, state ``self.s`` of shape (``plant_kernel.N_ROWS``, N) (the kernel's
    rows; ``s[STUCK_L]``, ``s[STUCK_R]`` NaN: no stuck spool), stepped by
    :func:`vehicle_sim.plant_kernel.step_kernel` over every column.

    ``step(u)`` holds the valve commands u (2, N) in V for one control period ``dt`` and
    integrates; afterwards ``speed`` and ``yaw_rate`` hold the true body speed (m/s) and
    yaw rate (rad/s) at the new state as ``Plant.truth`` reports them, ``x``, ``y`` the
    position (m). ``robot`` maps each column to its row in ``params`` and ``roadway``
    (several columns — one per controller — may share a robot). The batch loop
    (:mod:`~wecs_experiments.batch_loop`) runs the same kernels on the same arrays from
    compiled code: :meth:`schedule`, :meth:`track_distances`, :meth:`fill_slopes`,
    :meth:`fill_heights` and :meth:`advance` are the parts of a step it shares.
    """

    def __init__(self, nominal: PlantParams, params: RobotParams, roadway: BatchRoadway,
                 robot: NDArray[np.int64], disturbance: DisturbanceSpec,
                 dt: float = 1e-3, substep_s: float = 5e-4) -> None:
        self.p = nominal
        self.roadway = roadway
        self.robot = robot
        self.dist = disturbance
        self.n = n = int(robot.shape[0])
        self.dt = dt
        self.n_sub = max(1, round(dt / substep_s))
        self.h = dt / self.n_sub
        self.t = 0.0
        self.s = np.zeros((pk.N_ROWS, n))
        self.s[pk.STUCK_L:pk.STUCK_R + 1] = math.nan
        self.pos = np.zeros((2, n))
        self.x, self.y = self.pos[0], self.pos[1]
        self.table = np.ascontiguousarray(params.table[robot])
        self.trig = np.zeros((2, n))  #: cos φ₀, sin φ₀ of the period's start
        self.trig[0] = 1.0
        self.truth = np.zeros((pk.N_TRUTH, n))
        self.slope = np.zeros((2, n))  #: floor slopes under the tracks, this period
        self.outside = np.zeros((2, n), dtype=np.bool_)  #: lookups outside the window
        #: floor heights under the tracks at the state of an attitude sample, m (the roll)
        self.height = np.zeros((2, n))
        self._slipf = 1.0
        self._periods = 0
        pk.truth_kernel(self.s, self.truth, self.table, self._slipf)

    def place(self, x_m: float, y_m: float, heading_rad: float) -> None:
        """Put every machine at pose (x m, y m, heading rad) (``Plant.place``)."""
        self.pos[0], self.pos[1] = x_m, y_m
        self.s[pk.PHI] = heading_rad
        self.trig[0], self.trig[1] = math.cos(heading_rad), math.sin(heading_rad)

    def schedule(self, periods: int) -> PlantSchedule:
        """The time-dependent inputs of the next ``periods`` periods (nothing changes)."""
        t, slipf_prev, dt = self.t, self._slipf, self.dt
        out = PlantSchedule(np.empty(periods), np.empty(periods), np.empty(periods),
                            np.empty(periods), np.empty(periods, dtype=np.bool_),
                            np.empty(periods, dtype=np.bool_))
        for m in range(periods):
            out.step_l[m], out.step_r[m] = rw.step_load_torque(self.dist, t)
            slipf = rw.slip_factor(self.dist, t)
            out.slipf[m] = slipf
            out.reuse[m] = slipf == slipf_prev
            out.refresh[m] = (self._periods + m + 1) % pk.TRIG_REFRESH == 0
            slipf_prev = slipf
            t += dt
            out.t[m] = t
        return out

    def advance(self, schedule: PlantSchedule, periods: int) -> None:
        """Note that the first ``periods`` periods of ``schedule`` were integrated."""
        if periods > 0:
            self.t = float(schedule.t[periods - 1])
            self._slipf = float(schedule.slipf[periods - 1])
            self._periods += periods

    def track_distances(self) -> Array:
        """Distance each track has run, k·θ (2, N), m (where its roadway slope is read)."""
        out: Array = self.table[:, pk.K] * self.s[pk.TL:pk.TR + 1]
        return out

    def fill_slopes(self) -> None:
        """``slope`` at the current state: from the stored windows, and from the full
        profiles (``BatchRoadway.slope``) for tracks outside them."""
        self._fill(self.roadway.table, self.roadway.slope, self.slope)

    def fill_heights(self) -> None:
        """``height`` at the current state, as :meth:`fill_slopes` (``BatchRoadway.height``
        outside the windows): the floor heights the roll of an attitude sample is computed
        from (:func:`vehicle_sim.plant_kernel.roll_angle`)."""
        self._fill(self.roadway.heights, self.roadway.height, self.height)

    def _fill(self, window: Array, full: Callable[[Array, NDArray[np.int64]], Array],
              out: Array) -> None:
        """``out`` (2, N) under the tracks at the current state from the stored ``window``
        of a roadway profile, or from ``full`` (the lookup on the full profiles) if a
        track is outside it."""
        dist = self.track_distances()
        rd = self.roadway
        if not pk.window_slopes(window, self.robot, dist, rd.n, rd.n_fwd, rd.n_back, out,
                                self.outside):
            out[:] = full(dist, self.robot)

    def step(self, u: Array) -> None:
        """Hold the valve commands u (2, N), V, for one period ``dt`` and integrate."""
        sc = self.schedule(1)
        self.fill_slopes()
        pk.step_kernel(self.s, self.pos, self.trig, self.truth, np.ascontiguousarray(u),
                       self.table, sc.slipf[0], sc.step_l[0], sc.step_r[0],
                       bool(sc.reuse[0]), self.n_sub, self.h, bool(sc.refresh[0]),
                       self.slope)
        self.advance(sc, 1)

    @property
    def speed(self) -> Array:
        """True body forward speed v_x, m/s (N,)."""
        return self.truth[pk.T_VX]

    @property
    def yaw_rate(self) -> Array:
        """True yaw rate ω_z, rad/s (N,)."""
        return self.truth[pk.T_WZ]
