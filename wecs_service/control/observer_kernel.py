"""The improved-RBF observer's rules, compiled (numba), on fixed-capacity arrays.

One observer's hidden layer is ``c`` (capacity, dim) centres and ``w`` (capacity,) weights
with ``n`` active units in slots ``0 .. n−1``, *in the order of the paper's unit list*
(append on add; a merge deletes both units and appends the midpoint), so sums, ties of
the nearest unit and "the first unit closer than ω₁" are taken in that order. Free slots
hold a far-away :data:`SENTINEL` centre and a zero weight. :class:`~wecs_service.control.
observer.RBFObserver` (one observer) and ``wecs_experiments.batch_observer`` (one per
robot and loop) both run these functions, so the single-robot controller and the batch
simulator learn with the same arithmetic.

The rules (paper eq. 16–20 and 38; signs and the squared norm as in
:mod:`wecs_service.control.observer`): eq. 16 activations and F̂ = Ŵᵀh (eq. 20); the
normalised, σ-modified, projected weight law with clipped s (eq. 38); eq. 17 add-or-move
of the winner; eq. 18 merge of the moved unit with the first unit closer than ω₁.
A distance is ``sqrt`` of the summed squares, in input order.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

if TYPE_CHECKING:
    from numpy.typing import NDArray

    from wecs_service.control.observer import ObserverConfig

    Array = NDArray[np.float64]

#: Coordinate of an unused slot's centre.
SENTINEL = 1e100
#: Entries of the packed configuration vector (:func:`config_vector`).
(C_INV_2B2, C_GAIN, C_NORMALISED, C_LEARN_MAX, C_LEAKAGE, C_MAX_WEIGHT, C_ADD_DISTANCE,
 C_ADD_ERROR, C_CAP, C_CENTRE_RATE, C_MERGE_DISTANCE) = range(11)


def config_vector(cfg: ObserverConfig) -> Array:
    """The constants of one :class:`ObserverConfig` as a float64 vector (``C_*``)."""
    return np.array([1.0 / (2.0 * cfg.width * cfg.width), cfg.gain, float(cfg.normalised),
                     cfg.learn_error_max, cfg.leakage, cfg.max_weight, cfg.add_distance,
                     cfg.add_error, float(cfg.max_neurons), cfg.centre_rate,
                     cfg.merge_distance])


@njit(cache=True)
def estimate_column(c: Array, w: Array, n: int, z: Array, h: Array, d2: Array,
                    inv_2b2: float) -> float:
    """F̂(z) = Σ_j w_j h_j (eq. 20), h_j = exp(−‖z − c_j‖²/(2b²)) (eq. 16), over the n
    active units (c (capacity, dim), w (capacity,)); h and the squared distances d2 are
    kept for :func:`update_column`."""
    f_hat = 0.0
    for u in range(n):
        acc = 0.0
        for i in range(z.shape[0]):
            diff = z[i] - c[u, i]
            acc += diff * diff
        d2[u] = acc
        hu = math.exp(-acc * inv_2b2)
        h[u] = hu
        f_hat += w[u] * hu
    return f_hat


@njit(cache=True)
def update_column(c: Array, w: Array, n: int, z: Array, s: float, h: Array, d2: Array,
                  dt: float, cfg: Array) -> tuple[int, int, int]:
    """One period of learning (``RBFObserver.update``) at the h, d2 of
    :func:`estimate_column`: weights (eq. 38), then structure (eq. 17–18).

    Returns the new unit count and whether a unit was added, merged (0/1)."""
    # weight law: Ŵ ← Ŵ + Γ dt/max(Σh², 0.1) (h sat(s) − σ Ŵ), projected on |w| ≤ lim
    lim = cfg[C_MAX_WEIGHT]
    g = cfg[C_GAIN] * dt
    if cfg[C_NORMALISED] != 0.0:
        h2 = 0.0
        for u in range(n):
            h2 += h[u] * h[u]
        g /= 0.1 if 0.1 > h2 else h2
    sig = cfg[C_LEAKAGE]
    s_max = cfg[C_LEARN_MAX]
    s_learn = s if s < s_max else s_max
    s_learn = s_learn if s_learn > -s_max else -s_max
    for u in range(n):
        wu = w[u]
        wu += g * (h[u] * s_learn - sig * wu)
        wu = wu if wu < lim else lim
        w[u] = wu if wu > -lim else -lim
    # eq. 17: the nearest unit (the first of equally near ones)
    win = 0
    nearest = math.sqrt(d2[0])
    for u in range(1, n):
        d = math.sqrt(d2[u])
        if d < nearest:
            win, nearest = u, d
    dim = z.shape[0]
    if nearest > cfg[C_ADD_DISTANCE] and abs(s) > cfg[C_ADD_ERROR] and n < cfg[C_CAP]:
        for i in range(dim):
            c[n, i] = z[i]
        w[n] = 0.0
        return n + 1, 1, 0
    rate = cfg[C_CENTRE_RATE]
    for i in range(dim):
        c[win, i] = c[win, i] + rate * (z[i] - c[win, i])
    # eq. 18: merge the moved unit with the first other unit closer than ω₁
    for u in range(n):
        if u == win:
            continue
        acc = 0.0
        for i in range(dim):
            diff = c[win, i] - c[u, i]
            acc += diff * diff
        if math.sqrt(acc) < cfg[C_MERGE_DISTANCE]:
            merge_units(c, w, n, win, u)
            return n - 1, 0, 1
    return n, 0, 0


@njit(cache=True)
def merge_units(c: Array, w: Array, n: int, p: int, q: int) -> None:
    """Units p, q (of n) → one at their midpoint with the summed weight (eq. 18),
    appended after the others (kept in order); the freed slot gets the sentinel."""
    dim = c.shape[1]
    mid = np.empty(dim)
    for i in range(dim):
        mid[i] = (c[p, i] + c[q, i]) / 2.0
    wsum = w[p] + w[q]
    dst = 0
    for u in range(n):
        if u == p or u == q:
            continue
        for i in range(dim):
            c[dst, i] = c[u, i]
        w[dst] = w[u]
        dst += 1
    for i in range(dim):
        c[dst, i] = mid[i]
        c[dst + 1, i] = SENTINEL
    w[dst] = wsum
    w[dst + 1] = 0.0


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
    c, w = np.full((2, 1), SENTINEL), np.zeros(2)
    h, d2, z = np.zeros(2), np.zeros(2), np.zeros(1)
    cfg = np.zeros(C_MERGE_DISTANCE + 1)
    cfg[C_CAP] = 2.0
    estimate_column(c, w, 1, z, h, d2, 1.0)
    update_column(c, w, 1, z, 0.0, h, d2, 1e-3, cfg)
    merge_units(c, w, 2, 0, 1)
    _loaded = True
