"""AquaticNavEnv: Gymnasium conformance, the observation and action contracts, rewards."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from aquashield.core.contract import DISCRETE_MOTOR_TABLE, OBS_BEARING, OBS_DISTANCE, Action, ActionMode
from aquashield.sim_fmu.env import AquaticNavEnv
from aquashield.sim_fmu.scenario import Circle, Episode, Sea, Start, StartMode, TargetMode, Targets, load_scenario


def scenario_with(**kw):
    base = load_scenario("training")
    calm = Sea(hs_m=0.0, hs_min_m=0.0, hs_max_m=0.0)
    return replace(base, **({"sea": calm} | kw))


@pytest.mark.parametrize("mode", list(ActionMode))
def test_env_passes_gymnasium_check_env(mode):
    env = AquaticNavEnv("training", mode)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_render_returns_an_rgb_frame():
    env = AquaticNavEnv("training", render_mode="rgb_array")
    try:
        env.reset(seed=0)
        env.step(int(Action.STRAIGHT))
        frame = env.render()
        assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
        assert frame.std() > 10  # not a blank picture
    finally:
        env.close()


def test_observation_contract_bearing_and_distance():
    # Start facing North at the origin of an empty arena; target 10 m East: to starboard.
    sc = scenario_with(circles=(), boxes=(), start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                       targets=Targets(TargetMode.SEQUENCE, ((0.0, 10.0), (0.0, -10.0), (10.0, 0.0))))
    env = AquaticNavEnv(sc)
    try:
        obs, info = env.reset(seed=0)
        assert obs[OBS_BEARING] == pytest.approx(0.5, abs=1e-6)          # +90 deg / 180 deg
        assert obs[OBS_DISTANCE] == pytest.approx(10.0 / sc.arena.diagonal_m, rel=1e-6)
        assert info["distance_m"] == pytest.approx(10.0)
        assert np.all(obs[:15] == 1.0)  # nothing within lidar range... except no walls (25 m away)
        # Second target to port, third dead ahead (each reset without seed moves on).
        env.unwrapped.task.last_success[:] = False
        obs, _ = env.reset()
        assert obs[OBS_BEARING] == pytest.approx(-0.5, abs=1e-6)
        obs, _ = env.reset()
        assert obs[OBS_BEARING] == pytest.approx(0.0, abs=1e-6)
    finally:
        env.close()


def test_observation_lidar_is_normalised_left_to_right():
    sc = scenario_with(circles=(Circle(0.0, -5.0, 1.0),), boxes=(),
                       start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                       targets=Targets(TargetMode.SEQUENCE, ((10.0, 0.0),)))
    env = AquaticNavEnv(sc)
    try:
        obs, _ = env.reset(seed=0)
        assert obs[0] == pytest.approx(4.0 / sc.sensors.lidar_range_m, rel=1e-6)  # port abeam
        assert obs[14] == 1.0
        assert obs.dtype == np.float32 and obs.shape == (17,)
    finally:
        env.close()


def test_discrete_actions_map_through_the_motor_table():
    assert DISCRETE_MOTOR_TABLE[Action.STRAIGHT].tolist() == [1.0, 1.0]
    assert DISCRETE_MOTOR_TABLE[Action.STRONG_RIGHT][0] > DISCRETE_MOTOR_TABLE[Action.STRONG_RIGHT][1]
    assert DISCRETE_MOTOR_TABLE[Action.STRONG_LEFT][0] < DISCRETE_MOTOR_TABLE[Action.STRONG_LEFT][1]
    # Right actions turn to starboard (heading increases), left actions to port.
    sc = scenario_with(circles=(), boxes=(), start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                       targets=Targets(TargetMode.SEQUENCE, ((20.0, 0.0),)))
    rates = {}
    for action in Action:
        env = AquaticNavEnv(sc)
        try:
            env.reset(seed=0)
            for _ in range(30):
                env.step(int(action))
            rates[action] = float(env.unwrapped.task._heading[0])
        finally:
            env.close()
    headings = [rates[a] for a in Action]
    assert all(a > b for a, b in itertools.pairwise(headings))  # monotone right -> left
    assert headings[Action.STRAIGHT] == pytest.approx(0.0, abs=1e-9)


def test_reaching_the_target_pays_one_and_terminates():
    sc = scenario_with(circles=(), boxes=(), start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                       targets=Targets(TargetMode.SEQUENCE, ((8.0, 0.0), (8.0, 8.0)), radius_m=1.0))
    env = AquaticNavEnv(sc)
    try:
        env.reset(seed=0)
        total, steps = 0.0, 0
        while True:
            _, reward, terminated, truncated, info = env.step(int(Action.STRAIGHT))
            total += reward
            steps += 1
            if terminated or truncated:
                break
        assert terminated and not truncated and info["is_success"] and not info["collision"]
        # dense part: 0.1 per metre of progress (7 m to the target's rim) + 1 for reaching
        assert total == pytest.approx(1.0 + 0.1 * (8.0 - info["distance_m"]), abs=1e-6)
        # The next episode keeps the boat's pose (paper protocol) and aims at the next target.
        pos = env.unwrapped.position_m
        _obs, info = env.reset()
        assert env.unwrapped.position_m == pos
        assert info["distance_m"] == pytest.approx(math.hypot(8.0 - pos[0], 8.0 - pos[1]))
    finally:
        env.close()


def test_collision_costs_one_and_terminates():
    sc = scenario_with(circles=(Circle(6.0, 0.0, 1.0),), boxes=(),
                       start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                       targets=Targets(TargetMode.SEQUENCE, ((0.0, 20.0),)))
    env = AquaticNavEnv(sc)
    try:
        env.reset(seed=0)
        for _ in range(100):
            _obs, reward, terminated, _truncated, info = env.step(int(Action.STRAIGHT))
            if terminated:
                break
        assert terminated and info["collision"] and not info["is_success"]
        assert reward < -0.9
        env.reset()
        assert env.unwrapped.position_m == (0.0, 0.0)  # after a failure the boat restarts
    finally:
        env.close()


def test_time_limit_truncates():
    sc = scenario_with(circles=(), boxes=(), start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                       targets=Targets(TargetMode.SEQUENCE, ((0.0, 20.0),)),
                       episode=Episode(time_limit_s=2.0))
    env = AquaticNavEnv(sc, ActionMode.CONTINUOUS)
    try:
        env.reset(seed=0)
        flags = [env.step(np.zeros(2, np.float32))[3] for _ in range(20)]
        assert flags == [False] * 19 + [True]
    finally:
        env.close()


def test_bad_actions_are_refused_with_the_value():
    env = AquaticNavEnv("training")
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"out of range.*0\.\.6"):
            env.step(7)
        with pytest.raises(ValueError, match="out of range"):
            env.step(-1)
        with pytest.raises(ValueError, match="integers"):
            env.step(2.5)
    finally:
        env.close()
    env = AquaticNavEnv("training", ActionMode.CONTINUOUS)
    try:
        env.reset(seed=0)
        with pytest.raises(ValueError, match="non-finite"):
            env.step(np.array([np.nan, 0.5]))
    finally:
        env.close()


def test_a_collision_margin_ends_the_episode_before_contact():
    """With ``episode.collision_margin_m`` the boat sailing at a buoy dead ahead is stopped
    as a collision once its bow comes within the margin, some steps before the contact."""
    ends = {}
    for margin in (0.0, 0.5):
        sc = scenario_with(circles=(Circle(8.0, 0.0, 1.0),), boxes=(),
                           start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                           targets=Targets(TargetMode.SEQUENCE, ((0.0, 20.0),)),
                           episode=Episode(collision_margin_m=margin))
        env = AquaticNavEnv(sc)
        try:
            env.reset(seed=0)
            steps, terminated = 0, False
            while not terminated and steps < 100:
                _obs, reward, terminated, _truncated, info = env.step(int(Action.STRAIGHT))
                steps += 1
            assert terminated and info["collision"] and reward < -0.9
            ends[margin] = steps, env.unwrapped.position_m[0]
        finally:
            env.close()
    # The bow is 1 m ahead of the centre: contact with the buoy's rim at 7 m puts the centre
    # at 6 m; the margin stops the boat at the first step past 5.5 m (0.3 m a step at full speed).
    assert ends[0.5][0] < ends[0.0][0]
    assert 5.5 <= ends[0.5][1] < 5.5 + 0.31 < 6.0 <= ends[0.0][1]
