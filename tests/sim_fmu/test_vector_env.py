"""AquaticNavVectorEnv follows gymnasium.vector conventions, NEXT_STEP autoreset."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from aquashield.core.contract import ActionMode
from aquashield.sim_fmu.scenario import Circle, Start, StartMode, TargetMode, Targets, load_scenario
from aquashield.sim_fmu.vector_env import AquaticNavVectorEnv


def test_spaces_and_shapes():
    env = AquaticNavVectorEnv(6, "training", ActionMode.CONTINUOUS)
    try:
        assert env.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP
        assert env.observation_space.shape == (6, 17) and env.action_space.shape == (6, 2)
        obs, info = env.reset(seed=3)
        assert obs.shape == (6, 17) and obs.dtype == np.float32 and env.observation_space.contains(obs)
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        assert rew.shape == term.shape == trunc.shape == (6,)
        assert set(info) >= {"is_success", "_is_success", "collision", "distance_m"}
    finally:
        env.close()


def test_next_step_autoreset_after_a_collision():
    sc = replace(load_scenario("training"), circles=(Circle(6.0, 0.0, 1.0),), boxes=(),
                 start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                 targets=Targets(TargetMode.SEQUENCE, ((-20.0, 20.0),)))
    env = AquaticNavVectorEnv(2, sc, ActionMode.CONTINUOUS)
    try:
        env.reset(seed=0)
        go_and_wait = np.array([[1.0, 1.0], [0.0, 0.0]], np.float32)  # boat 0 rams the buoy
        for _ in range(60):
            _, rew, term, trunc, info = env.step(go_and_wait)
            if term[0]:
                break
        assert term[0] and info["collision"][0] and rew[0] < -0.9
        assert not term[1] and not trunc[1]
        steps_1 = env.task.episode_steps[1]
        _obs, rew, term, trunc, info = env.step(go_and_wait)
        # Sub-env 0 restarts at its start pose: reward 0, no flags, a fresh episode counter,
        # and the boat did not move during the reset step.
        assert rew[0] == 0.0 and not term[0] and not trunc[0] and not info["collision"][0]
        assert env.task.episode_steps[0] == 0
        assert (float(env.task._north[0]), float(env.task._east[0])) == (0.0, 0.0)
        # Sub-env 1 stepped on as usual.
        assert env.task.episode_steps[1] == steps_1 + 1
        for _ in range(10):
            env.step(go_and_wait)
        assert env.task.episode_steps[0] == 10 and float(env.task._north[0]) > 0.5  # accelerating from rest
    finally:
        env.close()


def test_reset_with_seed_list_and_wrong_length():
    env = AquaticNavVectorEnv(3, "training")
    try:
        a, _ = env.reset(seed=[1, 2, 3])
        b, _ = env.reset(seed=1)
        assert a.tobytes() == b.tobytes()
        with pytest.raises(ValueError, match="3 sub-environments"):
            env.reset(seed=[1, 2])
    finally:
        env.close()


def test_step_before_reset_is_refused():
    env = AquaticNavVectorEnv(2, "training")
    try:
        with pytest.raises(RuntimeError, match="reset"):
            env.step(np.zeros(2, np.int64))
    finally:
        env.close()


def test_a_snapshot_taken_in_an_autoreset_step_continues_exactly():
    # Boat 0 reaches a target 3 m ahead and keeps its pose and speed into the next episode:
    # in that autoreset step it sails on with its previous motor command, which the snapshot
    # must carry (a fresh env's command buffer holds zeros).
    sc = replace(load_scenario("training"), circles=(), boxes=(), start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                 targets=Targets(TargetMode.SEQUENCE, ((3.0, 0.0), (3.0, 20.0))))
    assert sc.episode.keep_pose_after_success
    act = np.array([[0.8, 0.6], [0.3, 0.3]], np.float32)
    a, b = AquaticNavVectorEnv(2, sc, ActionMode.CONTINUOUS), AquaticNavVectorEnv(2, sc, ActionMode.CONTINUOUS)
    try:
        a.reset(seed=0)
        b.reset(seed=1)
        for _ in range(100):
            _, _, term, _, info = a.step(act)
            if term[0]:
                break
        assert term[0] and info["is_success"][0]
        b.set_state(a.get_state())
        for _ in range(5):
            oa, ra, *_ = a.step(-act)
            ob, rb, *_ = b.step(-act)
            assert np.array_equal(oa, ob) and np.array_equal(ra, rb)
    finally:
        a.close()
        b.close()


def test_a_varied_scenario_gives_each_episode_its_own_layout_and_places_boat_and_target_clear_of_it():
    sc = load_scenario("varied")
    env = AquaticNavVectorEnv(4, sc)
    try:
        env.reset(seed=3)
        task, o = env.task, env.task.fmu.out_index
        seen, rng = set(), np.random.default_rng(0)
        success = np.zeros(4, bool)
        for _ in range(600):
            layouts = task.layouts.copy()
            _, _, term, trunc, info = env.step(rng.integers(0, 7, 4))
            for k in np.flatnonzero(task.episode_steps == 0):  # autoreset step: a new episode began
                layout = tuple(task.layouts[k])
                if success[k]:  # sailing on from the reached target: same pose, same layout
                    assert layout == tuple(layouts[k])
                else:
                    seen.add(layout)
                    n, e = task.fmu.outputs[k, o["north"]], task.fmu.outputs[k, o["east"]]
                    assert sc.point_clearance(np.array([n]), np.array([e]), layout)[0] >= sc.start.clearance_m - 1e-6
                tn, te = task.targets[k]
                assert sc.point_clearance(np.array([tn]), np.array([te]), layout)[0] >= sc.targets.clearance_m
            success = info["is_success"].copy()
        assert len(seen) >= 8
        # the layout is part of the snapshot
        twin = AquaticNavVectorEnv(4, sc)
        try:
            twin.reset(seed=99)
            twin.set_state(env.get_state())
            assert np.array_equal(twin.task.layouts, task.layouts)
            acts = rng.integers(0, 7, (50, 4))
            for a in acts:
                assert np.array_equal(env.step(a)[0], twin.step(a)[0])
        finally:
            twin.close()
    finally:
        env.close()


def test_a_snapshot_without_layouts_restores_the_whole_pool():
    env = AquaticNavVectorEnv(2, "training")
    try:
        env.reset(seed=0)
        state = env.get_state()
        del state["task"]["layouts"]  # a checkpoint written before random layouts
        env.task.layouts[:] = 5
        env.set_state(state)
        assert (env.task.layouts == -1).all()
    finally:
        env.close()
