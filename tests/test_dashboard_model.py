"""The dashboard's pure state (dashboard.model, dashboard.views): buffers, metrics, staleness,
discovery. No zenoh, no viser."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from dashboard.buffers import PathBuffer, RingBuffer, decimate, rows_from_samples
from dashboard.launcher import free_port
from dashboard.model import (
    STATE_COLUMNS,
    TRUTH_COLUMNS,
    FleetModel,
    RunningMetrics,
    is_stale,
    parse_key,
)
from dashboard.views import PLOTS, build_view
from wecs_experiments.metrics import compute_metrics, settling_time
from wecs_experiments.trace import Trace

# -- ring buffers ----------------------------------------------------------------------------


def test_ring_buffer_is_bounded_and_ordered() -> None:
    ring = RingBuffer(("t", "v"), capacity=100)
    for k in range(37):  # 37 batches of 7 rows: wraps around several times
        t = np.arange(k * 7, k * 7 + 7, dtype=float)
        ring.extend(np.column_stack((t, 2 * t)))
    assert len(ring) == 100
    assert ring.total == 37 * 7
    rows = ring.ordered()
    assert rows.shape == (100, 2)
    assert_allclose(rows[:, 0], np.arange(37 * 7 - 100, 37 * 7))
    assert_allclose(rows[:, 1], 2 * rows[:, 0])
    last = ring.last()
    assert last is not None
    assert_allclose(last, np.array([258.0, 516.0]))
    assert_allclose(ring.since(250.0)[:, 0], np.arange(250.0, 259.0))


def test_ring_buffer_takes_a_batch_larger_than_itself() -> None:
    ring = RingBuffer(("t",), capacity=10)
    ring.extend(np.arange(25.0)[:, None])
    assert_allclose(ring.ordered()[:, 0], np.arange(15.0, 25.0))
    ring.clear()
    assert len(ring) == 0 and ring.last() is None


def test_robot_buffers_stay_bounded_over_hours() -> None:
    """Hours of 1 kHz telemetry in 20 ms batches keep the buffers at their capacity."""
    fleet = FleetModel(capacity=2_000)
    batch = 20
    for k in range(2_000):  # 40 s here; capacity is what matters, not the duration
        t = (k * batch + np.arange(batch)) * 1e-3
        samples = {name: np.zeros(batch).tolist() for name in STATE_COLUMNS}
        samples["t"] = t.tolist()
        samples["x_ref"] = (0.2 * t).tolist()
        fleet.ingest("wecs/r1/telemetry/state", {"samples": samples}, now=float(k))
        truth = {name: np.zeros(batch).tolist() for name in TRUTH_COLUMNS}
        truth["t"] = t.tolist()
        truth["x"] = (0.2 * t).tolist()
        fleet.ingest("wecs/r1/sim/truth", {"samples": truth}, now=float(k))
        fleet.update()
    robot = fleet.robot("r1")
    assert robot is not None
    assert len(robot.state) == 2_000 and len(robot.truth) == 2_000
    assert robot.state.total == 40_000
    assert len(robot.trail) <= robot.trail._ring.capacity
    assert len(robot.path) <= robot.path._ring.capacity


def test_decimate_keeps_extremes_and_bounds_points() -> None:
    t = np.arange(10_000) * 1e-3
    v = np.sin(2 * np.pi * t)
    v[5_001] = 7.0  # a one-sample spike must survive
    rows = decimate(np.column_stack((t, v)), 1000)
    assert rows.shape[0] <= 1000
    assert rows[:, 1].max() == 7.0
    assert rows[:, 1].min() == pytest.approx(-1.0, abs=1e-4)
    assert np.all(np.diff(rows[:, 0]) >= 0)
    small = np.column_stack((t[:50], v[:50]))
    assert decimate(small, 1000) is small


def test_path_buffer_thins_by_distance() -> None:
    path = PathBuffer(capacity=1000, spacing_m=0.1)
    x = np.linspace(0.0, 1.0, 1001)
    path.extend(x, np.zeros_like(x))
    pts = path.points()
    assert 10 <= pts.shape[0] <= 11
    assert np.all(np.diff(pts[:, 0]) >= 0.1 - 1e-12)


def test_rows_from_samples_maps_null_to_nan_and_missing_columns() -> None:
    rows = rows_from_samples({"t": [0.0, 1.0], "a": [1.0, None]}, ("t", "a", "b"))
    assert rows.shape == (2, 3)
    assert rows[0, 1] == 1.0 and math.isnan(rows[1, 1]) and np.all(np.isnan(rows[:, 2]))


# -- running metrics ---------------------------------------------------------------------------


def _feed(fleet: FleetModel, robot: str, t: np.ndarray, ref: dict[str, np.ndarray],
          truth: dict[str, np.ndarray], batch: int = 50) -> None:
    for i in range(0, t.shape[0], batch):
        sl = slice(i, i + batch)
        state = {name: np.zeros(t[sl].shape[0]).tolist() for name in STATE_COLUMNS}
        state |= {"t": t[sl].tolist()} | {k: v[sl].tolist() for k, v in ref.items()}
        tr = {name: np.zeros(t[sl].shape[0]).tolist() for name in TRUTH_COLUMNS}
        tr |= {"t": t[sl].tolist()} | {k: v[sl].tolist() for k, v in truth.items()}
        fleet.ingest(f"wecs/{robot}/telemetry/state", {"samples": state}, 0.0)
        fleet.ingest(f"wecs/{robot}/sim/truth", {"samples": tr}, 0.0)
        fleet.update()


def test_running_maes_against_closed_form() -> None:
    """Straight reference along +X at 0.2 m/s from t = 0.5 s; the truth runs 10 mm behind
    and 20 mm to the left with a 0.01 rad heading error: MAE X 10 mm, Y 20 mm, heading
    0.01 rad, along-track 10 mm, cross-track 20 mm (heading_ref = 0)."""
    t = np.arange(0, 5.0, 1e-3)
    moving = t >= 0.5
    x_ref = np.where(moving, 0.2 * (t - 0.5), 0.0)
    speed_ref = np.where(moving, 0.2, 0.0)
    ref = {"x_ref": x_ref, "y_ref": np.zeros_like(t), "heading_ref": np.zeros_like(t),
           "speed_ref": speed_ref}
    truth = {"x": x_ref - 0.010, "y": np.full_like(t, 0.020), "heading": np.full_like(t, 0.01),
             "speed": speed_ref}
    fleet = FleetModel()
    _feed(fleet, "r1", t, ref, truth)
    m = fleet.robot("r1").metrics  # type: ignore[union-attr]
    assert m.t_step == pytest.approx(0.5)
    assert m.mae_x_mm == pytest.approx(10.0, rel=1e-9)
    assert m.mae_y_mm == pytest.approx(20.0, rel=1e-9)
    assert m.mae_heading_rad == pytest.approx(0.01, rel=1e-9)
    assert m.mae_longitudinal_mm == pytest.approx(10.0, rel=1e-9)
    assert m.mae_lateral_mm == pytest.approx(20.0, rel=1e-9)
    # the speed steps with its reference; the trailing 100 ms mean enters the ±5 % band
    # once 95 % of its window lies after the step: 0.1 s · 0.95
    assert m.settling_time_s == pytest.approx(0.095, abs=1.5e-3)


def test_track_errors_on_a_rotated_reference() -> None:
    """heading_ref = 90°: an X offset is cross-track (right), a Y offset along-track."""
    m = RunningMetrics()
    one = np.ones(1)
    m.add(t=one, x=one * 1.003, y=one * 2.004, heading=one * (np.pi / 2),
          speed=one * 0.2, x_ref=one, y_ref=one * 2.0, heading_ref=one * (np.pi / 2),
          speed_ref=one * 0.2)
    assert m.mae_longitudinal_mm == pytest.approx(4.0)
    assert m.mae_lateral_mm == pytest.approx(3.0)


def test_settling_time_matches_the_offline_definition() -> None:
    """First-order speed response, time constant 0.3 s: online settling equals
    wecs_experiments.metrics.settling_time on the same samples (≈ 0.3·ln(20) + window)."""
    dt, t_step, v_ref = 1e-3, 0.5, 0.2
    t = np.arange(0.0, 6.0, dt)
    speed = np.where(t >= t_step, v_ref * (1 - np.exp(-(t - t_step) / 0.3)), 0.0)
    speed_ref = np.where(t >= t_step, v_ref, 0.0)
    m = RunningMetrics()
    z = np.zeros_like(t)
    m.add(t, z, z, z, speed, z, z, z, speed_ref)
    trace = Trace(**{name: z for name in Trace.field_names()} | {
        "t": t, "speed": speed, "speed_ref": speed_ref})
    expected = settling_time(trace, t_step)
    assert m.settling_time_s == pytest.approx(expected, abs=1e-9)
    assert 0.9 < expected < 1.1


def test_settling_time_is_nan_while_outside_the_band() -> None:
    m = RunningMetrics()
    t = np.arange(0.0, 1.0, 1e-3)
    z = np.zeros_like(t)
    m.add(t, z, z, z, np.full_like(t, 0.1), z, z, z, np.full_like(t, 0.2))
    assert math.isnan(m.settling_time_s)


def test_new_run_resets_metrics_and_trail() -> None:
    fleet = FleetModel()
    t = np.arange(0, 2.0, 1e-3)
    ref = {"x_ref": 0.2 * t, "y_ref": 0 * t, "heading_ref": 0 * t, "speed_ref": 0 * t + 0.2}
    _feed(fleet, "r1", t, ref, {"x": 0.2 * t + 0.005, "y": 0 * t, "heading": 0 * t,
                                "speed": 0 * t + 0.2})
    robot = fleet.robot("r1")
    assert robot is not None and robot.metrics.n > 0 and len(robot.trail) > 0
    fleet.ingest("wecs/r1/status", {"state": "READY"}, 1.0)
    fleet.ingest("wecs/r1/events", {"kind": "state", "from": "READY", "to": "RUNNING"}, 1.0)
    assert robot.runs == 1 and robot.metrics.n == 0 and len(robot.trail) == 0
    assert robot.status["state"] == "RUNNING"


# -- staleness and discovery ---------------------------------------------------------------


def test_is_stale() -> None:
    assert is_stale(None, 10.0)
    assert not is_stale(9.5, 10.0)
    assert not is_stale(9.0, 10.0)  # exactly 1 s: not yet
    assert is_stale(8.9, 10.0)


def test_robot_stale_detection() -> None:
    fleet = FleetModel()
    fleet.ingest("wecs/r1/status", {"state": "RUNNING"}, now=100.0)
    robot = fleet.robot("r1")
    assert robot is not None
    assert not robot.stale(100.5)
    assert robot.stale(101.2)
    view = build_view(robot, 101.2)
    assert view.stale and view.age_s == pytest.approx(1.2)
    assert "#868e96" in view.state_html  # a stale state is greyed out


def test_parse_key() -> None:
    assert parse_key("wecs/wecs-1/telemetry/state") == ("wecs-1", "telemetry/state")
    assert parse_key("wecs/r2/status") == ("r2", "status")
    assert parse_key("wecs/r2/events") == ("r2", "events")
    assert parse_key("wecs/r2/sim/truth") == ("r2", "sim/truth")
    assert parse_key("wecs/r2/cmd/start") is None
    assert parse_key("other/r2/status") is None
    assert parse_key("wecs//status") is None
    assert parse_key("wecs/r2") is None


def test_fleet_discovers_robots_from_keys() -> None:
    fleet = FleetModel()
    assert fleet.ingest("wecs/beta/status", {"state": "READY"}, 0.0) == "beta"
    assert fleet.ingest("wecs/alpha/events", {"kind": "state"}, 0.0) == "alpha"
    assert fleet.ingest("wecs/alpha/cmd/start", {}, 0.0) is None
    assert fleet.ingest("wecs/gamma/status", None, 0.0) is None  # undecodable payload
    assert fleet.robot_ids() == ["alpha", "beta"]
    assert fleet.ignored == 2
    assert fleet.ingest("wecs/beta/telemetry/state", {"samples": {}}, 0.0) is None
    assert fleet.robot("beta").invalid_messages == 1  # type: ignore[union-attr]


def test_view_has_every_plot_and_a_pose() -> None:
    fleet = FleetModel()
    t = np.arange(0, 3.0, 1e-3)
    ref = {"x_ref": 0.2 * t, "y_ref": 0 * t, "heading_ref": 0 * t, "speed_ref": 0 * t + 0.2}
    _feed(fleet, "r1", t, ref, {"x": 0.2 * t, "y": 0 * t + 0.01, "heading": 0 * t,
                                "speed": 0 * t + 0.2})
    robot = fleet.robot("r1")
    assert robot is not None
    view = build_view(robot, 0.0).finish(max_points=400)
    assert set(view.plots) == {spec.key for spec in PLOTS}
    for spec in PLOTS:
        data = view.plots[spec.key]
        assert len(data) == len(spec.series)
        assert 0 < data[0].shape[0] <= 400
    assert_allclose(view.plots["errors"][2], 10.0, atol=1e-6)  # cross-track 10 mm
    assert view.pose == pytest.approx((0.2 * t[-1], 0.01, 0.0))
    assert 'id="wecs-pose-x"' in view.pose_html


def test_truth_on_another_clock_is_aligned_through_wall_time() -> None:
    """The simulator's clock started 3.7 s before the service's: truth t = state t + 3.7.
    With the batches' wall_time the errors are still the true 10 mm / 20 mm offsets."""
    fleet = FleetModel()
    t = np.arange(0, 4.0, 1e-3)
    wall0 = 1.7e9
    x_ref = 0.2 * t
    for i in range(0, t.shape[0], 20):
        sl = slice(i, i + 20)
        n = t[sl].shape[0]
        state = {name: np.zeros(n).tolist() for name in STATE_COLUMNS}
        state |= {"t": t[sl].tolist(), "x_ref": x_ref[sl].tolist(),
                  "speed_ref": np.full(n, 0.2).tolist()}
        truth = {name: np.zeros(n).tolist() for name in TRUTH_COLUMNS}
        truth |= {"t": (t[sl] + 3.7).tolist(), "x": (x_ref[sl] - 0.01).tolist(),
                  "y": np.full(n, 0.02).tolist(), "speed": np.full(n, 0.2).tolist()}
        wall = wall0 + float(t[sl][-1]) + 0.004  # put 4 ms after the batch's last sample
        fleet.ingest("wecs/r1/telemetry/state", {"samples": state, "wall_time": wall}, 0.0)
        fleet.ingest("wecs/r1/sim/truth", {"samples": truth, "wall_time": wall + 0.002}, 0.0)
        fleet.update()
    robot = fleet.robot("r1")
    assert robot is not None
    assert robot.truth_shift() == pytest.approx(-3.7 + 0.002, abs=1e-6)
    # the truth batches go out 2 ms later than the state's: the estimate is 2 ms off, which
    # at 0.2 m/s is 0.4 mm more along-track error (the bound on this method's bias)
    assert robot.metrics.mae_x_mm == pytest.approx(10.0 + 0.4, abs=0.01)
    assert robot.metrics.mae_y_mm == pytest.approx(20.0, abs=1e-6)
    view = build_view(robot, 0.0).finish()
    t_err = view.plots["errors"][0]
    assert t_err[-1] <= t[-1] + 1e-9  # errors on the service's time axis
    assert_allclose(view.plots["errors"][2], 20.0, atol=1e-6)


def test_truth_on_another_clock_is_aligned_exactly_through_time_ns() -> None:
    """Schema version 2: every sample carries its acquisition time (Unix ns). With it the
    2 ms later publication of the truth batches no longer biases the alignment: the errors
    are the true 10 mm / 20 mm offsets (the wall_time estimate above is 0.4 mm off)."""
    fleet = FleetModel()
    t = np.arange(0, 4.0, 1e-3)
    wall0_ns = 1_700_000_000_000_000_000
    x_ref = 0.2 * t
    for i in range(0, t.shape[0], 20):
        sl = slice(i, i + 20)
        n = t[sl].shape[0]
        stamps = [wall0_ns + round(v * 1e9) for v in t[sl]]  # one clock for both streams
        state = {name: np.zeros(n).tolist() for name in STATE_COLUMNS}
        state |= {"t": t[sl].tolist(), "x_ref": x_ref[sl].tolist(),
                  "speed_ref": np.full(n, 0.2).tolist(), "time_ns": stamps}
        truth = {name: np.zeros(n).tolist() for name in TRUTH_COLUMNS}
        truth |= {"t": (t[sl] + 3.7).tolist(), "x": (x_ref[sl] - 0.01).tolist(),
                  "y": np.full(n, 0.02).tolist(), "speed": np.full(n, 0.2).tolist(),
                  "time_ns": stamps}
        wall = wall0_ns * 1e-9 + float(t[sl][-1]) + 0.004
        fleet.ingest("wecs/r1/telemetry/state", {"samples": state, "wall_time": wall}, 0.0)
        fleet.ingest("wecs/r1/sim/truth", {"samples": truth, "wall_time": wall + 0.002}, 0.0)
        fleet.update()
    robot = fleet.robot("r1")
    assert robot is not None
    assert robot.truth_shift() == pytest.approx(-3.7, abs=1e-6)
    assert robot.metrics.mae_x_mm == pytest.approx(10.0, abs=1e-3)
    assert robot.metrics.mae_y_mm == pytest.approx(20.0, abs=1e-6)


# -- scene geometry and commands (pure helpers of the app) -------------------------------------


def test_scene_geometry() -> None:
    from dashboard.scene import (
        ROADWAY_WIDTH_M,
        heading_wxyz,
        node_name,
        polyline_segments,
        roadway_centreline,
        roadway_mesh,
    )

    w, x, y, z = heading_wxyz(np.pi / 2)
    assert (w, x, y, z) == pytest.approx((np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)))
    assert node_name("robot 1/a") == "robot_1_a"
    seg = polyline_segments(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]), 0.1)
    assert seg.shape == (2, 2, 3) and seg[1, 1].tolist() == pytest.approx([1.0, 1.0, 0.1])
    path = np.column_stack((np.linspace(0.0, 5.0, 251), np.zeros(251)))
    centre = roadway_centreline(path, (0.0, 0.0, 0.0))
    assert centre[0, 0] < 0.0 and centre[-1, 0] > 5.0  # extended behind and ahead
    wall_v, wall_f, floor_v, floor_f = roadway_mesh(centre)
    assert wall_f.max() < wall_v.shape[0] and floor_f.max() < floor_v.shape[0]
    assert_allclose(sorted({round(float(v), 6) for v in wall_v[:, 1]}),
                    [-ROADWAY_WIDTH_M / 2, ROADWAY_WIDTH_M / 2])
    standing = roadway_centreline(np.zeros((0, 2)), (1.0, 2.0, np.pi / 2))
    assert standing[:, 0] == pytest.approx([1.0, 1.0])  # along +y from the pose


def test_loopback_detection() -> None:
    from dashboard.app import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")


def test_decimate_keeps_the_whole_window() -> None:
    """Just above the limit the oldest and newest samples stay (no bucket remainder lost)."""
    for n in (1001, 1387, 1999, 2001, 30_000):
        t = np.arange(n, dtype=float)
        rows = decimate(np.column_stack((t, np.cos(t))), 1000)
        assert rows.shape[0] <= 1000
        assert rows[0, 0] == 0.0 and rows[-1, 0] == n - 1


def test_plot_gaps_hold_the_last_value() -> None:
    from dashboard.views import _hold_gaps

    table = np.array([[0.0, np.nan], [1.0, 2.0], [2.0, np.nan], [3.0, 5.0]])
    assert_allclose(_hold_gaps(table)[:, 1], [0.0, 2.0, 2.0, 5.0])


def test_zenoh_feed_discovers_robots_and_commands_get_replies() -> None:
    """Over a real zenoh session (loopback, no scouting): wildcard subscriptions find two
    robots; a command gets the queryable's reply; no queryable gives a clear refusal."""
    import json
    import time

    import zenoh

    from dashboard.zenoh_io import Commander, ZenohFeed
    from wecs_service.telemetry.zconfig import make_config

    port = free_port()
    session = zenoh.open(make_config([], [f"tcp/127.0.0.1:{port}"]))
    try:
        fleet = FleetModel()
        feed = ZenohFeed(session, fleet)
        queries: list[dict[str, object]] = []

        def on_query(query: zenoh.Query) -> None:
            assert query.payload is not None
            queries.append(json.loads(query.payload.to_bytes()))
            query.reply(query.key_expr, json.dumps({"accepted": False, "reason": "bad token"}))

        queryable = session.declare_queryable("wecs/r1/cmd/*", on_query)
        for robot in ("r1", "r2"):
            session.put(f"wecs/{robot}/status", json.dumps({"state": "READY"}))
        deadline = time.monotonic() + 5.0
        while fleet.robot_ids() != ["r1", "r2"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert fleet.robot_ids() == ["r1", "r2"]
        commander = Commander(session, timeout_s=1.0)
        result = commander.send("r1", "start", "tok")
        assert (result.accepted, result.reason) == (False, "bad token")
        assert queries[0]["token"] == "tok" and queries[0]["value"] is None
        assert isinstance(queries[0]["nonce"], str) and isinstance(queries[0]["time"], float)
        silent = commander.send("r2", "estop", "")
        assert not silent.accepted and "no reply" in silent.reason
        with pytest.raises(ValueError):
            commander.send("r1", "launch", "tok")
        queryable.undeclare()
        feed.close()
    finally:
        session.close()


def test_a_new_run_seen_only_in_events_resets_and_keeps_late_samples_out() -> None:
    """Stop → start within one status period: the status stays RUNNING, the state event
    starts the run; truth samples from before the event's time (late batches of the last
    run) stay out of the new run's trail and metrics."""
    fleet = FleetModel()
    t = np.arange(0.0, 2.0, 1e-3)
    ref = {"x_ref": 0.2 * t, "y_ref": 0 * t, "heading_ref": 0 * t, "speed_ref": 0 * t + 0.2}
    fleet.ingest("wecs/r1/status", {"state": "RUNNING"}, 0.0)
    _feed(fleet, "r1", t, ref, {"x": 0.2 * t + 0.5, "y": 0 * t, "heading": 0 * t,
                                "speed": 0 * t + 0.2})
    robot = fleet.robot("r1")
    assert robot is not None and robot.metrics.mae_x_mm == pytest.approx(500.0)
    runs = robot.runs  # 1: the first RUNNING status (no state events seen yet)
    fleet.ingest("wecs/r1/events", {"kind": "state", "t": 2.0, "from": "READY",
                                    "to": "RUNNING"}, 1.0)
    fleet.ingest("wecs/r1/status", {"state": "RUNNING"}, 1.0)
    assert robot.runs == runs + 1 and robot.metrics.n == 0 and len(robot.trail) == 0
    late = {name: [0.0] for name in TRUTH_COLUMNS} | {"t": [1.999], "x": [9.0]}
    fleet.ingest("wecs/r1/sim/truth", {"samples": late}, 1.0)  # from the last run
    assert len(robot.trail) == 0
    t2 = np.arange(2.0, 3.0, 1e-3)
    _feed(fleet, "r1", t2, {"x_ref": 0.2 * (t2 - 2.0), "y_ref": 0 * t2,
                            "heading_ref": 0 * t2, "speed_ref": 0 * t2 + 0.2},
          {"x": 0.2 * (t2 - 2.0) - 0.01, "y": 0 * t2, "heading": 0 * t2,
           "speed": 0 * t2 + 0.2})
    assert robot.metrics.mae_x_mm == pytest.approx(10.0, abs=0.05)
    assert robot.trail.points()[:, 0].max() < 1.0
    fleet.ingest("wecs/r1/events", {"kind": "fault", "t": 3.0, "from": "",
                                    "to": "SPEED_TIMEOUT"}, 2.0)
    assert robot.runs == runs + 1


def test_running_metrics_are_compute_metrics_on_the_same_samples() -> None:
    """The dashboard runs the experiments' accumulator: samples arriving in batches of
    any size give exactly compute_metrics' MAEs and settling time on the same samples
    (a trace that settles after a dip; the reference turns)."""
    dt, t_step = 1e-3, 0.5
    t = np.arange(0.0, 5.0, dt)
    rng = np.random.default_rng(4)
    speed_ref = np.where(t >= t_step, 0.2, 0.0)
    speed = speed_ref * (1 - np.exp(-np.maximum(t - t_step, 0) / 0.2)) \
        + rng.normal(0, 0.003, t.shape)
    speed[(t > 2.0) & (t < 2.2)] = 0.1
    heading_ref = 0.3 * np.sin(t)
    x_ref, y_ref = np.cumsum(np.cos(heading_ref)) * 2e-4, np.cumsum(np.sin(heading_ref)) * 2e-4
    x = x_ref + rng.normal(0, 1e-3, t.shape)
    y = y_ref + rng.normal(0, 1e-3, t.shape)
    heading = heading_ref + rng.normal(0, 1e-3, t.shape)
    m = RunningMetrics()
    i = 0
    while i < t.shape[0]:
        n = int(rng.integers(1, 300))
        sl = slice(i, i + n)
        m.add(t[sl], x[sl], y[sl], heading[sl], speed[sl], x_ref[sl], y_ref[sl],
              heading_ref[sl], speed_ref[sl])
        i += n
    z = np.zeros_like(t)
    trace = Trace(**{name: z for name in Trace.field_names()} | {
        "t": t, "x": x, "y": y, "heading": heading, "speed": speed, "x_ref": x_ref,
        "y_ref": y_ref, "heading_ref": heading_ref, "speed_ref": speed_ref})
    want = compute_metrics(trace, t_step)
    for key in ("mae_x_mm", "mae_y_mm", "mae_heading_rad", "mae_longitudinal_mm",
                "mae_lateral_mm", "settling_time_s"):
        assert getattr(m, key) == want[key], key
    assert 1.7 < m.settling_time_s < 1.9  # after the dip
    assert m.n == np.count_nonzero(t >= t_step)
