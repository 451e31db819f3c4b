"""The discrete motor table: its turning performance on the FMU, and policies that carry their own."""

import numpy as np
import pytest

from aquashield.core.contract import DISCRETE_MOTOR_TABLE, Action, ActionMode, check_motor_table, motor_powers
from aquashield.sim_fmu.baseline import action_kinematics
from aquashield.sim_fmu.env import AquaticNavEnv


def test_the_pivot_turns_brake_and_turn_tightest():
    kin = action_kinematics()  # steady (speed, yaw rate) per action in calm water
    radius = kin[:, 0] / np.maximum(np.abs(kin[:, 1]), 1e-9)
    assert kin[Action.STRAIGHT, 0] == pytest.approx(3.0, abs=0.05)
    assert kin[Action.STRONG_RIGHT, 0] < 1.2 and radius[Action.STRONG_RIGHT] < 3.0
    assert np.all(np.diff(kin[:4, 0]) > 0) and np.all(np.diff(radius[:3]) > 0)  # stronger = slower, tighter
    assert kin[Action.STRONG_RIGHT, 1] > 0 > kin[Action.STRONG_LEFT, 1]  # NED yaw: + to starboard
    assert kin[:, 0] == pytest.approx(kin[::-1, 0]) and kin[:, 1] == pytest.approx(-kin[::-1, 1])


def test_an_environment_flies_the_table_it_is_given():
    old = DISCRETE_MOTOR_TABLE.copy()
    old[0], old[6] = [1.0, -0.6], [-0.6, 1.0]
    tracks = []
    for table in (None, old):
        env = AquaticNavEnv("evaluation", motor_table=table)
        env.reset(seed=3)
        for _ in range(30):
            env.step(np.int64(Action.STRONG_RIGHT))
        tracks.append(env.position_m)
        env.close()
    ref = AquaticNavEnv("evaluation", action_mode=ActionMode.DISCRETE)
    ref.reset(seed=3)
    for _ in range(30):
        ref.step(np.int64(Action.STRONG_RIGHT))
    assert tracks[0] == pytest.approx(ref.position_m)
    assert np.hypot(*np.subtract(tracks[0], tracks[1])) > 0.5  # a different turn
    ref.close()


def test_bad_motor_tables_are_refused():
    with pytest.raises(ValueError, match=r"7 \(left, right\) pairs"):
        check_motor_table([[1.0, 1.0]] * 6)
    with pytest.raises(ValueError, match=r"in \[-1, 1\]"):
        AquaticNavEnv("evaluation", motor_table=np.full((7, 2), 1.5))
    assert motor_powers(np.array([0]), ActionMode.DISCRETE, np.full((7, 2), 0.5)).tolist() == [[0.5, 0.5]]
