"""The leg brake: a new target far off the bow is preceded by both motors astern until the
boat has stopped, in the simulator's task as the daemon flies it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from aquashield.core.contract import LEG_BRAKE, Action, LegBrake
from aquashield.sim_fmu.env import AquaticNavEnv
from aquashield.sim_fmu.scenario import Sea, Start, StartMode, TargetMode, Targets, load_scenario


def _out_and_back(second: tuple[float, float]):
    """Calm empty basin, the boat at the origin facing North; targets 15 m ahead, then ``second``."""
    base = load_scenario("training")
    return replace(base, circles=(), boxes=(), sea=Sea(hs_m=0.0, hs_min_m=0.0, hs_max_m=0.0),
                   start=Start(StartMode.FIXED, ((0.0, 0.0, 0.0),)),
                   targets=Targets(TargetMode.SEQUENCE, ((15.0, 0.0), second)))


def _reach_first(env) -> None:
    env.reset(seed=0)
    for _ in range(200):
        _, _, term, trunc, info = env.step(int(Action.STRAIGHT))
        if term or trunc:
            break
    assert info["is_success"]
    assert env.task._surge[0] > 2.5  # under way at the first target


def test_leg_brake_settings_are_checked():
    for bad in ({"angle_deg": -1.0}, {"angle_deg": 190.0}, {"angle_deg": float("nan")},
                {"stop_speed_mps": -0.1}, {"max_s": float("inf")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            LegBrake(**bad)
    assert LEG_BRAKE.angle_deg == 60.0  # ArduPilot Rover's WP_PIVOT_ANGLE default
    assert LEG_BRAKE.wanted(np.radians(61.0)) and not LEG_BRAKE.wanted(np.radians(-59.0))
    assert LEG_BRAKE.holds(1.0, 0.0) and not LEG_BRAKE.holds(0.2, 0.0) and not LEG_BRAKE.holds(1.0, 3.0)


def test_a_target_behind_the_boat_is_preceded_by_a_full_stop():
    env = AquaticNavEnv(_out_and_back((0.0, 0.0)), leg_brake=LEG_BRAKE)
    try:
        _reach_first(env)
        obs, info = env.reset()  # keeps the pose: the next target lies dead astern
        assert abs(obs[16]) > 0.9 and info["braking"]
        speeds, steps = [env.task._surge[0]], 0
        while info["braking"]:
            # the action is ignored while the brake holds: a full-ahead request does not go ahead
            _, _, term, trunc, info = env.step(int(Action.STRAIGHT))
            assert not (term or trunc)
            speeds.append(env.task._surge[0])
            steps += 1
        assert np.all(np.diff(speeds) < 0)  # it slowed every step
        assert speeds[-1] <= LEG_BRAKE.stop_speed_mps < speeds[-2]
        assert 3 <= steps < LEG_BRAKE.max_s / 0.1
        assert env.task.fmu.inputs[0].tolist() == [-1.0, -1.0]  # the last braking command
        env.step(int(Action.STRAIGHT))  # released: the policy's action flies again
        assert env.task.fmu.inputs[0].tolist() == [1.0, 1.0]
    finally:
        env.close()


def test_no_brake_for_a_target_ahead_nor_without_the_rule():
    for scenario, brake in ((_out_and_back((30.0, 3.0)), LEG_BRAKE), (_out_and_back((0.0, 0.0)), None)):
        env = AquaticNavEnv(scenario, leg_brake=brake)
        try:
            _reach_first(env)
            _, info = env.reset()
            assert not info["braking"]
            env.step(int(Action.STRAIGHT))
            assert env.task.fmu.inputs[0].tolist() == [1.0, 1.0]
        finally:
            env.close()


def test_the_brake_survives_a_snapshot():
    env = AquaticNavEnv(_out_and_back((0.0, 0.0)), leg_brake=LEG_BRAKE)
    try:
        _reach_first(env)
        env.reset()
        env.step(0)
        snap = env.task.get_state()
        first = [env.step(0)[4]["braking"] for _ in range(40)]
        env.task.set_state(snap)
        again = [env.step(0)[4]["braking"] for _ in range(40)]
        assert first == again and first[0] and not first[-1]
    finally:
        env.close()
