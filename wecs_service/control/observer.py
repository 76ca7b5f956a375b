"""State observer on an improved RBF network (paper eq. 15–20 and 38).

The observer estimates the part F of a loop's dynamics that the nominal model misses
(load torque, roadway, parameter error): F̂ = Ŵᵀ h(z) (eq. 20) with Gaussian units
h_j = exp(−‖z − c_j‖²/(2 b²)) (eq. 16; the paper's norm is squared here, as in every RBF
network — the unsquared norm of eq. 16 is a typesetting slip). Inputs z are normalised
to about ±1 by the caller so that distances mean something.

"Improved" (paper §3.1): the hidden layer grows and shrinks with the data.

- eq. 17: for each sample the nearest centre l = argmin_j ‖z − c_j‖ is found. If it is
  farther than ``add_distance`` and the sliding variable is large (|s| > ``add_error``),
  a unit is added at z with weight 0 (F̂ stays continuous), up to ``max_neurons``.
  Otherwise the winner moves a little toward the sample (competitive learning), which
  is what lets two centres drift close enough to merge.
- eq. 18: two centres closer than ``merge_distance`` (ω₁) merge into their midpoint
  with the summed weight (their joint output near them is preserved).

Weight law (eq. 38, with the sign of docs/model.md, slip 8): Ŵ̇ = Γ·(h·s − σ·Ŵ), with s
clipped to ±``learn_error_max`` in the law (a bounded-adaptation variant: see the field).
With the control u = (… − F̂ …)/g the closed loop is ṡ = F − F̂ − …, so
V = s²/2 + W̃ᵀW̃/(2Γ) decreases for Ŵ̇ = +Γ h s; the paper writes +F̂ in eq. 37, i.e. F
with the other sign. The σ-modification (σ > 0) keeps the weights bounded without
persistent excitation; each weight is also projected onto |w| ≤ ``max_weight``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np

from wecs_service.control.observer_kernel import (
    SENTINEL,
    estimate_column,
    merge_units,
    observer_arrays,
    update_column,
)
from wecs_service.control.observer_kernel import load as load_kernels


def entry_point(kernel: Any, *args: Any) -> Callable[..., Any]:
    """The machine code of numba ``kernel`` for the types of ``args``, callable directly.

    Calling a numba dispatcher types every argument and selects an overload on each call
    (≈ 40 % of the cost of an :func:`estimate_column` call). An observer always
    passes the same types (its own arrays, Python ints and floats), so it resolves the
    overload once, here, and calls its entry point: the same compiled function, which
    still unboxes (and checks) every argument.
    """
    kernel(*args)  # compiled, or loaded from numba's cache, for these types
    return kernel.overloads[tuple(numba.typeof(a) for a in args)].entry_point


@dataclass(frozen=True)
class ObserverConfig:
    """Structure and learning constants of one RBF observer."""

    #: number of (normalised) inputs
    n_inputs: int = 3
    #: Gaussian width b, in normalised input units
    width: float = 0.6
    #: eq. 17: add a unit when the nearest centre is farther than this
    add_distance: float = 0.5
    #: ... and |s| exceeds this (units of s)
    add_error: float = 0.02
    #: eq. 18: merge two centres closer than ω₁
    merge_distance: float = 0.2
    #: N_max
    max_neurons: int = 16
    #: adaptation gain Γ (units of F per unit of s per second)
    gain: float = 100.0
    #: σ-modification, 1/s (relative to Γ)
    leakage: float = 1e-3
    #: winner's step toward the sample per update (dimensionless)
    centre_rate: float = 2e-4
    #: projection bound on every weight, units of F
    max_weight: float = 1e3
    #: bound on the s that drives the weight law, units of s: the weights learn from
    #: sat(s/s_max)·s_max, so the large s of a reaching phase (a reference step) does
    #: not wind the weights up — they learn the steady mismatch, not the transient
    learn_error_max: float = 0.3
    #: normalise the weight law by Σh² (normalised gradient), so the loop's adaptation
    #: gain is Γ whatever the number of overlapping units (see module docstring)
    normalised: bool = True


class RBFObserver:
    """An RBF network with growing/merging hidden layer and adaptive weights.

    Explicit state: the hidden layer in fixed-capacity arrays (``max_neurons`` slots, the
    first :attr:`n_neurons` active, in unit-list order) that the compiled rules of
    :mod:`wecs_service.control.observer_kernel` update in place; :attr:`centres` and
    :attr:`weights` read and set them as lists. Call :meth:`estimate` with the current
    input to get F̂, then :meth:`update` with the same input and the sliding variable s
    once per control period.
    """

    def __init__(self, config: ObserverConfig, initial_centre: list[float] | None = None) -> None:
        self.config = config
        first = initial_centre if initial_centre is not None else [0.0] * config.n_inputs
        if len(first) != config.n_inputs:
            raise ValueError("initial centre has the wrong dimension")
        self._initial_centre = [float(x) for x in first]
        self._inv_2b2 = 1.0 / (2.0 * config.width * config.width)
        load_kernels()  # the compiled rules, ready before the first control period
        #: the hidden layer: one column of the kernels' layout (also what
        #: :class:`~wecs_service.control.laws.SlidingModeLaw` steps with SMC-SO)
        self.arrays = observer_arrays(config, 1)
        a = self.arrays
        self._c, self._w, self._h, self._d2, self._cfg = a.c, a.w, a.h, a.d2, a.cfg
        self._z = np.zeros((1, config.n_inputs))  # the input of the last estimate
        self._bind()
        self._last: list[float] | None = None
        """The input (object) of the last :meth:`estimate`, whose h the update reuses."""
        self.reset()

    _DERIVED = ("_z_flat", "_estimate_column", "_update_column")
    """Attributes :meth:`_bind` derives from the others (not pickled or copied)."""

    def _bind(self) -> None:
        """The flat view of the input array and the kernels' entry points."""
        cap, dim = self.config.max_neurons, self.config.n_inputs
        # z is written through a flat view: loading it this way takes half the time of
        # setting the array's items (no index tuple, no numpy scalar conversion)
        self._z_flat = self._z.data.cast("B").cast("d")
        # the kernels, resolved for the argument types this observer passes (on a scratch
        # column, so that the observer's state is not touched)
        scratch = (np.full((1, cap, dim), SENTINEL), np.zeros((1, cap)), np.zeros((1, cap)),
                   np.zeros((1, cap)))
        self._estimate_column: Callable[..., float] = entry_point(
            estimate_column, *scratch, 0, 1, self._z, 0, self._inv_2b2)
        self._update_column: Callable[..., tuple[int, int, int]] = entry_point(
            update_column, *scratch, 0, 1, self._z, 0, 0.0, 1e-3, self._cfg)

    def __getstate__(self) -> dict[str, Any]:
        """The state to pickle or copy: everything but what :meth:`_bind` derives (a
        memoryview and compiled entry points cannot be pickled)."""
        state = self.__dict__.copy()
        for name in self._DERIVED:
            del state[name]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._bind()

    def reset(self) -> None:
        """Back to one unit at the initial centre with weight 0 (F̂ = 0)."""
        self.centres = [self._initial_centre]
        self.weights = [0.0]
        self.arrays.added[0] = 0
        self.arrays.merged[0] = 0

    @property
    def _n(self) -> int:
        return int(self.arrays.n[0])

    @property
    def added(self) -> int:
        """Units added (eq. 17) since the last :meth:`reset`."""
        return int(self.arrays.added[0])

    @property
    def merged(self) -> int:
        """Merges (eq. 18) since the last :meth:`reset`."""
        return int(self.arrays.merged[0])

    @property
    def n_neurons(self) -> int:
        return self._n

    @property
    def centres(self) -> list[list[float]]:
        """The active units' centres, in unit order (a copy)."""
        return self._c[0, : self._n].tolist()

    @centres.setter
    def centres(self, centres: list[list[float]]) -> None:
        n = len(centres)
        if not 1 <= n <= self.config.max_neurons:
            raise ValueError(f"1..{self.config.max_neurons} units, got {n}")
        self._c[0] = SENTINEL
        self._c[0, :n] = centres
        self._w[0, n:] = 0.0
        self.arrays.n[0] = n
        self._last = None

    @property
    def weights(self) -> list[float]:
        """The active units' weights, in unit order (a copy)."""
        return self._w[0, : self._n].tolist()

    @weights.setter
    def weights(self, weights: list[float]) -> None:
        if len(weights) != self._n:
            raise ValueError(f"{self._n} weights expected, got {len(weights)}")
        self._w[0, : self._n] = weights

    def _load(self, z: list[float]) -> None:
        flat = self._z_flat
        for i, value in enumerate(z):
            flat[i] = value

    def activations(self, z: list[float]) -> list[float]:
        """h_j(z) for every unit (eq. 16)."""
        self._load(z)
        self._estimate_column(self._c, self._w, self._h, self._d2, 0, self._n, self._z, 0,
                              self._inv_2b2)
        self._last = None
        return self._h[0, : self._n].tolist()

    def estimate(self, z: list[float]) -> float:
        """F̂(z) = Ŵᵀ h(z) (eq. 20); remembers h(z) for the following :meth:`update`."""
        flat = self._z_flat  # self._load(z), inlined: this runs three times a period
        for i, value in enumerate(z):
            flat[i] = value
        self._last = z
        return self._estimate_column(self._c, self._w, self._h, self._d2, 0, self._n,
                                     self._z, 0, self._inv_2b2)

    def update(self, z: list[float], s: float, dt: float) -> None:
        """One period of learning: weights (eq. 38) at h(z), then structure (eq. 17–18).

        The weights learn with the same h(z) that produced F̂ this period (reused from
        :meth:`estimate` when z is the same object), then the hidden layer grows, moves
        or merges.
        """
        if self._last is not z:
            self.estimate(z)
        self._last = None
        # (s, dt: the entry point converts them to float64 as float() would)
        a = self.arrays
        a.n[0], added, merged = self._update_column(self._c, self._w, self._h, self._d2,
                                                    0, self._n, self._z, 0, s, dt, self._cfg)
        a.added[0] += added
        a.merged[0] += merged

    def merge(self, p: int, q: int) -> None:
        """Replace units p and q by one at their midpoint with the summed weight (eq. 18)."""
        n = self._n
        if not (0 <= p < n and 0 <= q < n and p != q):
            raise ValueError(f"units {p} and {q}: two different units of 0..{n - 1}")
        merge_units(self._c, self._w, 0, n, p, q)
        self.arrays.n[0] = n - 1
        self._last = None
        self.arrays.merged[0] += 1
