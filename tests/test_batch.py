"""The batch simulator (wecs_experiments.batch*) against the single-robot code it mirrors.

Agreement reached (float64, the same noise streams, ``vehicle_sim.sensors.NoiseStreams``):
trajectories within ~1e-15 m, motor speeds ~1e-15 rad/s, valve commands ~1e-14 V,
identical neuron counts and settling times (see docs/montecarlo.md). The tolerances below
are 1e-6 (m, rad/s, V) — a million times that, and still 100 times tighter than 0.1 mm — so that a
platform whose numpy ``tanh``/``exp`` round differently from this one still passes.
"""

from __future__ import annotations

import pathlib
from dataclasses import replace

import numpy as np
import pytest

from vehicle_sim.params import PlantParams
from vehicle_sim.plant import Plant
from vehicle_sim.plant_kernel import PHI, TL, WL, XL
from vehicle_sim.roadway import Roadway, band_limited_profiles
from wecs_experiments.batch import run_batch, simulate
from wecs_experiments.batch_params import PROFILE_CHUNK, BatchRoadway, robot_params
from wecs_experiments.batch_plant import BatchPlant
from wecs_experiments.metrics import compute_metrics
from wecs_experiments.runner import run_direct
from wecs_service.control.walking import CONTROLLERS
from wecs_service.scenario import (
    ControlSpec,
    DisturbanceSpec,
    PlantScales,
    load_scenario,
    suite_scenarios,
)

SCALES = [PlantScales(), PlantScales(1.3, 0.7, 1.2, 0.8, 1.3),
          PlantScales(0.7, 1.3, 0.8, 1.2, 0.7)]
SEEDS = [1, 11, 23]
FIELDS = ("x", "y", "heading", "speed", "omega_left", "omega_right", "omega_ref_left",
          "omega_ref_right", "u_left", "u_right", "f_hat_left", "f_hat_right",
          "f_hat_heading", "neurons_left", "neurons_right", "neurons_heading", "x_ref",
          "y_ref", "heading_ref", "speed_ref", "speed_scale")
SUITE = {pathlib.Path(p).stem: p for p in suite_scenarios()}


@pytest.mark.parametrize(("scenario", "controller", "follow"),
                         [("step", "smc-so", False), ("curve", "smc-so", False),
                          ("curve", "smc-so", True), ("curve", "pid-tuned", True),
                          ("arc-right-3m", "smc-so", True), ("arc-right-3m", "pid", True),
                          ("arc-right-8m-fast", "smc", True)])
def test_agrees_with_run_direct(scenario: str, controller: str, follow: bool) -> None:
    """Robot by robot, 3 s: every trace field and every metric as the scalar run, in the
    paper's structure and in path following (the suite's arcs: the supervisor limits)."""
    sc = load_scenario(SUITE.get(scenario, scenario))
    sc = replace(sc, control=ControlSpec(path_following=follow))
    duration = 6.0 if scenario in SUITE else 3.0  # the suite's arcs begin after a run-in
    res = run_batch(sc, controller, 3, scales=SCALES, seeds=SEEDS, duration_s=duration,
                    record=[0, 1, 2])
    for i in range(3):
        ref = run_direct(replace(sc, plant=SCALES[i], seed=SEEDS[i]), controller,
                         duration_s=duration)
        got = res.traces[(controller, i)]
        assert len(got) == len(ref) == round(duration * 1000)
        for name in FIELDS:
            np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-9,
                                       atol=1e-12, err_msg=name)
        want = compute_metrics(ref, sc.reference.start_time_s)
        have = res.robot_metrics(controller, i)
        assert have["stable"] == want["stable"]
        assert have["settling_time_s"] == pytest.approx(want["settling_time_s"], abs=1e-12,
                                                        nan_ok=True)
        for key, value in want.items():
            if key not in ("stable", "settling_time_s"):
                assert have[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
        # the streaming metrics equal compute_metrics of the batch's own trace
        own = compute_metrics(got, sc.reference.start_time_s)
        for key, value in own.items():
            assert have[key] == pytest.approx(value, rel=1e-9, abs=1e-12, nan_ok=True), key


@pytest.mark.parametrize("scenario", sorted(SUITE))
def test_every_suite_scenario_agrees_with_run_direct_to_1e9(scenario: str) -> None:
    """Issue 14: the single robot and the batch run the same kernels (plant, encoder and
    noise streams, laws, guidance, metrics), so on every roadway of the suite (its own
    plant scales and seed, path following, 6 s) each controller's batch column is the
    scalar run to 1e-9 relative (in fact bit for bit), every trace field and metric."""
    sc = load_scenario(SUITE[scenario])
    res = simulate(sc, CONTROLLERS, 1, seeds=[sc.seed], duration_s=6.0, record=[0])
    for controller in CONTROLLERS:
        ref = run_direct(sc, controller, duration_s=6.0)
        got = res.traces[(controller, 0)]
        for name in FIELDS:
            np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-9,
                                       atol=1e-12, err_msg=f"{controller} {name}")
        want = compute_metrics(ref, sc.reference.start_time_s)
        have = res.robot_metrics(controller, 0)
        for key, value in want.items():
            assert have[key] == pytest.approx(value, rel=1e-9, abs=1e-12, nan_ok=True), key


def test_one_robot_is_one_column_of_64() -> None:
    """N = 1 equals one column of N = 64 (random plant scales and seeds, every
    controller, path following on a saturating arc): the same metrics bit for bit."""
    rng = np.random.default_rng(64)
    scales = [PlantScales(*rng.uniform(0.7, 1.3, 5)) for _ in range(64)]
    seeds = [int(v) for v in rng.integers(0, 2**31, 64)]
    sc = load_scenario(SUITE["arc-right-8m-fast"])
    many = simulate(sc, CONTROLLERS, 64, scales=scales, seeds=seeds, duration_s=2.0)
    for i in (0, 17, 63):
        one = simulate(sc, CONTROLLERS, 1, scales=[scales[i]], seeds=[seeds[i]],
                       duration_s=2.0)
        for controller in CONTROLLERS:
            for key, value in one.metrics[controller].items():
                np.testing.assert_array_equal(many.metrics[controller][key][i], value[0],
                                              err_msg=f"{controller} {key}")


def test_mixed_batch_equals_separate_batches() -> None:
    """Several controllers in one batch give each controller's own results."""
    sc = load_scenario("step")
    both = simulate(sc, ("pid", "smc"), 2, scales=SCALES[1:], seeds=SEEDS[1:],
                    duration_s=1.0)
    for name in ("pid", "smc"):
        alone = run_batch(sc, name, 2, scales=SCALES[1:], seeds=SEEDS[1:], duration_s=1.0)
        for key, value in alone.metrics[name].items():
            np.testing.assert_array_equal(both.metrics[name][key], value, err_msg=key)


def test_results_do_not_depend_on_the_thread_count() -> None:
    """The robots split over threads give bit for bit the single loop's metrics/traces."""
    sc = load_scenario("curve")
    seeds = [5, 6, 7, 8, 9]
    scales = [SCALES[i % 3] for i in range(5)]
    one = simulate(sc, ("smc-so", "pid"), 5, scales=scales, seeds=seeds, duration_s=0.8,
                   record=[1, 4], threads=1)
    for threads in (2, 3):
        split = simulate(sc, ("smc-so", "pid"), 5, scales=scales, seeds=seeds,
                         duration_s=0.8, record=[1, 4], threads=threads)
        for name in ("smc-so", "pid"):
            for key, value in one.metrics[name].items():
                np.testing.assert_array_equal(split.metrics[name][key], value, err_msg=key)
        assert split.traces.keys() == one.traces.keys()
        for key, tr in one.traces.items():
            np.testing.assert_array_equal(split.traces[key].x, tr.x)
            np.testing.assert_array_equal(split.traces[key].u_left, tr.u_left)


def test_plant_open_loop_matches_scalar_plant() -> None:
    """Saturating, reversing commands, a step load and a slip change: BatchPlant's columns
    are the single Plant's runs bit for bit (both run vehicle_sim.plant_kernel's period;
    the batch reads the slopes from its stored windows, the Plant from the full
    profiles: the same samples)."""
    dist = DisturbanceSpec(roughness=1.5, load_torque_Nm=400.0, load_time_s=0.4,
                           load_side="right", slip_change_time_s=0.7, slip_change_scale=1.6)
    nominal = PlantParams()
    bp = BatchPlant(nominal, robot_params(SCALES), BatchRoadway(1.5, SEEDS, 3.0),
                    np.arange(3), dist)
    plants = [Plant(nominal.scaled(s), dist, seed=seed) for s, seed in zip(SCALES, SEEDS,
                                                                             strict=True)]
    rng = np.random.default_rng(3)
    for k in range(1200):
        u = np.vstack([8.0 * np.sin(k * 0.004) + rng.normal(0, 2.0, 3),
                       6.0 + 6.0 * np.cos(k * 0.003) + rng.normal(0, 2.0, 3)])
        bp.step(u)
        for i, p in enumerate(plants):
            p.step(float(u[0, i]), float(u[1, i]), 1e-3)
    for i, p in enumerate(plants):
        st = p.state
        tr = p.truth()
        assert bp.s[XL:WL + 2, i].tolist() == st[0:8]
        assert bp.s[TL:TL + 2, i].tolist() == st[8:10]
        assert bp.s[PHI, i] == st[12]
        assert (bp.x[i], bp.y[i]) == (st[10], st[11])
        assert (bp.speed[i], bp.yaw_rate[i]) == (tr.speed_mps, tr.yaw_rate_radps)


def test_roadway_window_and_fallback() -> None:
    """Slopes in the stored window and outside it (forward, backward) as Roadway's."""
    road = BatchRoadway(1.0, [4, 9], forward_m=2.0)
    scalar = [Roadway(1.0, 4), Roadway(1.0, 9)]
    s = np.array([[0.0, 0.37, 1.99, -0.5, 5.0, 400.2, -3.0],
                  [0.001, 1.2, 2.5, -0.999, 0.011, 12.0, 399.995]])
    for col in range(s.shape[1]):
        robots = np.array([col % 2] * 1)
        got = road.slope(s[:, col:col + 1], robots)
        for side in range(2):
            want = scalar[col % 2].slope(side, float(s[side, col]))
            assert got[side, 0] == pytest.approx(want, rel=1e-15, abs=1e-18)


def test_roadway_height_window_and_fallback() -> None:
    """Floor heights (the roll's) in the stored window and outside it (forward, backward):
    Roadway's, bit for bit (the same profile and interpolation)."""
    road = BatchRoadway(1.0, [4, 9], forward_m=2.0)
    scalar = [Roadway(1.0, 4), Roadway(1.0, 9)]
    s = np.array([[0.0, 0.37, 1.99, -0.5, 5.0, 400.2, -3.0],
                  [0.001, 1.2, 2.5, -0.999, 0.011, 12.0, 399.995]])
    for col in range(s.shape[1]):
        got = road.height(s[:, col:col + 1], np.array([col % 2]))
        for side in range(2):
            assert got[side, 0] == scalar[col % 2].height(side, float(s[side, col]))
    assert np.array_equal(road.full_heights(9), scalar[1].heights)
    assert np.any(road.heights != 0.0)


def test_roll_outside_the_stored_roadway_window_agrees_with_run_direct(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A roadway window of 0.2 m, shorter than the 1 m the cross-slope roadway's machine
    walks in 6 s: past it every period returns to Python for the slopes and, at the
    attitude samples, the floor heights the roll is computed from (the full profile);
    path following reads that roll, and each controller's column is still the scalar
    run to 1e-9."""
    import wecs_experiments.batch as batch_module
    monkeypatch.setattr(batch_module, "roadway_forward_m", lambda duration_s: 0.2)
    sc = load_scenario(SUITE["cross-slope"])
    res = simulate(sc, CONTROLLERS, 1, seeds=[sc.seed], duration_s=6.0, record=[0])
    for controller in CONTROLLERS:
        ref = run_direct(sc, controller, duration_s=6.0)
        got = res.traces[(controller, 0)]
        assert got.x[-1] > 0.5  # well past the window
        for name in FIELDS:
            np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-9,
                                       atol=1e-12, err_msg=f"{controller} {name}")


def test_roadway_profiles_batched_equal_the_scalar_roadway_bit_for_bit() -> None:
    """Profiles are shaped PROFILE_CHUNK robots at a time; every robot, in the first and a
    later chunk, gets exactly Roadway's slope table (issue 6: batching changed no bit)."""
    seeds = list(range(50, 50 + PROFILE_CHUNK + 3))
    road = BatchRoadway(0.8, seeds, forward_m=1.0)
    for r in (0, 1, PROFILE_CHUNK - 1, PROFILE_CHUNK, PROFILE_CHUNK + 2):
        slope = Roadway(0.8, seeds[r]).slopes  # (2, n) as the scalar code has it
        assert np.array_equal(road.table[r, :, : road.n_fwd + 1], slope[:, : road.n_fwd + 1])
        assert np.array_equal(road.table[r, :, road.n_fwd + 1:], slope[:, road.n - road.n_back:])
    assert np.array_equal(road.full_slopes(seeds[3]), Roadway(0.8, seeds[3]).slopes)
    rows = np.random.default_rng(1).standard_normal((3, 4000))
    together = band_limited_profiles(rows, 0.01)
    for i in range(3):
        assert np.array_equal(together[i], band_limited_profiles(rows[i], 0.01))
    assert np.sqrt(np.mean(np.gradient(together, 0.01, axis=-1) ** 2, axis=-1)) == \
        pytest.approx([1.0, 1.0, 1.0], rel=1e-12)  # unit-RMS slope, by construction




def test_run_batch_defaults_and_errors() -> None:
    sc = load_scenario("step")
    res = run_batch(sc, "smc", 2, duration_s=0.6)
    assert res.seeds == [sc.seed, sc.seed + 1]
    assert res.scales == [sc.plant, sc.plant]
    assert set(res.metrics["smc"]) >= {"mae_x_mm", "settling_time_s", "stable"}
    assert res.metrics["smc"]["mae_x_mm"].shape == (2,)
    with pytest.raises(ValueError, match="at least one robot"):
        run_batch(sc, "smc", 0)
    with pytest.raises(ValueError, match="n=2"):
        run_batch(sc, "smc", 2, seeds=[1])
    with pytest.raises(ValueError, match="unknown controller"):
        run_batch(sc, "nope", 1, duration_s=0.6)
