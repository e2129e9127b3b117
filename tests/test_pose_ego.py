"""The follower's IMU/GNSS ego-pose simulator: the paper's sensor figures, reproducibility, accuracy."""
import numpy as np
import pytest

from bench.pose.ego import DEG, HOUR, G, ImuSpec, draw_errors, simulate_ego, simulate_imu, wrap
from bench.pose.paths import SpeedProfile, kinematics, make_path


def _drive(kind="curved", seconds=20.0, rate=100.0):
    path = make_path(kind, 90.0)
    sp = SpeedProfile(s0=5.0, v0=3.0)
    t = np.arange(0, seconds + 1e-9, 1 / rate)
    return t, kinematics(path, sp.s(t), sp.v(t), sp.a(t))


def test_imu_figures_are_the_papers():
    spec = ImuSpec()
    assert spec.gyro_bias_deg_h == 0.1 and spec.gyro_scale_ppm == 50.0
    assert spec.accel_bias_mg == 3.5 and spec.accel_noise_ug_sqrt_hz == 25.0
    # 25 ug/sqrt(Hz) at 100 Hz -> 250 ug per sample
    assert spec.accel_sigma == pytest.approx(25e-6 * G * 10.0)


def test_drawn_errors_follow_the_spec():
    spec = ImuSpec()
    rng = np.random.default_rng(0)
    draws = [draw_errors(spec, rng) for _ in range(4000)]
    bias = np.array([d.gyro_bias for d in draws]) / DEG * HOUR
    assert np.std(bias) == pytest.approx(0.1, rel=0.06)          # 1 sigma = 0.1 deg/h
    scale = np.array([d.gyro_scale for d in draws]) * 1e6
    assert np.abs(scale).max() <= 50.0 and np.abs(scale).max() > 45.0
    acc = np.array([d.accel_bias for d in draws]) / G * 1e3
    assert np.abs(acc).max() <= 3.5 and np.abs(acc).max() > 3.3


def test_imu_noise_density():
    spec = ImuSpec()
    rng = np.random.default_rng(1)
    errors = draw_errors(spec, rng)
    n = 20000
    _, accel = simulate_imu(np.zeros(n), np.zeros((n, 2)), spec, errors, rng)
    # sample std of the noise equals density * sqrt(rate); the mean is the bias
    assert np.std(accel[:, 0]) == pytest.approx(spec.accel_sigma, rel=0.03)
    assert np.mean(accel, axis=0) == pytest.approx(errors.accel_bias, abs=4 * spec.accel_sigma / np.sqrt(n))


def test_same_seed_same_track_and_different_seed_differs():
    t, kin = _drive()
    a = simulate_ego(t, kin, 10, np.random.default_rng(5))
    b = simulate_ego(t, kin, 10, np.random.default_rng(5))
    c = simulate_ego(t, kin, 10, np.random.default_rng(6))
    assert np.array_equal(a.estimate, b.estimate)
    assert not np.allclose(a.estimate, c.estimate)
    assert a.estimate.shape == (201, 3)


@pytest.mark.parametrize("kind", ["straight", "curved"])
def test_ego_estimate_is_accurate(kind):
    t, kin = _drive(kind)
    track = simulate_ego(t, kin, 10, np.random.default_rng(2))
    err = track.error_summary()
    # RTK-class GNSS (2 cm) fused with a tactical IMU: centimetres and tenths of a degree
    assert err["pos_rmse_m"] < 0.03
    assert err["yaw_rmse_deg"] < 0.3
    # the filter must beat the raw initial heading error it starts from after convergence
    late = np.rad2deg(np.abs(wrap(track.estimate[100:, 2] - track.truth[100:, 2])))
    assert late.max() < 0.3


def test_heading_drift_without_gnss_matches_gyro_bias():
    """Dead-reckoned yaw drifts by bias x time: with a 360 deg/h bias, 36 s -> 3.6 deg."""
    from bench.pose.ego import ImuErrors

    spec = ImuSpec(gyro_arw_deg_sqrt_h=0.0)
    bias = 360.0 * DEG / HOUR
    n = 3601
    gyro, _ = simulate_imu(np.zeros(n), np.zeros((n, 2)), spec, ImuErrors(bias, 0.0, np.zeros(2)),
                           np.random.default_rng(0))
    assert np.rad2deg(gyro.sum() / spec.rate_hz) == pytest.approx(3.6, rel=1e-3)
