"""The Kalman filter against a simulated boat, its gating, and the observation box."""

from __future__ import annotations

import math

import numpy as np

from runtime.estimator import EstimatorConfig, StateEstimator, observation_box
from sim_fmu.contract import build_observation, target_geometry, wrap_pi


def _track(T=30.0, dt=0.1, seed=0):
    """A boat turning at 0.2 rad/s at 2 m/s; GPS at 5 Hz (0.5 m noise), compass at 10 Hz (1 deg)."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, T, dt)
    psi = 0.3 + 0.2 * t
    n = np.cumsum(2.0 * np.cos(psi) * dt)
    e = np.cumsum(2.0 * np.sin(psi) * dt)
    gps = np.stack([n, e], 1) + rng.normal(0, 0.5, (len(t), 2))
    comp = psi + rng.normal(0, math.radians(1.0), len(t))
    return t, n, e, psi, gps, comp


def test_filter_tracks_a_turning_boat_better_than_raw_gps():
    t, n, e, psi, gps, comp = _track()
    est = StateEstimator()
    errs, raw, nis, speed = [], [], [], []
    for k, tk in enumerate(t):
        if k % 2 == 0:
            est.update_gps(tk, *gps[k])
        est.update_compass(tk, float(comp[k] % (2 * math.pi)))
        if tk > 5:
            errs.append(math.hypot(est.x[0] - n[k], est.x[1] - e[k]))
            raw.append(math.hypot(gps[k, 0] - n[k], gps[k, 1] - e[k]))
            assert abs(float(wrap_pi(np.asarray(est.x[3] - psi[k])))) < math.radians(5)
            speed.append(est.x[2])
            nis.append(((est.x[0] - n[k]) / est.std[0]) ** 2 + ((est.x[1] - e[k]) / est.std[1]) ** 2)
    assert np.mean(errs) < 0.8 * np.mean(raw)
    assert abs(np.mean(speed) - 2.0) < 0.1 and np.std(speed) < 0.3
    assert abs(est.x[4] - 0.2) < 0.05
    # Consistency: the position error is covered by the filter's covariance (mean NEES ~ 2 for 2 dof).
    assert np.mean(nis) < 6.0
    assert est.rejected_gps == 0


def test_heading_wraps_across_north():
    est = StateEstimator()
    est.update_gps(0.0, 0.0, 0.0)
    for k in range(60):  # heading sweeping through 2 pi -> 0
        est.update_compass(0.1 * k, (6.1 + 0.02 * k) % (2 * math.pi))
    assert abs(float(wrap_pi(np.asarray(est.x[3] - (6.1 + 0.02 * 59))))) < math.radians(2)
    assert est.rejected_compass == 0


def test_outliers_are_gated():
    est = StateEstimator()
    for k in range(50):
        est.update_gps(0.1 * k, 0.0, 0.0)
        est.update_compass(0.1 * k, 1.0)
    assert not est.update_gps(5.0, 40.0, -30.0)  # a 50 m jump
    assert not est.update_compass(5.0, 1.0 + math.pi / 2)
    assert est.rejected_gps == 1 and est.rejected_compass == 1
    assert math.hypot(est.x[0], est.x[1]) < 0.5


def test_observation_box_contains_the_observations_of_poses_in_the_uncertainty_box():
    rng = np.random.default_rng(3)
    est = StateEstimator(EstimatorConfig(gps_std_m=2.0, compass_std_rad=math.radians(5)))
    est.update_gps(0.0, 3.0, -2.0)
    est.update_compass(0.0, 0.7)
    est.predict(1.0)
    lidar = rng.uniform(2, 10, (1, 15))
    for target in ((20.0, 15.0), (3.5, -1.5), (-30.0, 0.0)):
        x = est.x
        d, b = target_geometry(np.array([x[0]]), np.array([x[1]]), np.array([x[3]]), np.array([target[0]]),
                               np.array([target[1]]))
        obs = build_observation(lidar, 10.0, d, b, 70.0)[0]
        lo, hi = observation_box(obs, est, target, 70.0)
        assert np.all(lo <= obs) and np.all(obs <= hi)
        (n0, e0, p0), (n1, e1, p1) = est.box()
        for _ in range(2000):
            n, e, p = rng.uniform(n0, n1), rng.uniform(e0, e1), rng.uniform(p0, p1)
            d, b = target_geometry(np.array([n]), np.array([e]), np.array([p]), np.array([target[0]]),
                                   np.array([target[1]]))
            o = build_observation(lidar, 10.0, d, b, 70.0)[0]
            assert np.all(lo - 1e-6 <= o) and np.all(o <= hi + 1e-6), (target, o - lo, hi - o)
