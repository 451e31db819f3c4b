"""``AquaticNavVectorEnv``: many boats in one FMU instance, stepped by one ``fmi2DoStep``.

Follows ``gymnasium.vector.VectorEnv``. Autoreset mode is ``AutoresetMode.NEXT_STEP``
(Gymnasium's default): the step that ends a sub-environment's episode returns its final
observation with ``terminated`` or ``truncated`` set; the *next* step ignores that
sub-environment's action and returns the first observation of its new episode, with
reward 0 and both flags false. A boat that reached its target sails on from where it is
(when the scenario keeps the pose after success, as in the paper); any other boat is
reset by the FMU in that step and does not move during it.

``reset(seed=s)`` seeds sub-environment ``i`` with ``s + i``, so sub-environment ``i``
of a vector env and an :class:`~aquashield.sim_fmu.env.AquaticNavEnv` reset with seed ``s + i``
start from the same pose, target and sea.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from aquashield.core.contract import CONTROL_PERIOD_S, ActionMode, LegBrake
from aquashield.sim_fmu.env import action_space, observation_space
from aquashield.sim_fmu.nav import NavTask
from aquashield.sim_fmu.scenario import Scenario, load_scenario


class AquaticNavVectorEnv(VectorEnv):
    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": AutoresetMode.NEXT_STEP,
                                          "render_fps": round(1.0 / CONTROL_PERIOD_S)}

    def __init__(self, num_envs: int, scenario: str | Path | Scenario = "training",
                 action_mode: ActionMode | str = ActionMode.DISCRETE, fmu_path: str | Path | None = None,
                 leg_brake: LegBrake | None = None):
        """``leg_brake``: the vehicle's stop before a sharp leg (:class:`~aquashield.core.contract.LegBrake`;
        None, the default: none); the actions of the boats that brake in a step are ignored."""
        if num_envs < 1:
            raise ValueError(f"num_envs={num_envs} must be at least 1")
        self.num_envs = num_envs
        self.scenario = load_scenario(scenario)
        self.action_mode = ActionMode(action_mode)
        self.single_observation_space = observation_space()
        self.single_action_space = action_space(self.action_mode)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._task = NavTask(self.scenario, num_envs, self.action_mode, fmu_path, leg_brake=leg_brake)
        self._rngs = [seeding.np_random()[0] for _ in range(num_envs)]
        self._autoreset = np.zeros(num_envs, bool)
        self._all = np.ones(num_envs, bool)
        self._started = False

    @property
    def task(self) -> NavTask:
        return self._task

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            if len(seed) != self.num_envs:
                raise ValueError(f"got {len(seed)} seeds for {self.num_envs} sub-environments")
            seeds = list(seed)
        for i, s in enumerate(seeds):
            if s is not None or not self._started:
                self._rngs[i] = seeding.np_random(s)[0]
        self._started = True
        boats = list(range(self.num_envs))
        self._task.begin_episodes(boats, self._rngs, [True] * self.num_envs)
        self._task.settle()
        self._autoreset[:] = False
        info = {"distance_m": self._task.prev_distance.copy(), "_distance_m": self._all.copy()}
        return self._task.obs.copy(), info

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if not self._started:
            raise RuntimeError("call reset() before step()")
        resetting = None
        if self._autoreset.any():
            resetting = self._autoreset.copy()
            idx = np.flatnonzero(resetting).tolist()
            self._task.begin_episodes(idx, [self._rngs[i] for i in idx], [False] * len(idx))
        r = self._task.step(actions, resetting)
        np.logical_or(r.terminated, r.truncated, out=self._autoreset)
        info = {"is_success": r.is_success.copy(), "_is_success": self._all, "collision": r.collision.copy(),
                "_collision": self._all, "distance_m": r.distance_m.copy(), "_distance_m": self._all}
        return r.obs.copy(), r.reward.copy(), r.terminated.copy(), r.truncated.copy(), info

    def get_state(self) -> dict:
        """A picklable snapshot of every sub-environment (simulation, task, random
        streams, pending autoresets) for exact checkpoint and resume."""
        if not self._started:
            raise RuntimeError("call reset() before get_state()")
        return {"task": self._task.get_state(), "rngs": [r.bit_generator.state for r in self._rngs],
                "autoreset": self._autoreset.copy(), "num_envs": self.num_envs, "scenario": self.scenario.name}

    def set_state(self, state: dict) -> None:
        """Continues from :meth:`get_state` of an env with the same scenario and size."""
        if state["num_envs"] != self.num_envs or state["scenario"] != self.scenario.name:
            raise ValueError(f"checkpoint holds {state['num_envs']} sub-environments of scenario "
                             f"{state['scenario']!r}; this env has {self.num_envs} of {self.scenario.name!r}")
        self._task.set_state(state["task"])
        for r, st in zip(self._rngs, state["rngs"], strict=True):
            r.bit_generator.state = st
        self._autoreset[:] = state["autoreset"]
        self._started = True

    def close_extras(self, **kwargs: Any) -> None:
        self._task.close()
