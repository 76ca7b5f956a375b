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

Weight law (eq. 38, with DESIGN §5's sign): Ŵ̇ = Γ·(h·s − σ·Ŵ), with s clipped to
±``learn_error_max`` in the law (a bounded-adaptation variant: see the field). With the control
u = (… − F̂ …)/g the closed loop is ṡ = F − F̂ − …, so V = s²/2 + W̃ᵀW̃/(2Γ) decreases
for Ŵ̇ = +Γ h s; the paper writes +F̂ in eq. 37, i.e. F with the other sign. The
σ-modification (σ > 0) keeps the weights bounded without persistent excitation; each
weight is also projected onto |w| ≤ ``max_weight``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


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

    Explicit state: ``centres`` (list of input vectors) and ``weights``. Call
    :meth:`estimate` with the current input to get F̂, then :meth:`update` with the
    same input and the sliding variable s once per control period.
    """

    def __init__(self, config: ObserverConfig, initial_centre: list[float] | None = None) -> None:
        self.config = config
        first = initial_centre if initial_centre is not None else [0.0] * config.n_inputs
        if len(first) != config.n_inputs:
            raise ValueError("initial centre has the wrong dimension")
        self._initial_centre = list(first)
        self._inv_2b2 = 1.0 / (2.0 * config.width * config.width)
        self.centres: list[list[float]] = []
        self.weights: list[float] = []
        self.added = 0
        self.merged = 0
        self._last: tuple[list[float], list[float], list[float]] | None = None
        """(z, ‖z − c_j‖², h_j(z)) of the last :meth:`estimate`, for :meth:`update`."""
        self.reset()

    def reset(self) -> None:
        """Back to one unit at the initial centre with weight 0 (F̂ = 0)."""
        self.centres = [list(self._initial_centre)]
        self.weights = [0.0]
        self.added = 0
        self.merged = 0
        self._last = None

    @property
    def n_neurons(self) -> int:
        return len(self.weights)

    def distances2(self, z: list[float]) -> list[float]:
        """‖z − c_j‖² for every unit (the squared norm of eq. 16)."""
        inputs = range(len(z))
        out = []
        for c in self.centres:
            d2 = 0.0
            for i in inputs:
                diff = z[i] - c[i]
                d2 += diff * diff
            out.append(d2)
        return out

    def activations(self, z: list[float]) -> list[float]:
        """h_j(z) for every unit (eq. 16)."""
        k = self._inv_2b2
        exp = math.exp
        return [exp(-d2 * k) for d2 in self.distances2(z)]

    def estimate(self, z: list[float]) -> float:
        """F̂(z) = Ŵᵀ h(z) (eq. 20); remembers h(z) for the following :meth:`update`."""
        d2 = self.distances2(z)
        k = self._inv_2b2
        exp = math.exp
        h = [exp(-x * k) for x in d2]
        self._last = (z, d2, h)
        w = self.weights
        f_hat = 0.0  # summed in unit order, as sum() did up to Python 3.11
        for j in range(len(h)):
            f_hat += w[j] * h[j]
        return f_hat

    def update(self, z: list[float], s: float, dt: float) -> None:
        """One period of learning: weights (eq. 38) at h(z), then structure (eq. 17–18).

        The weights learn with the same h(z) that produced F̂ this period (reused from
        :meth:`estimate` when z is the same), then the hidden layer grows, moves or merges.
        """
        cfg = self.config
        last = self._last
        if last is not None and last[0] is z:
            d2, h = last[1], last[2]
        else:
            d2 = self.distances2(z)
            h = [math.exp(-x * self._inv_2b2) for x in d2]
        self._last = None
        lim = cfg.max_weight
        g = cfg.gain * dt
        if cfg.normalised:
            h2 = 0.0
            for hj in h:
                h2 += hj * hj
            g /= 0.1 if 0.1 > h2 else h2  # max(h2, 0.1)
        sig = cfg.leakage
        s_max = cfg.learn_error_max
        s_learn = s if s < s_max else s_max  # max(-s_max, min(s_max, s))
        s_learn = s_learn if s_learn > -s_max else -s_max
        old = self.weights
        weights = []
        for j in range(len(old)):
            w = old[j]
            w += g * (h[j] * s_learn - sig * w)
            # projection onto |w| <= lim, i.e. max(-lim, min(lim, w)) (also for NaN)
            w = w if w < lim else lim
            weights.append(w if w > -lim else -lim)
        self.weights = weights
        self._adapt_structure(z, s, d2)

    def _adapt_structure(self, z: list[float], s: float, d2: list[float]) -> None:
        """Grow or move the hidden layer (eq. 17–18); ``d2``: ‖z − c_j‖² of every unit."""
        cfg = self.config
        centres = self.centres
        # eq. 17: the nearest centre (the first of equally near ones), from the squared
        # distances eq. 16 already took
        winner, nearest2 = 0, d2[0]
        for j in range(1, len(d2)):
            if d2[j] < nearest2:
                winner, nearest2 = j, d2[j]
        nearest = math.sqrt(nearest2)
        if (
            nearest > cfg.add_distance
            and abs(s) > cfg.add_error
            and len(centres) < cfg.max_neurons
        ):
            centres.append(list(z))
            self.weights.append(0.0)
            self.added += 1
            return
        c = centres[winner]
        rate = cfg.centre_rate
        moved = []
        for i in range(len(z)):
            moved.append(c[i] + rate * (z[i] - c[i]))
        centres[winner] = moved
        self._merge_close(winner)

    def _merge_close(self, moved: int) -> None:
        """Merge the moved unit with any unit closer than ω₁ (eq. 18)."""
        cfg = self.config
        c = self.centres[moved]
        for j, other in enumerate(self.centres):
            if j != moved and math.dist(c, other) < cfg.merge_distance:
                self.merge(moved, j)
                return

    def merge(self, p: int, q: int) -> None:
        """Replace units p and q by one at their midpoint with the summed weight (eq. 18)."""
        mid = [(a + b) / 2.0 for a, b in zip(self.centres[p], self.centres[q], strict=True)]
        w = self.weights[p] + self.weights[q]
        for idx in sorted((p, q), reverse=True):
            del self.centres[idx]
            del self.weights[idx]
        self.centres.append(mid)
        self.weights.append(w)
        self.merged += 1
