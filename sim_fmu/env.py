"""``AquaticNavEnv``: the paper's aquatic navigation task as a Gymnasium environment."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from aquashield.core.contract import CONTROL_PERIOD_S, N_OBS, OBS_HIGH, OBS_LOW, ActionMode, LegBrake
from aquashield.sim_fmu.nav import VEHICLE_FIELDS, NavTask
from aquashield.sim_fmu.scenario import Scenario, load_scenario


def observation_space() -> spaces.Box:
    return spaces.Box(OBS_LOW, OBS_HIGH, (N_OBS,), np.float32)


def action_space(mode: ActionMode) -> spaces.Space:
    if mode is ActionMode.DISCRETE:
        return spaces.Discrete(7)
    return spaces.Box(-1.0, 1.0, (2,), np.float32)


class AquaticNavEnv(gym.Env[np.ndarray, np.int64 | np.ndarray]):
    """Mapless navigation to random targets among obstacles, on the AquaDrone FMU.

    Observation: 17 float32 (see :mod:`aquashield.core.contract`). Actions: ``Discrete(7)``
    steering commands or ``Box(-1, 1, (2,))`` motor powers, chosen at construction; the
    steering commands map to motor powers through ``motor_table`` (default: the
    contract's ``DISCRETE_MOTOR_TABLE``; a policy built for another table carries it).
    Reward: ``scale * (d(t-1) - d(t))`` plus +1 on reaching the target and -1 on a
    collision; both end the episode (``terminated``), the time limit truncates it.
    ``info`` carries ``is_success``, ``collision`` and ``distance_m``, and ``braking``: whether
    the next step brakes for a sharp leg (``leg_brake``, :class:`~aquashield.core.contract.LegBrake`;
    off by default), ignoring its action; ``reset()``'s info also ``kept_pose``: whether the boat
    kept its pose (and its obstacle layout) from the last episode.

    After a success the next ``reset()`` keeps the boat where it is and draws a new
    target (the paper's protocol), unless the scenario turns that off or a seed is given.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": round(1.0 / CONTROL_PERIOD_S)}

    def __init__(self, scenario: str | Path | Scenario = "training",
                 action_mode: ActionMode | str = ActionMode.DISCRETE, render_mode: str | None = None,
                 fmu_path: str | Path | None = None, motor_table: np.ndarray | None = None,
                 leg_brake: LegBrake | None = None):
        self.scenario = load_scenario(scenario)
        self.action_mode = ActionMode(action_mode)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}; supported: {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.observation_space = observation_space()
        self.action_space = action_space(self.action_mode)
        self._task = NavTask(self.scenario, 1, self.action_mode, fmu_path, motor_table, leg_brake)
        self._trail: list[tuple[float, float]] = []
        self._needs_restart = True

    @property
    def task(self) -> NavTask:
        return self._task

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        restart = seed is not None or self._needs_restart
        self._needs_restart = False
        moved = self._task.begin_episodes([0], [self.np_random], [restart])
        if moved:
            self._task.settle()
        else:
            self._task.refresh_observation()
        self._trail = [self.position_m]
        return self._task.obs[0].copy(), {"distance_m": float(self._task.prev_distance[0]),
                                          "braking": bool(self._task.braking()[0]), "kept_pose": not moved}

    def step(self, action: np.int64 | np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        return self._step(np.asarray(action).reshape(1, -1 if self.action_mode is ActionMode.CONTINUOUS else 1))

    def step_motors(self, motors: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """:meth:`step` with (left, right) motor powers in [-1, 1] in place of an action, in either
        action mode (a shield's command that no discrete action gives)."""
        return self._step(None, np.asarray(motors, np.float64).reshape(1, 2))

    def vehicle_state(self) -> tuple[float, ...]:
        """The boat's true (north, east, heading, surge, sway, yaw rate, left and right propeller
        speed), as :mod:`aquashield.runtime.hull` orders them."""
        o, out = self._task.fmu.out_index, self._task.fmu.outputs[0]
        return tuple(float(out[o[k]]) for k in VEHICLE_FIELDS)

    @property
    def forward_speed_mps(self) -> float:
        """The boat's true forward speed over ground."""
        return float(self._task._surge[0])

    @property
    def lidar_m(self) -> np.ndarray:
        """The lidar's 15 ranges (m) at the last step."""
        return self._task._lidar[0].copy()

    def _step(self, action, powers=None):
        r = self._task.step(action, powers=powers)
        self._trail.append(self.position_m)
        info = {"is_success": bool(r.is_success[0]), "collision": bool(r.collision[0]),
                "distance_m": float(r.distance_m[0]), "braking": bool(self._task.braking()[0])}
        return r.obs[0].copy(), float(r.reward[0]), bool(r.terminated[0]), bool(r.truncated[0]), info

    @property
    def position_m(self) -> tuple[float, float]:
        """True (north, east) of the boat."""
        return float(self._task._north[0]), float(self._task._east[0])

    @property
    def target_m(self) -> tuple[float, float]:
        return float(self._task.targets[0, 0]), float(self._task.targets[0, 1])

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from aquashield.sim_fmu.plot import render_frame

        return render_frame(self.scenario, self._trail, float(self._task._heading[0]), self.target_m,
                            self._task._lidar[0])

    def close(self) -> None:
        self._task.close()
        super().close()
