"""Single-loop control laws: PID and integral sliding-mode control (pure, explicit state).

Both act on an error e = y − y_ref (measured minus expected, as the paper's eq. 22 and
30 define it) and return a bounded output. Each law keeps its own state (integrator,
filtered derivative, observer) and is advanced once per control period by ``step``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from wecs_service.control.observer import RBFObserver


@dataclass(frozen=True)
class PIDGains:
    """Parallel-form PID gains (the paper's §4.1 gives k_P = 13, k_I = 8, k_D = 0.06)."""

    kp: float
    ki: float
    kd: float
    #: time constant of the derivative's first-order filter, s
    derivative_filter_s: float = 0.005


class PIDLaw:
    """u = −(k_P·e + k_I·∫e + k_D·ė), clamped to ±limit.

    The derivative acts on the filtered error; the integrator stops while the output is
    saturated in the direction the error drives it (conditional integration,
    anti-windup).
    """

    def __init__(self, gains: PIDGains, limit: float) -> None:
        self.gains = gains
        self.limit = limit
        self.integral = 0.0
        self._e_filt: float | None = None
        self.derivative = 0.0
        self.output = 0.0

    def reset(self) -> None:
        self.integral = 0.0
        self._e_filt = None
        self.derivative = 0.0
        self.output = 0.0

    def step(self, e: float, dt: float) -> float:
        g = self.gains
        if self._e_filt is None:
            self._e_filt = e
        alpha = dt / (g.derivative_filter_s + dt)
        e_filt = self._e_filt + alpha * (e - self._e_filt)
        self.derivative = (e_filt - self._e_filt) / dt
        self._e_filt = e_filt
        trial = self.integral + e * dt
        u = -(g.kp * e + g.ki * trial + g.kd * self.derivative)
        lim = self.limit
        if abs(u) > lim and (u > 0) == (-e > 0):
            # saturated and the error pushes further: hold the integrator
            u = -(g.kp * e + g.ki * self.integral + g.kd * self.derivative)
        else:
            self.integral = trial
        self.output = clamp(u, lim)
        return self.output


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


def sat(x: float) -> float:
    """The saturation function: x clipped to [−1, 1]."""
    return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)


def clamp(x: float, lim: float) -> float:
    """x clipped to [−lim, lim]: ``max(-lim, min(lim, x))`` (the same result, NaN → lim
    included) without the cost of two builtin calls per control period."""
    x = x if x < lim else lim
    return x if x > -lim else -lim


class SlidingModeLaw:
    """u = (1/g)·(ẏ_ref − f₀ − F̂ − k₁e − (k₂ + k₃)s − ε·sat(s/Φ)) (eq. 27, 35, 37).

    s = e + k₁∫e (eq. 21, 29). Without an observer (F̂ = 0) this is the paper's SMC
    with the saturated reaching law of eq. 24/32, where k₂s and k₃s of eq. 24 and 27
    add up (docs/model.md, slip 7); with an :class:`RBFObserver` it is SMC-SO (eq. 37–38).
    The output is clamped to ±limit; the integral of e and the observer's weights are held
    while the output is saturated in the direction that would wind them up.
    """

    def __init__(
        self,
        gains: SMCGains,
        g: float,
        limit: float,
        observer: RBFObserver | None = None,
    ) -> None:
        self.gains = gains
        self.g = g
        self.limit = limit
        self.observer = observer
        self.integral = 0.0
        self.s = 0.0
        self.f_hat = 0.0
        self.output = 0.0

    def reset(self) -> None:
        self.integral = 0.0
        self.s = 0.0
        self.f_hat = 0.0
        self.output = 0.0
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
        k = self.gains
        k1, g = k.k1, self.g
        trial = self.integral + e * dt
        s = e + k1 * trial
        obs = self.observer
        if obs is None:
            f_hat = 0.0
        elif z is None:
            raise ValueError("SMC-SO needs observer inputs z")
        else:
            f_hat = obs.estimate(z)
        u = (ref_rate - f0 - f_hat - k1 * e - (k.k2 + k.k3) * s
             - k.eps * sat(s / k.boundary)) / g
        lim = self.limit
        saturated = abs(u) > lim
        if saturated and (u > 0) == (-e * g > 0):
            # saturated and the error keeps pushing: freeze ∫e (anti-windup)
            s = e + k1 * self.integral
        else:
            self.integral = trial
        self.s = s
        # the observer would wind up as well: while the output is saturated in the
        # direction s drives F̂, the weights are held (same rule as for ∫e)
        if obs is not None and z is not None and not (saturated and (u > 0) == (-s * g > 0)):
            obs.update(z, s, dt)
        self.f_hat = f_hat
        if not math.isfinite(u):
            u = 0.0
        self.output = u = clamp(u, lim)
        return u
