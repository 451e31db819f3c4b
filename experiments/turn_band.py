"""How far out a turn's hull sweeps across the lidar ray at 26 degrees on the turn's side.

The narrowed properties Θ0 / Θ1 (``shield/properties/paper_*.toml``) forbid a turn towards
the near side only while that ray (ray 5 to port, ray 9 to starboard) sees an obstacle
within 9 m. This prints, for each port turn of the discrete action table, the stretch of
ray 5 that the hull's bounding circle covers while the boat holds the turn for 15 s in calm
water on the FMU, entered from full speed ahead and from rest, beside the estimate from the
steady turn (radius R from ``aquashield.sim_fmu.baseline.action_kinematics``: the path crosses the ray
at 2 R sin 25.7 deg, and the circle covers the ray to r / sin 25.7 deg on either side):

    python experiments/turn_band.py
"""

from __future__ import annotations

import numpy as np

from aquashield.core.contract import DISCRETE_MOTOR_TABLE, RAY_ANGLES_DEG, Action
from aquashield.sim_fmu.baseline import CALM_OPEN_WATER, action_kinematics
from aquashield.sim_fmu.fmu import BatchFmu, ResetRequest

HULL_BOUND_M = 0.5 * float(np.hypot(2.0, 1.08))
"""The bounding circle of the 2 m x 1.08 m hull (the FMU's collision pre-check)."""
TURNS = (Action.WEAK_LEFT, Action.LEFT, Action.STRONG_LEFT)
RAY = 5


def swept_band(from_full_speed: bool, hold_s: float = 15.0) -> dict[Action, tuple[float, float]]:
    """(nearest, farthest) range on ray ``RAY`` that each turn's hull circle covers."""
    n = len(TURNS)
    with BatchFmu.open(n, CALM_OPEN_WATER) as fmu:
        fmu.request_resets([ResetRequest(k, 0.0, 0.0, 0.0, 0) for k in range(n)])
        fmu.step()
        if from_full_speed:
            fmu.inputs[:] = DISCRETE_MOTOR_TABLE[Action.STRAIGHT]
            for _ in range(300):
                fmu.step()
        col = fmu.out_index
        start = fmu.outputs[:, [col["north"], col["east"]]].copy()
        heading = fmu.outputs[:, col["heading"]].copy()
        fmu.inputs[:] = DISCRETE_MOTOR_TABLE[list(TURNS)]
        path = []
        for _ in range(round(hold_s / 0.1)):
            fmu.step()
            path.append(fmu.outputs[:, [col["north"], col["east"]]].copy())
    path = np.asarray(path)
    bearing = np.radians(RAY_ANGLES_DEG[RAY])  # positive to port
    out = {}
    for k, turn in enumerate(TURNS):
        ray = np.array([np.cos(heading[k] - bearing), np.sin(heading[k] - bearing)])  # (north, east)
        rel = path[:, k] - start[k]
        along, across = rel @ ray, np.abs(rel @ np.array([-ray[1], ray[0]]))
        touch = across <= HULL_BOUND_M
        half = np.sqrt(HULL_BOUND_M**2 - across[touch] ** 2)
        out[turn] = (float(max(0.0, (along[touch] - half).min())), float((along[touch] + half).max()))
    return out


def steady_estimate() -> dict[Action, float]:
    """The farthest range on the ray that the steady turn's hull circle covers."""
    kin = action_kinematics()
    s = np.sin(np.radians(RAY_ANGLES_DEG[RAY]))
    return {t: 2.0 * kin[t, 0] / abs(kin[t, 1]) * s + HULL_BOUND_M / s for t in TURNS}


def main() -> None:
    full, rest, steady = swept_band(True), swept_band(False), steady_estimate()
    print(f"ray {RAY} at {RAY_ANGLES_DEG[RAY]:.1f} deg to port; hull circle {HULL_BOUND_M:.2f} m")
    print(f"{'turn':<12} {'steady estimate':>16} {'from full speed':>16} {'from rest':>12}")
    for t in TURNS:
        print(f"{t.name:<12} {steady[t]:>14.1f} m {full[t][1]:>14.1f} m {rest[t][1]:>10.1f} m")


if __name__ == "__main__":
    main()
