"""The walking controller of ``wecs_service.control`` over N robots (SMC laws compiled).

Mirrors, line by line, :class:`~wecs_service.control.laws.PIDLaw`,
:class:`~wecs_service.control.laws.SlidingModeLaw` (SMC, and SMC-SO with
:class:`~wecs_experiments.batch_observer.BatchRBF`),
:class:`~wecs_service.control.walking.HeadingFilter` and the cascade of
:class:`~wecs_service.control.walking.WalkingController` (heading loop → differential motor
speed Δ, bounded by ``DELTA_LIMIT`` → two motor-speed loops → valve commands, V).
Python's ``max(-lim, min(lim, u))`` is reproduced with its NaN behaviour (NaN → +lim).
The left and right speed loops run as one law over 2N columns (left first).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from wecs_experiments.batch_observer import C_INV_2B2, BatchRBF, estimate_column, update_column
from wecs_service.angles import TWO_PI
from wecs_service.control import walking as wk
from wecs_service.control.laws import PIDGains, SMCGains
from wecs_service.control.nominal import NominalModel
from wecs_service.control.observer import ObserverConfig
from wecs_service.reference import expected_track_speeds

Array = NDArray[np.float64]


def wrap(a: Array) -> Array:
    """``wecs_service.angles.wrap_angle`` on an array: a wrapped to (−π, π], rad."""
    out: Array = a - TWO_PI * np.ceil((a - math.pi) / TWO_PI)
    return out


def py_clamp(u: Array, lim: float | Array) -> Array:
    """``max(-lim, min(lim, u))`` elementwise, as Python evaluates it (NaN → lim)."""
    m = np.where(u < lim, u, lim)
    out: Array = np.where(m > -lim, m, -lim)
    return out


class BatchPID:
    """:class:`~wecs_service.control.laws.PIDLaw` over M columns (gains per column)."""

    def __init__(self, gains: list[PIDGains], limit: float) -> None:
        self.kp = np.array([g.kp for g in gains])
        self.ki = np.array([g.ki for g in gains])
        self.kd = np.array([g.kd for g in gains])
        self.tf = np.array([g.derivative_filter_s for g in gains])
        self.limit = limit
        m = len(gains)
        self.integral = np.zeros(m)
        self.e_filt = np.zeros(m)
        self._started = False

    def step(self, e: Array, dt: float) -> Array:
        """One period: output (M,) for errors e (M,)."""
        if not self._started:
            self._started = True
            self.e_filt = e.copy()
        alpha = dt / (self.tf + dt)
        e_filt = self.e_filt + alpha * (e - self.e_filt)
        deriv = (e_filt - self.e_filt) / dt
        self.e_filt = e_filt
        trial = self.integral + e * dt
        kde = self.kp * e
        kdd = self.kd * deriv
        u = -(kde + self.ki * trial + kdd)
        lim = self.limit
        hold = (np.abs(u) > lim) & ((u > 0) == (-e > 0))
        if hold.any():
            u = np.where(hold, -(kde + self.ki * self.integral + kdd), u)
            self.integral = np.where(hold, self.integral, trial)
        else:
            self.integral = trial
        return py_clamp(u, lim)


@njit(cache=True, nogil=True)
def _smc_kernel(e: Array, f0: Array, ref_rate: float, dt: float, gains: Array, g: float,
                lim: float, integral: Array, s_out: Array, f_hat: Array, u_out: Array,
                with_observer: bool, z: Array, c: Array, w: Array, n: NDArray[np.int64],
                added: NDArray[np.int64], merged: NDArray[np.int64], h: Array, d2: Array,
                cfg: Array) -> None:
    """``SlidingModeLaw.step`` on every column (with its RBF observer if with_observer):
    u = (ẏ_ref − f₀ − F̂ − k₁e − (k₂ + k₃)s − ε sat(s/Φ))/g, s = e + k₁∫e (eq. 21–37)."""
    k1, k23, eps, boundary = gains[0], gains[1], gains[2], gains[3]
    inv_2b2 = cfg[C_INV_2B2]
    for j in range(e.shape[0]):
        ej = e[j]
        trial = integral[j] + ej * dt
        s = ej + k1 * trial
        fh = 0.0
        if with_observer:
            fh = estimate_column(c, w, h, d2, j, n[j], z, j, inv_2b2)
        x = s / boundary
        sat = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
        u = (ref_rate - f0[j] - fh - k1 * ej - k23 * s - eps * sat) / g
        big = abs(u) > lim
        if big and (u > 0) == (-ej * g > 0):
            # saturated and the error keeps pushing: freeze ∫e (anti-windup)
            s = ej + k1 * integral[j]
        else:
            integral[j] = trial
        s_out[j] = s
        if with_observer and not (big and (u > 0) == (-s * g > 0)):
            n[j], a, m = update_column(c, w, h, d2, j, n[j], z, j, s, dt, cfg)
            added[j] += a
            merged[j] += m
        f_hat[j] = fh
        if not math.isfinite(u):
            u = 0.0
        u = u if u < lim else lim
        u_out[j] = u if u > -lim else -lim


class BatchSMC:
    """:class:`~wecs_service.control.laws.SlidingModeLaw` over M columns (compiled)."""

    def __init__(self, gains: SMCGains, g: float, limit: float, columns: int,
                 observer: BatchRBF | None = None) -> None:
        self.gains = gains
        self._gains = np.array([gains.k1, gains.k2 + gains.k3, gains.eps, gains.boundary])
        self.g = g
        self.limit = limit
        self.observer = observer
        self.integral = np.zeros(columns)
        self.s = np.zeros(columns)
        self.f_hat = np.zeros(columns)
        self._u = np.zeros(columns)
        # placeholders of the observer arrays when there is none
        self._none = BatchRBF(ObserverConfig(max_neurons=1), 1) if observer is None else None

    def step(self, e: Array, f0: Array | float, ref_rate: float, dt: float,
             z: Array | None = None) -> Array:
        """One period (see the scalar law); z (M, dim): normalised observer inputs."""
        obs = self.observer
        if obs is not None and z is None:
            raise ValueError("SMC-SO needs observer inputs z")
        o = obs if obs is not None else self._none
        assert o is not None
        zz = z if z is not None else o.h
        f0a = np.broadcast_to(np.asarray(f0, dtype=float), e.shape)
        _smc_kernel(np.ascontiguousarray(e, dtype=float), np.ascontiguousarray(f0a),
                    float(ref_rate), dt, self._gains, self.g, self.limit, self.integral,
                    self.s, self.f_hat, self._u, obs is not None, np.ascontiguousarray(zz),
                    o.c, o.w, o.n, o.added, o.merged, o.h, o.d2, o.cfg)
        return self._u.copy()


class BatchHeadingFilter:
    """:class:`~wecs_service.control.walking.HeadingFilter` over N robots."""

    def __init__(self, time_constant_s: float) -> None:
        self.tau = time_constant_s
        self.value: Array | None = None

    def update(self, heading: Array, yaw_rate: Array, dt: float) -> Array:
        if self.value is None:
            self.value = heading.copy()
            return heading
        v = self.value + yaw_rate * dt
        v += min(1.0, dt / self.tau) * wrap(heading - v)
        self.value = v
        return v


@dataclass
class BatchDiagnostics:
    """Internals after the last step, per robot (see ``walking.Diagnostics``)."""

    omega_ref: Array  #: (2, N) speed references, rad/s
    f_hat: Array  #: (3, N) observer estimates left, right, heading (0 without)
    neurons: Array  #: (3, N) neuron counts (0 without observer)


class BatchWalking:
    """One controller (``pid``, ``pid-tuned``, ``smc``, ``smc-so``) on N robots."""

    def __init__(self, name: str, nominal: NominalModel, n: int,
                 tuned: dict[str, PIDGains] | None = None) -> None:
        if name not in wk.CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}; choose from "
                             f"{', '.join(wk.CONTROLLERS)}")
        self.name = name
        self.nominal = nominal
        self.n = n
        self.heading_filter = BatchHeadingFilter(wk.HEADING_FILTER_S)
        self.diag = BatchDiagnostics(np.zeros((2, n)), np.zeros((3, n)), np.zeros((3, n)))
        u_max = nominal.u_max
        self._pid: tuple[BatchPID, BatchPID] | None = None
        self._smc: tuple[BatchSMC, BatchSMC] | None = None
        if name in ("pid", "pid-tuned"):
            gains = {"speed": wk.PAPER_PID, "heading": wk.PAPER_PID}
            if name == "pid-tuned":
                gains = tuned if tuned is not None else wk.load_tuned_pid()
            self._pid = (BatchPID([gains["speed"]] * 2 * n, u_max),
                         BatchPID([gains["heading"]] * n, wk.DELTA_LIMIT))
        else:
            with_obs = name == "smc-so"
            obs_s = BatchRBF(wk.SPEED_OBSERVER, 2 * n) if with_obs else None
            obs_h = BatchRBF(wk.HEADING_OBSERVER, n) if with_obs else None
            self._smc = (BatchSMC(wk.PAPER_SMC_SPEED, nominal.g, u_max, 2 * n, obs_s),
                         BatchSMC(wk.PAPER_SMC_HEADING, nominal.g_heading, wk.DELTA_LIMIT, n,
                                  obs_h))
        sc = wk.SPEED_INPUT_SCALE
        self._speed_scale = np.array([sc[0], sc[1], sc[2]])

    def step(self, omega: Array, heading: Array, yaw_rate: Array, pressure: Array,
             ref: wk.ReferenceLike, dt: float) -> Array:
        """One period: valve commands (2, N), V, from the latest measurements.

        omega (2, N) rad/s; heading, yaw_rate (N,) rad, rad/s; pressure (2, N) MPa.
        """
        nom = self.nominal
        n = self.n
        v_l, v_r = expected_track_speeds(ref.speed_mps, ref.yaw_rate_radps, nom.icr_spacing)
        ff_l, ff_r = nom.motor_speed(v_l), nom.motor_speed(v_r)
        acc = nom.motor_speed(ref.accel_mps2)
        h = self.heading_filter.update(heading, yaw_rate, dt)
        e_phi = wrap(h - ref.heading_rad)
        w_ref = np.empty((2, n))
        om = omega.reshape(-1)
        if self._pid is not None:
            pid_s, pid_h = self._pid
            delta = pid_h.step(e_phi, dt)
            np.subtract(ff_l, delta, out=w_ref[0])
            np.add(ff_r, delta, out=w_ref[1])
            u = pid_s.step(om - w_ref.reshape(-1), dt)
        else:
            assert self._smc is not None
            smc_s, smc_h = self._smc
            sh = wk.HEADING_INPUT_SCALE
            z_h = None
            if smc_h.observer is not None:
                z_h = np.empty((n, 3))
                np.divide(e_phi, sh[0], out=z_h[:, 0])
                z_h[:, 1] = ref.yaw_rate_radps / sh[1]
                np.divide(pressure[1] - pressure[0], sh[2], out=z_h[:, 2])
            delta = smc_h.step(e_phi, 0.0, 0.0, dt, z_h)
            np.subtract(ff_l, delta, out=w_ref[0])
            np.add(ff_r, delta, out=w_ref[1])
            wr = w_ref.reshape(-1)
            z = None
            if smc_s.observer is not None:
                z = np.stack((om, wr, pressure.reshape(-1)), axis=1) / self._speed_scale
            u = smc_s.step(om - wr, -nom.a * om, acc, dt, z)
            self.diag.f_hat[:2] = smc_s.f_hat.reshape(2, n)
            self.diag.f_hat[2] = smc_h.f_hat
            if smc_s.observer is not None and smc_h.observer is not None:
                self.diag.neurons[:2] = smc_s.observer.n.reshape(2, n)
                self.diag.neurons[2] = smc_h.observer.n
        self.diag.omega_ref = w_ref
        return u.reshape(2, n)
