"""The navigation task over a batch of FMU boats: targets, observations, rewards, resets.

:class:`NavTask` is the single implementation of the task; :class:`~aquashield.sim_fmu.env.AquaticNavEnv`
runs it with one boat and :class:`~aquashield.sim_fmu.vector_env.AquaticNavVectorEnv` with many, so
both environments behave identically per boat.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aquashield.core.contract import (
    BRAKE_POWERS,
    CONTROL_PERIOD_S,
    DISCRETE_MOTOR_TABLE,
    LEG_BRAKE,
    N_OBS,
    N_RAYS,
    ActionMode,
    LegBrake,
    LegBrakeState,
    build_observation,
    check_motor_table,
    motor_powers,
    target_geometry,
)
from aquashield.sim_fmu.fmu import LIDAR_FIELDS, BatchFmu, ResetRequest
from aquashield.sim_fmu.scenario import Scenario, StartMode, TargetMode

VEHICLE_FIELDS = ("north", "east", "heading", "surgeSpeed", "swaySpeed", "yawRate", "leftPropSpeed",
                  "rightPropSpeed")
"""The boat's state as :mod:`aquashield.runtime.hull` orders it (for the shield's lookahead)."""
TASK_FIELDS = (*LIDAR_FIELDS, *VEHICLE_FIELDS, "clearance")


@dataclass
class StepResult:
    """Per-boat arrays of one task step (views into the task's buffers)."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    is_success: np.ndarray
    collision: np.ndarray
    distance_m: np.ndarray


class NavTask:
    """The mapless navigation task of the paper on ``n_boats`` independent boats.

    With ``leg_brake`` a boat that keeps its pose for a new target lying far off its bow
    brakes before the policy steers (:class:`~aquashield.core.contract.LegBrake`): the steps in which
    :meth:`braking` is true command :data:`~aquashield.core.contract.BRAKE_POWERS` whatever action
    is passed, and score as any other step."""

    def __init__(self, scenario: Scenario, n_boats: int, action_mode: ActionMode,
                 fmu_path: str | Path | None = None, motor_table: np.ndarray | None = None,
                 leg_brake: LegBrake | None = None):
        self.scenario = scenario
        self.leg_brake = leg_brake
        self.n = n_boats
        self.action_mode = action_mode
        self.motor_table = DISCRETE_MOTOR_TABLE if motor_table is None else check_motor_table(motor_table)
        from aquashield.sim_fmu import build

        path = fmu_path if fmu_path is not None else build.cached_fmu(n_boats)
        self.fmu = BatchFmu(path, scenario.fmu_parameters(), fields=TASK_FIELDS, step_size_s=CONTROL_PERIOD_S)
        if self.fmu.n_boats != n_boats:
            self.fmu.close()
            raise ValueError(f"FMU {path} holds {self.fmu.n_boats} boats, the task needs {n_boats}")
        o = self.fmu.out_index
        self._lidar = self.fmu.outputs[:, o["lidar[0]"]:o["lidar[0]"] + N_RAYS]
        self._north, self._east = self.fmu.outputs[:, o["north"]], self.fmu.outputs[:, o["east"]]
        self._heading, self._clearance = self.fmu.outputs[:, o["heading"]], self.fmu.outputs[:, o["clearance"]]
        self._surge = self.fmu.outputs[:, o["surgeSpeed"]]
        self.targets = np.zeros((n_boats, 2))
        self._target_n, self._target_e = self.targets[:, 0], self.targets[:, 1]
        self._dist, self._bear = np.zeros(n_boats), np.zeros(n_boats)
        self._reward = np.zeros(n_boats)
        self._collided, self._reached = np.zeros(n_boats, bool), np.zeros(n_boats, bool)
        self._terminated, self._truncated = np.zeros(n_boats, bool), np.zeros(n_boats, bool)
        self._outcome = np.zeros(n_boats, np.intp)
        self.obs = np.zeros((n_boats, N_OBS), np.float32)
        self.prev_distance = np.zeros(n_boats)
        self.episode_steps = np.zeros(n_boats, np.int64)
        self.limit_steps = round(scenario.episode.time_limit_s / CONTROL_PERIOD_S)
        self._start_index = np.zeros(n_boats, np.int64)
        self._target_index = np.zeros(n_boats, np.int64)
        self.last_success = np.zeros(n_boats, bool)
        self.brakes = LegBrakeState(leg_brake or LEG_BRAKE, n_boats, CONTROL_PERIOD_S)
        """The leg brake of each boat (used only with ``leg_brake``)."""
        self.layouts = np.full((n_boats, 2), -1, np.int64)
        """Each boat's (circleMask, boxMask) since its last reset (all -1 on a fixed layout)."""
        self._rasters: dict[tuple[int, int], np.ndarray] = {}
        r = scenario.reward
        self._scale = r.distance_scale_per_m
        self._terminal_reward = np.array([0.0, r.reach, r.collision])
        self._radius = scenario.targets.radius_m
        self._collision_margin = scenario.episode.collision_margin_m
        self._range, self._dmax = scenario.sensors.lidar_range_m, scenario.distance_normaliser_m

    def close(self) -> None:
        self.fmu.close()

    @property
    def brake_steps(self) -> np.ndarray:
        """Control steps each boat has braked for its current target; -1 = not braking."""
        return self.brakes.steps

    # ------------------------------------------------------------- checkpoints
    _STATE_ARRAYS = ("targets", "_dist", "_bear", "_reward", "_collided", "_reached", "_terminated", "_truncated",
                     "_outcome", "obs", "prev_distance", "episode_steps", "_start_index", "_target_index",
                     "last_success", "layouts", "brake_steps")

    def get_state(self) -> dict:
        """Everything needed to continue exactly: the FMU's serialised state, the motor
        commands of the last step (a boat in its autoreset step keeps them) and the task's
        per-boat arrays. Take it between steps (no resets pending)."""
        snap = self.fmu.save_state()
        try:
            fmu = {"data": snap.data, "steps": snap.steps, "episode": list(snap.episode)}
        finally:
            self.fmu.free_state(snap)
        arrays = {k: getattr(self, k).copy() for k in self._STATE_ARRAYS}
        return {"fmu": fmu, "inputs": self.fmu.inputs.copy(), **arrays}

    def set_state(self, state: dict) -> None:
        """Restores :meth:`get_state` (same scenario, boat count and FMU build)."""
        from aquashield.sim_fmu.fmu import FmuSnapshot

        for k in self._STATE_ARRAYS:
            if k == "layouts" and k not in state:  # checkpoints before random layouts: the whole pool
                self.layouts[:] = -1
                continue
            if k == "brake_steps" and k not in state:  # checkpoints before the leg brake
                self.brake_steps[:] = -1
                continue
            dst, src = getattr(self, k), np.asarray(state[k])
            if src.shape != dst.shape:
                raise ValueError(f"checkpoint field {k} has shape {src.shape}, this task {dst.shape} "
                                 "(another boat count?)")
            dst[...] = src  # in place: other arrays are views of these
        f = state["fmu"]
        self.fmu.restore_state(FmuSnapshot(None, int(f["steps"]), list(f["episode"]), f["data"]))
        if "inputs" in state:  # checkpoints before it was saved resume with the inputs the reset left
            self.fmu.inputs[...] = state["inputs"]

    # ------------------------------------------------------------------ resets
    def _raster(self, k: int) -> np.ndarray | None:
        """The clearance raster of boat ``k``'s layout (None: the scenario's fixed one)."""
        if not self.scenario.random_layout.varies:
            return None
        key = (int(self.layouts[k, 0]), int(self.layouts[k, 1]))
        raster = self._rasters.get(key)
        if raster is None:
            if len(self._rasters) >= 4 * self.n:  # layouts rarely repeat: keep the live ones
                live = {(int(c), int(b)) for c, b in self.layouts}
                self._rasters = {q: r for q, r in self._rasters.items() if q in live}
            raster = self._rasters[key] = self.scenario.layout_raster(key)
        return raster

    def _start_pose(self, k: int, rng: np.random.Generator) -> tuple[float, float, float]:
        st = self.scenario.start
        if st.mode is StartMode.FIXED:
            n, e, h = st.poses[self._start_index[k] % len(st.poses)]
            self._start_index[k] += 1
            return n, e, math.radians(h)
        n, e = self.scenario.sample_free_point(rng, st.clearance_m, raster=self._raster(k))
        return n, e, float(rng.uniform(-math.pi, math.pi))

    def _new_target(self, k: int, rng: np.random.Generator, pos: tuple[float, float]) -> None:
        t = self.scenario.targets
        if t.mode is TargetMode.SEQUENCE:
            self.targets[k] = t.points[self._target_index[k] % len(t.points)]
            self._target_index[k] += 1
        else:
            self.targets[k] = self.scenario.sample_free_point(rng, t.clearance_m, pos, t.min_distance_m,
                                                              t.max_distance_m, self._raster(k))

    def begin_episodes(self, boats: list[int], rngs: list[np.random.Generator], restart: list[bool]) -> bool:
        """Starts a new episode on each listed boat.

        ``restart[i]`` resets the boat's counters (a new seed); otherwise a boat whose last
        episode succeeded keeps its pose when the scenario says so. Returns whether any boat
        needs an FMU reset, which takes effect at the next :meth:`step` or :meth:`settle`.
        """
        requests = []
        keep = self.scenario.episode.keep_pose_after_success
        for k, rng, fresh in zip(boats, rngs, restart, strict=True):
            if fresh:
                self._start_index[k] = 0
                self._target_index[k] = 0
            kept = keep and self.last_success[k] and not fresh
            if kept:
                pos = (float(self._north[k]), float(self._east[k]))
            else:
                self.layouts[k] = self.scenario.draw_layout(rng)
                n, e, h = self._start_pose(k, rng)
                requests.append(ResetRequest(k, n, e, h, int(rng.integers(0, 2**31 - 1)),
                                             int(self.layouts[k, 0]), int(self.layouts[k, 1])))
                pos = (n, e)
            self._new_target(k, rng, pos)
            self.brakes.cancel(k)
            if kept and self.leg_brake is not None:  # a boat set afresh starts at rest
                _, b = target_geometry(self._north[k], self._east[k], self._heading[k], *self.targets[k])
                self.brakes.start(k, float(b))
            self.episode_steps[k] = 0
            self.last_success[k] = False
        self.fmu.request_resets(requests)
        return bool(requests)

    def braking(self) -> np.ndarray:
        """Per boat, whether the next :meth:`step` brakes instead of taking its action."""
        if self.leg_brake is None:
            return np.zeros(self.n, bool)
        return self.brakes.braking(self._surge)

    def settle(self) -> None:
        """Applies pending FMU resets with one step in which no boat moves."""
        self.fmu.inputs[:] = 0.0
        self.fmu.step()
        self.refresh_observation()

    def refresh_observation(self) -> None:
        """Recomputes every boat's observation and distance from the current FMU outputs."""
        d, b = target_geometry(self._north, self._east, self._heading, self._target_n, self._target_e,
                               out=(self._dist, self._bear))
        build_observation(self._lidar, self._range, d, b, self._dmax, out=self.obs)
        self.prev_distance[:] = d

    # ------------------------------------------------------------------- step
    def step(self, action: np.ndarray, resetting: np.ndarray | None = None,
             powers: np.ndarray | None = None) -> StepResult:
        """Applies the actions, advances 0.1 s, and scores every boat.

        Boats flagged in ``resetting`` are starting a new episode in this step (NEXT_STEP
        autoreset): their action is ignored, they keep their previous motor commands, and
        they report reward 0 and neither termination nor truncation. ``powers`` ((N, 2) motor
        powers in [-1, 1]), when given, replaces the actions' (a discrete boat's shield may
        command what no action does: the stop). The returned arrays are the task's buffers,
        overwritten by the next step.
        """
        if powers is None:
            powers = motor_powers(action, self.action_mode, self.motor_table)
        else:
            powers = motor_powers(powers, ActionMode.CONTINUOUS)
        if self.leg_brake is not None and (self.brakes.steps >= 0).any():
            brake = self.braking()
            powers[brake] = BRAKE_POWERS
            self.brakes.advance(brake)
        if resetting is None:
            self.fmu.inputs[:] = powers
        else:
            keep = ~resetting
            self.fmu.inputs[keep] = powers[keep]
        self.fmu.step()
        d, b = target_geometry(self._north, self._east, self._heading, self._target_n, self._target_e,
                               out=(self._dist, self._bear))
        obs = build_observation(self._lidar, self._range, d, b, self._dmax, out=self.obs)
        collided = np.less_equal(self._clearance, self._collision_margin, out=self._collided)
        reached = np.less_equal(d, self._radius, out=self._reached)
        reached &= ~collided
        # outcome 0 = sailing on, 1 = reached, 2 = collided (a collision wins over reaching)
        outcome = np.add(reached, collided, out=self._outcome, dtype=np.intp)
        outcome += collided
        reward = np.subtract(self.prev_distance, d, out=self._reward)
        reward *= self._scale
        reward += self._terminal_reward.take(outcome)
        self.prev_distance[:] = d
        self.episode_steps += 1
        terminated = np.not_equal(outcome, 0, out=self._terminated)
        truncated = np.greater_equal(self.episode_steps, self.limit_steps, out=self._truncated)
        truncated &= ~terminated
        if resetting is not None:
            reward[resetting] = 0.0
            terminated[resetting] = truncated[resetting] = reached[resetting] = collided[resetting] = False
            self.episode_steps[resetting] = 0
        self.last_success[:] = reached
        return StepResult(obs, reward, terminated, truncated, reached, collided, d)
