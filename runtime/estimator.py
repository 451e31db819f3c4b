"""State estimation: an extended Kalman filter over position, speed, heading and yaw rate.

State ``x = [north, east, surge_speed, heading, yaw_rate]`` in the local NED frame. Motion
model: the boat moves along its heading at its surge speed and turns at its yaw rate,
``n' = u cos(psi)``, ``e' = u sin(psi)``, ``psi' = r``, with speed and yaw rate as random
walks (white acceleration and yaw-acceleration noise) and white position noise for what the
model leaves out (sway, drift in waves and current). Measurements: GPS position at the GPS
rate and compass heading at the compass rate, fused as they arrive; the filter predicts to
each measurement's time and to each control cycle.

Why an EKF: the motion model is non-linear in heading (velocity is the speed rotated by
the heading), and that coupling is what lets the compass sharpen the velocity estimate in
turns; a constant-velocity NED model (linear, a plain Kalman filter) lags every turn by
up to a metre per second at this boat's turn rates. The non-linearity over a 0.1 s step
is mild (the heading changes by at most ~2 degrees), so the EKF's first-order
linearisation is accurate and its analytic Jacobians are cheap; a UKF would cost several
model evaluations per step for no measurable gain here. Heading wrap-around is handled by
wrapping the compass innovation (the update's ``residual``) and the heading state.

Outlier gating: a measurement whose innovation has a squared Mahalanobis distance above
the chi-square 99.9 % quantile (13.8 for GPS, 2 dof; 10.8 for the compass, 1 dof) is
rejected and counted, and the filter keeps its prediction. The covariance gives each
state's 3-sigma interval, from which :func:`observation_box` bounds the policy's input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aquashield.core.config import bounded
from aquashield.core.contract import OBS_BEARING, OBS_DISTANCE, OBS_HIGH, OBS_LOW, wrap_pi

N, E, U, PSI, R = range(5)
GATE_GPS = 13.82
"""chi-square(2) 99.9 % quantile."""
GATE_COMPASS = 10.83
"""chi-square(1) 99.9 % quantile."""


@dataclass(frozen=True)
class EstimatorConfig:
    accel_noise: float = bounded(0.5, gt=0.0)
    """Surge acceleration noise density (m/s^2 per sqrt(s)): how fast the speed may change."""
    yaw_accel_noise: float = bounded(0.3, gt=0.0)
    """Yaw acceleration noise density (rad/s^2 per sqrt(s))."""
    drift_noise: float = bounded(0.3, gt=0.0)
    """Position noise density (m/s per sqrt(s)) for sway and drift the model leaves out."""
    gps_std_m: float = bounded(0.5, gt=0.0)
    """GPS position error per axis (1 sigma)."""
    compass_std_rad: float = bounded(math.radians(1.0), gt=0.0)
    """Compass heading error (1 sigma)."""
    sigmas: float = bounded(3.0, gt=0.0)
    """Half-width of the uncertainty box in standard deviations."""


def _heading_residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return wrap_pi(np.asarray(a, float) - np.asarray(b, float))


class _BoatEKF:
    """The extended Kalman filter of filterpy's ``ExtendedKalmanFilter`` (Labbe, *Kalman and
    Bayesian Filters in Python*, ch. 11), with the boat's motion model as its state transition.

    The same equations in the same order (``x = f(x)``, ``P = F P F' + Q``; ``K = P H' S^-1``,
    ``x = x + K y``, the Joseph form ``P = (I - K H) P (I - K H)' + K R K'``) on numpy alone:
    importing filterpy.kalman imports all of filterpy and, through ``filterpy.stats``, all of
    scipy.stats, most of the daemon's memory (docs/results/runtime.md). The tests check it
    step by step against filterpy's class."""

    def __init__(self, dim_x: int):
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.F = np.eye(dim_x)
        self.Q = np.eye(dim_x)
        self.dt = 0.0
        self._I = np.eye(dim_x)

    def predict_x(self) -> None:
        x, dt = self.x[:, 0], self.dt
        x[N] += x[U] * math.cos(x[PSI]) * dt
        x[E] += x[U] * math.sin(x[PSI]) * dt
        x[PSI] = float(wrap_pi(np.asarray(x[PSI] + x[R] * dt)))

    def predict(self) -> None:
        self.predict_x()
        self.P = np.dot(self.F, self.P).dot(self.F.T) + self.Q

    def update(self, z: np.ndarray, H: np.ndarray, R: np.ndarray, residual=np.subtract) -> None:
        PHT = np.dot(self.P, H.T)
        S = np.dot(H, PHT) + R
        K = PHT.dot(np.linalg.inv(S))
        y = residual(z, np.dot(H, self.x))
        self.x = self.x + np.dot(K, y)
        I_KH = self._I - np.dot(K, H)
        self.P = np.dot(I_KH, self.P).dot(I_KH.T) + np.dot(K, R).dot(K.T)


class StateEstimator:
    def __init__(self, cfg: EstimatorConfig = EstimatorConfig()):
        self.cfg = cfg
        self.kf = _BoatEKF(dim_x=5)
        self.t: float | None = None
        self.has_position = self.has_heading = False
        self.rejected_gps = self.rejected_compass = 0
        self._H_gps = np.zeros((2, 5))
        self._H_gps[0, N] = self._H_gps[1, E] = 1.0
        self._H_psi = np.zeros((1, 5))
        self._H_psi[0, PSI] = 1.0
        self._R_gps = np.eye(2) * cfg.gps_std_m**2
        self._R_psi = np.array([[cfg.compass_std_rad**2]])
        self.kf.P = np.diag([1e4, 1e4, 4.0, 10.0, 1.0])

    @property
    def ready(self) -> bool:
        return self.has_position and self.has_heading

    @property
    def x(self) -> np.ndarray:
        return self.kf.x[:, 0]

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(np.maximum(np.diag(self.kf.P), 0.0))

    @property
    def velocity_ned(self) -> tuple[float, float]:
        x = self.x
        return x[U] * math.cos(x[PSI]), x[U] * math.sin(x[PSI])

    def predict(self, t: float) -> None:
        """Advances the state to time ``t`` (s, monotonic); earlier times are ignored."""
        if self.t is None:
            self.t = t
            return
        dt = t - self.t
        if dt <= 0:
            return
        x, c = self.x, self.cfg
        cs, sn = math.cos(x[PSI]), math.sin(x[PSI])
        F = np.eye(5)
        F[N, U], F[N, PSI] = cs * dt, -x[U] * sn * dt
        F[E, U], F[E, PSI] = sn * dt, x[U] * cs * dt
        F[PSI, R] = dt
        Q = np.zeros((5, 5))
        Q[N, N] = Q[E, E] = c.drift_noise**2 * dt
        Q[U, U] = c.accel_noise**2 * dt
        q = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]) * c.yaw_accel_noise**2
        Q[np.ix_([PSI, R], [PSI, R])] = q
        self.kf.dt, self.kf.F, self.kf.Q = dt, F, Q
        self.kf.predict()
        self.t = t

    def _gate(self, y: np.ndarray, H: np.ndarray, R: np.ndarray, gate: float) -> bool:
        S = H @ self.kf.P @ H.T + R
        return float(y @ np.linalg.solve(S, y)) <= gate

    def update_gps(self, t: float, north_m: float, east_m: float) -> bool:
        """Fuses a GPS fix; returns False when it is gated out as an outlier."""
        self.predict(t)
        z = np.array([north_m, east_m])
        if not self.has_position:
            self.kf.x[N, 0], self.kf.x[E, 0] = z
            self.kf.P[N, N] = self.kf.P[E, E] = self.cfg.gps_std_m**2
            self.has_position = True
            return True
        if not self._gate(z - self.x[[N, E]], self._H_gps, self._R_gps, GATE_GPS):
            self.rejected_gps += 1
            return False
        H = self._H_gps
        self.kf.update(z.reshape(2, 1), H, self._R_gps)
        return True

    def update_compass(self, t: float, heading_rad: float) -> bool:
        """Fuses a compass heading; returns False when gated out."""
        self.predict(t)
        if not self.has_heading:
            self.kf.x[PSI, 0] = float(wrap_pi(np.asarray(heading_rad)))
            self.kf.P[PSI, PSI] = self.cfg.compass_std_rad**2
            self.has_heading = True
            return True
        innov = float(_heading_residual(heading_rad, self.x[PSI]))
        if not self._gate(np.array([innov]), self._H_psi, self._R_psi, GATE_COMPASS):
            self.rejected_compass += 1
            return False
        H = self._H_psi
        self.kf.update(np.array([[heading_rad]]), H, self._R_psi, residual=_heading_residual)
        self.kf.x[PSI, 0] = float(wrap_pi(np.asarray(self.kf.x[PSI, 0])))
        return True

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of [north, east, heading] at ``sigmas`` standard deviations."""
        x, s = self.x[[N, E, PSI]], self.std[[N, E, PSI]] * self.cfg.sigmas
        return x - s, x + s


def observation_box(obs: np.ndarray, est: StateEstimator, target_ne: tuple[float, float], distance_max_m: float,
                    lidar_halfwidth: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on the observation over the estimator's uncertainty box.

    The target distance ranges over the distances from the position box to the target;
    the bearing over the bearing interval from that box, widened by the heading interval
    (to [-1, 1] when the target lies inside the box or the interval wraps); the lidar
    entries by ``lidar_halfwidth`` (normalised ranges; the lidar is not filtered).
    """
    lo, hi = obs.astype(np.float64).copy(), obs.astype(np.float64).copy()
    (n_lo, e_lo, p_lo), (n_hi, e_hi, p_hi) = est.box()
    tn, te = target_ne
    dn_near = 0.0 if n_lo <= tn <= n_hi else min(abs(tn - n_lo), abs(tn - n_hi))
    de_near = 0.0 if e_lo <= te <= e_hi else min(abs(te - e_lo), abs(te - e_hi))
    dn_far, de_far = max(abs(tn - n_lo), abs(tn - n_hi)), max(abs(te - e_lo), abs(te - e_hi))
    lo[OBS_DISTANCE] = math.hypot(dn_near, de_near) / distance_max_m
    hi[OBS_DISTANCE] = math.hypot(dn_far, de_far) / distance_max_m
    if dn_near == 0.0 and de_near == 0.0:
        lo[OBS_BEARING], hi[OBS_BEARING] = -1.0, 1.0
    else:
        corners = [math.atan2(te - e, tn - n) for n in (n_lo, n_hi) for e in (e_lo, e_hi)]
        ref = corners[0]
        rel = [ref + math.remainder(c - ref, 2 * math.pi) for c in corners]  # unwrap around the first
        b_lo, b_hi = min(rel) - p_hi, max(rel) - p_lo
        if b_hi - b_lo >= 2 * math.pi:
            lo[OBS_BEARING], hi[OBS_BEARING] = -1.0, 1.0
        else:
            centre = math.remainder((b_lo + b_hi) / 2, 2 * math.pi)
            half = (b_hi - b_lo) / 2
            if centre - half < -math.pi or centre + half > math.pi:  # crosses the +-pi seam
                lo[OBS_BEARING], hi[OBS_BEARING] = -1.0, 1.0
            else:
                lo[OBS_BEARING], hi[OBS_BEARING] = (centre - half) / math.pi, (centre + half) / math.pi
    lo[:OBS_DISTANCE] -= lidar_halfwidth
    hi[:OBS_DISTANCE] += lidar_halfwidth
    return np.maximum(lo, OBS_LOW).astype(np.float32), np.minimum(hi, OBS_HIGH).astype(np.float32)
