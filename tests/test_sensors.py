"""Sensor models (vehicle_sim.sensors): the M/T encoder kernel, noise streams, heading wrapping."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_sim.sensors import (
    ATTITUDE,
    ENCODER_COUNTS,
    GROUP_DRAWS,
    MT_MIN_WINDOW_S,
    MT_TIMEOUT_S,
    TIMER_RESOLUTION_S,
    YAW_RATE_NOISE,
    EncoderBank,
    EncoderMT,
    NoiseStreams,
    SensorSuite,
)

COUNT_RAD = 2.0 * math.pi / ENCODER_COUNTS  # one encoder count, 1.534e-3 rad
DT = 1e-3


def _constant_speed(omega: float, n: int, theta0: float = 0.123) -> np.ndarray:
    """Measured speeds for a true angle θ(t) = θ₀ + ω t sampled every 1 ms."""
    enc = EncoderMT()
    out = np.empty(n)
    for k in range(n):
        out[k] = enc.sample((k - 1) * DT, theta0 + omega * (k - 1) * DT, k * DT,
                            theta0 + omega * k * DT)
    return out


@pytest.mark.parametrize("omega", [0.05, 0.5, 3.57, 20.0, 100.0, -0.5, -3.57, -20.0])
def test_mt_encoder_constant_speed_within_resolution(omega: float) -> None:
    """M/T method: ω̂ = N·Δθ_count/T with N counts between the first and last edge of the
    window and T their time difference. N is exact, and with a constant speed the edge
    times interpolated from the true angle are exact before rounding to the 1 µs timer,
    so each edge time is off by ≤ 0.5 µs and T by ≤ 1 µs. The window spans at least
    max(MT_MIN_WINDOW_S, one count period Δθ/|ω|) from the second real edge on (the first
    sample is not an edge), so |ω̂ − ω|/|ω| ≤ 1 µs / max(2 ms, Δθ/|ω|) (5e-4 at
    walking speed; a plain count per 1 ms would be off by up to Δθ/1 ms = 1.5 rad/s)."""
    assert MT_MIN_WINDOW_S == 2e-3 and TIMER_RESOLUTION_S == 1e-6
    meas = _constant_speed(omega, 2000)
    count_period = COUNT_RAD / abs(omega)
    assert count_period < MT_TIMEOUT_S  # else the reading would time out to 0
    # skip the start-up: the first window ends ≥ 2 ms + two count periods in
    warm = int(math.ceil((MT_MIN_WINDOW_S + 2 * count_period) / DT)) + 2
    bound = TIMER_RESOLUTION_S / max(MT_MIN_WINDOW_S, count_period)
    rel = np.abs(meas[warm:] - omega) / abs(omega)
    assert float(rel.max()) <= bound * (1 + 1e-6)
    assert np.all(np.sign(meas[warm:]) == np.sign(omega))


def test_mt_encoder_zero_speed_reads_zero() -> None:
    meas = _constant_speed(0.0, 300)
    assert np.all(meas == 0.0)


def test_mt_encoder_one_edge_at_rest_reads_zero() -> None:
    """A motor that starts just above a count boundary and settles back across it, 0.225 ms
    into the first period, then stays: one real edge, nothing to time it against,
    so the reading is 0 throughout. (Timed from the first sample's count, as the model did,
    it read one count over 0.225 ms, −6.8 rad/s, until the next edge or the 50 ms timeout;
    the dead reckoning ran backwards meanwhile.)"""
    enc = EncoderMT()
    theta0 = 1e-7  # just above the boundary at 0
    settle = theta0 - theta0 / 0.225  # crossing 0 at 0.225 of the first period
    enc.sample(0.0, theta0, 0.0, theta0)
    readings = [enc.sample(0.0, theta0, DT, settle)]
    readings += [enc.sample((k - 1) * DT, settle, k * DT, settle) for k in range(2, 101)]
    assert readings == [0.0] * 100


def test_mt_encoder_reads_zero_after_stopping() -> None:
    """After the shaft stops, no edge arrives; after MT_TIMEOUT_S = 50 ms the reading is 0
    (until then it holds the last M/T value)."""
    enc = EncoderMT()
    omega = 3.0
    theta = 0.0
    for k in range(1, 201):  # 200 ms at 3 rad/s
        enc.sample((k - 1) * DT, theta, k * DT, theta + omega * DT)
        theta += omega * DT
    assert enc.speed == pytest.approx(omega, rel=1e-3)
    t_stop = 200 * DT
    readings = []
    for k in range(201, 301):
        readings.append(enc.sample((k - 1) * DT, theta, k * DT, theta))
    times = (np.arange(201, 301)) * DT
    # the last edge was before t_stop, so by t_stop + 50 ms the reading must be 0
    assert all(r == 0.0 for r, t in zip(readings, times, strict=True)
               if t > t_stop + MT_TIMEOUT_S)
    assert readings[0] != 0.0  # not zeroed immediately


def test_speed_noise_std_as_configured() -> None:
    """White Gaussian noise of std σ on each speed sample. With N = 4000 samples the std
    estimate has relative standard error 1/sqrt(2N) = 1.1 %; tolerance 5 % (4.5 standard
    errors). The mean is within 4σ/sqrt(N) = 0.0063 (σ = 0.1) of the true speed (the M/T
    error itself is < 2e-3 rad/s at 3.57 rad/s). Fixed seed: deterministic."""
    sigma = 0.1
    suite = SensorSuite(seed=42, speed_noise=sigma)
    omega = (3.57, -2.0)
    n = 4000
    meas = np.empty((n, 2))
    for k in range(n):
        t0, t1 = (k - 1) * DT, k * DT
        meas[k] = suite.motor_speeds(t0, (omega[0] * t0, omega[1] * t0), t1,
                                     (omega[0] * t1, omega[1] * t1))
    err = meas[20:] - np.array(omega)
    for side in (0, 1):
        assert float(np.std(err[:, side])) == pytest.approx(sigma, rel=0.05)
        assert abs(float(np.mean(err[:, side]))) < 4 * sigma / math.sqrt(n)
    # the two sides draw independent noise
    assert abs(float(np.corrcoef(err[:, 0], err[:, 1])[0, 1])) < 4 / math.sqrt(n)


def test_no_noise_means_no_noise() -> None:
    suite = SensorSuite(seed=1, speed_noise=0.0)
    vals = [suite.motor_speeds((k - 1) * DT, (2.0 * (k - 1) * DT,) * 2, k * DT,
                               (2.0 * k * DT,) * 2) for k in range(200)]
    assert vals[-1][0] == pytest.approx(2.0, rel=5e-4)
    assert vals[-1][0] == vals[-1][1]


def test_heading_and_yaw_rate_noise_std() -> None:
    """Heading noise std as configured; the gyro's noise is YAW_RATE_NOISE (1e-3 rad/s).
    N = 4000, tolerance 5 % as above. Heading 0.3 rad is far from the wrap at ±π."""
    sigma_h = 1e-3
    suite = SensorSuite(seed=7, heading_noise=sigma_h)
    n = 4000
    readings = [suite.attitude(0.3, 0.05, 0.0, 0.0) for _ in range(n)]
    h = np.array([r.heading for r in readings]) - 0.3
    w = np.array([r.yaw_rate for r in readings]) - 0.05
    assert float(np.std(h)) == pytest.approx(sigma_h, rel=0.05)
    assert float(np.std(w)) == pytest.approx(YAW_RATE_NOISE, rel=0.05)
    assert abs(float(np.mean(h))) < 4 * sigma_h / math.sqrt(n)


def test_noise_is_reproducible_for_a_seed() -> None:
    a = SensorSuite(seed=3, heading_noise=1e-3)
    b = SensorSuite(seed=3, heading_noise=1e-3)
    c = SensorSuite(seed=4, heading_noise=1e-3)
    ra = [a.attitude(0.1, 0.0, 0.0, 0.0).heading for _ in range(10)]
    assert ra == [b.attitude(0.1, 0.0, 0.0, 0.0).heading for _ in range(10)]
    assert ra != [c.attitude(0.1, 0.0, 0.0, 0.0).heading for _ in range(10)]


@pytest.mark.parametrize(
    ("heading", "expected"),
    [
        (0.0, 0.0),
        (3.0 * math.pi / 2.0, -math.pi / 2.0),  # 3π/2 − 2π
        (-3.0 * math.pi / 2.0, math.pi / 2.0),  # −3π/2 + 2π
        (7.0, 7.0 - 2.0 * math.pi),
        (-7.0, -7.0 + 2.0 * math.pi),
        (20.0 * math.pi + 0.25, 0.25),
        (math.pi - 1e-9, math.pi - 1e-9),
        (-math.pi + 1e-9, -math.pi + 1e-9),
    ],
)
def test_heading_is_wrapped(heading: float, expected: float) -> None:
    suite = SensorSuite(seed=0)
    h = suite.attitude(heading, 0.0, 0.0, 0.0).heading
    assert h == pytest.approx(expected, abs=1e-9)
    assert -math.pi < h <= math.pi


def test_heading_wrap_edge_is_plus_pi() -> None:
    """(−π, π] contains +π and not −π: headings π, −π and 3π must all read +π."""
    suite = SensorSuite(seed=0)
    for heading in (math.pi, -math.pi, 3.0 * math.pi):
        h = suite.attitude(heading, 0.0, 0.0, 0.0).heading
        assert -math.pi < h <= math.pi
        assert h == pytest.approx(math.pi, abs=1e-12)


def test_encoder_columns_equal_one_channel_encoders() -> None:
    """N = 1 equals one column of N = 64: the kernel on 64 channels (rings of 4 slots, so
    they grow) and 64 one-channel EncoderMT read the same speeds, bit for bit, through
    standstill, creep, walking, fast, reversals, timeouts and a channel that goes dead
    (NaN angle: NaN from then on)."""
    m = 64
    bank = EncoderBank(m, capacity=4)
    ref = [EncoderMT() for _ in range(m)]
    rng = np.random.default_rng(5)
    base = rng.choice([0.0, 0.02, 0.3, 3.6, -2.5, 12.0, 40.0], m)
    theta = rng.uniform(-3.0, 3.0, m)
    t = 0.0
    for k in range(2500):
        t_prev, th_prev = t, theta.copy()
        t = (k + 1) * 1e-3
        w = base * (1.0 + 0.3 * np.sin(k * 0.01)) + rng.normal(0, 0.05, m)
        if k > 1200:
            w[3::7] = 4.0 * math.sin(k * 0.004)  # reversals
            w[1::7] = 0.0  # timeouts
        theta = theta + w * 1e-3
        if k == 1800:
            theta[5] = math.nan
        got = bank.sample(t_prev, th_prev, t, theta).copy()
        want = [e.sample(t_prev, a, t, b) for e, a, b in zip(ref, th_prev, theta, strict=True)]
        np.testing.assert_array_equal(got, want)
    assert bank.cap > 4
    assert math.isnan(ref[5].speed) and not np.isnan(got[np.arange(m) != 5]).any()


def test_noise_streams_do_not_depend_on_the_block_size() -> None:
    """A robot's draws are the same however they are split into blocks, and one robot's
    SensorSuite reads what column j of a 64-robot NoiseStreams draws (heading noise on:
    heading = h + σ z₀, yaw rate = ω + σ_gyro z₁, every attitude sample 4 draws)."""
    seeds = list(range(100, 164))
    batch = NoiseStreams(seeds)
    whole = batch.draw(ATTITUDE, 300)
    other = NoiseStreams(seeds)
    parts = np.concatenate([other.draw(ATTITUDE, n) for n in (7, 1, 192, 100)], axis=1)
    np.testing.assert_array_equal(whole, parts)
    assert whole.shape == (64, 300, GROUP_DRAWS[ATTITUDE])
    j, sigma = 17, 1e-3
    suite = SensorSuite(seed=seeds[j], heading_noise=sigma)
    readings = [suite.attitude(0.3, 0.05, 0.0, 0.0) for _ in range(300)]
    np.testing.assert_array_equal([r.heading for r in readings], 0.3 + whole[j, :, 0] * sigma)
    np.testing.assert_array_equal([r.yaw_rate for r in readings],
                                  0.05 + whole[j, :, 1] * YAW_RATE_NOISE)
    # the groups are independent streams: speeds and pressures do not shift the attitude
    mixed = SensorSuite(seed=seeds[j], heading_noise=sigma, speed_noise=0.1)
    for k in range(40):
        mixed.motor_speeds(k * DT, (0.0, 0.0), (k + 1) * DT, (0.0, 0.0))
        mixed.pressures(1e6, 1e6)
    assert mixed.attitude(0.3, 0.05, 0.0, 0.0).heading == readings[0].heading
