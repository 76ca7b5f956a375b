"""The improved-RBF observer of ``wecs_service.control.observer``, over M columns at once.

Each column is one :class:`~wecs_service.control.observer.RBFObserver` with its own
hidden layer. The variable layer lives in fixed-capacity arrays: centres (dim, N_max, M)
and weights (N_max, M), with ``n`` (M,) active units per column. Column j's units are
slots ``0 .. n[j]−1`` *in the scalar list's order* (append on add; a merge deletes both
units and appends the midpoint), so sums, ``argmin`` ties and the "first unit closer
than ω₁" are taken in the same order as the scalar code. Free slots hold a far-away
sentinel centre (their Gaussian is exactly 0) and a zero weight, so the sums over all
slots equal the sums over the active units.

The rules are the scalar ones: eq. 16 activations, F̂ = Ŵᵀh; the normalised,
σ-modified, projected weight law with clipped s; eq. 17 add-or-move of the winner; eq.
18 merge of the moved unit with the first unit closer than ω₁. Departure (rounding
level): distances are compared squared (d² > δ_add² instead of ``math.dist(z, c) >
δ_add``), which can differ only when a distance is within ~1e-16 of a threshold.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from wecs_service.control.observer import ObserverConfig

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Coordinate of an unused slot's centre (its Gaussian underflows to exactly 0).
SENTINEL = 1e100


class BatchRBF:
    """M independent RBF observers with one :class:`ObserverConfig`."""

    def __init__(self, config: ObserverConfig, columns: int) -> None:
        self.config = config
        self.m = columns
        self.cap = config.max_neurons
        self._inv_2b2 = 1.0 / (2.0 * config.width * config.width)
        self._add2 = config.add_distance * config.add_distance
        self._merge2 = config.merge_distance * config.merge_distance
        self._cols = np.arange(columns)
        self.centres = np.full((config.n_inputs, self.cap, columns), SENTINEL)
        self.weights = np.zeros((self.cap, columns))
        self.n = np.ones(columns, dtype=np.int64)
        self.centres[:, 0, :] = 0.0  # the initial unit at the origin, weight 0
        self.added = np.zeros(columns, dtype=np.int64)
        self.merged = np.zeros(columns, dtype=np.int64)
        # merge screening: while the centres' summed movement since the last exact check
        # (drift) stays below gap = (closest pair's distance − ω₁), no unit can have come
        # within ω₁ of another, so the exact eq. 18 check is skipped (same result)
        self._gap = np.full(columns, np.inf)
        self._drift = np.zeros(columns)
        self._h: Array | None = None
        self._d2: Array | None = None

    @property
    def k(self) -> int:
        """Slots in use by the fullest column (the arrays are sliced to it)."""
        return int(self.n.max())

    def estimate(self, z: Array) -> Array:
        """F̂(z) (M,) for inputs z (dim, M); keeps h and the distances for :meth:`update`."""
        k = self.k
        c = self.centres[:, :k]
        diff = z[0] - c[0]
        d2 = diff * diff
        for i in range(1, z.shape[0]):
            diff = z[i] - c[i]
            d2 += diff * diff
        h = np.exp(-d2 * self._inv_2b2)
        self._h, self._d2 = h, d2
        out: Array = np.sum(self.weights[:k] * h, axis=0)
        return out

    def update(self, z: Array, s: Array, dt: float, active: NDArray[np.bool_]) -> None:
        """One period of learning in the columns where ``active``: weights, then structure.

        z: the inputs of the last :meth:`estimate`; s: the sliding variable (M,).
        """
        cfg = self.config
        h, d2 = self._h, self._d2
        assert h is not None and d2 is not None, "estimate() first"
        k = h.shape[0]
        lim = cfg.max_weight
        g = cfg.gain * dt
        if cfg.normalised:
            g = g / np.maximum(np.sum(h * h, axis=0), 0.1)
        s_learn = np.clip(s, -cfg.learn_error_max, cfg.learn_error_max)
        w = self.weights[:k]
        new = w + g * (h * s_learn - cfg.leakage * w)
        new = np.where(new < lim, new, lim)
        new = np.where(new > -lim, new, -lim)
        self.weights[:k] = np.where(active, new, w)
        self._h = self._d2 = None
        self._structure(z, s, d2, active)

    def _structure(self, z: Array, s: Array, d2: Array, active: NDArray[np.bool_]) -> None:
        cfg = self.config
        cols = self._cols
        win = np.argmin(d2, axis=0)
        add = active & (d2[win, cols] > self._add2) & (np.abs(s) > cfg.add_error) & (
            self.n < self.cap)
        dwin = np.sqrt(d2[win, cols])
        if add.any():
            ac = cols[add]
            slot = self.n[ac]
            self.centres[:, slot, ac] = z[:, ac]
            self.weights[slot, ac] = 0.0
            self.n[ac] += 1
            self.added[ac] += 1
            # the new unit is at least dwin from every other one
            self._gap[ac] = np.minimum(self._gap[ac] - self._drift[ac],
                                       dwin[ac] - cfg.merge_distance)
            self._drift[ac] = 0.0
        move = active & ~add
        self._drift += np.where(move, cfg.centre_rate * dwin, 0.0)
        check = move & ~(self._drift < self._gap - 1e-9)
        mc = cols[move]
        if mc.size == 0:
            return
        wm = win[move]
        cw = self.centres[:, wm, mc]
        cw = cw + cfg.centre_rate * (z[:, mc] - cw)
        self.centres[:, wm, mc] = cw
        sel = check[mc]
        if sel.any():
            self._merge_close(mc[sel], wm[sel], cw[:, sel])
            self._reset_gap(mc[sel])

    def _merge_close(self, mc: IntArray, wm: IntArray, cw: Array) -> None:
        """Merge each moved unit with the first other unit closer than ω₁ (eq. 18)."""
        k = self.k
        c = self.centres[:, :k, mc]
        diff = c[0] - cw[0]
        dm2 = diff * diff
        for i in range(1, c.shape[0]):
            diff = c[i] - cw[i]
            dm2 += diff * diff
        close = dm2 < self._merge2
        close[wm, np.arange(mc.size)] = False
        hit = close.any(axis=0)
        if not hit.any():
            return
        first = np.argmax(close, axis=0)
        for col, p, q in zip(mc[hit], wm[hit], first[hit], strict=True):
            self._merge(int(col), int(p), int(q))

    def _reset_gap(self, cols: IntArray) -> None:
        """Exact closest-pair distance − ω₁ of these columns; their drift restarts at 0."""
        k = self.k
        c = self.centres[:, :k, cols]  # (dim, k, m)
        diff = c[:, :, None, :] - c[:, None, :, :]
        dist = np.sqrt(np.sum(diff * diff, axis=0))  # (k, k, m)
        dist[np.arange(k), np.arange(k)] = np.inf
        unused = np.arange(k)[:, None] >= self.n[cols][None, :]  # (k, m)
        dist[unused[:, None, :] | unused[None, :, :]] = np.inf
        self._gap[cols] = dist.min(axis=(0, 1)) - self.config.merge_distance
        self._drift[cols] = 0.0

    def _merge(self, col: int, p: int, q: int) -> None:
        """Units p, q of column ``col`` → one at their midpoint with the summed weight."""
        n = int(self.n[col])
        c = self.centres[:, :n, col]
        w = self.weights[:n, col]
        mid = (c[:, p] + c[:, q]) / 2.0
        wsum = w[p] + w[q]
        keep = [j for j in range(n) if j not in (p, q)]
        new_c = np.concatenate((c[:, keep], mid[:, None]), axis=1)
        new_w = np.concatenate((w[keep], [wsum]))
        self.centres[:, :n, col] = SENTINEL
        self.weights[:n, col] = 0.0
        self.centres[:, : n - 1, col] = new_c
        self.weights[: n - 1, col] = new_w
        self.n[col] = n - 1
        self.merged[col] += 1
