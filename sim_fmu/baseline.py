"""A reactive, hand-written controller for the demo and for smoke tests.

It is not a learned policy: it steers toward the target and turns away from the side
whose lidar rays read closer. Trained policies replace it once the training issue lands.
"""

from __future__ import annotations

import numpy as np

from sim_fmu.contract import N_RAYS, OBS_BEARING, Action

_LEFT = slice(0, 6)      # rays from port abeam to 26 deg port of the bow
_FRONT = slice(5, 10)    # rays within +-26 deg of the bow
_RIGHT = slice(9, N_RAYS)


def reactive_action(obs: np.ndarray) -> int:
    """A discrete action (0..6) for one observation of the contract."""
    lidar = obs[:N_RAYS]
    front = float(lidar[_FRONT].min())
    left, right = float(lidar[_LEFT].mean()), float(lidar[_RIGHT].mean())
    if front < 0.45:
        # Obstacle ahead: turn hard toward the more open side.
        return int(Action.STRONG_LEFT if left > right else Action.STRONG_RIGHT)
    steer = float(obs[OBS_BEARING]) * 3.0  # positive: target to starboard
    # Keep off whichever side is close.
    steer += 1.5 * max(0.0, 0.35 - float(lidar[_LEFT].min())) - 1.5 * max(0.0, 0.35 - float(lidar[_RIGHT].min()))
    levels = (0.6, 0.3, 0.08)
    for i, lim in enumerate(levels):
        if steer > lim:
            return int(Action.STRONG_RIGHT) + i
        if steer < -lim:
            return int(Action.STRONG_LEFT) - i
    return int(Action.STRAIGHT)
