"""The improved-RBF observer of ``wecs_service.control.observer``, over M columns at once.

Each column is one :class:`~wecs_service.control.observer.RBFObserver` with its own
hidden layer, in fixed-capacity arrays: centres (M, N_max, dim) and weights (M, N_max),
with ``n`` (M,) active units per column. Column j's units are slots ``0 .. n[j]−1`` *in
the scalar list's order* (append on add; a merge deletes both units and appends the
midpoint), so sums, ties of the nearest unit and the "first unit closer than ω₁" are
taken in the same order as the scalar code. Free slots hold a far-away sentinel centre
and a zero weight. The per-column rules are compiled (numba) and loop over the column's
active units only, in the scalar code's order of operations:

eq. 16 activations, F̂ = Ŵᵀh (eq. 20); the normalised, σ-modified, projected weight law
with clipped s (eq. 38); eq. 17 add-or-move of the winner; eq. 18 merge of the moved
unit with the first unit closer than ω₁.

Departure (rounding level): distances are compared squared (d² > δ_add², d² < ω₁², the
nearest unit is the first smallest d²) where the scalar code compares ``math.dist``, so
a decision can differ only when two distances are within ~1e-16 of each other or of the
threshold.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from wecs_service.control.observer import ObserverConfig

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Coordinate of an unused slot's centre.
SENTINEL = 1e100
#: Entries of the packed configuration vector (:func:`config_vector`).
#: (C_ADD2, C_MERGE2: the squared distances δ_add², ω₁²)
(C_INV_2B2, C_GAIN, C_NORMALISED, C_LEARN_MAX, C_LEAKAGE, C_MAX_WEIGHT, C_ADD2,
 C_ADD_ERROR, C_CAP, C_CENTRE_RATE, C_MERGE2) = range(11)


def config_vector(cfg: ObserverConfig) -> Array:
    """The constants of one :class:`ObserverConfig` as a float64 vector (``C_*``)."""
    return np.array([1.0 / (2.0 * cfg.width * cfg.width), cfg.gain, float(cfg.normalised),
                     cfg.learn_error_max, cfg.leakage, cfg.max_weight,
                     cfg.add_distance * cfg.add_distance, cfg.add_error,
                     float(cfg.max_neurons), cfg.centre_rate,
                     cfg.merge_distance * cfg.merge_distance])


# The per-column functions take the whole arrays and the column index j (a view per
# column would cost two atomic reference-count updates each, more than the arithmetic).

@njit(cache=True)
def estimate_column(c: Array, w: Array, h: Array, d2: Array, j: int, n: int, z: Array,
                    zj: int, inv_2b2: float) -> float:
    """F̂(z) = Σ_u w_u h_u (eq. 20), h_u = exp(−‖z − c_u‖²/(2b²)) (eq. 16), over the n
    active units of column j (c (M, N_max, dim), w (M, N_max)), z = z[zj] (dim,); h and
    the squared distances d2 (M, N_max) are kept for :func:`update_column`."""
    f_hat = 0.0
    for u in range(n):
        acc = 0.0
        for i in range(z.shape[1]):
            diff = z[zj, i] - c[j, u, i]
            acc += diff * diff
        d2[j, u] = acc
        hu = math.exp(-acc * inv_2b2)
        h[j, u] = hu
        f_hat += w[j, u] * hu
    return f_hat


@njit(cache=True)
def update_column(c: Array, w: Array, h: Array, d2: Array, j: int, n: int, z: Array,
                  zj: int, s: float, dt: float, cfg: Array) -> tuple[int, int, int]:
    """One period of learning of column j (``RBFObserver.update``) at the h, d2 of
    :func:`estimate_column`: weights (eq. 38), then structure (eq. 17–18).

    Returns the new unit count and whether a unit was added, merged (0/1)."""
    # weight law: Ŵ ← Ŵ + Γ dt/max(Σh², 0.1) (h sat(s) − σ Ŵ), projected on |w| ≤ lim
    lim = cfg[C_MAX_WEIGHT]
    g = cfg[C_GAIN] * dt
    if cfg[C_NORMALISED] != 0.0:
        h2 = 0.0
        for u in range(n):
            h2 += h[j, u] * h[j, u]
        g /= 0.1 if 0.1 > h2 else h2
    sig = cfg[C_LEAKAGE]
    s_max = cfg[C_LEARN_MAX]
    s_learn = s if s < s_max else s_max
    s_learn = s_learn if s_learn > -s_max else -s_max
    for u in range(n):
        wu = w[j, u]
        wu += g * (h[j, u] * s_learn - sig * wu)
        wu = wu if wu < lim else lim
        w[j, u] = wu if wu > -lim else -lim
    # eq. 17: the nearest unit (the first of equally near ones)
    win = 0
    for u in range(1, n):
        if d2[j, u] < d2[j, win]:
            win = u
    dim = z.shape[1]
    if d2[j, win] > cfg[C_ADD2] and abs(s) > cfg[C_ADD_ERROR] and n < cfg[C_CAP]:
        for i in range(dim):
            c[j, n, i] = z[zj, i]
        w[j, n] = 0.0
        return n + 1, 1, 0
    rate = cfg[C_CENTRE_RATE]
    for i in range(dim):
        c[j, win, i] = c[j, win, i] + rate * (z[zj, i] - c[j, win, i])
    # eq. 18: merge the moved unit with the first other unit closer than ω₁
    for u in range(n):
        if u == win:
            continue
        acc = 0.0
        for i in range(dim):
            diff = c[j, win, i] - c[j, u, i]
            acc += diff * diff
        if acc < cfg[C_MERGE2]:
            _merge(c, w, j, n, win, u)
            return n - 1, 0, 1
    return n, 0, 0


@njit(cache=True)
def _merge(c: Array, w: Array, j: int, n: int, p: int, q: int) -> None:
    """Units p, q of column j → one at their midpoint with the summed weight, appended
    after the others (kept in order), as ``RBFObserver.merge``."""
    dim = c.shape[2]
    mid = np.empty(dim)
    for i in range(dim):
        mid[i] = (c[j, p, i] + c[j, q, i]) / 2.0
    wsum = w[j, p] + w[j, q]
    dst = 0
    for u in range(n):
        if u == p or u == q:
            continue
        for i in range(dim):
            c[j, dst, i] = c[j, u, i]
        w[j, dst] = w[j, u]
        dst += 1
    for i in range(dim):
        c[j, dst, i] = mid[i]
        c[j, dst + 1, i] = SENTINEL
    w[j, dst] = wsum
    w[j, dst + 1] = 0.0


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
        self.cfg = config_vector(config)
        self.c = np.full((columns, self.cap, config.n_inputs), SENTINEL)
        self.w = np.zeros((columns, self.cap))
        self.n = np.ones(columns, dtype=np.int64)
        self.c[:, 0, :] = 0.0  # the initial unit at the origin, weight 0
        self.added = np.zeros(columns, dtype=np.int64)
        self.merged = np.zeros(columns, dtype=np.int64)
        self.h = np.zeros((columns, self.cap))  #: activations of the last estimate
        self.d2 = np.zeros((columns, self.cap))  #: squared distances of the last estimate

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
