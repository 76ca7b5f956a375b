"""Single-loop control laws: PID and integral sliding-mode control (explicit state).

Both act on an error e = y − y_ref (measured minus expected, as the paper's eq. 22 and
30 define it) and return a bounded output. Each law keeps its own state (integrator,
filtered derivative, observer) and is advanced once per control period by ``step``.

The laws themselves are the compiled kernels of :mod:`wecs_service.control.law_kernels`
(the same ones the batch simulator runs over many columns): the classes here hold one
column of their arrays and call the kernels' entry points, resolved once
(:func:`~wecs_service.control.observer.entry_point`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from wecs_service.control.law_kernels import (
    PIDArrays,
    SMCArrays,
    pid_arrays,
    pid_reset,
    pid_step,
    sat,
    smc_arrays,
    smc_reset,
    smc_step,
)
from wecs_service.control.observer import RBFObserver, entry_point

__all__ = ["PIDGains", "PIDLaw", "SMCGains", "SlidingModeLaw", "sat"]

_entries: dict[str, Callable[..., Any]] = {}


def resolved_entry(name: str, kernel: Any,
                   scratch: Callable[[], tuple[Any, ...]]) -> Callable[..., Any]:
    """The entry point of ``kernel`` for the types of the arguments ``scratch()`` makes,
    resolved at the first use (the call runs the kernel once on those scratch
    arguments), then kept under ``name``."""
    if name not in _entries:
        _entries[name] = entry_point(kernel, *scratch())
    return _entries[name]


class _Column:
    """What both laws keep of one column of their kernel's arrays."""

    arrays: PIDArrays | SMCArrays

    @property
    def limit(self) -> float:
        """Output bound (units of u)."""
        return float(self.arrays.limit[0])

    @limit.setter
    def limit(self, value: float) -> None:
        self.arrays.limit[0] = value

    @property
    def integral(self) -> float:
        """∫e (units of e·s)."""
        return float(self.arrays.integral[0])

    @integral.setter
    def integral(self, value: float) -> None:
        self.arrays.integral[0] = value


@dataclass(frozen=True)
class PIDGains:
    """Parallel-form PID gains (the paper's §4.1 gives k_P = 13, k_I = 8, k_D = 0.06)."""

    kp: float
    ki: float
    kd: float
    #: time constant of the derivative's first-order filter, s
    derivative_filter_s: float = 0.005


class PIDLaw(_Column):
    """u = −(k_P·e + k_I·∫e + k_D·ė), clamped to ±limit
    (:func:`~wecs_service.control.law_kernels.pid_kernel` on one column).

    The derivative acts on the filtered error; the integrator stops while the output is
    saturated in the direction the error drives it (conditional integration,
    anti-windup).
    """

    def __init__(self, gains: PIDGains, limit: float) -> None:
        self._bind(gains, pid_arrays([gains], limit))

    @classmethod
    def on(cls, gains: PIDGains, arrays: PIDArrays) -> PIDLaw:
        """The law on one column of state that others hold (``arrays``, one column)."""
        law = cls.__new__(cls)
        law._bind(gains, arrays)
        return law

    def _bind(self, gains: PIDGains, arrays: PIDArrays) -> None:
        self.gains = gains
        self.arrays: PIDArrays = arrays
        self._e = np.zeros(1)
        self._step: Callable[[PIDArrays, Any, float, float], float] = resolved_entry(
            "pid", pid_step, lambda: (pid_arrays([gains], 1.0), np.zeros(1), 0.0, 1e-3))

    @property
    def derivative(self) -> float:
        """ė of the filtered error at the last step (units of e per s)."""
        return float(self.arrays.derivative[0])

    @property
    def output(self) -> float:
        """The last output."""
        return float(self.arrays.out[0])

    def reset(self) -> None:
        pid_reset(self.arrays)

    def step(self, e: float, dt: float) -> float:
        """One period for the error e: the output."""
        return self._step(self.arrays, self._e, e, dt)


@dataclass(frozen=True)
class SMCGains:
    """Integral sliding surface and reaching-law gains (paper eq. 21–24, 37).

    The paper's §4.1: ε = 2, k₁ = 0.6, k₂ = 8, k₃ = 8 for both loops. ``boundary`` is the
    width Φ of the saturation function's boundary layer, in the units of s: the paper
    writes sat(s) with no width (docs/model.md, slip 7); Φ is ours.
    """

    k1: float = 0.6
    k2: float = 8.0
    k3: float = 8.0
    eps: float = 2.0
    boundary: float = 0.2


class SlidingModeLaw(_Column):
    """u = (1/g)·(ẏ_ref − f₀ − F̂ − k₁e − (k₂ + k₃)s − ε·sat(s/Φ)) (eq. 27, 35, 37)
    (:func:`~wecs_service.control.law_kernels.smc_kernel` on one column).

    s = e + k₁∫e (eq. 21, 29). Without an observer (F̂ = 0) this is the paper's SMC
    with the saturated reaching law of eq. 24/32, where k₂s and k₃s of eq. 24 and 27
    add up (docs/model.md, slip 7); with an :class:`RBFObserver` it is SMC-SO (eq. 37–38):
    the kernel steps the observer's own arrays. The output is clamped to ±limit; the
    integral of e and the observer's weights are held while the output is saturated in
    the direction that would wind them up.
    """

    def __init__(
        self,
        gains: SMCGains,
        g: float,
        limit: float,
        observer: RBFObserver | None = None,
    ) -> None:
        arrays = smc_arrays(gains, g, limit, 1,
                            observer.arrays if observer is not None else None)
        self._bind(gains, arrays, observer)

    @classmethod
    def on(cls, gains: SMCGains, arrays: SMCArrays,
           observer: RBFObserver | None = None) -> SlidingModeLaw:
        """The law on one column of state that others hold (``arrays``, one column)."""
        law = cls.__new__(cls)
        law._bind(gains, arrays, observer)
        return law

    def _bind(self, gains: SMCGains, arrays: SMCArrays, observer: RBFObserver | None) -> None:
        self.gains = gains
        self.g = arrays.g
        self.observer = observer
        self.arrays: SMCArrays = arrays
        self._e, self._f0 = np.zeros(1), np.zeros(1)
        dim = arrays.obs.c.shape[2]
        self._z = np.zeros((1, dim))
        self._z_flat = self._z.data.cast("B").cast("d")  # loaded as RBFObserver loads z
        self._step: Callable[..., float] = resolved_entry(
            "smc", smc_step, lambda: (smc_arrays(gains, 1.0, 1.0, 1), np.zeros(1),
                                      np.zeros(1), np.zeros((1, 3)), 0.0, 0.0, 0.0, 1e-3))

    @property
    def s(self) -> float:
        """The sliding variable of the last step."""
        return float(self.arrays.s[0])

    @property
    def f_hat(self) -> float:
        """The observer's estimate F̂ of the last step (0 without observer)."""
        return float(self.arrays.f_hat[0])

    @property
    def output(self) -> float:
        """The last output."""
        return float(self.arrays.u[0])

    def reset(self) -> None:
        smc_reset(self.arrays)
        if self.observer is not None:
            self.observer.reset()

    def step(
        self,
        e: float,
        f0: float,
        ref_rate: float,
        dt: float,
        z: list[float] | None = None,
    ) -> float:
        """Advance one period.

        e: error y − y_ref; f0: known drift of the nominal model at the current state;
        ref_rate: ẏ_ref; z: normalised observer inputs (needed with an observer).
        """
        if self.observer is not None:
            if z is None:
                raise ValueError("SMC-SO needs observer inputs z")
            flat = self._z_flat
            for i, value in enumerate(z):
                flat[i] = value
            self.observer._last = None  # the kernel moves the layer: no h to reuse
        return self._step(self.arrays, self._e, self._f0, self._z, e, f0, ref_rate, dt)
