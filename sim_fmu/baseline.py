"""A hand-written baseline controller: a dynamic-window planner over the 7 discrete actions.

It is not a learned policy. For each action it predicts the steady-turn arc the boat
would sail for a few seconds (speed and yaw rate of that action, measured once on the
FMU in calm water), discards arcs that pass too close to the obstacle points seen by
the lidar, and picks the admissible arc that ends best aligned with, and closest to,
the target (Fox, Burgard & Thrun, "The dynamic window approach to collision
avoidance", IEEE RAM 1997, reduced to the discrete action set). It reads only the
observation of the contract, like a policy would.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np

from aquashield.core.contract import DISCRETE_MOTOR_TABLE, N_RAYS, OBS_BEARING, OBS_DISTANCE, RAY_ANGLES_DEG, Action

CALM_OPEN_WATER = {"waves.Hs": 0.0, "waves.HsMin": 0.0, "waves.HsMax": 0.0, "arena.northMin": -500.0,
                   "arena.northMax": 500.0, "arena.eastMin": -500.0, "arena.eastMax": 500.0}
"""FMU parameters for calm water with the arena's walls far away: the boat's own kinematics."""
HULL_RADIUS_M = 1.15
"""Radius of the circle around the 2 m x 1.08 m hull, plus a little margin."""


@cache
def action_kinematics() -> np.ndarray:
    """(7, 2) steady (speed m/s, yaw rate rad/s) of each discrete action, measured on the FMU."""
    from aquashield.sim_fmu.fmu import BatchFmu, ResetRequest

    with BatchFmu.open(len(Action), CALM_OPEN_WATER) as fmu:
        fmu.request_resets([ResetRequest(k, 0.0, 0.0, 0.0, 0) for k in range(len(Action))])
        fmu.step()
        fmu.inputs[:] = DISCRETE_MOTOR_TABLE
        for _ in range(300):
            fmu.step()
        return np.stack([fmu.outputs[:, fmu.out_index["surgeSpeed"]],
                         fmu.outputs[:, fmu.out_index["yawRate"]]], axis=1)


class DwaController:
    """Chooses a discrete action from one observation (see the module docstring)."""

    def __init__(self, lidar_range_m: float, distance_max_m: float, horizon_s: float = 5.0,
                 margin_m: float = 0.8):
        self.lidar_range_m = lidar_range_m
        self.distance_max_m = distance_max_m
        self.margin_m = margin_m
        kin = action_kinematics()
        t = np.arange(1, int(horizon_s / 0.25) + 1) * 0.25
        # Arc points in the body frame (x forward, y starboard) for each action: (7, T, 2).
        u, r = kin[:, :1], kin[:, 1:]
        turn = np.abs(r) > 1e-6
        safe_r = np.where(turn, r, 1.0)
        x = np.where(turn, u / safe_r * np.sin(safe_r * t), u * t)
        y = np.where(turn, u / safe_r * (1 - np.cos(safe_r * t)), 0.0)
        self._arcs = np.stack([x, y], axis=2)
        self._end_heading = r[:, 0] * t[-1]
        ang = np.radians(RAY_ANGLES_DEG)  # positive to port
        self._ray_xy = np.stack([np.cos(ang), -np.sin(ang)], axis=1)

    def __call__(self, obs: np.ndarray) -> int:
        ranges = np.asarray(obs[:N_RAYS], float) * self.lidar_range_m
        seen = ranges < self.lidar_range_m - 1e-6
        hits = ranges[:, None] * self._ray_xy
        # Rays are 12.9 deg apart: join neighbouring hits into segments so that a buoy
        # between two rays still blocks the arcs through it.
        both = seen[:-1] & seen[1:]
        f = np.linspace(0.0, 1.0, 5)[None, :, None]
        seg = hits[:-1][both][:, None] * (1 - f) + hits[1:][both][:, None] * f
        points = np.concatenate([hits[seen], seg.reshape(-1, 2)])
        if points.size:
            gaps = np.linalg.norm(self._arcs[:, :, None, :] - points[None, None], axis=3).min(axis=(1, 2))
        else:
            gaps = np.full(len(Action), np.inf)
        clear = gaps - HULL_RADIUS_M
        bearing = float(obs[OBS_BEARING]) * math.pi
        dist = float(obs[OBS_DISTANCE]) * self.distance_max_m
        target = np.array([dist * math.cos(bearing), dist * math.sin(bearing)])
        # Progress: how far the arc's end is from the target, and where it then points.
        end = self._arcs[:, -1, :]
        to_go = np.linalg.norm(target - end, axis=1)
        aim = np.arctan2(target[1] - end[:, 1], target[0] - end[:, 0]) - self._end_heading
        aim = np.abs((aim + math.pi) % (2 * math.pi) - math.pi)
        score = -to_go - 2.0 * aim + np.minimum(clear, 3.0)
        # When the target is closer than the horizon, only how near the arc passes matters.
        if dist < 6.0:
            score = -np.linalg.norm(self._arcs - target, axis=2).min(axis=1) + np.minimum(clear, 3.0)
        admissible = clear > self.margin_m
        if not admissible.any():
            return int(np.argmax(clear))  # everything is tight: take the most open arc
        score[~admissible] = -np.inf
        return int(np.argmax(score))
