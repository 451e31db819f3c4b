"""The Kalman filter against a simulated boat, its gating, and the observation box."""

from __future__ import annotations

import math

import numpy as np

from aquashield.core.contract import build_observation, target_geometry, wrap_pi
from aquashield.runtime.estimator import EstimatorConfig, StateEstimator, observation_box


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


def test_the_filter_is_filterpys_extended_kalman_filter_step_by_step():
    """The daemon's EKF against filterpy.kalman.ExtendedKalmanFilter fed the same F, Q, H, R and
    measurements (filterpy is the reference; the daemon does not import it)."""
    from filterpy.kalman import ExtendedKalmanFilter

    from aquashield.runtime.estimator import _heading_residual

    t, n, e, psi, gps, comp = _track(T=20.0)
    est = StateEstimator()
    est.update_gps(t[0], *gps[0])
    est.update_compass(t[0], comp[0])
    ref = ExtendedKalmanFilter(dim_x=5, dim_z=2)
    ref.x, ref.P = est.kf.x.copy(), est.kf.P.copy()
    for k in range(1, len(t)):
        est.predict(t[k])  # the daemon's F and Q for this step, and its prediction
        ref.F, ref.Q = est.kf.F, est.kf.Q
        x = ref.x[:, 0]  # filterpy's predict_x is the model's to supply: the same motion model
        x[0] += x[2] * math.cos(x[3]) * est.kf.dt
        x[1] += x[2] * math.sin(x[3]) * est.kf.dt
        x[3] = float(wrap_pi(np.asarray(x[3] + x[4] * est.kf.dt)))
        ref.P = ref.F @ ref.P @ ref.F.T + ref.Q
        np.testing.assert_allclose(est.kf.x, ref.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(est.kf.P, ref.P, rtol=1e-12, atol=1e-12)
        if k % 2 == 0:
            H = est._H_gps
            est.kf.update(gps[k].reshape(2, 1), H, est._R_gps)
            ref.update(gps[k].reshape(2, 1), lambda _x, H=H: H, lambda x, H=H: H @ x, R=est._R_gps)
        H = est._H_psi
        est.kf.update(np.array([[comp[k]]]), H, est._R_psi, residual=_heading_residual)
        ref.update(np.array([[comp[k]]]), lambda _x, H=H: H, lambda x, H=H: H @ x, R=est._R_psi,
                   residual=_heading_residual)
        np.testing.assert_allclose(est.kf.x, ref.x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(est.kf.P, ref.P, rtol=1e-10, atol=1e-12)
    assert abs(est.x[2] - 2.0) < 0.3  # and it tracked the boat: 2 m/s


def test_the_daemon_imports_neither_filterpy_nor_scipy():
    import subprocess
    import sys

    code = ("import sys, aquashield.runtime.daemon; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'filterpy', 'scipy', 'fmpy', 'torch', 'onnx', "
            "'gymnasium', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
