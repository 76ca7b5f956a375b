"""The improved-RBF observer's rules, compiled (numba), on fixed-capacity arrays.

M observers' hidden layers are ``c`` (M, capacity, dim) centres and ``w`` (M, capacity)
weights; column j has ``n`` active units in slots ``0 .. n−1``, *in the order of the
paper's unit list* (append on add; a merge deletes both units and appends the midpoint),
so sums, ties of the nearest unit and "the first unit closer than ω₁" are taken in that
order. Free slots hold a far-away :data:`SENTINEL` centre and a zero weight. The
functions take the whole arrays and the column index j (a view per column would cost two
atomic reference-count updates, more than the arithmetic). :class:`~wecs_service.control.
observer.RBFObserver` (one observer) and ``wecs_experiments.batch_observer`` (one per
robot and loop) both run these functions, so the single-robot controller and the batch
simulator learn with the same arithmetic.

The rules (paper eq. 16–20 and 38; signs and the squared norm as in
:mod:`wecs_service.control.observer`): eq. 16 activations and F̂ = Ŵᵀh (eq. 20); the
normalised, σ-modified, projected weight law with clipped s (eq. 38); eq. 17 add-or-move
of the winner; eq. 18 merge of the moved unit with the first unit closer than ω₁.
Distances are compared squared (d² > δ_add², d² < ω₁², the nearest unit is the first
smallest d²) where the paper compares distances: the same decisions but when two
distances are within ~1e-16 of each other or of a threshold.

These functions read nothing from other files, so numba's on-disk cache (``cache=True``,
keyed on the file that holds a function) stays valid; the kernels that call them (the
control laws', ``law_kernels.py``, and the batch's) are dropped from the cache when this
file changes (:mod:`wecs_service.kernel_cache`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

if TYPE_CHECKING:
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


class ObserverArrays(NamedTuple):
    """The hidden layers of M observers of one :class:`ObserverConfig` (the layout above):
    what an observer keeps between periods, and its scratch."""

    c: Array  #: centres (M, capacity, dim), normalised input units
    w: Array  #: weights (M, capacity), units of F
    n: IntArray  #: active units per column (M,)
    added: IntArray  #: units added so far per column (M,)
    merged: IntArray  #: merges so far per column (M,)
    h: Array  #: activations of the last estimate (M, capacity)
    d2: Array  #: squared distances of the last estimate (M, capacity)
    cfg: Array  #: the constants (:func:`config_vector`)


def observer_arrays(cfg: ObserverConfig, columns: int) -> ObserverArrays:
    """M = ``columns`` observers, each with one unit at the origin of weight 0 (F̂ = 0)."""
    cap = cfg.max_neurons
    o = ObserverArrays(np.empty((columns, cap, cfg.n_inputs)), np.empty((columns, cap)),
                       np.empty(columns, dtype=np.int64), np.empty(columns, dtype=np.int64),
                       np.empty(columns, dtype=np.int64), np.zeros((columns, cap)),
                       np.zeros((columns, cap)), config_vector(cfg))
    observer_reset(o)
    return o


def observer_reset(o: ObserverArrays) -> None:
    """Every column back to one unit at the origin with weight 0, counters at 0."""
    o.c[:] = SENTINEL
    o.c[:, 0, :] = 0.0
    o.w[:] = 0.0
    o.n[:] = 1
    o.added[:] = 0
    o.merged[:] = 0


# The per-column functions take the whole arrays and the column index j (a view per
# column would cost two atomic reference-count updates each, more than the arithmetic).

@njit(cache=True, inline="always")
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


@njit(cache=True, inline="always")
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
            merge_units(c, w, j, n, win, u)
            return n - 1, 0, 1
    return n, 0, 0


@njit(cache=True, inline="always")
def merge_units(c: Array, w: Array, j: int, n: int, p: int, q: int) -> None:
    """Units p, q (of n) of column j → one at their midpoint with the summed weight
    (eq. 18), appended after the others (kept in order); the freed slot gets the
    sentinel."""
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



_loaded = False


def load() -> None:
    """Make every compiled function ready for the argument types the observers pass.

    Numba compiles (≈ 1–2 s, the first time on a machine) or loads from its cache
    (``__pycache__``, a few tenths of a second in a new process) at a function's first
    call. :class:`~wecs_service.control.observer.RBFObserver` and the service core call
    this when they are built, so the cost falls at start-up, never in a control cycle
    (e.g. the first one after a switch to SMC-SO). Calls after the first return at once.
    """
    global _loaded
    if _loaded:
        return
    c, w = np.full((1, 2, 1), SENTINEL), np.zeros((1, 2))
    h, d2, z = np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 1))
    cfg = np.zeros(C_MERGE2 + 1)
    cfg[C_CAP] = 2.0
    estimate_column(c, w, h, d2, 0, 1, z, 0, 1.0)
    update_column(c, w, h, d2, 0, 1, z, 0, 0.0, 1e-3, cfg)
    merge_units(c, w, 0, 2, 0, 1)
    _loaded = True
