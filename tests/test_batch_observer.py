"""BatchRBF (fixed-capacity arrays + active counts) against the scalar RBFObserver.

Two input sequences: the observers' own inputs recorded from a scalar SMC-SO run, and a
synthetic random walk with a small capacity and a fast centre rate that makes units be
added, refused at N_max, moved and merged many times. After every step the batch's
active units (count, order, centres, weights) must be the scalar list's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from wecs_experiments.batch_observer import SENTINEL, BatchRBF
from wecs_experiments.runner import run_direct
from wecs_service.control.observer import ObserverConfig, RBFObserver
from wecs_service.control.walking import HEADING_OBSERVER, SPEED_OBSERVER, WalkingController
from wecs_service.scenario import load_scenario


def _compare(batch: BatchRBF, col: int, ref: RBFObserver) -> None:
    n = int(batch.n[col])
    assert n == ref.n_neurons <= batch.cap
    np.testing.assert_allclose(batch.centres[:, :n, col].T, np.array(ref.centres),
                               rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(batch.weights[:n, col], ref.weights, rtol=1e-9, atol=1e-12)
    assert np.all(batch.centres[:, n:, col] == SENTINEL)
    assert np.all(batch.weights[n:, col] == 0.0)
    assert (batch.added[col], batch.merged[col]) == (ref.added, ref.merged)


def _replay(config: ObserverConfig, seqs: list[list[tuple[list[float], float, bool]]],
            dt: float) -> tuple[int, int]:
    """Feed every column its sequence (z, s, learn?); compare after every step."""
    m = len(seqs)
    batch = BatchRBF(config, m)
    refs = [RBFObserver(config) for _ in range(m)]
    steps = min(len(s) for s in seqs)
    for k in range(steps):
        z = np.array([seqs[j][k][0] for j in range(m)]).T
        s = np.array([seqs[j][k][1] for j in range(m)])
        active = np.array([seqs[j][k][2] for j in range(m)])
        f = batch.estimate(z)
        for j, ref in enumerate(refs):
            assert f[j] == pytest.approx(ref.estimate(list(z[:, j])), rel=1e-9, abs=1e-12)
            if active[j]:
                ref.update(list(z[:, j]), float(s[j]), dt)
        batch.update(z, s, dt, active)
        assert int(batch.n.max()) <= config.max_neurons
        for j, ref in enumerate(refs):
            _compare(batch, j, ref)
    return int(batch.added.sum()), int(batch.merged.sum())


def test_recorded_smc_so_inputs(monkeypatch: pytest.MonkeyPatch) -> None:
    """The three observers' inputs (z, s) of a scalar curve run, replayed period by
    period (every period learns)."""
    log: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    def recorded(original: Any) -> Any:
        def step(self: WalkingController, *args: Any) -> Any:
            out = original(self, *args)
            ca = self.arrays
            log.append((ca.z.copy(), ca.smc_speed.s.copy(), ca.z_h.copy(),
                        ca.smc_heading.s.copy()))
            return out
        return step

    for name in ("step", "step_path"):
        monkeypatch.setattr(WalkingController, name, recorded(getattr(WalkingController, name)))
    run_direct(load_scenario("curve"), "smc-so", duration_s=4.0)
    monkeypatch.undo()
    assert len(log) == 4000
    speed = [[(z[j].tolist(), float(s[j]), True) for z, s, _, _ in log] for j in range(2)]
    heading = [[(z_h[0].tolist(), float(s_h[0]), True) for _, _, z_h, s_h in log]]
    added, _ = _replay(SPEED_OBSERVER, speed, 1e-3)
    assert added >= 4  # the speed observers grow during the run
    _replay(HEADING_OBSERVER, heading, 1e-3)


def test_synthetic_add_refuse_move_merge() -> None:
    """Small N_max, fast centre moves: adds, refusals at capacity and merges all occur."""
    cfg = ObserverConfig(max_neurons=5, add_distance=0.45, merge_distance=0.4,
                         centre_rate=0.2, add_error=0.01, gain=50.0)
    rng = np.random.default_rng(11)
    seqs = []
    for j in range(6):
        z = np.zeros(3)
        seq = []
        for k in range(1500):
            z = 0.97 * z + rng.normal(0.0, 0.12 + 0.02 * j, 3)
            s = float(rng.normal(0.0, 0.2))
            seq.append((z.tolist(), s, bool(k % 7 != 3)))  # some steps held
        seqs.append(seq)
    added, merged = _replay(cfg, seqs, 1e-3)
    assert added > 20 and merged > 5
