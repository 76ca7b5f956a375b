"""The improved-RBF observer of ``wecs_service.control.observer``, over M columns at once.

Each column is one :class:`~wecs_service.control.observer.RBFObserver` with its own
hidden layer, in fixed-capacity arrays: centres (M, N_max, dim) and weights (M, N_max),
with ``n`` (M,) active units per column, run by the same compiled rules as the single
observer (:mod:`wecs_service.control.observer_kernel`: eq. 16–20 and 38, the layout and
the squared-distance comparisons are described there); this module loops them over the
columns and holds the arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from wecs_experiments.kernel_cache import refresh
from wecs_service.control.observer import ObserverConfig
from wecs_service.control.observer_kernel import (
    C_INV_2B2,
    SENTINEL,
    estimate_column,
    observer_arrays,
    update_column,
)

__all__ = ["SENTINEL", "BatchRBF"]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

@njit(cache=True, nogil=True)
def _estimate_kernel(z: Array, c: Array, w: Array, n: IntArray, h: Array, d2: Array,
                     inv_2b2: float, out: Array) -> None:
    for j in range(c.shape[0]):
        out[j] = estimate_column(c, w, h, d2, j, n[j], z, j, inv_2b2)


@njit(cache=True, nogil=True)
def _update_kernel(z: Array, s: Array, dt: float, active: NDArray[np.bool_], c: Array,
                   w: Array, n: IntArray, added: IntArray, merged: IntArray, h: Array,
                   d2: Array, cfg: Array) -> None:
    for j in range(c.shape[0]):
        if active[j]:
            n[j], a, m = update_column(c, w, h, d2, j, n[j], z, j, s[j], dt, cfg)
            added[j] += a
            merged[j] += m


class BatchRBF:
    """M independent RBF observers with one :class:`ObserverConfig`."""

    def __init__(self, config: ObserverConfig, columns: int) -> None:
        self.config = config
        self.m = columns
        self.cap = config.max_neurons
        #: the hidden layers, each with the initial unit at the origin, weight 0
        self.arrays = observer_arrays(config, columns)
        a = self.arrays
        self.c, self.w, self.n, self.added, self.merged = a.c, a.w, a.n, a.added, a.merged
        self.h, self.d2, self.cfg = a.h, a.d2, a.cfg  #: of the last estimate; constants

    @property
    def centres(self) -> Array:
        """Centres as (dim, N_max, M) (a view)."""
        out: Array = self.c.transpose(2, 1, 0)
        return out

    @property
    def weights(self) -> Array:
        """Weights as (N_max, M) (a view)."""
        out: Array = self.w.T
        return out

    @property
    def k(self) -> int:
        """Slots in use by the fullest column."""
        return int(self.n.max())

    def estimate(self, z: Array) -> Array:
        """F̂(z) (M,) for inputs z (dim, M); keeps h and the distances for :meth:`update`."""
        out = np.empty(self.m)
        _estimate_kernel(np.ascontiguousarray(z.T), self.c, self.w, self.n, self.h, self.d2,
                         float(self.cfg[C_INV_2B2]), out)
        return out

    def update(self, z: Array, s: Array, dt: float, active: NDArray[np.bool_]) -> None:
        """One period of learning in the columns where ``active``: weights, then structure.

        z: the inputs of the last :meth:`estimate` (dim, M); s: the sliding variable (M,).
        """
        _update_kernel(np.ascontiguousarray(z.T), np.ascontiguousarray(s, dtype=float), dt,
                       np.ascontiguousarray(active), self.c, self.w, self.n, self.added,
                       self.merged, self.h, self.d2, self.cfg)


refresh(__name__)
