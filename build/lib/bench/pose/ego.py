"""The follower's own global pose from a simulated IMU and GNSS (seeded, reproducible).

Sensor model (the Pillar-Bin paper's IMU figures; see :class:`ImuSpec`):

* gyro (yaw axis): ``w_m = (1 + k_g) w + b_g + n_g``; turn-on bias ``b_g ~ N(0, 0.1 deg/h)``
  (the bias repeatability, taken as 1 sigma), scale factor ``k_g ~ U(-50, 50) ppm`` (the
  "< 50 ppm" repeatability as a bound), white noise of angle random walk ``gyro_arw``
  (the paper gives none; 0.005 deg/sqrt(h), typical of a 0.1 deg/h-class FOG, is assumed and
  configurable);
* accelerometer (forward, left): ``f_m = f + b_a + n_a``; bias ``b_a ~ U(-3.5, 3.5) mg`` per axis
  (the "< 3.5 mg" repeatability as a bound), white noise of density 25 ug/sqrt(Hz), i.e.
  ``sigma = 25e-6 * g * sqrt(rate)`` per sample;
* GNSS: position and velocity fixes at ``gnss.rate_hz`` with white noise ``pos_sigma``
  (RTK-fixed class, 2 cm by default; assumed, the paper gives no GNSS figure) and ``vel_sigma``.

Navigation: a loosely coupled 2D error-state-free EKF at the IMU rate with state
``[px, py, vx, vy, yaw, b_g, b_af, b_al]`` (world position and velocity, yaw, gyro bias and the
two accelerometer biases): strapdown prediction from the IMU, updates from each GNSS fix and a
non-holonomic pseudo-measurement (a ground vehicle's lateral body velocity is zero), which makes
yaw observable on a straight drive. Output: the estimated pose ``(x, y, yaw)`` of the follower at
each LiDAR frame time. The LiDAR is assumed mounted at the follower's reference point, aligned
with its body axes (no lever arm).

Everything random is drawn from one ``numpy.random.Generator`` seeded by the caller.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

G = 9.80665
DEG = np.pi / 180.0
HOUR = 3600.0


@dataclass(frozen=True)
class ImuSpec:
    """IMU error figures, in the units the datasheet uses."""

    rate_hz: float = 100.0
    gyro_bias_deg_h: float = 0.1        # bias repeatability, 1 sigma
    gyro_scale_ppm: float = 50.0        # scale-factor repeatability bound
    gyro_arw_deg_sqrt_h: float = 0.005  # assumed (not in the paper)
    accel_bias_mg: float = 3.5          # bias repeatability bound
    accel_noise_ug_sqrt_hz: float = 25.0

    @property
    def accel_sigma(self) -> float:
        """Per-sample accelerometer noise, m/s^2."""
        return self.accel_noise_ug_sqrt_hz * 1e-6 * G * np.sqrt(self.rate_hz)

    @property
    def gyro_sigma(self) -> float:
        """Per-sample gyro noise, rad/s (ARW in rad/sqrt(s) times sqrt(rate))."""
        return self.gyro_arw_deg_sqrt_h * DEG / np.sqrt(HOUR) * np.sqrt(self.rate_hz)


@dataclass(frozen=True)
class GnssSpec:
    rate_hz: float = 10.0
    pos_sigma_m: float = 0.02
    vel_sigma_mps: float = 0.02


@dataclass(frozen=True)
class ImuErrors:
    """The error state drawn for one run (what the filter does not know)."""

    gyro_bias: float    # rad/s
    gyro_scale: float   # dimensionless
    accel_bias: np.ndarray  # (2,) m/s^2, forward and left


@dataclass
class EgoTrack:
    """The follower's ego-pose over a drive.

    t:         (T,) LiDAR frame times, s.
    truth:     (T, 3) true world pose (x, y, yaw).
    estimate:  (T, 3) IMU/GNSS estimate (yaw wrapped to [-pi, pi)).
    errors:    the drawn sensor errors.
    """

    t: np.ndarray
    truth: np.ndarray
    estimate: np.ndarray
    errors: ImuErrors

    def error_summary(self) -> dict[str, float]:
        d = self.estimate[:, :2] - self.truth[:, :2]
        dyaw = wrap(self.estimate[:, 2] - self.truth[:, 2])
        return {"pos_rmse_m": float(np.sqrt((d ** 2).sum(1).mean())),
                "pos_max_m": float(np.linalg.norm(d, axis=1).max()),
                "yaw_rmse_deg": float(np.rad2deg(np.sqrt((dyaw ** 2).mean()))),
                "yaw_max_deg": float(np.rad2deg(np.abs(dyaw).max()))}


def wrap(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def draw_errors(spec: ImuSpec, rng: np.random.Generator) -> ImuErrors:
    return ImuErrors(gyro_bias=rng.normal(0.0, spec.gyro_bias_deg_h * DEG / HOUR),
                     gyro_scale=rng.uniform(-1, 1) * spec.gyro_scale_ppm * 1e-6,
                     accel_bias=rng.uniform(-1, 1, size=2) * spec.accel_bias_mg * 1e-3 * G)


def simulate_imu(yaw_rate: np.ndarray, accel_body: np.ndarray, spec: ImuSpec, errors: ImuErrors,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """IMU readings for true yaw rate (N,) rad/s and body specific force (N, 2) m/s^2 sampled at
    ``spec.rate_hz``: returns (gyro (N,), accel (N, 2))."""
    n = len(yaw_rate)
    gyro = (1 + errors.gyro_scale) * yaw_rate + errors.gyro_bias + rng.normal(0, spec.gyro_sigma, n)
    accel = accel_body + errors.accel_bias + rng.normal(0, spec.accel_sigma, (n, 2))
    return gyro, accel


class NavFilter:
    """The 8-state IMU/GNSS EKF (see the module docstring). ``x`` (8,), ``P`` (8, 8)."""

    def __init__(self, pose0: np.ndarray, vel0: np.ndarray, imu: ImuSpec, gnss: GnssSpec,
                 init_pos_sigma: float = 0.05, init_vel_sigma: float = 0.05,
                 init_yaw_sigma_deg: float = 1.0, nhc_sigma: float = 0.02) -> None:
        self.x = np.array([pose0[0], pose0[1], vel0[0], vel0[1], pose0[2], 0.0, 0.0, 0.0])
        bg = imu.gyro_bias_deg_h * DEG / HOUR
        ba = imu.accel_bias_mg * 1e-3 * G
        self.P = np.diag([init_pos_sigma ** 2] * 2 + [init_vel_sigma ** 2] * 2
                         + [(init_yaw_sigma_deg * DEG) ** 2, bg ** 2, ba ** 2, ba ** 2])
        self.imu, self.gnss, self.nhc_sigma = imu, gnss, nhc_sigma
        self.dt = 1.0 / imu.rate_hz

    def predict(self, gyro: float, accel: np.ndarray) -> None:
        dt, x = self.dt, self.x
        yaw = x[4]
        f = accel - x[6:8]
        c, s = np.cos(yaw), np.sin(yaw)
        aw = np.array([c * f[0] - s * f[1], s * f[0] + c * f[1]])   # body -> world
        F = np.eye(8)
        F[0, 2] = F[1, 3] = dt
        F[2, 4], F[3, 4] = (-s * f[0] - c * f[1]) * dt, (c * f[0] - s * f[1]) * dt
        F[2, 6], F[2, 7], F[3, 6], F[3, 7] = -c * dt, s * dt, -s * dt, -c * dt
        F[4, 5] = -dt
        x[0:2] += x[2:4] * dt + 0.5 * aw * dt * dt
        x[2:4] += aw * dt
        x[4] += (gyro - x[5]) * dt
        qa, qg = self.imu.accel_sigma ** 2 * dt, self.imu.gyro_sigma ** 2 * dt  # per-step noise
        Q = np.zeros((8, 8))
        Q[2, 2] = Q[3, 3] = qa * dt
        Q[4, 4] = max(qg * dt, 1e-14)
        Q[5, 5] = 1e-16 * dt   # biases: random constants with a little freedom
        Q[6, 6] = Q[7, 7] = 1e-10 * dt
        self.P = F @ self.P @ F.T + Q

    def _update(self, z: np.ndarray, h: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        y = z - h
        S = H @ self.P @ H.T + R
        K = np.linalg.solve(S, H @ self.P).T
        self.x = self.x + K @ y
        IKH = np.eye(8) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T  # Joseph form: stays symmetric PSD

    def update_gnss(self, pos: np.ndarray, vel: np.ndarray) -> None:
        H = np.zeros((4, 8))
        H[0, 0] = H[1, 1] = H[2, 2] = H[3, 3] = 1.0
        R = np.diag([self.gnss.pos_sigma_m ** 2] * 2 + [self.gnss.vel_sigma_mps ** 2] * 2)
        self._update(np.concatenate([pos, vel]), self.x[:4].copy(), H, R)

    def update_nhc(self) -> None:
        """Lateral body velocity ``-sin(yaw) vx + cos(yaw) vy = 0``."""
        vx, vy, yaw = self.x[2], self.x[3], self.x[4]
        s, c = np.sin(yaw), np.cos(yaw)
        H = np.zeros((1, 8))
        H[0, 2], H[0, 3], H[0, 4] = -s, c, -c * vx - s * vy
        self._update(np.zeros(1), np.array([-s * vx + c * vy]), H, np.array([[self.nhc_sigma ** 2]]))


def simulate_ego(t_imu: np.ndarray, truth_imu: dict[str, np.ndarray], frame_every: int,
                 rng: np.random.Generator, imu: ImuSpec = ImuSpec(), gnss: GnssSpec = GnssSpec(),
                 init_yaw_sigma_deg: float = 0.5) -> EgoTrack:
    """Run IMU + GNSS + EKF over a drive and report the pose at every LiDAR frame.

    Args:
        t_imu: (N,) IMU sample times at ``imu.rate_hz`` starting at 0.
        truth_imu: :func:`bench.pose.paths.kinematics` at ``t_imu`` (pose, yaw_rate,
            accel_body, velocity).
        frame_every: IMU samples per LiDAR frame (10 for 100 Hz IMU and 10 Hz LiDAR).
        rng: the run's generator (errors, then noise, in that order: reproducible).
    """
    errors = draw_errors(imu, rng)
    gyro, accel = simulate_imu(truth_imu["yaw_rate"], truth_imu["accel_body"], imu, errors, rng)
    pose, vel = truth_imu["pose"], truth_imu["velocity"]
    n = len(t_imu)
    gnss_every = max(1, round(imu.rate_hz / gnss.rate_hz))
    pos_noise = rng.normal(0, gnss.pos_sigma_m, (n, 2))
    vel_noise = rng.normal(0, gnss.vel_sigma_mps, (n, 2))
    pose0 = pose[0].copy()
    pose0[:2] += pos_noise[0]
    pose0[2] += rng.normal(0, init_yaw_sigma_deg * DEG)
    nav = NavFilter(pose0, vel[0] + vel_noise[0], imu, gnss, init_pos_sigma=max(gnss.pos_sigma_m, 1e-3),
                    init_yaw_sigma_deg=max(init_yaw_sigma_deg, 0.01))
    est = np.empty((n, 3))
    for i in range(n):
        if i > 0:
            # The IMU sample at i-1 drives the step to i (rectangular rule, as a strapdown does).
            nav.predict(gyro[i - 1], accel[i - 1])
        if i % gnss_every == 0 and i > 0:
            nav.update_gnss(pose[i, :2] + pos_noise[i], vel[i] + vel_noise[i])
            nav.update_nhc()
        est[i] = nav.x[[0, 1, 4]]
    frames = np.arange(0, n, frame_every)
    out = est[frames].copy()
    out[:, 2] = wrap(out[:, 2])
    truth = pose[frames].copy()
    truth[:, 2] = wrap(truth[:, 2])
    return EgoTrack(t_imu[frames], truth, out, errors)
